"""Forward and backward of the whole network for each conditioning (S, P, M), in fp32 and
under bf16 autocast: shapes, finiteness, fp32 matching outputs, and gradients reaching the
backbone through the score matrix."""

import pytest
import torch

from cnstrain.losses import servo_loss
from cnstrain.model import CNSNet, ModelConfig

TINY = dict(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=4,
            fine_width=8, controller_width=32, controller_depth=1)


def images(B, H, W, seed):
    gen = torch.Generator().manual_seed(seed)
    return [torch.randint(0, 256, (B, 3, H, W), dtype=torch.uint8, generator=gen) for _ in range(2)]


@pytest.mark.parametrize("amp", [False, True], ids=["fp32", "bf16"])
@pytest.mark.parametrize("rep", ["P", "S", "M"])
def test_forward_backward(rep, amp):
    torch.manual_seed(0)
    model = CNSNet(ModelConfig(representation=rep, **TINY))
    cur, des = images(2, 48, 64, seed=1)  # not square: 3 x 4 patches
    v_target = torch.randn(2, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        out = model(cur, des)
        total, loss_norm, loss_dir = servo_loss(out, v_target)
    assert out.grid == (3, 4)
    assert out.log_norm.shape == (2,) and out.direction.shape == (2, 6)
    assert out.scores.shape == (2, 12, 12) and out.confidence.shape == (2, 12)
    assert out.scores.dtype == torch.float32 and out.confidence.dtype == torch.float32  # fp32 under autocast
    torch.testing.assert_close(out.scores.sum(-1), torch.ones(2, 12))
    assert torch.isfinite(total) and torch.isfinite(out.velocity()).all()
    total.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    # The backbone learns only through S -> representation -> controller.
    assert grads["backbone.patch_embed.weight"].abs().sum() > 0
    assert grads["matcher.layers.1.attn.kv.weight"].abs().sum() > 0


def test_frozen_backbone_gets_no_gradient():
    model = CNSNet(ModelConfig(freeze_backbone=True, **TINY))
    cur, des = images(1, 32, 32, seed=2)
    servo_loss(model(cur, des), torch.randn(1, 6))[0].backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    assert model.matcher.layers[0].attn.q.weight.grad is not None


def test_rejects_float_images_and_bad_sizes():
    model = CNSNet(ModelConfig(**TINY))
    cur, des = images(1, 32, 32, seed=3)
    with pytest.raises(TypeError, match="uint8"):
        model(cur.float(), des.float())
    with pytest.raises(ValueError, match="multiple of the patch"):
        model(cur[..., :24], des[..., :24])
