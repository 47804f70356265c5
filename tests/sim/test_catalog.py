"""Mesh catalogs: scanning good and broken meshes, the built-in catalog, loading and checks."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cnsdata.sim.catalog import (
    SPLITS,
    load_catalog,
    mesh_id_for,
    pybullet_data_catalog,
    scan_catalog,
    split_of,
    write_catalog,
)
from cnsdata.cli import main
from cnsdata.errors import UserError

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CNSDATA_CACHE", str(tmp_path / "cache"))


def _box(extents=(0.1, 0.2, 0.3)):
    return trimesh.creation.box(extents=extents)


@pytest.fixture
def mesh_folder(tmp_path):
    """Good meshes in five formats and layouts, and one broken mesh per failure mode."""
    d = tmp_path / "meshes"
    d.mkdir()
    _box().export(d / "box.obj")
    trimesh.creation.icosphere(subdivisions=2, radius=0.5).export(d / "ball.glb")
    trimesh.creation.cylinder(radius=0.1, height=0.4).export(d / "can.ply")
    trimesh.creation.cone(radius=0.2, height=0.3).export(d / "cone.stl")
    from PIL import Image

    painted = trimesh.creation.box()
    painted.visual = trimesh.visual.TextureVisuals(
        uv=np.random.default_rng(0).random((len(painted.vertices), 2)),
        image=Image.fromarray(np.random.default_rng(1).integers(0, 255, (16, 16, 3), dtype=np.uint8)))
    painted.export(d / "painted.glb")
    # Google Scanned Objects layout: NAME/meshes/model.obj, texture under materials/textures.
    gso = d / "Shoe_Red" / "meshes"
    gso.mkdir(parents=True)
    (d / "Shoe_Red" / "materials" / "textures").mkdir(parents=True)
    tex = d / "Shoe_Red" / "materials" / "textures" / "texture.png"
    import cv2

    cv2.imwrite(str(tex), np.full((8, 8, 3), 128, np.uint8))
    (gso / "model.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd ../materials/textures/texture.png\n")
    (gso / "model.obj").write_text(
        "mtllib model.mtl\nusemtl m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\n"
        "f 1/1 3/3 2/2\nf 1/1 2/2 4/3\nf 1/1 4/3 3/2\nf 2/1 3/2 4/3\n")
    # Broken ones.
    (d / "empty.obj").write_text("")
    (d / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (d / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    (d / "junk.glb").write_bytes(b"\x00garbage\xff" * 20)
    (d / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    return d


BROKEN = {"empty.obj": "empty", "nan.obj": "non-finite", "flat.obj": "zero surface area",
          "junk.glb": "unreadable", "nofaces.obj": "empty"}


def test_scan_keeps_good_meshes_and_reports_each_broken_one(mesh_folder):
    catalog, report = scan_catalog(mesh_folder, name="mine")
    reasons = {r["path"]: r["reason"] for r in report}
    assert set(reasons) == set(BROKEN)
    for path, word in BROKEN.items():
        assert word in reasons[path], (path, reasons[path])
    by_id = {e["id"]: e for e in catalog["entries"]}
    assert set(by_id) == {"box", "ball", "can", "cone", "painted", "Shoe_Red"}
    assert by_id["painted"]["textured"] and not by_id["ball"]["textured"]
    assert by_id["Shoe_Red"]["path"] == "Shoe_Red/meshes/model.obj" and by_id["Shoe_Red"]["textured"]
    box = by_id["box"]
    assert (box["vertices"], box["faces"]) == (8, 12) and box["watertight"] and not box["textured"]
    np.testing.assert_allclose(box["bounds"], [[-0.05, -0.1, -0.15], [0.05, 0.1, 0.15]], atol=1e-12)
    assert box["radius"] == pytest.approx(0.5 * np.linalg.norm([0.1, 0.2, 0.3]))
    assert by_id["ball"]["radius"] == pytest.approx(0.5, rel=1e-6)
    import hashlib

    for e in catalog["entries"]:
        assert e["sha256"] == hashlib.sha256((mesh_folder / e["path"]).read_bytes()).hexdigest()
        assert e["split"] == split_of(e["id"]) and e["split"] in SPLITS


def test_scanned_catalog_loads_resolves_and_detects_tampering(mesh_folder, tmp_path):
    catalog, _ = scan_catalog(mesh_folder, name="mine")
    out = write_catalog(catalog, tmp_path / "manifests" / "mine.json")
    assert not Path(json.loads(out.read_text())["root"]).is_absolute()  # portable manifest
    cat = load_catalog(out)
    assert cat.name == "mine" and len(cat) == 6
    assert cat.resolve(cat.get("box")) == str(mesh_folder / "box.obj")
    # Non-OBJ meshes are converted to an OBJ that loads back with the same geometry.
    obj = cat.render_path(cat.get("can"))
    assert obj.endswith(".obj")
    back = trimesh.load(obj, force="mesh")
    np.testing.assert_allclose(back.bounds, cat.get("can").bounds, atol=1e-6)
    # A textured GLB keeps its texture through the conversion.
    painted = Path(cat.render_path(cat.get("painted")))
    assert any(p.suffix == ".png" for p in painted.parent.iterdir())
    assert "map_Kd" in "".join(p.read_text() for p in painted.parent.glob("*.mtl"))
    with open(mesh_folder / "cone.stl", "ab") as f:
        f.write(b"\0")
    with pytest.raises(UserError, match="sha256"):
        cat.resolve(cat.get("cone"))


def test_folder_without_usable_mesh_is_one_line_error(tmp_path, capsys):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "x.obj").write_text("")
    assert main(["catalog", "scan", str(d), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(d) in err and "no usable mesh" in err
    assert not (tmp_path / "o.json").exists()


def test_scan_command_writes_manifest_and_names_broken_meshes(mesh_folder, tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["catalog", "scan", str(mesh_folder), "--out", str(out), "--name", "mine"]) == 0
    text = capsys.readouterr().out
    assert "6 meshes" in text
    for path in BROKEN:
        assert f"left out {path}" in text
    assert len(load_catalog(out)) == 6


def test_ids_follow_gso_and_omniobject3d_layouts():
    assert mesh_id_for(Path("Shoe_Red/meshes/model.obj")) == "Shoe_Red"
    assert mesh_id_for(Path("raw/meshes/apple/apple_001/Scan/Scan.obj")) == "apple_001"
    assert mesh_id_for(Path("toys/duck.glb")) == "duck"


def test_split_is_a_stable_hash_with_the_intended_fractions():
    splits = [split_of(f"mesh_{i}") for i in range(20000)]
    frac = {s: splits.count(s) / len(splits) for s in SPLITS}
    assert abs(frac["train"] - 0.8) < 0.02 and abs(frac["val"] - 0.1) < 0.01 and abs(frac["test"] - 0.1) < 0.01
    assert split_of("mesh_1") == split_of("mesh_1")


def test_builtin_catalog_matches_the_installed_package():
    cat = load_catalog("pybullet_data")
    assert cat.name == "pybullet_data" and len(cat) > 1000
    ids = {e.id for e in cat.entries}
    assert {"duck", "teddy", "mug", "lego", "soccerball", "bunny", "jenga", "domino"} <= ids
    assert not any(w in e.path for e in cat.entries for w in ("plane", "r2d2", "kuka", "terrain", "cloth"))
    assert all(cat.by_split(s) for s in SPLITS)
    # The committed manifest is exactly what the installed package gives (sha256, counts...).
    rebuilt, _ = pybullet_data_catalog()
    committed = json.loads((ROOT / "manifests" / "catalogs" / "pybullet_data.json").read_text())
    assert rebuilt["entries"] == committed["entries"]
    for e in cat.entries[::97] + [cat.get("duck")]:
        assert Path(cat.resolve(e)).is_file()


def test_catalog_list_shows_builtin(capsys):
    assert main(["catalog", "list"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("pybullet_data"))
    assert "1017 meshes" in line


def test_unknown_catalog_is_a_user_error():
    with pytest.raises(UserError, match="no catalog named"):
        load_catalog("no_such_catalog")


def test_box_uv_copy_keeps_the_geometry_and_adds_uvs():
    cat = load_catalog("pybullet_data")
    e = cat.get("random_000")
    assert not e.textured
    path = cat.textured_render_path(e)
    assert path != cat.render_path(e) and path.endswith(".obj")
    lines = Path(path).read_text().splitlines()
    n_v = sum(l.startswith("v ") for l in lines)
    n_vt = sum(l.startswith("vt ") for l in lines)
    assert n_v == n_vt == 3 * e.faces
    back = trimesh.load(path, force="mesh", process=False)
    np.testing.assert_allclose(back.bounds, e.bounds, atol=1e-5)
    uv = np.array([[float(x) for x in l.split()[1:]] for l in lines if l.startswith("vt ")])
    assert uv.min() >= -1e-6 and uv.max() <= 1 + 1e-6 and uv.std() > 0.05
    assert cat.textured_render_path(cat.get("duck")) == cat.render_path(cat.get("duck"))  # own UVs


def test_hull_points_from_the_disk_cache_equal_a_fresh_computation(tmp_path):
    from cnsdata.sim.catalog import _compute_hull_points, hull_points
    from cnsdata.sim.textures import cache_dir

    mesh = trimesh.creation.icosphere(subdivisions=3)  # 642 hull vertices: subsampled to 256
    path = str(tmp_path / "ball.obj")
    mesh.export(path)
    hull_points.cache_clear()
    first = hull_points(path)
    files = list((cache_dir() / "hulls").glob("*.npy"))
    assert len(files) == 1 and first.shape == (256, 3) and not first.flags.writeable
    hull_points.cache_clear()
    again = hull_points(path)  # read from disk this time
    assert np.array_equal(again, first) and np.array_equal(again, _compute_hull_points(path, 256))
    files[0].write_bytes(b"not an npy file")  # a damaged cache entry is recomputed and replaced
    hull_points.cache_clear()
    assert np.array_equal(hull_points(path), first)
    assert np.array_equal(np.load(files[0]), first)
    hull_points.cache_clear()
