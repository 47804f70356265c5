"""cnsdata.geometry.plane: the homography of the ground plane between two cameras gives the ratio
of their heights above it and the plane's normal, against poses drawn at random."""

import numpy as np
import pytest

from cnsdata.geometry import Intrinsics, look_at, relative_pose
from cnsdata.geometry.plane import plane_from_homography


def random_camera(rng):
    az, el, r = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(25, 90)), rng.uniform(0.2, 2.0)
    eye = r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(eye, np.r_[rng.uniform(-0.2, 0.2, 2), 0.0])


def test_height_ratio_and_normal_of_the_ground_from_its_homography():
    """H = K_d (R + t n^T / d_c) K_c^-1 for the plane z = 0 (n: world down in the current frame,
    d_c the current camera's height) at any scale and sign: the ratio is z_c / z_d and one of
    the returned normals is n; every returned normal keeps the ground in front of the camera."""
    rng = np.random.default_rng(4)
    K_c = Intrinsics(150.0, 140.0, 60.0, 70.0, 128, 128).K
    K_d = Intrinsics.canonical(128).K
    counts = []
    for _ in range(200):
        T_c, T_d = random_camera(rng), random_camera(rng)
        T = relative_pose(T_d, T_c)  # X_d = R X_c + t
        n = T_c[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        G = T[:3, :3] + np.outer(T[:3, 3], n) / T_c[2, 3]
        H = K_d @ G @ np.linalg.inv(K_c) * rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 10.0)
        view = plane_from_homography(H, K_c, K_d)
        assert view is not None
        assert view.height_ratio == pytest.approx(T_c[2, 3] / T_d[2, 3], rel=1e-9)
        assert min(np.linalg.norm(view.normals - n, axis=1)) < 1e-6
        assert (view.normals[:, 2] > 0).all()  # the principal ray meets the plane
        counts.append(len(view.normals))
    assert set(counts) <= {1, 2}


def test_no_plane_from_a_degenerate_homography_or_one_behind_a_camera():
    K = Intrinsics.canonical(128).K
    assert plane_from_homography(np.zeros((3, 3)), K) is None
    assert plane_from_homography(np.full((3, 3), np.nan), K) is None
    assert plane_from_homography(np.diag([1.0, 1.0, -1.0]) @ np.diag([1.0, -1.0, 1.0]), K) is None  # det < 0
