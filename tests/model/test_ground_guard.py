"""model.ground_guard: the policy reads the camera's height share from the plane polish's
homography of a rendered pair (against the true heights, through the quarter turn it takes
out), and a camera below the share is never commanded towards the ground."""

from pathlib import Path

import numpy as np
import pytest

from cnsdata.geometry import look_at, make_pose

WEIGHTS = Path(__file__).resolve().parents[2] / "policies" / "cpu-P-wide1-plane" / "model.safetensors"
SETTINGS = ["refine_lk=true", "refine_plane=true", "turn_select=aligned"]


def rendered_pair(cur_eye, roll_deg):
    from scipy.spatial.transform import Rotation

    from cnsdata.geometry import Intrinsics
    from cnsdata.sim.render import Renderer
    from cnsdata.sim.scene import SceneConfig, assemble_scene

    spec = assemble_scene(np.random.default_rng(5), "pybullet_data", SceneConfig(min_objects=2), 1.0, "train", "g")
    K = Intrinsics.canonical(128)
    T_des = look_at(np.array([0.05, -0.05, 0.7]), np.zeros(3))
    T_cur = look_at(np.asarray(cur_eye, float), np.zeros(3)) @ make_pose(
        Rotation.from_euler("z", roll_deg, degrees=True).as_matrix(), np.zeros(3))
    with Renderer(128, 128) as r:
        r.load_scene(spec)
        des, cur = r.render(T_des, K).rgb.copy(), r.render(T_cur, K).rgb.copy()
    return cur, des, K, T_cur, T_des


def policy(extra=()):
    from cnstrain.export import with_model_settings
    from cnstrain.model import load_model
    from cnstrain.policy import NeuralPolicy

    return NeuralPolicy(with_model_settings(load_model(WEIGHTS), SETTINGS + list(extra), WEIGHTS), hybrid=False)


def test_keep_off_plane_removes_only_the_approach():
    from cnstrain.policy import keep_off_plane

    rng = np.random.default_rng(0)
    for _ in range(100):
        normals = rng.normal(size=(2, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        v = rng.normal(size=6)
        out, changed = keep_off_plane(v, normals)
        assert (normals @ out[:3] <= 1e-9).all()
        np.testing.assert_array_equal(out[3:], v[3:])
        assert changed == bool((normals @ v[:3] > 1e-12).any())
        one, _ = keep_off_plane(v, normals[:1])  # one plane: the closed-form projection
        a = normals[0] @ v[:3]
        np.testing.assert_allclose(one[:3], v[:3] - max(a, 0.0) * normals[0], atol=1e-12)


@pytest.mark.parametrize("k", [0, 1, 3])
def test_ground_view_reads_the_true_homography_through_the_turn_and_opencv_pixels(k):
    """The ground plane's true homography, current to the desired image turned by k quarter
    turns (OpenCV pixels, a principal point off the centre, so the turn is no camera roll):
    ground_view gives the true height share and normal."""
    import torch

    from cnsdata.geometry import Intrinsics, relative_pose
    from cnstrain.model.align import turn_map

    K = Intrinsics(120.0, 120.0, 58.0, 69.0, 128, 128)
    T_des = look_at(np.array([0.05, -0.05, 0.7]), np.zeros(3))
    T_cur = look_at(np.array([-0.3, 0.2, 0.35]), np.array([0.02, 0.0, 0.0]))
    T = relative_pose(T_des, T_cur)
    n = T_cur[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    H_own = K.K @ (T[:3, :3] + np.outer(T[:3, 3], n) / T_cur[2, 3]) @ np.linalg.inv(K.K)  # K's pixels
    S = np.diag([16.0, 16.0, 1.0])
    H_turned = np.linalg.inv(S @ turn_map(k, (8, 8)).numpy() @ np.linalg.inv(S)) @ H_own
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])  # OpenCV pixel centres at integers
    view = policy().ground_view(torch.from_numpy(np.linalg.inv(shift) @ H_turned @ shift), k, (8, 8), K)
    assert view.height_ratio == pytest.approx(T_cur[2, 3] / T_des[2, 3], rel=1e-6)
    assert min(np.linalg.norm(view.normals - n, axis=1)) < 1e-6


@pytest.mark.usefixtures("shared_cache")
@pytest.mark.parametrize("roll", [0.0, 100.0])
def test_the_height_share_from_the_polish_is_the_true_one_and_the_guard_keeps_the_camera_up(roll):
    from cnsdata.control.policy import Observation

    cur, des, K, T_cur, T_des = rendered_pair([-0.12, 0.08, 0.42], roll)
    truth = T_cur[2, 3] / T_des[2, 3]
    obs = Observation(cur, des, K, 0.7, T_cur, T_des)
    plain, guarded = policy(), policy(["ground_guard=0.95"])
    for p in (plain, guarded):
        p.reset(obs)
    v_plain, v_guard = plain.act(obs), guarded.act(obs)
    info = guarded.last
    assert info.height_share == pytest.approx(truth, rel=0.25)  # ECC's plane, objects and all: 0.56 and 0.72 here
    assert plain.last.height_share is None  # the guard off: not read
    down = T_cur[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # world down in the camera frame
    if info.guarded:
        assert down @ v_guard[:3] <= 1e-3 * np.linalg.norm(v_guard[:3]) + 1e-9
        np.testing.assert_allclose(v_guard[3:], v_plain[3:], atol=1e-9)
    else:
        np.testing.assert_allclose(v_guard, v_plain, atol=1e-9)
    # above the share nothing changes
    high = policy(["ground_guard=0.3"])
    high.reset(obs)
    np.testing.assert_allclose(high.act(obs), v_plain, atol=1e-9)
    assert not high.last.guarded


def test_ground_guard_refusals():
    from cnstrain.model import ModelConfig

    with pytest.raises(ValueError, match="ground_guard must be"):
        ModelConfig(refine=True, refine_lk=True, refine_plane=True, ground_guard=1.5)
    with pytest.raises(ValueError, match="ground_guard needs refine_plane"):
        ModelConfig(ground_guard=0.3)
