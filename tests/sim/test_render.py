"""Rendering: exact pinhole projection, metric depth, segmentation labels, determinism."""

import dataclasses

import numpy as np
import pybullet as p
import pytest

from cnsdata.geometry import Intrinsics, look_at
from cnsdata.sim.render import Renderer, depth_from_buffer, projection_matrix
from cnsdata.sim.scene import GroundSpec, LightSpec, SceneConfig, SceneSpec, assemble_scene

LIGHT = LightSpec((0.3, 0.2, 0.9), (1.0, 1.0, 1.0), 2.0, 0.6, 0.6, 0.2, False)


pytestmark = pytest.mark.usefixtures("shared_cache")  # conftest.py


def _empty_spec(ground_size=1e-4):
    return SceneSpec("empty", "train", 1.0, (0.0, 0.0, 0.0), (), GroundSpec(ground_size, (0.5, 0.5, 0.5, 1.0)), LIGHT)


CAMERAS = [
    Intrinsics(80.0, 90.0, 40.3, 35.7, 96, 64),     # wide, off-centre principal point
    Intrinsics(120.0, 100.0, 20.0, 70.0, 64, 128),  # tall, far off-centre
    Intrinsics.canonical(128),
]


@pytest.mark.parametrize("K", CAMERAS, ids=lambda K: f"{K.width}x{K.height}")
def test_marker_lands_where_the_pinhole_model_says(K):
    rng = np.random.default_rng(K.width)
    T_world_cam = look_at(np.array([0.3, -0.2, 0.5]), np.zeros(3))
    with Renderer(K.width, K.height) as r:
        r.load_scene(_empty_spec())
        for _ in range(5):
            # A known pixel and depth -> a world point (closed form), then a small sphere there.
            uv = np.array([rng.uniform(10, K.width - 10), rng.uniform(10, K.height - 10)])
            Z = rng.uniform(0.3, 1.0)
            X_cam = np.array([(uv[0] - K.cx) / K.fx * Z, (uv[1] - K.cy) / K.fy * Z, Z])
            X_world = T_world_cam[:3, :3] @ X_cam + T_world_cam[:3, 3]
            radius = 5.0 * Z / K.fx  # about five pixels
            shape = p.createVisualShape(p.GEOM_SPHERE, radius=radius, physicsClientId=r.client)
            body = p.createMultiBody(0, -1, shape, X_world.tolist(), physicsClientId=r.client)
            r._seg_lut[body] = 7
            out = r.render(T_world_cam, K, depth=True, segmentation=True)
            rows, cols = np.nonzero(out.seg == 7)
            found = np.array([cols.mean() + 0.5, rows.mean() + 0.5])  # pixel centres at +0.5
            assert np.all(np.abs(found - uv) < 0.5), (uv, found)
            # Depth at the marker's centre pixel: the front surface along the ray through the
            # centre, at camera z = Z - radius Z / |X| (loose: pybullet's sphere is a coarse mesh;
            # the ground test below checks depth exactly).
            d = out.depth[int(uv[1]), int(uv[0])]
            assert d == pytest.approx(Z - radius * Z / np.linalg.norm(X_cam), abs=0.3 * radius)
            p.removeBody(body, physicsClientId=r.client)
            del r._seg_lut[body]


def test_depth_of_the_ground_matches_ray_plane_intersection():
    K = Intrinsics(70.0, 60.0, 30.0, 26.0, 64, 48)
    eye = np.array([0.4, -0.3, 0.6])
    T = look_at(eye, np.array([0.05, 0.02, 0.0]))
    with Renderer(64, 48) as r:
        r.load_scene(_empty_spec(ground_size=10.0))
        out = r.render(T, K, depth=True, segmentation=True)
    assert np.all(out.seg == 0)
    for v in range(2, 48, 9):
        for u in range(2, 64, 11):
            ray = T[:3, :3] @ np.array([(u + 0.5 - K.cx) / K.fx, (v + 0.5 - K.cy) / K.fy, 1.0])
            z_expected = -eye[2] / ray[2]  # camera z of the hit, since the ray has z = 1
            assert out.depth[v, u] == pytest.approx(z_expected, rel=2e-3)


def test_projection_matrix_maps_points_to_ndc_of_their_pixels():
    K = Intrinsics(50.0, 70.0, 21.0, 13.0, 40, 30)
    P = projection_matrix(K, 0.01, 10.0)
    X_cv = np.array([0.1, -0.05, 0.8])
    clip = P @ np.array([X_cv[0], -X_cv[1], -X_cv[2], 1.0])  # OpenGL camera axes
    ndc = clip[:3] / clip[3]
    u, v = K.project(X_cv[None])[0]
    assert ndc[0] == pytest.approx(2 * u / K.width - 1)
    assert ndc[1] == pytest.approx(1 - 2 * v / K.height)
    buf = (ndc[2] + 1) / 2
    assert depth_from_buffer(np.array([buf]), 0.01, 10.0)[0] == pytest.approx(0.8, rel=1e-5)


@pytest.fixture(scope="module")
def spec():
    return assemble_scene(np.random.default_rng(21), "pybullet_data", SceneConfig(min_objects=3), 1.0, "train", "r")


def test_segmentation_labels_ground_and_each_object(spec):
    K = Intrinsics.canonical(128)
    T = look_at(np.array(spec.center) + [0.0, -0.05, 0.7], np.array(spec.center))
    with Renderer(128, 128) as r:
        r.load_scene(spec)
        out = r.render(T, K, segmentation=True)
    labels = set(np.unique(out.seg).tolist())
    assert 0 in labels and labels <= set(range(-1, len(spec.objects) + 1))
    assert len(labels & set(range(1, len(spec.objects) + 1))) >= 2


def test_rendering_is_deterministic_and_light_matters(spec):
    K = Intrinsics.canonical(96)
    T = look_at(np.array(spec.center) + [0.3, -0.2, 0.5], np.array(spec.center))
    other = assemble_scene(np.random.default_rng(22), "pybullet_data", SceneConfig(), 1.0, "train", "o")
    with Renderer(96, 96) as a, Renderer(96, 96) as b:
        a.load_scene(spec)
        b.load_scene(other)  # b has a history (bodies removed, textures kept): same pixels
        b.render(T, K)
        b.load_scene(spec)
        img = a.render(T, K).rgb
        assert np.array_equal(img, a.render(T, K).rgb) and np.array_equal(img, b.render(T, K).rgb)
        dim = dataclasses.replace(spec.light, ambient=0.1, diffuse=0.2)
        assert b.render(T, K, dim).rgb.mean() < img.mean() - 5
        shadowed = dataclasses.replace(spec.light, shadow=not spec.light.shadow)
        assert not np.array_equal(b.render(T, K, shadowed).rgb, img)


def test_textureless_scene_has_no_texture_variation_on_the_ground():
    spec = assemble_scene(np.random.default_rng(4), "pybullet_data", SceneConfig(textureless=True), 1.0, "train", "t")
    K = Intrinsics.canonical(64)
    T = look_at(np.array([0.0, 0.0, 0.6]) + np.array(spec.center), np.array(spec.center))
    light = dataclasses.replace(spec.light, specular=0.0, shadow=False)
    with Renderer(64, 64) as r:
        r.load_scene(spec)
        out = r.render(T, K, light, segmentation=True)
    ground = out.rgb[out.seg == 0].astype(np.float64)
    assert ground.std(0).max() < 3.0  # a flat colour under a directional light


def test_renderer_checks_sizes_and_engine():
    with Renderer(32, 32) as r:
        r.load_scene(_empty_spec())
        with pytest.raises(ValueError, match="renderer is 32 x 32"):
            r.render(np.eye(4), Intrinsics.canonical(64))
        assert r.name == "pybullet-tinyrenderer"
    with pytest.raises(ValueError, match="engine"):
        Renderer(32, 32, engine="vulkan")


def test_a_texture_shows_on_a_mesh_without_uvs():
    from cnsdata.sim.textures import TextureSpec

    spec = assemble_scene(np.random.default_rng(3), "pybullet_data", SceneConfig(min_objects=1, max_objects=1,
                                                                                 textureless=True), 1.0, "train", "u")
    o = spec.objects[0]
    flat = dataclasses.replace(o, rgba=(1.0, 1.0, 1.0, 1.0), specular=0.0)
    checker = dataclasses.replace(flat, texture=TextureSpec(pattern="checker", seed=5, size=64))
    K = Intrinsics.canonical(128)
    T = look_at(np.array(spec.center) + [0.0, -0.1, 0.35], np.array(spec.center))
    # Ambient light only: a flat colour renders flat, so any contrast comes from the texture.
    light = dataclasses.replace(spec.light, shadow=False, ambient=1.0, diffuse=0.0, specular=0.0)
    stds = []
    with Renderer(128, 128) as r:
        for obj in (flat, checker):
            s = dataclasses.replace(spec, objects=(obj,))
            r.load_scene(s)
            out = r.render(T, K, light, segmentation=True)
            pix = out.rgb[out.seg == 1].astype(np.float64)
            assert len(pix) > 200
            stds.append(pix.std(0).max())
    assert stds[0] < 2.0 and stds[1] > 20.0


def test_contact_sheet_layout():
    from cnsdata.dataset.contact_sheet import contact_sheet

    a = np.zeros((40, 50, 3), np.uint8)
    b = np.full((20, 25, 3), 200, np.uint8)  # resized to the first pair's height
    sheet = contact_sheet([(a, b, "one"), (a, a, "two\nlines"), (b, b, "three")], columns=2, gap=4)
    assert sheet.dtype == np.uint8 and sheet.ndim == 3
    tile_w = 50 + 2 + 50
    assert sheet.shape[1] == 2 * (tile_w + 4) + 4
    assert np.array_equal(sheet[4:44, 4:54], a)  # first image placed as it is
    with pytest.raises(ValueError):
        contact_sheet([])


def test_preview_command_writes_a_contact_sheet(tmp_path, capsys):
    import cv2

    from cnsdata.cli import main

    out = tmp_path / "sheet.png"
    assert main(["preview", "--out", str(out), "--pairs", "2", "--size", "64", "--mode", "illumination"]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] > 2 * 64 and img.std() > 10
    assert "2 pairs" in capsys.readouterr().out


def test_preview_follows_a_recipe(tmp_path, capsys):
    import cv2

    from cnsdata.cli import main

    recipe = tmp_path / "r.toml"
    recipe.write_text('name = "p"\nscene_scale = 2.0\n[camera]\nwidth = 48\nheight = 32\n'
                      '[scene]\nmin_objects = 1\nmax_objects = 1\n')
    out = tmp_path / "sheet.png"
    assert main(["preview", str(recipe), "--out", str(out), "--pairs", "1", "--columns", "1"]) == 0
    img = cv2.imread(str(out))
    assert img.shape[1] == 2 * 48 + 2 + 2 * 6  # two 48 px images, separator, gaps
    bad = tmp_path / "bad.toml"
    bad.write_text("[scene]\nmax_objects = 0\n")
    assert main(["preview", str(bad), "--out", str(out)]) == 2
    assert str(bad) in capsys.readouterr().err


@pytest.mark.parametrize("keep", [True, False])
def test_a_textured_mesh_keeps_or_drops_its_own_texture(keep):
    from cnsdata.sim.catalog import load_catalog
    from cnsdata.sim.scene import ObjectSpec

    e = load_catalog("pybullet_data").get("duck")
    duck = ObjectSpec("pybullet_data", "duck", e.path, e.split, 0.1 / e.radius, (0.0, 0.0, 0.05),
                      (0.7071068, 0.0, 0.0, 0.7071068), (1.0, 1.0, 1.0, 1.0), 0.0, None, keep)
    ambient_only = LightSpec((0.0, 0.0, 1.0), (1.0, 1.0, 1.0), 2.0, 1.0, 0.0, 0.0, False)
    spec = dataclasses.replace(_empty_spec(), objects=(duck,), light=ambient_only)
    K = Intrinsics.canonical(96)
    with Renderer(96, 96) as r:
        r.load_scene(spec)
        out = r.render(look_at(np.array([0.0, -0.35, 0.2]), np.array([0.0, 0.0, 0.05])), K, segmentation=True)
    pix = out.rgb[out.seg == 1].astype(np.float64)
    assert len(pix) > 500
    # Under ambient light only, the duck's own texture is the only source of contrast.
    assert (pix.std(0).max() > 10) if keep else (pix.std(0).max() < 1)


def test_the_obj_ground_draws_what_the_vertex_array_ground_drew():
    # The ground was a vertex-array mesh until the EGL plugin was found to crash on those; the
    # OBJ ground must leave TinyRenderer's pixels as they were (datasets stay byte-identical).
    from cnsdata.sim.textures import TextureSpec

    K = Intrinsics(90.0, 80.0, 41.3, 30.2, 80, 64)
    T = look_at(np.array([0.35, -0.45, 0.5]), np.array([0.05, 0.0, 0.0]))
    ground = GroundSpec(6.0, (0.9, 0.85, 0.95, 1.0), TextureSpec(pattern="checker", seed=3, size=64), 6.0 / 0.37)
    spec = dataclasses.replace(_empty_spec(), ground=ground)
    with Renderer(80, 64) as r:
        r.load_scene(spec)
        new = r.render(T, K, depth=True, segmentation=True)
        (body,) = r._seg_lut
        p.removeBody(body, physicsClientId=r.client)
        h, rep = ground.size / 2.0, ground.texture_repeat
        shape = p.createVisualShape(
            p.GEOM_MESH, vertices=[[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], indices=[0, 1, 2, 0, 2, 3],
            uvs=[[0, 0], [rep, 0], [rep, rep], [0, rep]], normals=[[0, 0, 1]] * 4, rgbaColor=list(ground.rgba),
            specularColor=[0.05, 0.05, 0.05], physicsClientId=r.client)
        old_body = p.createMultiBody(0, -1, shape, [0, 0, 0], physicsClientId=r.client)
        p.changeVisualShape(old_body, -1, textureUniqueId=r._texture_id(ground.texture), physicsClientId=r.client)
        r._seg_lut = {old_body: 0}
        old = r.render(T, K, depth=True, segmentation=True)
    assert new.rgb.std() > 10  # the checker shows
    assert np.array_equal(new.rgb, old.rgb) and np.array_equal(new.depth, old.depth)
    assert np.array_equal(new.seg, old.seg)


def test_ground_obj_is_written_once_per_side_and_repeat():
    from cnsdata.sim.render import ground_obj, ground_obj_text

    a = ground_obj(3.0, 16.2)
    assert ground_obj(3.0, 16.2) == a and ground_obj(3.0, 16.25) != a and ground_obj(2.0, 16.2) != a
    assert open(a).read() == ground_obj_text(3.0, 16.2)
    lines = ground_obj_text(0.5, 1.0 / 3.0).splitlines()
    assert "v -0.5 -0.5 0.0" in lines and f"vt {1.0 / 3.0!r} {1.0 / 3.0!r}" in lines


# -- EGL (pybullet's eglRenderer plugin; Mesa's llvmpipe will do), in a child process: a crash
# of the plugin fails a test instead of ending pytest.

_EGL_CHILD = r"""
import dataclasses, json, sys
import numpy as np

out, stages = sys.argv[1], []
def stage(name, **kw):
    stages.append(name)
    json.dump({"stages": stages, **kw}, open(out + ".json", "w"))

import importlib.util
if importlib.util.find_spec("eglRenderer") is None:
    stage("skip", reason="pybullet's eglRenderer plugin is not installed"); sys.exit(0)
from cnsdata.geometry import Intrinsics, look_at
from cnsdata.sim.catalog import load_catalog
from cnsdata.sim.render import Renderer
from cnsdata.sim.scene import SceneConfig, assemble_scene

stage("load plugin")
try:
    probe = Renderer(8, 8, "egl")
except RuntimeError as e:
    stage("skip", reason=str(e)); sys.exit(0)
probe.close()
stage("assemble scenes")
cat = load_catalog("pybullet_data")
specs = [assemble_scene(np.random.default_rng([31, i]), cat, SceneConfig(min_objects=2), 1.0, "train", f"e{i}")
         for i in range(2)]
one = specs[0].objects[0]  # the same mesh twice, the second twice as large
twice = dataclasses.replace(one, scale=2.0 * one.scale, position=(one.position[0] + 0.25, *one.position[1:]))
dup = dataclasses.replace(specs[0], objects=(one, twice), center=(one.position[0] + 0.12, one.position[1], 0.0))
K = Intrinsics.canonical(96)
def view(s):
    return look_at(np.array(s.center) + [0.25, -0.3, 0.45], np.array(s.center))
imgs = {}
stage("load_scene")
r = Renderer(96, 96, "egl")
r.load_scene(specs[0], {cat.name: cat})
stage("render")
imgs["reused_0"] = r.render(view(specs[0]), K).rgb
stage("second scene")
r.load_scene(specs[1], {cat.name: cat})
o = r.render(view(specs[1]), K, segmentation=True)
imgs["reused_1"], imgs["reused_1_seg"] = o.rgb, o.seg
r.load_scene(dup, {cat.name: cat})
imgs["dup_egl_seg"] = r.render(view(dup), K, segmentation=True).seg
r.close()
stage("fresh renderer")
with Renderer(96, 96, "egl") as f:
    f.load_scene(specs[1], {cat.name: cat})
    imgs["fresh_1"] = f.render(view(specs[1]), K).rgb
with Renderer(96, 96) as t:
    t.load_scene(specs[1], {cat.name: cat})
    imgs["tiny_1"] = t.render(view(specs[1]), K).rgb
    t.load_scene(dup, {cat.name: cat})
    imgs["dup_tiny_seg"] = t.render(view(dup), K, segmentation=True).seg
np.savez(out + ".npz", **imgs)
stage("done")
"""


@pytest.fixture(scope="module")
def egl_run(tmp_path_factory):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    base = tmp_path_factory.mktemp("egl")
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "CNSDATA_CACHE": str(tmp_path_factory.getbasetemp() / "cache"),
           "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", _EGL_CHILD, str(base / "out")], cwd=root, env=env,
                          capture_output=True, text=True, timeout=300)
    try:
        info = json.loads((base / "out.json").read_text())
    except (OSError, ValueError):
        info = {"stages": []}
    stages = info["stages"]
    if stages and stages[-1] == "skip":
        pytest.skip(f"EGL unavailable: {info['reason']}")
    if stages == ["load plugin"] and proc.returncode != 0:
        pytest.skip(f"the EGL plugin failed to load (exit status {proc.returncode}): {proc.stderr[-300:]}")
    return proc, stages, base / "out.npz"


def test_egl_load_scene_and_render_do_not_crash(egl_run):
    proc, stages, _ = egl_run
    assert proc.returncode == 0 and stages[-1] == "done", (
        f"the EGL child ended with exit status {proc.returncode} after stage {stages[-1:]}"
        f" (-11: SIGSEGV); stderr: {proc.stderr[-600:]}")


def test_a_reused_egl_renderer_draws_later_scenes_as_a_fresh_one(egl_run):
    proc, stages, npz = egl_run
    if stages[-1] != "done":
        pytest.fail(f"the EGL child did not finish (stage {stages[-1:]}, exit status {proc.returncode})")
    imgs = np.load(npz)
    reused, fresh, tiny = (imgs[k].astype(np.float64) for k in ("reused_1", "fresh_1", "tiny_1"))
    assert imgs["reused_0"].std() > 10 and fresh.std() > 10
    # Textures lost on the reused renderer's later scenes gave 87-140 against TinyRenderer,
    # where a fresh renderer gives 13-31 (shading and shadows differ).
    assert np.abs(reused - fresh).mean() < 1.0
    assert np.abs(reused - tiny).mean() < 45.0
    # The same mesh twice in a scene, at two scales: each copy keeps its own.
    for label in (1, 2):
        n_egl, n_tiny = (int(np.sum(imgs[k] == label)) for k in ("dup_egl_seg", "dup_tiny_seg"))
        assert n_tiny > 50 and abs(n_egl - n_tiny) < 0.2 * n_tiny, (label, n_egl, n_tiny)
