"""Pose difficulty keys: relative draws stay in their ranges, final-approach offsets are
log-uniform, the default protocol draws what it always drew, bad keys are one-line errors."""

import math

import numpy as np
import pytest
from scipy import stats

from cnsdata.config import from_dict, to_dict
from cnsdata.dataset.recipe import DataRecipe, load_data_recipe
from cnsdata.errors import ConfigError
from cnsdata.geometry import pose_errors
from cnsdata.sim.sampling import PoseConfig, hemisphere_pose_pair
from test_sampling import _inside, decompose

NEAR = PoseConfig(relative_azimuth_deg=(-25.0, 25.0), relative_elevation_deg=(-10.0, 10.0),
                  relative_radius=(0.8, 1.25), current_elevation_deg=(60.0, 90.0))
APPROACH = PoseConfig(offset_translation=(0.003, 0.3), offset_rotation_deg=(0.1, 20.0))


@pytest.mark.parametrize("scale", [1.0, 5.0])
def test_relative_draws_follow_the_desired_pose(scale):
    center = np.array([0.1, -0.2, 0.0]) * scale
    rel_az = []
    for seed in range(400):
        T_des, T_cur = hemisphere_pose_pair(np.random.default_rng(seed), NEAR, center, scale)
        r_d, el_d, az_d, _ = decompose(T_des, center, scale)
        r_c, el_c, az_c, (rz, ry, rx) = decompose(T_cur, center, scale)
        assert _inside(r_c / r_d, NEAR.relative_radius, 1e-9)
        assert _inside(el_c, NEAR.current_elevation_deg, 1e-6)
        clipped = min(90.0, max(60.0, el_c))
        assert el_c == pytest.approx(clipped)
        if 60.0 + 1e-6 < el_c < 90.0 - 1e-6:  # not clipped: the relative elevation shows
            assert _inside(el_c - el_d, NEAR.relative_elevation_deg, 1e-6)
        if el_c < 89.0 and el_d < 89.0:  # azimuth is defined away from the pole
            rel_az.append(math.degrees(math.remainder(az_c - az_d, 2 * math.pi)))
        if el_c < 89.9:  # at the pole the recovered azimuth, and so rz, is arbitrary
            assert _inside(rz, NEAR.current_rz_deg, 1e-6)
    rel_az = np.array(rel_az)
    assert rel_az.min() >= -25.0 - 1e-6 and rel_az.max() <= 25.0 + 1e-6
    assert stats.kstest((rel_az + 25.0) / 50.0, "uniform").pvalue > 1e-3


def test_final_approach_offsets_are_log_uniform():
    center = np.zeros(3)
    t_frac, angles = [], []
    for seed in range(600):
        T_des, T_cur = hemisphere_pose_pair(np.random.default_rng(seed), APPROACH, center, 1.0)
        te, re = pose_errors(T_des, T_cur)
        t_frac.append(te / np.linalg.norm(T_des[:3, 3] - center))
        angles.append(re)
    for x, (lo, hi) in ((np.array(t_frac), APPROACH.offset_translation), (np.array(angles), APPROACH.offset_rotation_deg)):
        assert x.min() >= lo * (1 - 1e-9) and x.max() <= hi * (1 + 1e-9)
        u = (np.log(x) - math.log(lo)) / (math.log(hi) - math.log(lo))
        assert stats.kstest(u, "uniform").pvalue > 1e-3
    assert np.median(angles) < 2.0  # log-uniform: half the offsets below the geometric mean (1.4 deg)


def test_the_default_protocol_is_unchanged_by_the_new_keys():
    """The default pair of a seed is drawn in the documented order: desired (radius,
    elevation, azimuth, rz, ry, rx), then the current camera's, all independent."""
    cfg = PoseConfig()
    for seed in range(20):
        T_des, T_cur = hemisphere_pose_pair(np.random.default_rng(seed), cfg, np.zeros(3), 1.0)
        rng = np.random.default_rng(seed)
        draws = [rng.uniform(*r) for r in ((0.5, 0.9), (math.sin(math.radians(70)), 1.0), (-math.pi, math.pi),
                                           (-15, 15), (-5, 5), (-5, 5), (0.5, 0.9),
                                           (math.sin(math.radians(30)), 1.0), (-math.pi, math.pi))]
        r_d, el_d, az_d, _ = decompose(T_des, np.zeros(3), 1.0)
        r_c, el_c, az_c, _ = decompose(T_cur, np.zeros(3), 1.0)
        assert r_d == pytest.approx(draws[0]) and math.sin(math.radians(el_d)) == pytest.approx(draws[1])
        assert r_c == pytest.approx(draws[6]) and math.sin(math.radians(el_c)) == pytest.approx(draws[7])
    assert "relative_azimuth_deg" not in to_dict(cfg) and "offset_translation" not in to_dict(cfg)


@pytest.mark.parametrize("poses, words", [
    ({"offset_translation": [0.01, 0.1]}, "set together"),
    ({"offset_translation": [0.0, 0.1], "offset_rotation_deg": [1.0, 2.0]}, "offset_translation"),
    ({"relative_azimuth_deg": [10.0, -10.0]}, "relative_azimuth_deg"),
    ({"relative_azimuth_deg": "wide"}, "relative_azimuth_deg"),
    ({"relative_radius": [0.5]}, "relative_radius"),
    ({"relative_elevation_deg": [-100.0, 0.0]}, "relative_elevation_deg"),
])
def test_bad_pose_keys_are_one_line_errors(tmp_path, poses, words):
    path = tmp_path / "r.toml"
    lines = ["[poses]"] + [f"{k} = {v!r}".replace("'", '"') for k, v in poses.items()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError) as e:
        load_data_recipe(path)
    assert words in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


def test_depth_keys_are_checked(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text('[camera]\nwidth = 100\nheight = 100\n[output]\nstore_depth = true\ndepth_stride = 8\n')
    with pytest.raises(ConfigError, match="depth_stride"):
        load_data_recipe(path)
    path.write_text('[output]\ndepth_encoding = "16SC1"\n')
    with pytest.raises(ConfigError, match="depth_encoding"):
        load_data_recipe(path)


def test_new_keys_round_trip_through_the_stored_recipe():
    r = from_dict(DataRecipe, {"poses": {"offset_translation": [0.01, 0.1], "offset_rotation_deg": [0.5, 5.0]},
                               "output": {"store_depth": True, "depth_encoding": "16UC1", "depth_stride": 4}})
    again = from_dict(DataRecipe, to_dict(r))
    assert again == r and again.hash == r.hash
    assert from_dict(DataRecipe, to_dict(DataRecipe())).hash == DataRecipe().hash


def test_a_missing_required_key_is_one_line_naming_it(tmp_path):
    from cnstrain.recipe import load_train_recipe

    path = tmp_path / "t.toml"
    path.write_text("[[data.sources]]\nweight = 1.0\n")
    with pytest.raises(ConfigError) as e:
        load_train_recipe(path)
    assert "data.sources[0].path" in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)
