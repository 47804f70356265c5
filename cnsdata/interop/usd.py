"""``cnsdata export-usd DIR --scene ID --out FILE.usda``: a dataset scene as USD, for Isaac Sim.

The stage (docs/usd.md has the whole mapping) holds, under the default prim ``/World``:

- ``Objects/object_<k>``: one ``UsdGeom.Mesh`` per object of the scene spec (``k`` as in the
  shards' ``/tf`` frames), points in mesh-file units with ``xformOp:translate``,
  ``xformOp:orient`` and ``xformOp:scale`` giving ``p_world = R (scale p_file) + t``; normals
  and, where the mesh has them, UVs as ``primvars:st``;
- ``Ground``: the ground quad at z = 0 with UVs that repeat its texture as pybullet does;
- ``Looks/*``: one ``UsdPreviewSurface`` material per object and the ground: ``diffuseColor``
  the tint, ``specularColor`` the specular coefficient, and for textured surfaces a
  ``UsdUVTexture`` (scaled by the tint) reading a PNG copied into ``FILE_textures/`` next to
  the ``.usda``, so that the export is self-contained;
- ``Lights``: a ``DistantLight`` along the scene light's direction (intensity pi x diffuse) and
  a ``DomeLight`` for the ambient term (intensity = ambient);
- ``Cameras/desired`` and ``Cameras/current``: ``UsdGeom.Camera`` prims whose focal length,
  apertures and aperture offsets reproduce K; a ``RenderSettings`` prim per camera under
  ``/Render`` holds the image resolution.

Frames: the world is z up, metres (``metersPerUnit = 1``, ``upAxis = Z``). USD cameras look
down -Z with +Y up, OpenCV cameras down +Z with +Y down, so ``T_world_usdcam = T_world_cam @
diag(1, -1, -1, 1)``. Each camera's ``customData["cnsdata"]`` also keeps K and the OpenCV
``T_world_cam`` in float64 for exact round trips; :func:`camera_from_usd` ignores it and reads
the USD attributes.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, UsdUtils, Vt
from scipy.spatial.transform import Rotation

from ..dataset.manifest import read_manifest, shard_file
from ..dataset.shards import iter_raw_groups, read_shard_info
from ..errors import UserError
from ..fileio import atomic_output, atomic_write_bytes
from ..geometry import Intrinsics
from ..sim.catalog import load_catalog
from ..sim.render import FAR_PER_SCALE, NEAR_PER_SCALE
from ..sim.scene import LightSpec, ObjectSpec, SceneSpec
from ..sim.textures import texture_path
from ..storage import add_storage_argument, open_root, parse_storage_options

USD_SUFFIXES = (".usda", ".usd", ".usdc")
HORIZONTAL_APERTURE = 20.955
"""Horizontal aperture of every exported camera (USD's default, "mm"); the focal length and
the vertical aperture follow from K. Only their ratios reach the image."""
GROUND_SPECULAR = 0.05
"""Specular coefficient of the ground (as in :mod:`cnsdata.sim.render`)."""
_CV_TO_USD = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenCV camera axes (x right, y down, z forward) to USD camera axes (x right, y up, z back)."""


# --- small conversions -----------------------------------------------------------------------


def _np_matrix(M) -> np.ndarray:
    """Gf.Matrix4d -> column-vector 4 x 4 numpy pose (USD multiplies row vectors: the transpose)."""
    return np.array([[M[i][j] for j in range(4)] for i in range(4)], dtype=np.float64).T


def _quatd(q_xyzw):
    x, y, z, w = (float(v) for v in q_xyzw)
    return Gf.Quatd(w, x, y, z)


def _set_pose_ops(xformable, T: np.ndarray, scale: float | None = None) -> None:
    """Author translate, orient (double precision) and optionally a uniform scale."""
    T = np.asarray(T, dtype=np.float64)
    xformable.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*[float(v) for v in T[:3, 3]]))
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    xformable.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(_quatd(q))
    if scale is not None:
        xformable.AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(scale, scale, scale))


# --- cameras ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class UsdCameraParams:
    """USD camera attributes for K (aperture units, nominally mm): see docs/usd.md."""

    focal_length: float
    horizontal_aperture: float
    vertical_aperture: float
    horizontal_aperture_offset: float
    vertical_aperture_offset: float
    pixel_aspect_ratio: float
    """Width over height of one pixel, fy / fx (1 for square pixels)."""


def usd_camera_params(K: Intrinsics, horizontal_aperture: float = HORIZONTAL_APERTURE) -> UsdCameraParams:
    """Focal length, apertures and offsets whose projection is K's.

    A USD camera maps image-plane x_f = f X / (-Z) to the screen coordinate
    ``(x_f - offset_x) / (aperture_x / 2)`` in [-1, 1] (and likewise y, upwards), so with
    u = fx X_cv / Z_cv + cx: ``fx = f W / aperture_x``, ``fy = f H / aperture_y``,
    ``offset_x = (W / 2 - cx) f / fx`` and ``offset_y = (cy - H / 2) f / fy``.
    """
    f = K.fx * horizontal_aperture / K.width
    return UsdCameraParams(
        focal_length=f,
        horizontal_aperture=horizontal_aperture,
        vertical_aperture=f * K.height / K.fy,
        horizontal_aperture_offset=(K.width / 2.0 - K.cx) * f / K.fx,
        vertical_aperture_offset=(K.cy - K.height / 2.0) * f / K.fy,
        pixel_aspect_ratio=K.fy / K.fx,
    )


def intrinsics_from_usd_params(p: UsdCameraParams, width: int, height: int) -> Intrinsics:
    """The inverse of :func:`usd_camera_params` for an image of ``width`` x ``height``."""
    fx = p.focal_length * width / p.horizontal_aperture
    fy = p.focal_length * height / p.vertical_aperture
    return Intrinsics(fx, fy, width / 2.0 - p.horizontal_aperture_offset * fx / p.focal_length,
                      height / 2.0 + p.vertical_aperture_offset * fy / p.focal_length, int(width), int(height))


def _define_camera(stage, path: str, T_world_cam: np.ndarray, K: Intrinsics, scene_scale: float) -> None:
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    cam = UsdGeom.Camera.Define(stage, path)
    _set_pose_ops(cam, T_world_cam @ _CV_TO_USD)
    p = usd_camera_params(K)
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateFocalLengthAttr(p.focal_length)
    cam.CreateHorizontalApertureAttr(p.horizontal_aperture)
    cam.CreateVerticalApertureAttr(p.vertical_aperture)
    cam.CreateHorizontalApertureOffsetAttr(p.horizontal_aperture_offset)
    cam.CreateVerticalApertureOffsetAttr(p.vertical_aperture_offset)
    cam.CreateClippingRangeAttr(Gf.Vec2f(NEAR_PER_SCALE * scene_scale, FAR_PER_SCALE * scene_scale))
    cam.GetPrim().SetCustomDataByKey("cnsdata", {
        "K": {k: (int(v) if k in ("width", "height") else float(v)) for k, v in K.to_dict().items()},
        "T_world_cam": Vt.DoubleArray([float(x) for x in T_world_cam.ravel()]),
        "T_world_cam_convention": "4x4 row-major, OpenCV camera frame (x right, y down, z forward)",
    })
    name = Sdf.Path(path).name
    settings = UsdRender.Settings.Define(stage, f"/Render/{name}")
    settings.CreateCameraRel().SetTargets([Sdf.Path(path)])
    settings.CreateResolutionAttr(Gf.Vec2i(K.width, K.height))
    settings.CreatePixelAspectRatioAttr(p.pixel_aspect_ratio)


def _resolution_of(stage, camera_path) -> tuple[int, int]:
    for prim in stage.Traverse():
        if prim.IsA(UsdRender.SettingsBase):
            base = UsdRender.SettingsBase(prim)
            if camera_path in base.GetCameraRel().GetForwardedTargets():
                w, h = base.GetResolutionAttr().Get()
                return int(w), int(h)
    raise ValueError(f"no RenderSettings names camera {camera_path} (its image size is unknown)")


def camera_from_usd(stage, prim_path: str) -> tuple[np.ndarray, Intrinsics]:
    """(T_world_cam [4, 4] in the OpenCV camera frame, Intrinsics) of a camera prim, read from
    its transform, focal length, apertures and offsets, and the resolution of the
    ``RenderSettings`` that targets it (not from ``customData``)."""
    prim = stage.GetPrimAtPath(prim_path)
    if not prim or not prim.IsA(UsdGeom.Camera):
        raise ValueError(f"{prim_path} is not a camera prim")
    cam = UsdGeom.Camera(prim)
    T_world_usdcam = _np_matrix(cam.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    p = UsdCameraParams(
        float(cam.GetFocalLengthAttr().Get()), float(cam.GetHorizontalApertureAttr().Get()),
        float(cam.GetVerticalApertureAttr().Get()), float(cam.GetHorizontalApertureOffsetAttr().Get()),
        float(cam.GetVerticalApertureOffsetAttr().Get()), 1.0)
    w, h = _resolution_of(stage, Sdf.Path(prim_path))
    return T_world_usdcam @ _CV_TO_USD, intrinsics_from_usd_params(p, w, h)


# --- materials and textures ------------------------------------------------------------------


class _Textures:
    """Copies texture images into the export's texture folder once each; gives asset paths."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.files: dict[str, bytes] = {}  # file name -> PNG/JPEG bytes

    def add_file(self, src: str, name_hint: str) -> str:
        import cv2

        suffix = Path(src).suffix.lower()
        if suffix in (".png", ".jpg", ".jpeg"):
            data = Path(src).read_bytes()
        else:  # bmp / tga: USD's portable texture formats are png, jpg and exr
            img = cv2.imread(src, cv2.IMREAD_UNCHANGED)
            if img is None:
                raise UserError("cannot read texture image", src)
            data, suffix = cv2.imencode(".png", img)[1].tobytes(), ".png"
        return self._add(f"{name_hint}{suffix}", data)

    def add_image(self, image, name: str) -> str:
        """A PIL image (a mesh's own texture as trimesh loads it), saved as PNG."""
        buf = io.BytesIO()
        image.convert("RGBA" if "A" in image.getbands() else "RGB").save(buf, format="PNG")
        return self._add(f"{name}.png", buf.getvalue())

    def _add(self, name: str, data: bytes) -> str:
        self.files[name] = data
        return f"./{self.folder.name}/{name}"

    def write(self) -> None:
        for name, data in sorted(self.files.items()):
            target = self.folder / name
            if not (target.is_file() and target.read_bytes() == data):
                atomic_write_bytes(target, data)


def _texture_asset(textures: _Textures, tex) -> str:
    src = texture_path(tex)
    stem = Path(src).stem if tex.kind == "procedural" else f"{Path(src).stem}-{tex.key()[:8]}"
    return textures.add_file(src, stem)


def _define_material(stage, path: str, rgba, specular: float, texture_asset: str | None):
    """A UsdPreviewSurface material; with a texture, diffuse = texture x tint (UsdUVTexture scale)."""
    mat = UsdShade.Material.Define(stage, path)
    surf = UsdShade.Shader.Define(stage, f"{path}/PreviewSurface")
    surf.CreateIdAttr("UsdPreviewSurface")
    r, g, b, a = (float(v) for v in rgba)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(r, g, b))
    surf.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(1)
    surf.CreateInput("specularColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(specular, specular, specular))
    surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(a)
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    if texture_asset is not None:
        reader = UsdShade.Shader.Define(stage, f"{path}/stReader")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
        tex = UsdShade.Shader.Define(stage, f"{path}/diffuseTexture")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(texture_asset))
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(reader.ConnectableAPI(), "result")
        tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
        tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
        tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
        tex.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(r, g, b, a))
        tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        surf.GetInput("diffuseColor").ConnectToSource(tex.ConnectableAPI(), "rgb")
    return mat


def _bind(prim, material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


# --- geometry --------------------------------------------------------------------------------


def load_mesh(path: str):
    """(mesh, normals_from_file): the mesh file as one ``trimesh.Trimesh``, with the same
    vertices as ``trimesh.load(path, force="mesh")``. A file of several meshes is flattened,
    which drops its normals (as in the OBJ that :meth:`Catalog.render_path` makes for
    pybullet); a single mesh keeps the normals the file has."""
    import trimesh

    try:
        mesh = trimesh.load(path)
        if not isinstance(mesh, trimesh.Trimesh):
            mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types on bad input
        raise UserError(f"cannot read mesh ({type(exc).__name__}: {exc})".splitlines()[0], path) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise UserError("mesh holds no triangles", path)
    # trimesh keeps the normals it read in its cache; computed ones only appear there once
    # asked for, and nothing has asked yet.
    return mesh, "vertex_normals" in mesh._cache


def _mesh_uv(mesh) -> np.ndarray | None:
    uv = getattr(mesh.visual, "uv", None) if getattr(mesh.visual, "kind", None) == "texture" else None
    return None if uv is None or len(uv) != len(mesh.vertices) else np.asarray(uv, dtype=np.float64)


def _mesh_image(mesh):
    """The mesh's own texture image (PIL) when trimesh found one, else None."""
    mat = getattr(mesh.visual, "material", None)
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    return img


def _define_mesh(stage, path: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                 normals_interpolation: str, uv: np.ndarray | None, rgba):
    mesh = UsdGeom.Mesh.Define(stage, path)
    points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(vertices, dtype=np.float32))
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, dtype=np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, dtype=np.int32).ravel()))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, dtype=np.float32)))
    mesh.SetNormalsInterpolation(normals_interpolation)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # polygons as authored, normals respected
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(points))
    pv = UsdGeom.PrimvarsAPI(mesh)
    if uv is not None:
        st = pv.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv, dtype=np.float32)))
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, rgba[:3]))]))
    return mesh


def _define_object(stage, path: str, o: ObjectSpec, mesh_path: str, mesh_sha: str, textures: _Textures,
                   material_path: str) -> None:
    mesh, file_normals = load_mesh(mesh_path)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if file_normals:
        normals, interp = np.asarray(mesh.vertex_normals), "vertex"
    else:  # pybullet shades meshes without normals flat: one normal per face corner
        normals, interp = np.repeat(np.asarray(mesh.face_normals), 3, axis=0), "faceVarying"
    uv = _mesh_uv(mesh)
    asset = None
    if o.texture is not None:
        asset = _texture_asset(textures, o.texture)
    elif o.keep_mesh_texture and uv is not None and _mesh_image(mesh) is not None:
        asset = textures.add_image(_mesh_image(mesh), f"mesh-{mesh_sha[:16]}")
    usd_mesh = _define_mesh(stage, path, np.asarray(mesh.vertices), faces, normals, interp, uv, o.rgba)
    _set_pose_ops(usd_mesh, o.T_world_mesh(), scale=float(o.scale))
    _bind(usd_mesh.GetPrim(), _define_material(stage, material_path, o.rgba, o.specular, asset))


def _define_ground(stage, spec: SceneSpec, textures: _Textures) -> None:
    g = spec.ground
    h, rep = g.size / 2.0, g.texture_repeat
    vertices = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=np.float64)
    uv = np.array([[0, 0], [rep, 0], [rep, rep], [0, rep]], dtype=np.float64)  # as render.py's quad
    mesh = _define_mesh(stage, "/World/Ground", vertices, np.array([[0, 1, 2], [0, 2, 3]]),
                        np.tile([0.0, 0.0, 1.0], (4, 1)), "vertex", uv, g.rgba)
    # One quad rather than the two triangles pybullet takes.
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([4]))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([0, 1, 2, 3]))
    asset = None if g.texture is None else _texture_asset(textures, g.texture)
    _bind(mesh.GetPrim(), _define_material(stage, "/World/Looks/ground", g.rgba, GROUND_SPECULAR, asset))


# --- lights ----------------------------------------------------------------------------------


def light_intensities(light: LightSpec) -> tuple[float, float]:
    """(DistantLight intensity, DomeLight intensity) for a pybullet light (docs/usd.md).

    pybullet shades ``ambient x albedo + diffuse x cos x albedo x colour``. A Lambertian
    UsdPreviewSurface under a normalized distant light of intensity E (illuminance) returns
    ``albedo x E x cos / pi``, and under a uniform white dome of radiance L returns
    ``albedo x L`` on an unoccluded up-facing surface: E = pi x diffuse, L = ambient.
    """
    return math.pi * float(light.diffuse), float(light.ambient)


def _define_lights(stage, prefix: str, light: LightSpec, visible: bool) -> None:
    distant_I, dome_I = light_intensities(light)
    d = np.asarray(light.direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    # A DistantLight shines along its -Z: its +Z must point from the scene to the light.
    R = Rotation.align_vectors([d], [[0.0, 0.0, 1.0]])[0]
    sun = UsdLux.DistantLight.Define(stage, f"/World/Lights/{prefix}sun")
    sun.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(_quatd(R.as_quat()))
    sun.CreateIntensityAttr(distant_I)
    sun.CreateNormalizeAttr(True)  # intensity is then the illuminance, whatever the angle
    sun.CreateColorAttr(Gf.Vec3f(*[float(c) for c in light.color]))
    UsdLux.ShadowAPI.Apply(sun.GetPrim()).CreateShadowEnableAttr(bool(light.shadow))
    dome = UsdLux.DomeLight.Define(stage, f"/World/Lights/{prefix}ambient")
    dome.CreateIntensityAttr(dome_I)
    dome.CreateColorAttr(Gf.Vec3f(1.0, 1.0, 1.0))
    for lt in (sun, dome):
        lt.GetPrim().SetCustomDataByKey("cnsdata:light", json.dumps(light.to_dict(), sort_keys=True))
        if not visible:
            lt.CreateVisibilityAttr(UsdGeom.Tokens.invisible)


# --- the stage -------------------------------------------------------------------------------


def textures_folder(out_path: str | Path) -> Path:
    """Where the textures of ``FILE.usda`` go: ``FILE_textures/`` beside it."""
    out = Path(out_path)
    return out.with_name(f"{out.stem}_textures")


def export_scene(spec: SceneSpec, catalogs: dict | None, cameras: dict[str, tuple[np.ndarray, Intrinsics]],
                 out_path: str | Path, info: dict | None = None) -> Path:
    """Write ``spec`` as a USD stage at ``out_path`` (``.usda``, ``.usd`` or ``.usdc``).

    ``catalogs`` maps the objects' catalog names to loaded catalogs (others are loaded by
    name); ``cameras`` maps a prim name (e.g. ``"desired"``) to ``(T_world_cam [4, 4] OpenCV
    frame, metres, Intrinsics)``; ``info`` (string / number values) goes into the layer's
    ``customLayerData["cnsdata"]`` beside the scene spec as JSON. Textures are copied into
    :func:`textures_folder`. The file is written through a temporary file and a rename.
    """
    out = Path(out_path)
    if out.suffix.lower() not in USD_SUFFIXES:
        raise UserError(f"output must end in {', '.join(USD_SUFFIXES)}", out)
    for name in cameras:
        if not Sdf.Path.IsValidIdentifier(name):
            raise ValueError(f"camera name {name!r} is not a valid USD prim name")
    catalogs = dict(catalogs or {})
    textures = _Textures(textures_folder(out))

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Scope.Define(stage, "/World/Looks")
    UsdGeom.Scope.Define(stage, "/World/Lights")
    UsdGeom.Xform.Define(stage, "/World/Objects")
    UsdGeom.Xform.Define(stage, "/World/Cameras")

    _define_ground(stage, spec, textures)
    for k, o in enumerate(spec.objects):
        if o.catalog not in catalogs:
            catalogs[o.catalog] = load_catalog(o.catalog)
        cat = catalogs[o.catalog]
        entry = cat.get(o.mesh_id)
        _define_object(stage, f"/World/Objects/object_{k}", o, cat.resolve(entry), entry.sha256, textures,
                       f"/World/Looks/object_{k}")
    _define_lights(stage, "", spec.light, visible=True)
    if spec.light_current is not None:
        _define_lights(stage, "current_", spec.light_current, visible=False)
    if cameras:
        UsdGeom.Scope.Define(stage, "/Render")
    for name, (T_world_cam, K) in cameras.items():
        _define_camera(stage, f"/World/Cameras/{name}", T_world_cam, K, spec.scene_scale)

    layer_data = {"scene_id": spec.scene_id, "scene_spec": json.dumps(spec.to_dict(), sort_keys=True)}
    layer_data.update({str(k): v for k, v in (info or {}).items()})
    stage.GetRootLayer().customLayerData = {"cnsdata": layer_data}

    textures.write()
    with atomic_output(out, suffix=f".tmp{out.suffix}") as tmp:  # USD picks the format by extension
        if not stage.GetRootLayer().Export(str(tmp)):
            raise UserError("USD could not write the file", out)
    return out


# --- checking --------------------------------------------------------------------------------


def compliance_problems(path: str | Path) -> list[str]:
    """What usd-core's own checkers find wrong with a written file, one string each (empty when
    clean): ``UsdUtils.ComplianceChecker(arkit=False)`` errors and failed checks where this
    usd-core has it (it was removed in 26.x), and every registered ``UsdValidation``
    validator's errors and warnings where it has that."""
    problems = []
    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is not None:
        checker = checker_cls(arkit=False)
        checker.CheckCompliance(str(path))
        problems += [f"ComplianceChecker error: {e}" for e in checker.GetErrors()]
        problems += [f"ComplianceChecker failed check: {e}" for e in checker.GetFailedChecks()]
    try:
        from pxr import UsdValidation
    except ImportError:  # usd-core before 24.11
        UsdValidation = None
    if UsdValidation is not None:
        validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
        stage = Usd.Stage.Open(str(path))
        for err in UsdValidation.ValidationContext(validators).Validate(stage):
            if not err.HasNoError():
                problems.append(f"UsdValidation {err.GetErrorAsString()}")
    if checker_cls is None and UsdValidation is None:  # pragma: no cover - every usd-core has one
        raise RuntimeError("this usd-core has neither UsdUtils.ComplianceChecker nor UsdValidation")
    return problems


# --- datasets --------------------------------------------------------------------------------


@dataclass
class SceneSample:
    """A scene spec from a dataset and one of its samples' camera pair."""

    spec: SceneSpec
    index: int
    sample_id: str
    K: Intrinsics
    T_world_des: np.ndarray
    T_world_cur: np.ndarray


def _scene_id_in(scenes: list[str], wanted: str) -> str | None:
    if wanted in scenes:
        return wanted
    if wanted.isdigit() and f"scene-{int(wanted):07d}" in scenes:  # --scene 3 for scene-0000003
        return f"scene-{int(wanted):07d}"
    return None


def find_scene_sample(dataset_dir: str | Path, scene_id: str, sample_index: int | None = None) -> SceneSample:
    """The spec of ``scene_id`` (or its number) in a dataset and a sample of it: the scene's
    first sample, or sample ``sample_index`` (a dataset index), which must be of that scene.
    Problems are one-line :class:`UserError` naming the dataset."""
    m = read_manifest(dataset_dir)
    infos = [(entry, read_shard_info(shard_file(dataset_dir, entry))) for entry in m.shards]
    all_scenes = sorted({s for _, info in infos for s in info.scenes})
    sid = _scene_id_in(all_scenes, scene_id)
    if sid is None:
        shown = ", ".join(all_scenes[:3]) + (f", ... ({len(all_scenes)} scenes)" if len(all_scenes) > 3 else "")
        raise UserError(f"no scene {scene_id!r} in the dataset (it has {shown or 'no scene'})", dataset_dir)
    spec_dict = next(info.scenes[sid] for _, info in infos if sid in info.scenes)
    try:
        spec = SceneSpec.from_dict(spec_dict)
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"scene {sid!r} has a malformed spec ({exc})", dataset_dir) from None

    if sample_index is None:
        candidates = [entry for entry, info in infos if sid in info.scenes]
    else:
        candidates = [e for e in m.shards if e.first_index <= sample_index < e.first_index + e.samples]
        if not candidates:
            raise UserError(f"no sample {sample_index} in the dataset ({m.num_samples} samples)", dataset_dir)
    for entry in candidates:
        for rec, _, _ in iter_raw_groups(shard_file(dataset_dir, entry)):
            if sample_index is not None and rec["index"] != sample_index:
                continue
            if rec["scene_id"] != sid:
                if sample_index is None:
                    continue
                raise UserError(f"sample {sample_index} is of scene {rec['scene_id']!r}, not {sid!r}", dataset_dir)
            return SceneSample(spec, int(rec["index"]), str(rec["sample_id"]), Intrinsics.from_dict(rec["K"]),
                               np.array(rec["T_world_des"], dtype=np.float64).reshape(4, 4),
                               np.array(rec["T_world_cur"], dtype=np.float64).reshape(4, 4))
    what = f"sample {sample_index}" if sample_index is not None else f"a sample of scene {sid!r}"
    raise UserError(f"no {what} in the dataset's shards", dataset_dir)


# --- command line ----------------------------------------------------------------------------


def configure_parser(parser) -> None:
    parser.add_argument("dataset", help="dataset directory (holds dataset.json), or object-store URL (s3://bucket/prefix)")
    parser.add_argument("--scene", required=True, help="scene id, e.g. scene-0000003 (or its number, 3)")
    parser.add_argument("--out", required=True, help="USD file to write (.usda); textures go to FILE_textures/")
    parser.add_argument("--sample", type=int, default=None, metavar="INDEX",
                        help="dataset index of the sample whose cameras to export (default: the scene's first)")
    add_storage_argument(parser)


def run(args) -> int:
    found = find_scene_sample(open_root(args.dataset, parse_storage_options(args.storage_option)), args.scene, args.sample)
    cameras = {"desired": (found.T_world_des, found.K), "current": (found.T_world_cur, found.K)}
    info = {"dataset": str(args.dataset), "sample_index": found.index, "sample_id": found.sample_id}
    out = export_scene(found.spec, None, cameras, args.out, info)
    tex = f"; textures in {textures_folder(out)}" if textures_folder(out).is_dir() else ""
    print(f"{out}: scene {found.spec.scene_id} ({len(found.spec.objects)} objects, ground, lights), "
          f"cameras desired and current of sample {found.index}{tex}")
    return 0
