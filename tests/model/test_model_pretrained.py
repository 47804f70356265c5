"""The timm ViT-B/16 adapter: a randomly initialised state dict with timm's exact key names and
ViT-B widths (two blocks, to stay fast) loads from .safetensors and .pth, frozen; a missing or
unfitting file is a UserError naming the file and the problem."""

import pytest
import torch
from safetensors.torch import save_file

from cnsdata.errors import UserError
from cnstrain.model import CNSNet, ModelConfig
from cnstrain.model.pretrained import expected_shapes, load_timm_vit_b16

DEPTH = 2
TINY = dict(image_size=64, width=32, heads=2, matching_layers=("cross",), anchors=4, fine_width=8,
            controller_width=32, controller_depth=1, pretrained_depth=DEPTH)


def timm_state_dict(depth=DEPTH, grid=14, seed=0):
    gen = torch.Generator().manual_seed(seed)
    sd = {k: 0.02 * torch.randn(shape, generator=gen) for k, shape in expected_shapes(depth).items()}
    sd["pos_embed"] = 0.02 * torch.randn(1, 1 + grid * grid, 768, generator=gen)
    sd["head.weight"] = torch.randn(1000, 768, generator=gen)  # classifier: ignored
    sd["head.bias"] = torch.zeros(1000)
    return sd


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    sd = timm_state_dict()
    path = tmp_path_factory.mktemp("vit") / "vit_b16.safetensors"
    save_file(sd, str(path))
    return path, sd


def test_loads_into_the_network_frozen(checkpoint):
    path, sd = checkpoint
    model = CNSNet(ModelConfig(pretrained_backbone=str(path), **TINY))
    vit = model.backbone.vit
    torch.testing.assert_close(vit.blocks[1].mlp.fc2.weight, sd["blocks.1.mlp.fc2.weight"])
    torch.testing.assert_close(vit.cls_token, sd["cls_token"])
    # pos_embed: the class position kept, the 14 x 14 grid resampled to the 4 x 4 of 64 px.
    assert vit.pos_embed.shape == (1, 1 + 16, 768)
    torch.testing.assert_close(vit.pos_embed[:, :1], sd["pos_embed"][:, :1])
    assert not any(p.requires_grad for p in vit.parameters())
    cur = torch.randint(0, 256, (1, 3, 64, 64), dtype=torch.uint8)
    out = model(cur, cur.flip(-1))
    out.log_norm.sum().backward()
    assert all(p.grad is None for p in vit.parameters())
    assert model.backbone.proj.weight.grad.abs().sum() > 0


def test_pth_at_its_native_grid_copies_pos_embed(tmp_path, checkpoint):
    _, sd = checkpoint
    path = tmp_path / "vit.pth"
    torch.save({"model": sd}, path)  # a {"model": ...} wrapper, as many trainers write
    vit = load_timm_vit_b16(path, DEPTH, grid=14)
    torch.testing.assert_close(vit.pos_embed, sd["pos_embed"])
    x = torch.randn(1, 3, 224, 224)
    assert vit(x).shape == (1, 196, 768)


def test_grid_only_pos_embed_is_accepted(tmp_path):
    sd = timm_state_dict(grid=14)
    sd["pos_embed"] = sd["pos_embed"][:, 1:]
    path = tmp_path / "noclass.safetensors"
    save_file(sd, str(path))
    vit = load_timm_vit_b16(path, DEPTH, grid=14)
    assert torch.all(vit.pos_embed[:, 0] == 0)
    torch.testing.assert_close(vit.pos_embed[:, 1:], sd["pos_embed"])


def test_missing_file(tmp_path):
    path = tmp_path / "absent.safetensors"
    with pytest.raises(UserError, match="no such checkpoint file") as err:
        CNSNet(ModelConfig(pretrained_backbone=str(path), **TINY))
    assert str(path) in str(err.value)


def test_unreadable_file(tmp_path):
    path = tmp_path / "garbage.pth"
    path.write_bytes(b"not a checkpoint at all")
    with pytest.raises(UserError, match="cannot read checkpoint") as err:
        load_timm_vit_b16(path, DEPTH, 4)
    assert str(path) in str(err.value)


def test_wrong_shape(tmp_path):
    sd = timm_state_dict()
    sd["blocks.0.attn.qkv.weight"] = torch.zeros(3 * 384, 384)  # a ViT-S block
    path = tmp_path / "vit_s.safetensors"
    save_file(sd, str(path))
    with pytest.raises(UserError, match=r"blocks\.0\.attn\.qkv\.weight has shape \(1152, 384\), expected \(2304, 768\)") as err:
        load_timm_vit_b16(path, DEPTH, 4)
    assert str(path) in str(err.value)


def test_missing_keys(tmp_path):
    sd = timm_state_dict()
    del sd["norm.weight"]
    path = tmp_path / "no_norm.safetensors"
    save_file(sd, str(path))
    with pytest.raises(UserError, match="missing norm.weight") as err:
        load_timm_vit_b16(path, DEPTH, 4)
    assert str(path) in str(err.value)


def test_too_few_blocks(checkpoint):
    path, _ = checkpoint
    with pytest.raises(UserError, match="it has 2 blocks, pretrained_depth is 3"):
        load_timm_vit_b16(path, 3, 4)
