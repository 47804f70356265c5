"""Benchmark manifests: deterministic, exact round trip, test-split meshes only, d* as the
datasets define it, the committed manifests match their recipes; metrics against scipy."""

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest

from cnsdata.errors import UserError
from cnsdata.geometry import invert_pose
from cnsdata.sim.sampling import center_in_view
from cnstrain.evaluate.bench import (BenchCamera, BenchRecipe, build_benchmark, load_bench_recipe, load_benchmark,
                                     manifest_text, read_manifest, write_manifest)
from cnstrain.evaluate.metrics import scene_traits, success_by_scene, summarise, wilson_interval

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def recipe():
    return BenchRecipe(name="t-bench", seed=5, episodes=2, camera=BenchCamera(64, 64), camera_distance_scale=0.8)


def test_build_is_deterministic_and_round_trips(recipe, tmp_path):
    a, b = build_benchmark(recipe), build_benchmark(recipe)
    assert manifest_text(a) == manifest_text(b)
    path = write_manifest(a, tmp_path / "t.json")
    back = read_manifest(path)
    assert manifest_text(back) == manifest_text(a)
    for ep in back.episodes:
        assert all(o.split == "test" for o in ep.spec.objects)
        # d* as stored (10 significant digits, like every float of a manifest) is the depth of the scene centre
        assert ep.d_star == pytest.approx((invert_pose(ep.T_world_des) @ np.append(ep.spec.center, 1.0))[2], rel=1e-9)
        assert center_in_view(ep.T_world_des, ep.K, ep.spec.center) and center_in_view(ep.T_world_cur, ep.K, ep.spec.center)


def test_camera_distance_scale_scales_the_radii_only(recipe):
    bench = build_benchmark(recipe)
    for ep in bench.episodes:
        r = np.linalg.norm(ep.T_world_des[:3, 3] - np.asarray(ep.spec.center))
        assert 0.5 * 0.8 - 1e-9 <= r <= 0.9 * 0.8 + 1e-9
    assert bench.episodes[0].spec.scene_scale == 1.0


def test_committed_manifests_match_their_recipes():
    recipes = sorted((ROOT / "recipes" / "bench").glob("*.toml"))
    assert len(recipes) >= 8
    for path in recipes:
        r = load_bench_recipe(path)
        m = read_manifest(ROOT / "manifests" / "benchmarks" / f"{r.name}.json")
        assert m.recipe.hash == r.hash, path.name
        assert load_benchmark(path).source.endswith(f"{r.name}.json")  # the committed one is used


def test_manifest_errors_name_the_file(tmp_path, recipe):
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(UserError, match="bad.json"):
        read_manifest(bad)
    d = json.loads(manifest_text(build_benchmark(recipe)))
    d["recipe"]["episodes"] = 3
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(d))
    with pytest.raises(UserError, match="recipe_hash"):
        read_manifest(edited)
    toml = tmp_path / "r.toml"
    toml.write_text('name = "x"\n[loop]\ngain_typo = 2.0\n')
    with pytest.raises(UserError, match=r"r\.toml.*loop\.gain_typo"):
        load_bench_recipe(toml)


@pytest.mark.parametrize("k, n", [(0, 20), (16, 20), (19, 20), (20, 20), (3, 7)])
def test_wilson_interval_against_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(wilson_interval(k, n), (ci.low, ci.high), atol=1e-9)


def test_summary_statistics():
    recs = [dict(success=s, te_mm=t, re_deg=r, steps=n, act_seconds=0.1, failed_steps=0, stop_reason="converged")
            for s, t, r, n in [(True, 1.0, 0.1, 100), (True, 3.0, 0.3, 200), (False, 500.0, 90.0, 600)]]
    s = summarise(recs)
    assert s["successes"] == 2 and s["success_rate"] == pytest.approx(2 / 3)
    assert s["te_mm"]["success"] == {"mean": 2.0, "std": 1.0, "n": 2}
    assert s["re_deg"]["all"]["mean"] == pytest.approx((0.1 + 0.3 + 90.0) / 3)
    assert s["fps"] == pytest.approx(900 / 0.3)
    assert s["below_ground"] == 0


def test_summary_counts_below_ground_and_bins_successes_by_initial_rotation():
    recs = [dict(success=ok, te_mm=1.0, re_deg=1.0, steps=10, act_seconds=0.1, failed_steps=0, stop_reason=why,
                 initial_re_deg=re0)
            for ok, why, re0 in [(True, "converged", 10.0), (False, "below_ground", 100.0), (True, "max_steps", 95.0),
                                 (False, "below_ground", 180.0), (True, "converged", 45.0)]]
    s = summarise(recs)
    assert s["below_ground"] == 2 and s["stop_reasons"]["below_ground"] == 2
    assert [(b["successes"], b["episodes"]) for b in s["success_by_initial_re"]] == [(1, 1), (1, 1), (1, 2), (0, 1)]


def test_successes_by_scene_count_each_ground_and_object_bin():
    recs = [dict(success=ok, ground=g, objects=n) for ok, g, n in
            [(True, "noise", 1), (False, "checker", 1), (True, "checker", 3), (False, "image", 6), (True, "flat", 2),
             (True, "checker", 4), (False, "stripes", 2)]]
    t = success_by_scene(recs)
    assert [(r["name"], r["successes"], r["episodes"]) for r in t["ground"]] == [
        ("noise", 1, 1), ("checker", 2, 3), ("stripes", 0, 1), ("image", 0, 1), ("flat", 1, 1)]
    assert [(r["name"], r["successes"], r["episodes"]) for r in t["objects"]] == [("1", 1, 2), ("2-3", 2, 3), ("4+", 1, 2)]
    assert sum(r["episodes"] for r in t["ground"]) == sum(r["episodes"] for r in t["objects"]) == len(recs)
    assert summarise([dict(r, te_mm=1.0, re_deg=1.0, steps=10, act_seconds=0.1, failed_steps=0, stop_reason="converged")
                      for r in recs])["success_by_scene"] == t
    assert success_by_scene(recs + [dict(success=True)]) is None  # results written before the traits


def test_scene_traits_of_the_committed_sets_as_their_manifests_spell_them():
    """Read from the manifests' JSON as written: a procedural ground is named by its pattern,
    an image file is 'image', the textureless set's grounds are 'flat'."""
    for name, want in (("sim-v1-cns", None), ("sim-v1-textureless", "flat")):
        path = ROOT / "manifests" / "benchmarks" / f"{name}.json"
        raw = json.loads(path.read_text())["episodes"]
        traits = [scene_traits(e.spec) for e in read_manifest(path).episodes]
        for d, t in zip(raw, traits, strict=True):
            tex = d["scene"]["ground"]["texture"]
            ground = "flat" if tex is None else tex["pattern"] if tex["kind"] == "procedural" else "image"
            assert t == {"ground": want or ground, "objects": len(d["scene"]["objects"])}
        if want is None:  # cns episodes 0 and 4: a checker ground under six objects, an image under one
            assert traits[0] == {"ground": "checker", "objects": 6} and traits[4] == {"ground": "image", "objects": 1}


@pytest.mark.parametrize("name", sorted(p.stem for p in (ROOT / "recipes" / "bench").glob("*.toml")
                                         if p.stem != "sim-v1-paper-512"))  # 512 px: the default set's poses, 8 s
def test_sets_rebuild_byte_identically(name):
    """Built from their recipes, the committed manifests come out byte for byte: the relative
    draws (near) and the independent ones, which the pose-difficulty keys must leave unchanged."""
    recipe = load_bench_recipe(ROOT / "recipes" / "bench" / f"{name}.toml")
    committed = (ROOT / "manifests" / "benchmarks" / f"{name}.json").read_text()
    assert manifest_text(build_benchmark(recipe)) == committed


def test_manifest_floats_are_rounded_so_a_last_bit_difference_does_not_show():
    """Two builds whose floats differ in their last bit (numpy's vectorised sin/cos differ
    between CPUs) give the same manifest text."""
    from cnstrain.evaluate.bench import MANIFEST_DIGITS, _rounded

    x = 0.5721832564253186
    assert _rounded(x) == _rounded(np.nextafter(x, 1.0)) == _rounded(np.nextafter(x, 0.0))
    assert _rounded({"a": [x, 2, "s", (1.25, True)]}) == {"a": [float(f"{x:.{MANIFEST_DIGITS}g}"), 2, "s", [1.25, True]]}
    assert abs(_rounded(x) - x) <= 0.5e-10 * x
