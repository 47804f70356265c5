"""Ground-truth coarse matches: against closed-form ray-plane geometry, occlusion by a body
placed on a known line of sight, the cur -> des -> cur round trip, and the stored-depth path."""

import numpy as np
import pybullet as p
import pytest
import torch

from cnsdata.dataset.shards import decode_depth, depth_stride_view, _depth_message
from cnsdata.geometry import Intrinsics, look_at, relative_pose
from cnsdata.geometry.correspondence import coarse_matches, patch_centres, sample_depth, transfer_points
from cnsdata.sim.render import Renderer
from cnsdata.sim.scene import GroundSpec, LightSpec, SceneSpec

LIGHT = LightSpec((0.3, 0.2, 0.9), (1.0, 1.0, 1.0), 2.0, 0.6, 0.6, 0.2, False)
K = Intrinsics.canonical(128)
GRID = (8, 8)
T_CUR = look_at(np.array([0.25, -0.35, 0.6]), np.array([0.02, 0.01, 0.0]))
T_DES = look_at(np.array([-0.1, -0.2, 0.7]), np.array([0.0, 0.0, 0.0]))


pytestmark = pytest.mark.usefixtures("shared_cache")  # conftest.py


def _ground_spec():
    return SceneSpec("ground", "train", 1.0, (0.0, 0.0, 0.0), (), GroundSpec(10.0, (0.5, 0.5, 0.5, 1.0)), LIGHT)


def ground_point(T_world_cam, uv):
    """World point where the ray through pixel ``uv`` meets the ground z = 0 (closed form)."""
    ray = T_world_cam[:3, :3] @ np.array([(uv[0] - K.cx) / K.fx, (uv[1] - K.cy) / K.fy, 1.0])
    eye = T_world_cam[:3, 3]
    return eye + (-eye[2] / ray[2]) * ray


def project(T_world_cam, X):
    Xc = np.linalg.inv(T_world_cam) @ np.append(X, 1.0)
    return K.project(Xc[None, :3])[0], Xc[2]


@pytest.fixture(scope="module")
def renders():
    with Renderer(K.width, K.height) as r:
        r.load_scene(_ground_spec())
        cur = r.render(T_CUR, K, depth=True).depth
        des = r.render(T_DES, K, depth=True).depth
        # A sphere on the desired camera's line of sight to the ground point of patch 27,
        # near the desired camera, where the current camera does not look.
        i = 27
        G = ground_point(T_CUR, patch_centres(GRID, K.width, K.height)[i])
        eye = T_DES[:3, 3]
        centre = eye + 0.25 * (G - eye)
        shape = p.createVisualShape(p.GEOM_SPHERE, radius=0.03, physicsClientId=r.client)
        body = p.createMultiBody(0, -1, shape, centre.tolist(), physicsClientId=r.client)
        r._seg_lut[body] = 5
        cur_occ = r.render(T_CUR, K, depth=True).depth
        des_occ = r.render(T_DES, K, depth=True).depth
    return {"cur": cur, "des": des, "cur_occ": cur_occ, "des_occ": des_occ, "hidden": i}


def expected_landing():
    """Closed form: each patch centre's ground point projected into the desired camera, in
    desired patch units, and whether it lands inside the image."""
    out, inside = [], []
    for uv in patch_centres(GRID, K.width, K.height):
        uv_d, z = project(T_DES, ground_point(T_CUR, uv))
        out.append(uv_d * np.array([GRID[1] / K.width, GRID[0] / K.height]))
        inside.append(z > 0 and 0 <= uv_d[0] < K.width and 0 <= uv_d[1] < K.height)
    return np.array(out), np.array(inside)


def test_ground_plane_matches_the_closed_form(renders):
    xy, seen = coarse_matches(renders["cur"], renders["des"], K, K, relative_pose(T_DES, T_CUR), GRID)
    want, inside = expected_landing()
    assert seen.sum() >= 40  # the two views overlap widely
    np.testing.assert_array_equal(seen, inside)
    assert np.abs(xy[seen] - want[seen]).max() < 0.05  # patch units; nearest-pixel depth
    assert np.all(np.isnan(xy[~seen]))


def test_a_body_on_the_line_of_sight_hides_the_point(renders):
    i = renders["hidden"]
    uv_i = patch_centres(GRID, K.width, K.height)[i]
    # Precondition: the current camera still sees the ground at that patch.
    assert sample_depth(renders["cur_occ"], uv_i[None], K)[0] == pytest.approx(renders["cur"][int(uv_i[1]), int(uv_i[0])])
    xy0, seen0 = coarse_matches(renders["cur"], renders["des"], K, K, relative_pose(T_DES, T_CUR), GRID)
    xy, seen = coarse_matches(renders["cur_occ"], renders["des_occ"], K, K, relative_pose(T_DES, T_CUR), GRID)
    assert seen0[i] and not seen[i]
    # Patches whose landing point is far from the sphere's image stay seen, at the same place.
    sphere_uv = xy0[i]
    far = seen0 & (np.abs(xy0 - sphere_uv).max(axis=1) > 2.0)
    assert far.sum() >= 20
    assert np.all(seen[far]) and np.allclose(xy[far], xy0[far])


def test_cur_des_cur_round_trip(renders):
    T = relative_pose(T_DES, T_CUR)
    xy, seen = coarse_matches(renders["cur"], renders["des"], K, K, T, GRID)
    uv_d = xy[seen] / np.array([GRID[1] / K.width, GRID[0] / K.height])
    Z_d = sample_depth(renders["des"], uv_d, K)
    back, _z = transfer_points(uv_d, Z_d, K, K, np.linalg.inv(T))
    start = patch_centres(GRID, K.width, K.height)[seen]
    assert np.abs(back - start).max() < 0.6  # pixels: one nearest-pixel depth read each way


def test_16_bit_strided_depth_gives_the_same_patches(renders):
    T = relative_pose(T_DES, T_CUR)
    xy, seen = coarse_matches(renders["cur"], renders["des"], K, K, T, GRID)
    stored = [decode_depth(_depth_message(depth_stride_view(renders[k], 4), "c", 0, "16UC1").SerializeToString())
              for k in ("cur", "des")]
    assert stored[0].shape == (32, 32)
    assert np.abs(stored[0] - depth_stride_view(renders["cur"], 4)).max() <= 0.0005 + 1e-6  # half a millimetre
    xy4, seen4 = coarse_matches(stored[0], stored[1], K, K, T, GRID)
    np.testing.assert_array_equal(seen4, seen)
    assert np.abs(xy4[seen] - xy[seen]).max() < 0.15  # patch units: depth read up to 2.5 px away
    from cnstrain.losses import match_targets  # the cells the matching loss targets

    cells = [match_targets(torch.from_numpy(m)[None], GRID)[0][0] for m in (xy4, xy)]
    assert (cells[0] == cells[1]).float().mean() >= 0.9


def test_resizing_keeps_the_geometry(renders):
    """The same pair at half the resolution (K scaled, depth read from the full-size map):
    patch centres of the 4 x 4 grid are centres of 2 x 2 blocks of the 8 x 8 grid, so their
    landing points are the blocks' mean landing points (the ground is a plane seen through a
    pinhole, and the map between the two images is a homography: close to affine here)."""
    T = relative_pose(T_DES, T_CUR)
    half = K.scaled(64, 64)
    xy_half, seen_half = coarse_matches(renders["cur"], renders["des"], half, half, T, (4, 4))
    want, inside = expected_landing()
    for h in range(4):
        for w in range(4):
            uv = np.array([(w + 0.5) * 16.0, (h + 0.5) * 16.0])  # 64 px image
            uv_d, z = project(T_DES, ground_point(T_CUR, uv * 2.0))
            if seen_half[h * 4 + w]:
                assert np.abs(xy_half[h * 4 + w] - uv_d / 32.0).max() < 0.05
