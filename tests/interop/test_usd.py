"""cnsdata export-usd: validators, camera round trips through the USD attributes, projection,
mesh placement, materials, lights, and one-line errors."""

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from pxr import Gf, Usd, UsdGeom, UsdLux, UsdShade
from scipy.spatial.transform import Rotation

from cnsdata.dataset.generate import generate
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.dataset.shards import read_shard, read_shard_info
from cnsdata.geometry import Intrinsics, look_at
from cnsdata.interop.usd import camera_from_usd, compliance_problems, export_scene, light_intensities
from cnsdata.sim.catalog import load_catalog
from cnsdata.sim.scene import LightSpec, ObjectSpec, SceneSpec
from cnsdata.sim.textures import TextureSpec, texture_path

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """One shard of 4 samples, 2 scenes (samples 0-1 and 2-3)."""
    d = tmp_path_factory.mktemp("usd-data")
    overrides = {"output": {"num_shards": 1, "samples_per_shard": 4, "samples_per_scene": 2}}
    generate(load_data_recipe(ROOT / "recipes/data/tiny.toml", overrides), d, progress=False)
    return d


@pytest.fixture(scope="module")
def samples(dataset):
    return list(read_shard(next((dataset / "shards").glob("*.mcap")), decode_images=False))


@pytest.fixture(scope="module")
def specs(dataset):
    info = read_shard_info(next((dataset / "shards").glob("*.mcap")))
    return {k: SceneSpec.from_dict(v) for k, v in info.scenes.items()}


def cli(*args):
    return subprocess.run([sys.executable, "-m", "cnsdata", "export-usd", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)


@pytest.fixture(scope="module")
def exported(dataset, tmp_path_factory):
    """The second scene exported by the command line, cameras of its second sample (index 3)."""
    out = tmp_path_factory.mktemp("usd-out") / "scene.usda"
    r = cli(dataset, "--scene", "scene-0000001", "--out", out, "--sample", 3)
    assert r.returncode == 0, r.stderr
    return out


def rich_spec(spec: SceneSpec) -> SceneSpec:
    """The dataset scene plus a flat-coloured object (lego, no normals in its file), a
    procedurally textured one (soccerball, normals and UVs in its file), a mesh keeping its own
    texture (duck), and a second light for the current image: every material and light path."""
    cat = load_catalog("pybullet_data")
    duck = cat.get("duck")
    extra = [
        ObjectSpec("pybullet_data", "lego", cat.get("lego").path, "train", 0.02, (0.0, 0.2, 0.01),
                   (0.0, 0.0, 0.0, 1.0), (0.2, 0.4, 0.6, 1.0), 0.7),
        ObjectSpec("pybullet_data", "soccerball", cat.get("soccerball").path, "train", 0.05, (0.2, 0.0, 0.05),
                   (0.0, 0.0, 0.0, 1.0), (0.9, 0.8, 0.7, 1.0), 0.3, TextureSpec("procedural", "checker", 7, 64)),
        ObjectSpec("pybullet_data", "duck", duck.path, "train", 0.03, (-0.2, 0.1, 0.0),
                   tuple(Rotation.from_euler("x", 90, degrees=True).as_quat()), (1.0, 1.0, 1.0, 1.0), 0.1,
                   None, keep_mesh_texture=True),
    ]
    light2 = LightSpec((0.0, 0.6, 0.8), (1.0, 0.9, 0.8), 2.0, 0.4, 0.7, 0.2, True)
    return dataclasses.replace(spec, objects=spec.objects + tuple(extra), light_current=light2)


# --- validity --------------------------------------------------------------------------------


def test_cli_export_passes_usd_validators_and_declares_units(exported):
    assert compliance_problems(exported) == []
    stage = Usd.Stage.Open(str(exported))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert stage.GetDefaultPrim().GetPath() == "/World"


def test_every_material_and_light_path_passes_usd_validators(specs, tmp_path):
    out = export_scene(rich_spec(specs["scene-0000000"]), None, {}, tmp_path / "rich.usda")
    assert compliance_problems(out) == []


def test_the_validators_do_catch_problems(tmp_path):
    # Negative control: a stage without units, up axis or default prim is reported.
    bad = tmp_path / "bad.usda"
    stage = Usd.Stage.CreateNew(str(bad))
    UsdGeom.Xform.Define(stage, "/World")
    stage.Save()
    problems = " ".join(compliance_problems(bad))
    assert "metersPerUnit" in problems and "upAxis" in problems and "defaultPrim" in problems


# --- cameras ---------------------------------------------------------------------------------


def assert_same_K(K: Intrinsics, ref: Intrinsics):
    assert (K.width, K.height) == (ref.width, ref.height)
    for name in ("fx", "fy", "cx", "cy"):
        a, b = getattr(K, name), getattr(ref, name)
        assert abs(a - b) <= 1e-6 * abs(b), (name, a, b)


def test_cameras_read_back_from_usd_attributes_give_the_sample(exported, samples):
    stage = Usd.Stage.Open(str(exported))
    s = samples[3]
    assert s.scene_id == "scene-0000001"
    for name, T_ref in (("desired", s.T_world_des), ("current", s.T_world_cur)):
        T, K = camera_from_usd(stage, f"/World/Cameras/{name}")
        assert_same_K(K, s.K)
        np.testing.assert_allclose(T, T_ref, rtol=0, atol=1e-9)
        # customData keeps the exact values too.
        data = stage.GetPrimAtPath(f"/World/Cameras/{name}").GetCustomDataByKey("cnsdata")
        assert Intrinsics.from_dict(dict(data["K"])) == s.K
        np.testing.assert_array_equal(np.array(data["T_world_cam"]).reshape(4, 4), T_ref)


def test_default_sample_is_the_first_of_the_scene(dataset, samples, tmp_path):
    out = tmp_path / "first.usda"
    assert cli(dataset, "--scene", "1", "--out", out).returncode == 0  # "1": scene-0000001 by number
    stage = Usd.Stage.Open(str(out))
    T, _ = camera_from_usd(stage, "/World/Cameras/desired")
    first = min((s for s in samples if s.scene_id == "scene-0000001"), key=lambda s: s.index)
    np.testing.assert_allclose(T, first.T_world_des, rtol=0, atol=1e-9)


def test_usd_camera_projects_like_the_pinhole_model(specs, tmp_path):
    """Gf.Camera's own frustum (USD's projection) against u = fx X/Z + cx, v = fy Y/Z + cy, for
    a non-square image, fx != fy and an off-centre principal point."""
    K = Intrinsics(300.0, 340.0, 130.5, 95.25, 320, 200)
    T = look_at(np.array([0.4, -0.3, 0.6]), np.zeros(3), up=np.array([0.0, 0.0, 1.0]))
    out = export_scene(specs["scene-0000000"], None, {"cam": (T, K)}, tmp_path / "proj.usda")
    stage = Usd.Stage.Open(str(out))
    gf_cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Cameras/cam")).GetCamera(Usd.TimeCode.Default())
    frustum = gf_cam.frustum
    M = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    rng = np.random.default_rng(0)
    pts_cam = np.c_[rng.uniform(-0.3, 0.3, (20, 2)), rng.uniform(0.5, 1.5, 20)]
    pts_world = (T[:3, :3] @ pts_cam.T).T + T[:3, 3]
    for pc, pw in zip(pts_cam, pts_world):
        ndc = M.Transform(Gf.Vec3d(*pw))
        u, v = (ndc[0] + 1) / 2 * K.width, (1 - ndc[1]) / 2 * K.height
        np.testing.assert_allclose([u, v], K.project(pc[None])[0], rtol=0, atol=1e-4)
    assert_same_K(camera_from_usd(stage, "/World/Cameras/cam")[1], K)


# --- geometry --------------------------------------------------------------------------------


def world_transform(prim) -> np.ndarray:
    M = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    return np.array(M).T  # USD matrices act on row vectors


def test_one_mesh_per_object_placed_as_the_spec_says(exported, specs):
    spec = specs["scene-0000001"]
    stage = Usd.Stage.Open(str(exported))
    meshes = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/World/Objects")) if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == len(spec.objects) >= 1
    cat = load_catalog("pybullet_data")
    for k, o in enumerate(spec.objects):
        prim = stage.GetPrimAtPath(f"/World/Objects/object_{k}")
        pts = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=np.float64)
        T = world_transform(prim)
        got = pts @ T[:3, :3].T + T[:3, 3]
        v = np.asarray(trimesh.load(cat.resolve(cat.get(o.mesh_id)), force="mesh").vertices)
        want = o.scale * v @ Rotation.from_quat(o.orientation).as_matrix().T + np.asarray(o.position)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)  # points are float32
        counts = np.array(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get())
        assert (counts == 3).all() and len(counts) == len(trimesh.load(cat.resolve(cat.get(o.mesh_id)),
                                                                        force="mesh").faces)


def test_ground_quad_repeats_its_texture_like_the_renderer(exported, specs):
    g = specs["scene-0000001"].ground
    stage = Usd.Stage.Open(str(exported))  # held: prims of a freed stage are invalid
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground"))
    pts = np.array(mesh.GetPointsAttr().Get())
    np.testing.assert_allclose(np.abs(pts[:, :2]), g.size / 2, rtol=1e-7)
    np.testing.assert_array_equal(pts[:, 2], 0)
    st = np.array(UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st").Get())
    # st grows with x and y: 0 at the (-h, -h) corner, texture_repeat at (h, h).
    np.testing.assert_allclose(st, (pts[:, :2] / g.size + 0.5) * g.texture_repeat, rtol=1e-6, atol=1e-6)


def test_normals_are_the_files_or_flat_like_pybullet(specs, tmp_path):
    spec = rich_spec(specs["scene-0000000"])
    stage = Usd.Stage.Open(str(export_scene(spec, None, {}, tmp_path / "n.usda")))
    n = len(spec.objects)
    lego = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Objects/object_{n - 3}"))
    ball = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Objects/object_{n - 2}"))
    assert lego.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying
    normals = np.array(lego.GetNormalsAttr().Get())
    assert len(normals) == len(lego.GetFaceVertexIndicesAttr().Get())
    # Flat: each corner carries its triangle's normal, perpendicular to the triangle's edges.
    pts = np.array(lego.GetPointsAttr().Get(), dtype=np.float64)
    tri = pts[np.array(lego.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)]
    edges = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    big = np.linalg.norm(edges, axis=1) > 1e-6 * np.linalg.norm(edges, axis=1).max()
    cos = np.einsum("ij,ij->i", edges[big] / np.linalg.norm(edges[big], axis=1)[:, None], normals[::3][big])
    np.testing.assert_allclose(cos, 1.0, atol=1e-4)
    assert ball.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    assert len(ball.GetNormalsAttr().Get()) == len(ball.GetPointsAttr().Get())


# --- materials and lights --------------------------------------------------------------------


def surface_inputs(stage, material_path):
    shader = UsdShade.Shader(stage.GetPrimAtPath(f"{material_path}/PreviewSurface"))
    return {i.GetBaseName(): i for i in shader.GetInputs()}


def test_materials_carry_tint_specular_and_self_contained_textures(specs, tmp_path):
    spec = rich_spec(specs["scene-0000000"])
    out = export_scene(spec, None, {}, tmp_path / "m.usda")
    stage = Usd.Stage.Open(str(out))
    n = len(spec.objects)
    # Flat object: diffuseColor = tint, specular grey, nothing connected.
    flat = surface_inputs(stage, f"/World/Looks/object_{n - 3}")
    assert not flat["diffuseColor"].HasConnectedSource()
    np.testing.assert_allclose(flat["diffuseColor"].Get(), spec.objects[n - 3].rgba[:3], rtol=1e-6)
    np.testing.assert_allclose(flat["specularColor"].Get(), [spec.objects[n - 3].specular] * 3, rtol=1e-6)
    # Procedurally textured object: its PNG is copied beside the file, scaled by the tint.
    tex_in = surface_inputs(stage, f"/World/Looks/object_{n - 2}")["diffuseColor"]
    tex = UsdShade.Shader(tex_in.GetConnectedSources()[0][0].source.GetPrim())
    asset = tex.GetInput("file").Get()
    assert asset.path.startswith("./m_textures/")
    assert Path(asset.resolvedPath).read_bytes() == Path(texture_path(spec.objects[n - 2].texture)).read_bytes()
    np.testing.assert_allclose(tex.GetInput("scale").Get(), spec.objects[n - 2].rgba, rtol=1e-6)
    # The duck keeps its own texture, written as PNG beside the file, and its UVs.
    duck_in = surface_inputs(stage, f"/World/Looks/object_{n - 1}")["diffuseColor"]
    duck_tex = UsdShade.Shader(duck_in.GetConnectedSources()[0][0].source.GetPrim())
    assert Path(duck_tex.GetInput("file").Get().resolvedPath).is_file()
    duck_mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Objects/object_{n - 1}"))
    assert UsdGeom.PrimvarsAPI(duck_mesh).GetPrimvar("st").HasValue()
    assert all(p.parent == out.parent / "m_textures" for p in (out.parent / "m_textures").iterdir())


def test_lights_follow_the_scene_light(specs, tmp_path):
    spec = rich_spec(specs["scene-0000000"])
    stage = Usd.Stage.Open(str(export_scene(spec, None, {}, tmp_path / "l.usda")))
    for prefix, light, visible in (("", spec.light, True), ("current_", spec.light_current, False)):
        sun = stage.GetPrimAtPath(f"/World/Lights/{prefix}sun")
        # A DistantLight shines along its -Z; the spec's direction points from the scene to the light.
        emit = world_transform(sun)[:3, :3] @ np.array([0.0, 0.0, -1.0])
        np.testing.assert_allclose(emit, -np.asarray(light.direction) / np.linalg.norm(light.direction), atol=1e-9)
        assert UsdLux.DistantLight(sun).GetIntensityAttr().Get() == pytest.approx(math.pi * light.diffuse, rel=1e-6)
        assert UsdLux.DistantLight(sun).GetNormalizeAttr().Get()  # intensity = illuminance
        np.testing.assert_allclose(UsdLux.DistantLight(sun).GetColorAttr().Get(), light.color, rtol=1e-6)
        assert bool(UsdLux.ShadowAPI(sun).GetShadowEnableAttr().Get()) == light.shadow
        dome = UsdLux.DomeLight(stage.GetPrimAtPath(f"/World/Lights/{prefix}ambient"))
        assert dome.GetIntensityAttr().Get() == pytest.approx(light.ambient, rel=1e-6)
        assert light_intensities(light) == pytest.approx((math.pi * light.diffuse, light.ambient))
        want = UsdGeom.Tokens.inherited if visible else UsdGeom.Tokens.invisible
        assert UsdGeom.Imageable(sun).ComputeVisibility() == want
        assert json.loads(sun.GetCustomDataByKey("cnsdata:light")) == light.to_dict()


def test_layer_keeps_the_scene_spec(exported, specs):
    stage = Usd.Stage.Open(str(exported))
    data = stage.GetRootLayer().customLayerData["cnsdata"]
    assert SceneSpec.from_dict(json.loads(data["scene_spec"])) == specs["scene-0000001"]
    assert data["sample_index"] == 3


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["unknown scene", "missing dataset", "sample of another scene", "no such sample",
                                  "bad suffix"])
def test_bad_input_is_one_line_naming_the_dataset(dataset, tmp_path, case):
    out = tmp_path / "x.usda"
    args, expect = {
        "unknown scene": ((dataset, "--scene", "scene-9999999", "--out", out), ["scene-9999999", str(dataset)]),
        "missing dataset": ((tmp_path / "nope", "--scene", "0", "--out", out), [str(tmp_path / "nope")]),
        "sample of another scene": ((dataset, "--scene", "0", "--out", out, "--sample", 3),
                                    ["sample 3", "scene-0000001", "scene-0000000", str(dataset)]),
        "no such sample": ((dataset, "--scene", "0", "--out", out, "--sample", 99), ["sample 99", str(dataset)]),
        "bad suffix": ((dataset, "--scene", "0", "--out", tmp_path / "x.obj"), ["x.obj", ".usda"]),
    }[case]
    r = cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    for text in expect:
        assert text in lines[0], (text, lines[0])
    assert not out.exists()
