"""A larger pretrained ViT as the frozen coarse-feature backbone, read from a local file (and
:func:`pretrained_backbone`, which builds whichever pretrained backbone a config asks for: this
ViT, or XFeat from its installed wheel, :mod:`cnstrain.model.xfeat`).

The paper uses AM-RADIOv2.5 ViT-B/16. The practical case supported here is a timm ViT-B/16
state dict (``vit_base_patch16_224`` layout) in a local .safetensors or .pth file: nothing is
downloaded. :class:`TimmViTB16` re-implements that architecture with timm's parameter names,
so the file loads without timm. Its absolute position embedding (``pos_embed``, class token
first; a grid-only one is accepted too) is resampled bicubically to the model's patch grid on
load, and again on the fly when an image of another size comes in. The 768-d features are
projected to the matcher width by a trainable linear layer (:class:`PretrainedBackbone`).

Every problem with the file (missing, unreadable, missing keys, wrong shapes, too few blocks)
raises :class:`cnsdata.errors.UserError` naming the file.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from cnsdata.errors import UserError

VIT_B_WIDTH = 768
VIT_B_HEADS = 12
VIT_B_MLP = 3072
VIT_B_PATCH = 16
TIMM_MEAN = (0.5, 0.5, 0.5)
TIMM_STD = (0.5, 0.5, 0.5)
"""Normalisation of timm's augreg ViT-B/16 weights (vit_base_patch16_224.augreg*)."""


class _PatchEmbed(nn.Module):
    def __init__(self):
        super().__init__()
        self.proj = nn.Conv2d(3, VIT_B_WIDTH, VIT_B_PATCH, stride=VIT_B_PATCH)


class _Attention(nn.Module):
    def __init__(self):
        super().__init__()
        self.qkv = nn.Linear(VIT_B_WIDTH, 3 * VIT_B_WIDTH)
        self.proj = nn.Linear(VIT_B_WIDTH, VIT_B_WIDTH)

    def forward(self, x):
        B, N, C = x.shape
        q, k, v = self.qkv(x).view(B, N, 3, VIT_B_HEADS, -1).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C))


class _Mlp(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(VIT_B_WIDTH, VIT_B_MLP)
        self.fc2 = nn.Linear(VIT_B_MLP, VIT_B_WIDTH)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class _Block(nn.Module):
    def __init__(self):
        super().__init__()
        self.norm1 = nn.LayerNorm(VIT_B_WIDTH, eps=1e-6)
        self.attn = _Attention()
        self.norm2 = nn.LayerNorm(VIT_B_WIDTH, eps=1e-6)
        self.mlp = _Mlp()

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def resample_pos_embed(pos: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Patch position embedding [1, G_h * G_w, C] (square G) -> [1, grid_h * grid_w, C], bicubic."""
    n = pos.shape[1]
    side = math.isqrt(n)
    if (side, side) == tuple(grid):
        return pos
    img = pos.reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
    img = F.interpolate(img, size=tuple(grid), mode="bicubic", align_corners=False)
    return img.permute(0, 2, 3, 1).reshape(1, grid[0] * grid[1], -1).to(pos.dtype)


class TimmViTB16(nn.Module):
    """timm's ViT-B/16 (names and shapes), the first ``depth`` blocks, position embedding for
    a ``grid`` x ``grid`` patch grid. [B, 3, H, W] -> patch features [B, H16 * W16, 768]."""

    mean, std = TIMM_MEAN, TIMM_STD

    def __init__(self, depth: int = 12, grid: int = 14):
        super().__init__()
        self.patch_embed = _PatchEmbed()
        self.cls_token = nn.Parameter(torch.zeros(1, 1, VIT_B_WIDTH))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, VIT_B_WIDTH))
        self.blocks = nn.ModuleList([_Block() for _ in range(depth)])
        self.norm = nn.LayerNorm(VIT_B_WIDTH, eps=1e-6)
        self.out_dim = VIT_B_WIDTH

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.patch_embed.proj(x)  # [B, 768, H16, W16]
        grid = tuple(x.shape[-2:])
        x = x.flatten(2).transpose(1, 2)  # [B, N, 768]
        pos = self.pos_embed
        x = x + resample_pos_embed(pos[:, 1:], grid)
        cls = (self.cls_token + pos[:, :1]).expand(x.shape[0], -1, -1)
        x = torch.cat([cls, x], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)[:, 1:]  # drop the class token


def expected_shapes(depth: int) -> dict[str, tuple[int, ...]]:
    """The timm keys :class:`TimmViTB16` needs, with their shapes (pos_embed checked apart)."""
    C, M = VIT_B_WIDTH, VIT_B_MLP
    shapes = {
        "patch_embed.proj.weight": (C, 3, VIT_B_PATCH, VIT_B_PATCH),
        "patch_embed.proj.bias": (C,),
        "cls_token": (1, 1, C),
        "norm.weight": (C,),
        "norm.bias": (C,),
    }
    for i in range(depth):
        p = f"blocks.{i}."
        shapes |= {
            p + "norm1.weight": (C,), p + "norm1.bias": (C,),
            p + "attn.qkv.weight": (3 * C, C), p + "attn.qkv.bias": (3 * C,),
            p + "attn.proj.weight": (C, C), p + "attn.proj.bias": (C,),
            p + "norm2.weight": (C,), p + "norm2.bias": (C,),
            p + "mlp.fc1.weight": (M, C), p + "mlp.fc1.bias": (M,),
            p + "mlp.fc2.weight": (C, M), p + "mlp.fc2.bias": (C,),
        }
    return shapes


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a local .safetensors or .pth file (torch.load with weights_only=True; a
    ``{"model": ...}`` or ``{"state_dict": ...}`` wrapper is unwrapped)."""
    path = Path(path)
    if not path.is_file():
        raise UserError("no such checkpoint file", path)
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any failure to parse is the file's fault
        raise UserError(f"cannot read checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})", path) from None
    for wrapper in ("model", "state_dict"):
        if isinstance(sd, dict) and isinstance(sd.get(wrapper), dict):
            sd = sd[wrapper]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise UserError("is not a state dict of tensors", path)
    return sd


def load_timm_vit_b16(path: str | Path, depth: int, grid: int) -> TimmViTB16:
    """A frozen :class:`TimmViTB16` with the first ``depth`` blocks of the file at ``path``."""
    sd = read_state_dict(path)
    shapes = expected_shapes(depth)
    missing = [k for k in list(shapes) + ["pos_embed"] if k not in sd]
    if missing:
        n_blocks = len({k.split(".")[1] for k in sd if k.startswith("blocks.") and k.endswith("attn.qkv.weight")})
        hint = f"; it has {n_blocks} blocks, pretrained_depth is {depth}" if any(k.startswith("blocks.") for k in missing) else ""
        more = f" and {len(missing) - 3} more" if len(missing) > 3 else ""
        raise UserError(
            f"not a timm ViT-B/16 checkpoint: missing {', '.join(missing[:3])}{more}{hint}", path
        )
    for k, shape in shapes.items():
        if tuple(sd[k].shape) != shape:
            raise UserError(f"not a ViT-B/16 checkpoint: {k} has shape {tuple(sd[k].shape)}, expected {shape}", path)
    pos = sd["pos_embed"]
    n = pos.shape[1] if pos.dim() == 3 else -1
    has_cls_pos = n > 1 and math.isqrt(n - 1) ** 2 == n - 1
    if pos.dim() != 3 or pos.shape[0] != 1 or pos.shape[2] != VIT_B_WIDTH or not (has_cls_pos or math.isqrt(n) ** 2 == n):
        raise UserError(f"pos_embed has shape {tuple(pos.shape)}, expected (1, [1 +] G*G, {VIT_B_WIDTH})", path)
    cls_pos = pos[:, :1] if has_cls_pos else torch.zeros(1, 1, VIT_B_WIDTH, dtype=pos.dtype)
    patch_pos = pos[:, 1:] if has_cls_pos else pos
    model = TimmViTB16(depth, grid)
    state = {k: sd[k].float() for k in shapes}
    state["pos_embed"] = torch.cat([cls_pos, resample_pos_embed(patch_pos, (grid, grid))], dim=1).float()
    model.load_state_dict(state, strict=True)
    return model.requires_grad_(False)


class PretrainedBackbone(nn.Module):
    """A frozen pretrained encoder (its patch features [B, N, D], D = ``encoder.out_dim``; its
    ``mean`` / ``std`` the normalisation it expects) and a trainable projection D -> ``width``:
    [B, 3, H, W] -> [B, H16 * W16, width]. The encoder is the submodule ``name``: "vit" for
    :class:`TimmViTB16`, "xfeat" for :class:`cnstrain.model.xfeat.XFeatPatches`."""

    def __init__(self, encoder: nn.Module, width: int, name: str = "vit"):
        super().__init__()
        self.encoder_name = name
        self.add_module(name, encoder.requires_grad_(False))
        self.proj = nn.Linear(encoder.out_dim, width)
        self.mean, self.std = encoder.mean, encoder.std
        self.out_dim = width

    @property
    def encoder(self) -> nn.Module:
        return getattr(self, self.encoder_name)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            f = self.encoder(x)
        return self.proj(f)


def pretrained_backbone(config, load: bool = True) -> PretrainedBackbone | None:
    """The frozen pretrained backbone a :class:`~cnstrain.model.config.ModelConfig` asks for,
    None when it asks for none (the small ViT). ``load=False``: the architecture with empty
    weights, for a saved model to fill."""
    if not config.pretrained:
        return None
    if config.pretrained_kind == "xfeat":
        from .xfeat import XFeatPatches

        return PretrainedBackbone(XFeatPatches(config.patch, load), config.width, "xfeat")
    grid = config.image_size // config.patch
    vit = (load_timm_vit_b16(config.pretrained_backbone, config.pretrained_depth, grid) if load
           else TimmViTB16(config.pretrained_depth, grid).requires_grad_(False))
    return PretrainedBackbone(vit, config.width)
