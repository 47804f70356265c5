"""The CNSv2 policy network, one file per stage (see docs/model.md):

rope (2-D axial RoPE) -> backbone (patch-16 ViT) | pretrained (timm ViT-B/16 adapter) | xfeat (XFeat, from its wheel)
-> matching (self/cross transformer, score matrix) -> representation (P, S, M)
-> fine (CNN + fusion) -> controller -> network (CNSNet); velocity (sigma, decoding);
serialization (save_model / load_model).
"""

from .config import ModelConfig
from .network import CNSNet, ServoOutput
from .representation import splat_to_anchors, splat_to_anchors_reference, splat_to_anchors_scatter
from .serialization import load_model, read_model_config, save_model
from .velocity import sigma, sigma_inv, velocity

__all__ = [
    "CNSNet", "ModelConfig", "ServoOutput", "load_model", "read_model_config", "save_model", "sigma",
    "sigma_inv", "splat_to_anchors", "splat_to_anchors_reference", "splat_to_anchors_scatter", "velocity",
]
