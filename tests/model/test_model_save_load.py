"""save_model / load_model: a round trip reproduces the network exactly; a missing or
unfitting file is a UserError naming it."""

import json

import pytest
import torch
from safetensors.torch import save_file

from cnsdata.errors import UserError
from cnstrain.model import CNSNet, ModelConfig, load_model, read_model_config, save_model
from cnstrain.model.serialization import CONFIG_KEY, FORMAT, FORMAT_KEY

TINY = dict(image_size=32, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=4,
            fine_width=8, controller_width=32, controller_depth=1)


@pytest.mark.parametrize("rep", ["P", "M"])
def test_round_trip(tmp_path, rep):
    torch.manual_seed(1)
    model = CNSNet(ModelConfig(representation=rep, **TINY)).eval()
    path = save_model(model, tmp_path / "sub" / "model.safetensors")
    assert not list(path.parent.glob("*.partial"))
    loaded = load_model(path)
    assert loaded.config == model.config and not loaded.training
    cur, des = (torch.randint(0, 256, (2, 3, 32, 48), dtype=torch.uint8) for _ in range(2))
    with torch.no_grad():
        a, b = model(cur, des), loaded(cur, des)
    assert torch.equal(a.log_norm, b.log_norm) and torch.equal(a.direction, b.direction)


def test_saving_is_byte_deterministic_and_the_header_canonical(tmp_path):
    """The same weights and config give the same bytes however often they are saved (safetensors
    alone orders its metadata map differently from call to call); the canonical header holds what
    safetensors wrote: the same tensors and metadata load from both."""
    from safetensors import safe_open
    from safetensors.torch import save

    from cnstrain.model.serialization import canonical_header

    torch.manual_seed(2)
    model = CNSNet(ModelConfig(**TINY)).eval()
    blobs = {save_model(model, tmp_path / f"m{i}.safetensors").read_bytes() for i in range(8)}
    assert len(blobs) == 1
    blob = blobs.pop()
    n = int.from_bytes(blob[:8], "little")
    assert n % 8 == 0 and blob[8:9] == b"{"
    header = blob[8:8 + n].decode().rstrip()
    assert header == json.dumps(json.loads(header), sort_keys=True, separators=(",", ":"))
    raw = save({k: v.contiguous() for k, v in model.state_dict().items()}, metadata={"b": "2", "a": "1", "c": "3"})
    (tmp_path / "raw.safetensors").write_bytes(raw)
    (tmp_path / "canon.safetensors").write_bytes(canonical_header(raw))
    with safe_open(str(tmp_path / "raw.safetensors"), "pt") as f, safe_open(str(tmp_path / "canon.safetensors"), "pt") as g:
        assert f.metadata() == g.metadata() == {"a": "1", "b": "2", "c": "3"}
        assert sorted(f.keys()) == sorted(g.keys())
        assert all(torch.equal(f.get_tensor(k), g.get_tensor(k)) for k in f.keys())


def test_missing_file(tmp_path):
    path = tmp_path / "nope.safetensors"
    with pytest.raises(UserError, match="no such model file") as err:
        load_model(path)
    assert str(path) in str(err.value)


def test_not_safetensors(tmp_path):
    path = tmp_path / "model.safetensors"
    path.write_bytes(b"\x00" * 64)
    with pytest.raises(UserError, match="not a safetensors model file"):
        load_model(path)


def test_safetensors_without_config(tmp_path):
    path = tmp_path / "bare.safetensors"
    save_file({"x": torch.zeros(2)}, str(path))
    with pytest.raises(UserError, match="not a cnstrain model"):
        load_model(path)


def test_weights_that_do_not_fit_the_config(tmp_path):
    small = CNSNet(ModelConfig(**TINY))
    path = tmp_path / "mismatch.safetensors"
    other = ModelConfig(**(TINY | {"anchors": 8}))  # 64 representation channels, not 16
    meta = {CONFIG_KEY: json.dumps(other.to_dict()), FORMAT_KEY: FORMAT}
    save_file({k: v.contiguous() for k, v in small.state_dict().items()}, str(path), metadata=meta)
    assert read_model_config(path) == other
    with pytest.raises(UserError, match="fusion.rep_in.weight has shape") as err:
        load_model(path)
    assert str(path) in str(err.value)


def test_invalid_stored_config(tmp_path):
    path = tmp_path / "badcfg.safetensors"
    meta = {CONFIG_KEY: json.dumps({"anchors": 0}), FORMAT_KEY: FORMAT}
    save_file({"x": torch.zeros(1)}, str(path), metadata=meta)
    with pytest.raises(UserError, match="ModelConfig.anchors"):
        load_model(path)


def test_pretrained_model_reloads_without_its_checkpoint(tmp_path):
    from test_model_pretrained import timm_state_dict

    ckpt = tmp_path / "vit.safetensors"
    save_file(timm_state_dict(depth=1), str(ckpt))
    model = CNSNet(ModelConfig(pretrained_backbone=str(ckpt), pretrained_depth=1, **TINY)).eval()
    path = save_model(model, tmp_path / "m.safetensors")
    ckpt.unlink()
    loaded = load_model(path)
    torch.testing.assert_close(loaded.backbone.vit.pos_embed, model.backbone.vit.pos_embed)
    assert not any(p.requires_grad for p in loaded.backbone.vit.parameters())
