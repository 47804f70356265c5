"""Mesh catalogs: folders of meshes ingested into JSON manifests, and the built-in catalog.

A catalog manifest (``manifests/catalogs/NAME.json``) lists usable meshes::

    {"format": "cnsdata-catalog/1", "name": "mine", "root": "../../meshes",
     "entries": [{"id": "shoe_01", "path": "shoe_01/meshes/model.obj", "sha256": "...",
                  "format": "obj", "vertices": 12034, "faces": 24000,
                  "bounds": [[x, y, z], [x, y, z]], "center": [x, y, z], "radius": 0.12,
                  "watertight": true, "textured": true, "split": "train"}, ...]}

- ``root`` is the folder the entry paths are relative to: a path (relative paths are taken
  from the manifest's folder) or ``{"package": "pybullet_data"}`` for the installed package.
- ``bounds``, ``center`` (the centre of the bounds) and ``radius`` (largest distance of a
  vertex from ``center``) are in the file's units; scenes scale each mesh to a bounding
  radius drawn in metres, so the units never matter.
- ``split`` comes from a hash of the id (80 % train, 10 % val, 10 % test), so it is stable
  when a catalog grows and evaluation can use objects never seen in training. A scene uses
  meshes of one split only: the split of the scene (see :func:`cnsdata.sim.scene.assemble_scene`).

The built-in catalog ``pybullet_data`` (manifest committed under ``manifests/catalogs/``)
holds the thousand procedural ``random_urdfs`` objects and the real object meshes shipped in
the package; it is resolved against the installed package and checked by sha256.

Command line: ``cnsdata catalog scan DIR --out FILE [--name NAME]``, ``cnsdata catalog list``
and ``cnsdata catalog build-builtin --out FILE`` (rebuilds the built-in manifest).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import UserError
from ..fileio import file_sha256

FORMAT = "cnsdata-catalog/1"
BUILTIN = "pybullet_data"
SPLITS = ("train", "val", "test")
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl")
MAX_FACES = 2_000_000
"""Meshes with more faces are refused by a scan as absurdly large."""
MAX_BYTES = 1 << 30
"""Mesh files larger than this (1 GiB) are refused by a scan without being read."""
MAX_RADIUS = 1e5
"""A bounding radius above this (file units) is taken as broken geometry."""

# File and folder names that say nothing about the object: an id is taken from the nearest
# ancestor with a more telling name (GSO: NAME/meshes/model.obj; OmniObject3D:
# .../CATEGORY_NNN/Scan/Scan.obj).
_GENERIC = {"model", "models", "mesh", "meshes", "scan", "textured", "untitled", "visual",
            "standard", "raw", "obj", "object", "geometry", "render", "simplified"}

# Real object meshes shipped in pybullet_data (id -> path); robots, planes, terrain, cloth,
# buildings and furniture are left out on purpose.
_PYBULLET_REAL_OBJECTS = {
    "duck": "duck.obj",
    "teddy": "teddy2_VHACD_CHs.obj",
    "mug": "objects/mug.obj",
    "lego": "lego/lego.obj",
    "soccerball": "soccerball.obj",
    "bunny": "bunny.obj",
    "jenga": "jenga/jenga.obj",
    "domino": "domino/domino.obj",
    "torus": "torus/torus_textured.obj",
    "textured_sphere": "textured_sphere_smooth.obj",
    "cube": "cube.obj",
    "stone": "stone.obj",
    "tray": "tray/tray_textured.obj",
    "toy_concave_box": "toys/concave_box.obj",
    "toy_cube": "toys/cube.obj",
    "toy_cylinder": "toys/cylinder.obj",
    "toy_prism": "toys/prism.obj",
    "toy_shape_sorter": "toys/shape_sorter.obj",
}


def split_of(mesh_id: str) -> str:
    """train / val / test from a hash of the id: 80 / 10 / 10 %, stable and seed-free."""
    h = int.from_bytes(hashlib.sha256(f"split:{mesh_id}".encode()).digest()[:8], "big") / 2.0**64
    return "train" if h < 0.8 else ("val" if h < 0.9 else "test")


@dataclass(frozen=True)
class CatalogEntry:
    """One usable mesh of a catalog (fields as in the manifest; lengths in file units)."""

    id: str
    path: str
    """Relative to the catalog root, with forward slashes."""
    sha256: str
    format: str
    vertices: int
    faces: int
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    center: tuple[float, float, float]
    radius: float
    watertight: bool
    textured: bool
    split: str

    def to_dict(self) -> dict:
        return {
            "id": self.id, "path": self.path, "sha256": self.sha256, "format": self.format,
            "vertices": self.vertices, "faces": self.faces,
            "bounds": [list(self.bounds[0]), list(self.bounds[1])], "center": list(self.center),
            "radius": self.radius, "watertight": self.watertight, "textured": self.textured,
            "split": self.split,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "CatalogEntry":
        b = d["bounds"]
        return cls(
            str(d["id"]), str(d["path"]), str(d["sha256"]), str(d.get("format", Path(d["path"]).suffix[1:])),
            int(d["vertices"]), int(d["faces"]),
            (tuple(map(float, b[0])), tuple(map(float, b[1]))), tuple(map(float, d["center"])),
            float(d["radius"]), bool(d["watertight"]), bool(d["textured"]), str(d["split"]),
        )


@dataclass
class Catalog:
    """A loaded catalog: ``name``, ``root`` (absolute folder), ``entries``.

    ``resolve(entry)`` gives the mesh file's absolute path and checks its sha256 the first
    time each file is resolved in a process; ``render_path(entry)`` gives an OBJ pybullet can
    load (non-OBJ meshes are converted once into the cache).
    """

    name: str
    root: Path
    entries: list[CatalogEntry]
    manifest_path: Path | None = None
    _by_id: dict = field(default_factory=dict, repr=False)
    _verified: set = field(default_factory=set, repr=False)

    def __post_init__(self):
        self._by_id = {e.id: e for e in self.entries}

    def __len__(self) -> int:
        return len(self.entries)

    def get(self, mesh_id: str) -> CatalogEntry:
        try:
            return self._by_id[mesh_id]
        except KeyError:
            raise UserError(f"no mesh with id {mesh_id!r} in catalog {self.name!r}", self.manifest_path) from None

    def by_split(self, split: str) -> list[CatalogEntry]:
        """Entries of one split, in manifest order."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return [e for e in self.entries if e.split == split]

    def counts(self) -> dict[str, int]:
        return {s: sum(e.split == s for e in self.entries) for s in SPLITS}

    def resolve(self, entry: CatalogEntry, verify: bool = True) -> str:
        """Absolute path of ``entry``'s mesh; with ``verify``, its sha256 is checked once per
        process (a mismatch or a missing file is a :class:`UserError`)."""
        path = self.root / entry.path
        if verify and entry.path not in self._verified:
            if not path.is_file():
                raise UserError(f"mesh {entry.id!r} of catalog {self.name!r} is missing", path)
            if file_sha256(path) != entry.sha256:
                raise UserError(f"mesh {entry.id!r} of catalog {self.name!r} does not match its sha256", path)
            self._verified.add(entry.path)
        return str(path)

    def render_path(self, entry: CatalogEntry) -> str:
        """An OBJ file for pybullet: the mesh itself, or its conversion cached by sha256."""
        src = self.resolve(entry)
        if entry.format == "obj":
            return src
        from .textures import cache_dir

        return _converted_obj(src, entry.sha256, str(cache_dir()))


    def textured_render_path(self, entry: CatalogEntry) -> str:
        """An OBJ with texture coordinates, for applying a random texture: the mesh itself when
        it is textured, else a cached copy with box-projected UVs (:func:`box_uv_obj`)."""
        if entry.textured:
            return self.render_path(entry)
        from .textures import cache_dir

        return box_uv_obj(self.render_path(entry), entry.sha256, entry.center, entry.radius, str(cache_dir()))


UV_VERSION = 1
"""Version of :func:`box_uv_obj`'s output; part of its cache key."""


@lru_cache(maxsize=4096)
def box_uv_obj(src: str, sha: str, center: tuple, radius: float, cache: str) -> str:
    """Copy of an OBJ with per-face box-projected texture coordinates, cached by sha256.

    Each triangle is projected along the axis its normal is closest to; UVs are the other two
    coordinates relative to the bounds centre divided by the bounding radius, so a texture
    repeats about once across the object. Faces are unshared (three vertices each).
    """
    import trimesh

    from ..fileio import atomic_write_bytes

    out = Path(cache) / "meshes" / f"{sha[:32]}-uv{UV_VERSION}.obj"
    if out.is_file():
        return str(out)
    mesh = trimesh.load(src, force="mesh")
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # [F, 3, 3]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    axis = np.argmax(np.abs(normals), axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # [F, 2] the two other coordinates
    rel = (tri - np.asarray(center)) / float(radius)
    uv = np.take_along_axis(rel, keep[:, None, :].repeat(3, axis=1), axis=2) * 0.5 + 0.5  # [F, 3, 2]
    lines = ["# box-projected UVs by cnsdata"]
    lines += [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in tri.reshape(-1, 3)]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv.reshape(-1, 2)]
    lines += [f"f {3 * i + 1}/{3 * i + 1} {3 * i + 2}/{3 * i + 2} {3 * i + 3}/{3 * i + 3}" for i in range(len(tri))]
    atomic_write_bytes(out, ("\n".join(lines) + "\n").encode(), durable=False)  # a cache entry
    return str(out)


@lru_cache(maxsize=4096)
def _converted_obj(src: str, sha: str, cache: str) -> str:
    """Convert a GLB/glTF/PLY/STL mesh to OBJ (+ MTL and texture) in ``cache``, atomically."""
    import tempfile

    import trimesh

    out_dir = Path(cache) / "meshes" / sha[:32]
    out = out_dir / "model.obj"
    if out.is_file():
        return str(out)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=sha[:8] + ".", dir=out_dir.parent))
    mesh = trimesh.load(src, force="mesh")
    mesh.export(tmp / "model.obj", file_type="obj")
    try:
        os.replace(tmp, out_dir)  # a folder rename: another process may have won the race
    except OSError:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return str(out)


@lru_cache(maxsize=4096)
def hull_points(path: str, max_points: int = 256) -> np.ndarray:
    """Vertices of the convex hull of a mesh file [N, 3] (file units), at most ``max_points``
    (farthest-point subsampled): a small, cheap collision shape for settling.

    Loading a mesh and computing its hull costs several milliseconds, about a third of a
    scene's assembly, so the result is also kept on disk (the cache folder's ``hulls/``, keyed
    by the file's path, size and modification time): the exact same array, read back in
    microseconds by every later process.
    """
    import io

    from ..fileio import atomic_write_bytes, file_cache_key
    from .textures import cache_dir

    cached = cache_dir() / "hulls" / f"{file_cache_key(path, max_points)}.npy"
    pts = None
    if cached.is_file():
        try:
            pts = np.load(cached, allow_pickle=False)
        except (OSError, ValueError):  # a damaged cache file is recomputed and replaced
            pts = None
    if pts is None or pts.ndim != 2 or pts.shape[1] != 3:
        pts = _compute_hull_points(path, max_points)
        buf = io.BytesIO()
        np.save(buf, pts, allow_pickle=False)
        try:
            atomic_write_bytes(cached, buf.getvalue(), durable=False)
        except OSError:  # a read-only cache only costs speed
            pass
    pts.setflags(write=False)
    return pts


def _compute_hull_points(path: str, max_points: int) -> np.ndarray:
    import trimesh

    mesh = trimesh.load(path, force="mesh")
    pts = np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
    if len(pts) > max_points:
        chosen = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
        d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
        for _ in range(max_points - 1):
            chosen.append(int(np.argmax(d)))
            d = np.minimum(d, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
        pts = pts[chosen]
    return pts


# --- scanning ------------------------------------------------------------------------------


def inspect_mesh(path: Path, max_faces: int = MAX_FACES) -> tuple[dict | None, str | None]:
    """(statistics, None) for a usable mesh file, or (None, reason) for one that is not."""
    import trimesh

    try:
        size = path.stat().st_size
    except OSError as exc:
        return None, f"unreadable: {exc.strerror or exc}"
    if size == 0:
        return None, "empty file"
    if size > MAX_BYTES:
        return None, f"too large: {size / 2**30:.1f} GiB file"
    try:
        # process=False: keep the file's data as it is, so that NaNs and degenerate faces are
        # reported rather than silently dropped.
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on bad input
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        kind = path.suffix.lstrip(".").upper() or "a mesh"
        return None, f"unreadable as {kind}, the file does not parse (trimesh: {msg[:120]})"
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        return None, "empty: no triangles"
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        return None, "non-finite vertex coordinates"
    if len(mesh.faces) > max_faces:
        return None, f"too large: {len(mesh.faces)} faces (limit {max_faces})"
    if not np.isfinite(mesh.area) or mesh.area <= 0.0:
        return None, "zero surface area"
    bounds = mesh.bounds
    center = bounds.mean(0)
    radius = float(np.linalg.norm(v - center, axis=1).max())
    if not radius > 0.0 or radius > MAX_RADIUS:
        return None, f"absurd size: bounding radius {radius:g}"
    material = getattr(mesh.visual, "material", None)
    image = getattr(material, "image", None)
    if image is None:  # glTF: a PBR material holds its image as the base colour texture
        image = getattr(material, "baseColorTexture", None)
    textured = bool(getattr(mesh.visual, "kind", None) == "texture" and image is not None) or _mtl_has_texture(path)
    stats = {
        "format": path.suffix.lower()[1:],
        "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
        "bounds": [[float(x) for x in bounds[0]], [float(x) for x in bounds[1]]],
        "center": [float(x) for x in center], "radius": radius,
        # Watertightness of the merged geometry: UV seams split vertices in the raw file.
        "watertight": bool(trimesh.Trimesh(v, mesh.faces, process=True).is_watertight), "textured": textured,
    }
    return stats, None


def _mtl_has_texture(path: Path) -> bool:
    """An OBJ whose MTL names a diffuse map that exists (trimesh may not load every image)."""
    if path.suffix.lower() != ".obj":
        return False
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("mtllib"):
            mtl = path.parent / line.split(None, 1)[1].strip()
            if mtl.is_file():
                for m in mtl.read_text(errors="replace").splitlines():
                    m = m.strip()
                    if m.lower().startswith("map_kd"):
                        tex = (mtl.parent / m.split()[-1].replace("\\", "/")).resolve()
                        return tex.is_file()
    return False


def mesh_id_for(rel: Path) -> str:
    """An id from a mesh path relative to the catalog root: the file stem, or the nearest
    folder with a telling name when the stem is generic (GSO, OmniObject3D layouts)."""
    parts = list(rel.parts[:-1]) + [rel.stem]
    for name in reversed(parts):
        if name.lower() not in _GENERIC:
            return name
    return rel.with_suffix("").as_posix()


def find_meshes(root: Path) -> list[Path]:
    """Mesh files under ``root``, sorted, skipping hidden files and folders."""
    found = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for f in sorted(filenames):
            if not f.startswith(".") and Path(f).suffix.lower() in MESH_SUFFIXES:
                found.append(Path(dirpath) / f)
    return found


def _build_entries(root: Path, files: list[tuple[str, Path]], max_faces: int, progress: bool):
    entries, report = [], []
    seen: dict[str, int] = {}
    it = files
    if progress:
        from tqdm import tqdm

        it = tqdm(files, desc="scanning", unit="mesh", file=sys.stderr)
    for mesh_id, path in it:
        rel = path.relative_to(root).as_posix()
        stats, reason = inspect_mesh(path, max_faces)
        if reason is not None:
            report.append({"path": rel, "reason": reason})
            continue
        if mesh_id in seen:  # two meshes with one telling name: fall back to the path
            mesh_id = Path(rel).with_suffix("").as_posix()
        seen[mesh_id] = 1
        entries.append({"id": mesh_id, "path": rel, "sha256": file_sha256(path), **stats,
                        "split": split_of(mesh_id)})
    return entries, report


def scan_catalog(directory: str | Path, name: str | None = None, max_faces: int = MAX_FACES,
                 progress: bool = False) -> tuple[dict, list[dict]]:
    """Scan a folder of meshes: (catalog manifest dict, report of refused meshes).

    The manifest's ``root`` is the absolute folder; :func:`write_catalog` rewrites it relative
    to where the manifest is saved. Each report item is ``{"path", "reason"}``. A folder that
    does not exist or holds no usable mesh is a :class:`UserError`.
    """
    root = Path(directory).expanduser().resolve()
    if not root.is_dir():
        raise UserError("mesh folder not found", directory)
    files = [(mesh_id_for(p.relative_to(root)), p) for p in find_meshes(root)]
    entries, report = _build_entries(root, files, max_faces, progress)
    if not entries:
        why = f"{len(report)} mesh files, none usable" if report else "no OBJ/GLB/glTF/PLY/STL file"
        raise UserError(f"no usable mesh ({why})", directory)
    catalog = {"format": FORMAT, "name": name or root.name, "root": str(root), "entries": entries}
    return catalog, report


def pybullet_data_catalog() -> tuple[dict, list[dict]]:
    """The built-in catalog's manifest, built from the installed ``pybullet_data``."""
    import pybullet_data

    root = Path(pybullet_data.getDataPath())
    files = [(f"random_{p.parent.name}", p) for p in sorted((root / "random_urdfs").glob("*/*.obj"))]
    files += [(k, root / v) for k, v in _PYBULLET_REAL_OBJECTS.items()]
    entries, report = _build_entries(root, files, MAX_FACES, progress=False)
    return {"format": FORMAT, "name": BUILTIN, "root": {"package": "pybullet_data"}, "entries": entries}, report


def write_catalog(catalog: dict, out: str | Path) -> Path:
    """Save a manifest (root made relative to the manifest's folder when it is a path)."""
    from ..fileio import atomic_write_bytes

    out = Path(out)
    data = dict(catalog)
    if isinstance(data["root"], str):
        root = Path(data["root"])
        try:
            data["root"] = os.path.relpath(root, out.parent.resolve())
        except ValueError:  # another drive on Windows
            data["root"] = str(root)
    atomic_write_bytes(out, (json.dumps(data, indent=1) + "\n").encode())
    return out


# --- loading -------------------------------------------------------------------------------


def catalog_dirs() -> list[Path]:
    """Folders searched for ``NAME.json``: ``$CNSDATA_CATALOGS`` (os.pathsep-separated),
    ``./manifests/catalogs`` and the project's own ``manifests/catalogs``."""
    dirs = [Path(p) for p in os.environ.get("CNSDATA_CATALOGS", "").split(os.pathsep) if p]
    dirs += [Path.cwd() / "manifests" / "catalogs", Path(__file__).resolve().parents[1] / "manifests" / "catalogs"]
    out = []
    for d in dirs:
        if d.is_dir() and d.resolve() not in [o.resolve() for o in out]:
            out.append(d)
    return out


def _find_manifest(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".json" or p.is_file():
        if not p.is_file():
            raise UserError("catalog manifest not found", p)
        return p
    for d in catalog_dirs():
        if (d / f"{name_or_path}.json").is_file():
            return d / f"{name_or_path}.json"
    raise UserError(f"no catalog named {str(name_or_path)!r} (searched: "
                    f"{', '.join(str(d) for d in catalog_dirs()) or 'no catalog folder'})")


@lru_cache(maxsize=16)
def _load_cached(manifest: str) -> Catalog:
    path = Path(manifest)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"cannot read catalog manifest: {exc}", path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise UserError(f"not a catalog manifest (expected format {FORMAT!r})", path)
    root = data.get("root")
    if isinstance(root, dict) and root.get("package") == "pybullet_data":
        import pybullet_data

        root_path = Path(pybullet_data.getDataPath())
    elif isinstance(root, str):
        root_path = (path.parent / root).resolve()
    else:
        raise UserError("catalog manifest has no valid root", path)
    try:
        entries = [CatalogEntry.from_dict(e) for e in data["entries"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"malformed catalog entry ({exc})", path) from None
    if not entries:
        raise UserError("catalog manifest lists no mesh", path)
    return Catalog(str(data.get("name", path.stem)), root_path, entries, path)


def catalog_ref(name_or_catalog, cat: Catalog) -> str:
    """The string to store in a scene spec so that :func:`load_catalog` finds ``cat`` again:
    its name when the name finds it, else its manifest's absolute path."""
    if isinstance(name_or_catalog, str):
        p = Path(name_or_catalog)
        return str(p.resolve()) if (p.suffix == ".json" or p.is_file()) else name_or_catalog
    try:
        if cat.manifest_path is not None and _find_manifest(cat.name).resolve() == cat.manifest_path.resolve():
            return cat.name
    except UserError:
        pass
    return str(cat.manifest_path) if cat.manifest_path is not None else cat.name


def load_catalog(name_or_path: str | Path) -> Catalog:
    """A catalog by name (``"pybullet_data"``, or NAME.json in :func:`catalog_dirs`) or by
    manifest path. Loaded once per process."""
    if isinstance(name_or_path, Catalog):
        return name_or_path
    return _load_cached(str(_find_manifest(name_or_path).resolve()))


# --- command line --------------------------------------------------------------------------


def configure_parser(parser) -> None:
    sub = parser.add_subparsers(dest="catalog_command", metavar="ACTION", required=True)
    scan = sub.add_parser("scan", help="ingest a folder of meshes into a catalog manifest")
    scan.add_argument("directory", help="folder of OBJ/GLB/glTF/PLY/STL meshes (GSO and OmniObject3D layouts work)")
    scan.add_argument("--out", required=True, help="manifest to write, e.g. manifests/catalogs/NAME.json")
    scan.add_argument("--name", help="catalog name (default: the folder's name)")
    scan.add_argument("--max-faces", type=int, default=MAX_FACES, help="refuse meshes with more faces")
    sub.add_parser("list", help="show the catalogs found and their counts")
    build = sub.add_parser("build-builtin", help="rebuild the pybullet_data manifest from the installed package")
    build.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "manifests" / "catalogs" / f"{BUILTIN}.json"))


def run(args) -> int:
    if args.catalog_command == "scan":
        catalog, report = scan_catalog(args.directory, args.name, args.max_faces, progress=sys.stderr.isatty())
        out = write_catalog(catalog, args.out)
        counts = {s: sum(e["split"] == s for e in catalog["entries"]) for s in SPLITS}
        print(f"{out}: {len(catalog['entries'])} meshes "
              f"({', '.join(f'{k} {v}' for k, v in counts.items())}), {len(report)} left out")
        for item in report:
            print(f"  left out {item['path']}: {item['reason']}")
        return 0
    if args.catalog_command == "build-builtin":
        catalog, report = pybullet_data_catalog()
        out = write_catalog(catalog, args.out)
        print(f"{out}: {len(catalog['entries'])} meshes, {len(report)} left out")
        for item in report:
            print(f"  left out {item['path']}: {item['reason']}")
        return 0
    # list
    seen = set()
    for d in catalog_dirs():
        for m in sorted(d.glob("*.json")):
            try:
                cat = _load_cached(str(m.resolve()))
            except UserError as exc:
                print(f"{m}: unreadable ({exc})")
                continue
            if cat.name in seen:
                continue
            seen.add(cat.name)
            c = cat.counts()
            print(f"{cat.name:<24} {len(cat):>6} meshes  train {c['train']:>5}  val {c['val']:>4}  "
                  f"test {c['test']:>4}  {m}")
    if not seen:
        print("no catalog found")
    return 0
