"""Pose-pair sampling: every range holds over many seeds, sine-uniform elevation, visibility."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from cnsdata.geometry import Intrinsics, hemisphere_pose, is_rotation, look_at
from cnsdata.sim.render import Renderer
from cnsdata.sim.sampling import (
    PoseConfig,
    VisibilityError,
    center_in_view,
    hemisphere_pose_pair,
    is_blank,
    sample_visible_pair,
)
from cnsdata.sim.scene import SceneConfig, assemble_scene


pytestmark = pytest.mark.usefixtures("shared_cache")  # conftest.py


def decompose(T, center, scale):
    """(radius / d*, elevation deg, azimuth, (rz, ry, rx) deg) of a sampled pose, recovered
    independently: position gives the sphere coordinates, the rest is the perturbation."""
    d = T[:3, 3] - center
    r = np.linalg.norm(d)
    el, az = math.asin(d[2] / r), math.atan2(d[1], d[0])
    base = hemisphere_pose(r, el, az, center)
    R_pert = base[:3, :3].T @ T[:3, :3]
    rz, ry, rx = Rotation.from_matrix(R_pert).as_euler("ZYX", degrees=True)
    return r / scale, math.degrees(el), az, (rz, ry, rx)


def _inside(x, r, tol=1e-7):
    return r[0] - tol <= x <= r[1] + tol


@pytest.mark.parametrize("cfg", [PoseConfig(), PoseConfig(current_rz_deg=(-180.0, 180.0),
                                                           desired_elevation_deg=(45.0, 60.0),
                                                           current_radius=(0.3, 1.2))])
@pytest.mark.parametrize("scale", [1.0, 0.2, 5.0])
def test_sampled_poses_respect_every_range(cfg, scale):
    center = np.array([0.1, -0.2, 0.0]) * scale
    for seed in range(300):
        T_des, T_cur = hemisphere_pose_pair(np.random.default_rng(seed), cfg, center, scale)
        for T, side in ((T_des, "desired"), (T_cur, "current")):
            assert is_rotation(T[:3, :3])
            r, el, _, (rz, ry, rx) = decompose(T, center, scale)
            assert _inside(r, getattr(cfg, f"{side}_radius"))
            assert _inside(el, getattr(cfg, f"{side}_elevation_deg"))
            assert _inside(rz, getattr(cfg, f"{side}_rz_deg"), 1e-6)
            assert _inside(ry, getattr(cfg, f"{side}_ry_deg"), 1e-6)
            assert _inside(rx, getattr(cfg, f"{side}_rx_deg"), 1e-6)


def test_in_plane_rotation_reaches_180_degrees():
    cfg = PoseConfig(current_rz_deg=(-180.0, 180.0))
    rz = [decompose(hemisphere_pose_pair(np.random.default_rng(s), cfg, np.zeros(3))[1], np.zeros(3), 1.0)[3][0]
          for s in range(400)]
    assert max(np.abs(rz)) > 172


def test_elevation_is_uniform_in_sine_and_azimuth_uniform():
    cfg = PoseConfig()
    rng = np.random.default_rng(0)
    sines, az = [], []
    for _ in range(3000):
        _, T = hemisphere_pose_pair(rng, cfg, np.zeros(3))
        _, el, a, _ = decompose(T, np.zeros(3), 1.0)
        sines.append(math.sin(math.radians(el)))
        az.append(a)
    lo, hi = math.sin(math.radians(30)), 1.0
    assert stats.kstest(sines, stats.uniform(lo, hi - lo).cdf).pvalue > 1e-3
    # Uniform in the angle itself would be rejected: the test can tell the two apart.
    els = np.degrees(np.arcsin(sines))
    assert stats.kstest(els, stats.uniform(30, 60).cdf).pvalue < 1e-6
    assert stats.kstest(az, stats.uniform(-math.pi, 2 * math.pi).cdf).pvalue > 1e-3


def test_same_rng_same_pair():
    a = hemisphere_pose_pair(np.random.default_rng(9), PoseConfig(), np.zeros(3))
    b = hemisphere_pose_pair(np.random.default_rng(9), PoseConfig(), np.zeros(3))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_center_in_view_closed_form():
    K = Intrinsics(100.0, 100.0, 20.0, 30.0, 64, 48)
    T = look_at(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    assert center_in_view(T, K, np.zeros(3))  # projects to (cx, cy)
    # A point that projects to u = 20 + 100 * 0.5 = 70 > 64: out of the image.
    p = T[:3, :3] @ np.array([0.5, 0.0, 1.0]) + T[:3, 3]
    assert not center_in_view(T, K, p)
    p_in = T[:3, :3] @ np.array([0.4, 0.0, 1.0]) + T[:3, 3]  # u = 60
    assert center_in_view(T, K, p_in)
    behind = T[:3, :3] @ np.array([0.0, 0.0, -1.0]) + T[:3, 3]
    assert not center_in_view(T, K, behind)


def test_is_blank():
    assert is_blank(np.full((8, 8, 3), 120, np.uint8))
    img = np.full((8, 8, 3), 120, np.uint8)
    img[:4] = 10
    assert not is_blank(img)


@pytest.fixture(scope="module")
def scene_and_renderer():
    spec = assemble_scene(np.random.default_rng(2), "pybullet_data", SceneConfig(illumination_change=True), 1.0,
                          "train", "vis")
    r = Renderer(64, 64)
    r.load_scene(spec)
    yield spec, r
    r.close()


def test_visible_pair_satisfies_the_constraint(scene_and_renderer):
    spec, r = scene_and_renderer
    K = Intrinsics.canonical(64)
    cfg = PoseConfig(min_object_fraction=0.05)
    for seed in range(4):
        T_des, T_cur, (des, cur), rej = sample_visible_pair(r, spec, np.random.default_rng(seed), cfg, K,
                                                            depth=True, segmentation=True)
        assert rej["tries"] == 1 + rej["center_out_of_view"] + rej["few_object_pixels"] + rej["blank_image"]
        for T, out, which in ((T_des, des, "desired"), (T_cur, cur, "current")):
            assert center_in_view(T, K, spec.center)
            assert np.mean(out.seg >= 1) >= 0.05
            assert out.depth is not None and out.rgb.shape == (64, 64, 3)
            again = r.render(T, K, spec.light_for(which)).rgb
            assert np.array_equal(again, out.rgb)  # the pair was rendered with its own light
        assert not np.array_equal(r.render(T_cur, K, spec.light).rgb, cur.rgb)  # illumination changed


def test_impossible_constraint_raises_with_counts(scene_and_renderer):
    spec, r = scene_and_renderer
    cfg = PoseConfig(min_object_fraction=0.99, max_tries=3)
    with pytest.raises(VisibilityError, match="3 tries"):
        sample_visible_pair(r, spec, np.random.default_rng(0), cfg, Intrinsics.canonical(64))


def test_all_background_images_are_redrawn(scene_and_renderer):
    spec, _ = scene_and_renderer
    # The same scene with its objects shrunk to a hundredth: from the usual distances they
    # cover no pixel. Even with no minimum fraction, an image without object pixels is redrawn.
    specks = dataclasses.replace(spec, objects=tuple(dataclasses.replace(o, scale=o.scale / 100) for o in spec.objects))
    cfg = PoseConfig(min_object_fraction=0.0, max_tries=4)
    with Renderer(64, 64) as r:
        r.load_scene(specks)
        with pytest.raises(VisibilityError) as exc:
            sample_visible_pair(r, specks, np.random.default_rng(0), cfg, Intrinsics.canonical(64))
    assert exc.value.rejections["few_object_pixels"] == 4


def test_blank_images_are_redrawn():
    spec = assemble_scene(np.random.default_rng(2), "pybullet_data", SceneConfig(), 1.0, "train", "blank")
    empty = dataclasses.replace(spec, objects=(), ground=dataclasses.replace(spec.ground, size=1e-4))
    with Renderer(64, 64) as r:
        r.load_scene(empty)
        with pytest.raises(VisibilityError) as exc:
            sample_visible_pair(r, empty, np.random.default_rng(0), PoseConfig(max_tries=3), Intrinsics.canonical(64))
    assert exc.value.rejections["blank_image"] == 3


@pytest.mark.parametrize("kwargs, field", [({"desired_radius": (0.9, 0.5)}, "desired_radius"),
                                           ({"current_elevation_deg": (30.0, 95.0)}, "current_elevation_deg"),
                                           ({"current_rz_deg": (-200.0, 0.0)}, "current_rz_deg"),
                                           ({"min_object_fraction": 1.0}, "min_object_fraction"),
                                           ({"max_tries": 0}, "max_tries")])
def test_pose_config_validates(kwargs, field):
    with pytest.raises(ValueError, match=field):
        PoseConfig(**kwargs)


def test_defaults_are_the_predecessor_protocol():
    c = PoseConfig()
    assert (c.desired_radius, c.desired_elevation_deg, c.desired_rz_deg, c.desired_ry_deg, c.desired_rx_deg) == (
        (0.5, 0.9), (70.0, 90.0), (-15.0, 15.0), (-5.0, 5.0), (-5.0, 5.0))
    assert (c.current_radius, c.current_elevation_deg, c.current_rz_deg, c.current_ry_deg, c.current_rx_deg) == (
        (0.5, 0.9), (30.0, 90.0), (-60.0, 60.0), (-10.0, 10.0), (-10.0, 10.0))
    assert dataclasses.is_dataclass(c)


def test_euler_zyx_equals_scipy_intrinsic_zyx():
    from cnsdata.sim.sampling import euler_zyx

    rng = np.random.default_rng(3)
    for _ in range(200):
        a = rng.uniform([-180, -89, -180], [180, 89, 180])
        assert np.allclose(euler_zyx(*a), Rotation.from_euler("ZYX", a, degrees=True).as_matrix(), atol=1e-12)
