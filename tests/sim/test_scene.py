"""Scene assembly: determinism, JSON round trip, ranges, splits, scale, and settled physics."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from cnsdata.geometry import Intrinsics, hemisphere_pose
from cnsdata.sim.catalog import load_catalog
from cnsdata.sim.render import Renderer
from cnsdata.sim.scene import SceneConfig, SceneSpec, assemble_scene


pytestmark = pytest.mark.usefixtures("shared_cache")  # conftest.py


@pytest.fixture(scope="module")
def catalog():
    return load_catalog("pybullet_data")


def _scene(seed, cfg=SceneConfig(), scale=1.0, split="train"):
    return assemble_scene(np.random.default_rng(seed), "pybullet_data", cfg, scale, split, f"s{seed}")


def _world_vertices(cat, o):
    v = np.asarray(trimesh.load(cat.resolve(cat.get(o.mesh_id)), force="mesh", process=False).vertices)
    return (o.scale * v) @ Rotation.from_quat(o.orientation).as_matrix().T + np.asarray(o.position)


def test_same_seed_same_spec_and_pixels():
    a, b = _scene(3), _scene(3)
    assert a.to_dict() == b.to_dict()
    _scene(4)  # another scene in between must not leak state through the physics client
    assert _scene(3).to_dict() == a.to_dict()
    assert _scene(5).to_dict() != a.to_dict()
    K = Intrinsics.canonical(64)
    T = hemisphere_pose(0.6, np.radians(70), 0.4, np.array(a.center))
    images = []
    for spec in (a, b):
        with Renderer(64, 64) as r:
            r.load_scene(spec)
            images.append(r.render(T, K).rgb)
    assert np.array_equal(images[0], images[1]) and images[0].std() > 5


def test_same_seed_same_spec_in_a_fresh_process():
    import subprocess
    import sys

    code = ("import json, numpy as np; from cnsdata.sim.scene import SceneConfig, assemble_scene; "
            "print(json.dumps(assemble_scene(np.random.default_rng(3), 'pybullet_data', SceneConfig(), 1.0, "
            "'train', 's3').to_dict()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert json.loads(out.strip().splitlines()[-1]) == json.loads(json.dumps(_scene(3).to_dict()))


def test_spec_round_trips_through_json():
    for cfg in (SceneConfig(), SceneConfig(illumination_change=True), SceneConfig(textureless=True)):
        spec = _scene(11, cfg)
        text = json.dumps(spec.to_dict())
        assert SceneSpec.from_dict(json.loads(text)) == spec
        assert SceneSpec.from_dict(json.loads(text)).to_dict() == spec.to_dict()


def test_counts_sizes_placement_and_split_respect_the_config(catalog):
    cfg = SceneConfig(min_objects=2, max_objects=4, size_radius=(0.05, 0.08), placement_radius=0.1)
    counts = set()
    for seed in range(30):
        split = ("train", "val", "test")[seed % 3]
        spec = _scene(seed, cfg, split=split)
        counts.add(len(spec.objects))
        assert spec.split == split
        for o in spec.objects:
            e = catalog.get(o.mesh_id)
            assert o.split == e.split == split and o.mesh_path == e.path
            assert 0.05 - 1e-12 <= e.radius * o.scale <= 0.08 + 1e-12
            assert np.isclose(np.linalg.norm(o.orientation), 1.0)
    assert counts == {2, 3, 4}


def test_scene_scale_magnifies_the_unit_scene_exactly():
    a, b = _scene(8, scale=1.0), _scene(8, scale=5.0)
    assert [o.mesh_id for o in a.objects] == [o.mesh_id for o in b.objects]
    for oa, ob in zip(a.objects, b.objects):
        assert ob.scale == pytest.approx(5 * oa.scale)
        np.testing.assert_allclose(ob.position, 5 * np.asarray(oa.position), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ob.orientation, oa.orientation)
    np.testing.assert_allclose(b.center, 5 * np.asarray(a.center))
    assert b.ground.size == pytest.approx(5 * a.ground.size)
    assert b.light.distance == pytest.approx(5 * a.light.distance)


def test_modes_textureless_and_illumination_change():
    for seed in range(5):
        flat = _scene(seed, SceneConfig(textureless=True))
        assert flat.textureless and flat.ground.texture is None
        assert all(o.texture is None and not o.keep_mesh_texture for o in flat.objects)
        lit = _scene(seed, SceneConfig(illumination_change=True))
        assert lit.light_current is not None and lit.light_current != lit.light
        assert lit.light_for("current") == lit.light_current and lit.light_for("desired") == lit.light
        assert _scene(seed).light_current is None


@pytest.mark.parametrize("full_orientation", [False, True])
def test_settled_objects_rest_on_the_plane_without_intersecting(catalog, full_orientation):
    cfg = SceneConfig(full_orientation=full_orientation)
    for seed in range(12):
        spec = _scene(100 + seed, cfg)
        verts = [_world_vertices(catalog, o) for o in spec.objects]
        hulls = [ConvexHull(v) for v in verts]
        for i, v in enumerate(verts):
            assert v[:, 2].min() > -1e-3, "below the ground"
            assert v[:, 2].min() < 0.3, "flew away"
            for j, h in enumerate(hulls):
                if i != j:  # depth of i's vertices inside j's hull (positive = inside)
                    depth = -(v @ h.equations[:, :3].T + h.equations[:, 3]).max(axis=1)
                    assert depth.max() < 2e-3, (seed, i, j, depth.max())
        # Nothing floats: each object touches the ground or another object (closest points
        # between the convex hulls of the full render meshes, in a fresh pybullet client).
        gaps = _hull_gaps(verts)
        for i, v in enumerate(verts):
            touching = v[:, 2].min() < 3e-3 or min((gaps[i, j] for j in range(len(verts)) if j != i),
                                                    default=np.inf) < 3e-3
            assert touching, (seed, i, v[:, 2].min())
        assert any(v[:, 2].min() < 3e-3 for v in verts)


def _hull_gaps(verts):
    """Distances [n, n] between the convex hulls of point sets (metres)."""
    import pybullet as p

    c = p.connect(p.DIRECT)
    try:
        bodies = [p.createMultiBody(0, p.createCollisionShape(p.GEOM_MESH, vertices=ConvexHull(v).points[
            ConvexHull(v).vertices].tolist(), physicsClientId=c), physicsClientId=c) for v in verts]
        n = len(bodies)
        gaps = np.full((n, n), np.inf)
        for i in range(n):
            for j in range(n):
                if i != j:
                    pts = p.getClosestPoints(bodies[i], bodies[j], 0.05, physicsClientId=c)
                    if pts:
                        gaps[i, j] = min(q[8] for q in pts)
        return gaps
    finally:
        p.disconnect(c)


@pytest.mark.parametrize("kwargs, field", [
    ({"min_objects": 0}, "min_objects"), ({"min_objects": 5, "max_objects": 2}, "max_objects"),
    ({"size_radius": (0.2, 0.1)}, "size_radius"), ({"placement_radius": -1.0}, "placement_radius"),
    ({"light_elevation_deg": (10.0, 120.0)}, "light_elevation_deg"), ({"textureless": 1}, "textureless"),
    ({"shadow_probability": 2.0}, "shadow_probability")])
def test_scene_config_validates(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SceneConfig(**kwargs)


def test_scene_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        SceneConfig().min_objects = 3
