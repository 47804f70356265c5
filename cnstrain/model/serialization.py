"""Saving and loading a trained network: one .safetensors file holding the weights and, in
its metadata, the ModelConfig as JSON. safetensors holds tensors only, so loading can never
run code (the weights_only guarantee). The file is written next to its destination and
renamed into place, so a crash never leaves a half-written model. The header is written in one
canonical order (keys sorted), so the same weights and config give the same bytes: an export
reproduces exactly (safetensors itself orders the metadata map differently from call to call).

A pretrained backbone's frozen weights are saved with the rest: a saved model loads without
the original checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from cnsdata.errors import UserError
from cnsdata.fileio import atomic_write_bytes

from .config import ModelConfig
from .network import CNSNet

CONFIG_KEY = "cnstrain.model_config"
FORMAT_KEY = "cnstrain.format"
FORMAT = "cnsnet-1"


def canonical_header(blob: bytes) -> bytes:
    """A safetensors file's bytes with its JSON header rewritten with sorted keys (padded with
    spaces to a multiple of 8 bytes, as the format allows); the tensor data, whose offsets are
    relative to the end of the header, is unchanged."""
    n = int.from_bytes(blob[:8], "little")
    header = json.dumps(json.loads(blob[8:8 + n]), sort_keys=True, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)
    return len(header).to_bytes(8, "little") + header + blob[8 + n:]


def save_model(model: CNSNet, path: str | Path) -> Path:
    """Write ``model`` (weights + config) to ``path`` (.safetensors), atomically and
    byte-deterministically."""
    from safetensors.torch import save

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    meta = {CONFIG_KEY: json.dumps(model.config.to_dict(), sort_keys=True), FORMAT_KEY: FORMAT}
    atomic_write_bytes(path, canonical_header(save(state, metadata=meta)))
    return path


def read_model_config(path: str | Path) -> ModelConfig:
    """The ModelConfig stored in a saved model's metadata."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise UserError("no such model file", path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except Exception as exc:
        raise UserError(f"not a safetensors model file ({type(exc).__name__})", path) from None
    if meta.get(FORMAT_KEY) != FORMAT or CONFIG_KEY not in meta:
        raise UserError(f"not a cnstrain model: its metadata has no {CONFIG_KEY!r} of format {FORMAT!r}", path)
    try:
        return ModelConfig.from_dict(json.loads(meta[CONFIG_KEY]))
    except (ValueError, TypeError) as exc:
        raise UserError(f"stored model config is invalid: {exc}", path) from None


def load_model(path: str | Path, device: str | torch.device = "cpu") -> CNSNet:
    """The network saved at ``path``, in eval mode, on ``device``."""
    from safetensors.torch import load_file

    path = Path(path)
    config = read_model_config(path)
    model = CNSNet(config, load_pretrained=False)
    state = load_file(str(path))
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    if missing or unexpected:
        raise UserError(
            f"weights do not fit the stored config: missing {missing[:3]}, unexpected {unexpected[:3]}", path
        )
    for k, v in expected.items():
        if v.shape != state[k].shape:
            raise UserError(f"weights do not fit the stored config: {k} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}", path)
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


__all__ = ["save_model", "load_model", "read_model_config"]
