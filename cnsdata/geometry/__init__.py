"""Camera geometry shared by labels, denormalisation, control and evaluation.

Frames and conventions are stated in docs/geometry.md.
"""

from .denormalize import adapt_pose_to_camera, denormalize_velocity, normalized_label
from .hybrid import (
    dual_softmax_confidence,
    gravity_centres,
    hybrid_error,
    hybrid_jacobian,
    hybrid_velocity,
    use_hybrid,
)
from .intrinsics import CANONICAL_SIZE, Intrinsics
from .pbvs import decode_velocity, encode_velocity, inverse_pbvs, pbvs_velocity, sigma, sigma_inv
from .se3 import (
    hemisphere_pose,
    integrate_velocity,
    invert_pose,
    is_rotation,
    look_at,
    make_pose,
    pose_errors,
    relative_pose,
    roll_and_tilt,
    quat_from_matrix,
    rotvec,
    se3_exp,
)

__all__ = [name for name in dir() if not name.startswith("_")]
