"""Rendering scenes with pybullet: the CPU TinyRenderer by default, the EGL plugin on a GPU.

One :class:`Renderer` owns one pybullet DIRECT client (pybullet clients are per process: a
worker process makes its own). ``load_scene(spec)`` builds the scene's visual bodies;
``render(T_world_cam, K, ...)`` draws it from an OpenCV camera pose with exact pinhole
intrinsics.

Projection: for the pixel convention of :mod:`cnsdata.geometry.intrinsics` (pixel centres at
+0.5, v downwards) and the OpenGL camera frame (x right, y up, z backwards), the clip
coordinates that land a point (X, Y, Z) at ``u = fx X/Z + cx``, ``v = fy Y/Z + cy`` are given
by :func:`projection_matrix`; the view matrix is ``diag(1, -1, -1, 1) @ inv(T_world_cam)``
(OpenCV -> OpenGL axes). pybullet takes both column-major. A test renders a marker at a known
point and finds it where the pinhole model says, for non-square images and off-centre
principal points.

Outputs (:class:`RenderOutput`): ``rgb`` uint8 [H, W, 3]; ``depth`` float32 [H, W], metres
along the optical axis (camera z), 0 where no surface is hit; ``seg`` int32 [H, W]: -1
nothing, 0 the ground, k >= 1 object k - 1 of ``spec.objects``.

The TinyRenderer and EGL images differ (shading, shadows, anti-aliasing), so
``Renderer.name`` ("pybullet-tinyrenderer" or "pybullet-egl") is recorded with the data.
Rendering is deterministic: the same scene, pose and light give the same pixels.

Three defects of pybullet 3.2.7's EGL plugin shape how scenes are built (TinyRenderer's pixels
are those it drew before these measures):

- It crashes (SIGSEGV) on a visual mesh given as vertex arrays, so the ground quad is an OBJ file
  (:func:`ground_obj`, cached per side and texture repeat).
- ``changeVisualShape(textureUniqueId=...)`` only textures the right shape with the right image
  while the plugin's shape, instance and texture counters agree, which holds from a fresh
  plugin until the first body is removed or the simulation reset. So under EGL every scene
  after the first gets a new client and plugin, and a scene loads its textures before its
  bodies (a mesh's own texture would shift the plugin's counters).
- It builds a mesh file once per client and file name, whatever the scale: a mesh that comes
  twice in one scene would get the first copy's scale and shape. Under EGL a repeat is loaded
  through another name of the same file (``dir/./name``).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from ..geometry import Intrinsics, invert_pose
from ._pybullet import c_output_discarded
from .catalog import load_catalog
from .scene import LightSpec, SceneSpec
from .textures import cache_dir, texture_path

ENGINES = {"tiny": "pybullet-tinyrenderer", "egl": "pybullet-egl"}
NEAR_PER_SCALE = 0.01
"""Near plane in metres per unit of d*."""
FAR_PER_SCALE = 20.0
"""Far plane in metres per unit of d*."""

PIXEL_SHIFT = {"tiny": (-0.5, 0.5), "egl": (0.0, 0.0)}
"""Principal-point correction per engine, pixels. pybullet's TinyRenderer samples each pixel
at its corner (integer window coordinates) and flips rows, which moves the image by half a
pixel right and up; the projection test measures it and this undoes it. OpenGL hardware
samples at pixel centres (no correction; not measured on this project's CPU machines)."""

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class RenderOutput:
    """One rendered image: rgb uint8 [H, W, 3]; depth float32 [H, W] metres or None; seg
    int32 [H, W] (-1 nothing, 0 ground, k >= 1 object k - 1) or None."""

    rgb: np.ndarray
    depth: np.ndarray | None = None
    seg: np.ndarray | None = None


def projection_matrix(K: Intrinsics, near: float, far: float, pixel_shift: tuple[float, float] = (0.0, 0.0)
                      ) -> np.ndarray:
    """OpenGL projection [4, 4] (row-major) that reproduces the pinhole model ``K`` exactly.

    NDC x = 2 u / W - 1 and y = 1 - 2 v / H, so with w_clip = -z_gl:
    P[0] = (2 fx / W, 0, 1 - 2 cx / W, 0) and P[1] = (0, 2 fy / H, 2 cy / H - 1, 0).
    ``pixel_shift`` (du, dv) is added to the principal point to undo a rasteriser that does
    not sample at pixel centres (see :data:`PIXEL_SHIFT`).
    """
    W, H = K.width, K.height
    cx, cy = K.cx + pixel_shift[0], K.cy + pixel_shift[1]
    return np.array([
        [2.0 * K.fx / W, 0.0, 1.0 - 2.0 * cx / W, 0.0],
        [0.0, 2.0 * K.fy / H, 2.0 * cy / H - 1.0, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2.0 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def view_matrix(T_world_cam: np.ndarray) -> np.ndarray:
    """OpenGL view matrix [4, 4] (row-major) of an OpenCV camera pose."""
    return _CV_TO_GL @ invert_pose(np.asarray(T_world_cam, dtype=np.float64))


def _column_major(M: np.ndarray) -> list[float]:
    return [float(x) for x in M.T.ravel()]


GROUND_OBJ_VERSION = 1
"""Version of :func:`ground_obj_text`'s output; part of the cached file's content and name."""


def ground_obj_text(half: float, repeat: float) -> str:
    """OBJ text of the ground quad: the square [-half, half]^2 at z = 0, normal +z, texture
    coordinates 0..repeat along x and y, two triangles (0, 1, 2) and (0, 2, 3).

    Numbers are written with ``repr``, which reads back as the same double; pybullet's OBJ
    reader then rounds it to float as it rounds a vertex array passed from Python, so the quad
    is the one ``createVisualShape(vertices=...)`` built (TinyRenderer draws the same pixels).
    """
    h, r = float(half), float(repeat)
    n, p, u = repr(-h), repr(h), repr(r)
    return (f"# cnsdata ground quad v{GROUND_OBJ_VERSION}\n"
            f"v {n} {n} 0.0\nv {p} {n} 0.0\nv {p} {p} 0.0\nv {n} {p} 0.0\n"
            f"vt 0.0 0.0\nvt {u} 0.0\nvt {u} {u}\nvt 0.0 {u}\n"
            "vn 0.0 0.0 1.0\n"
            "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")


_FALLBACK_DIR: list[str] = []


def ground_obj(half: float, repeat: float) -> str:
    """Path of the ground quad's OBJ file (:func:`ground_obj_text`), written once into the
    cache folder's ``meshes/``, named by the sha256 of its content. Where the cache cannot be
    written, a private temporary folder of this process holds it."""
    data = ground_obj_text(half, repeat).encode()
    name = f"ground-{hashlib.sha256(data).hexdigest()[:32]}.obj"
    path = cache_dir() / "meshes" / name
    if not path.is_file():
        try:
            atomic_write_bytes(path, data, durable=False)  # a cache entry
        except OSError:  # a read-only cache
            if not _FALLBACK_DIR:
                import tempfile

                _FALLBACK_DIR.append(tempfile.mkdtemp(prefix="cnsdata-ground-"))
            path = Path(_FALLBACK_DIR[0]) / name
            if not path.is_file():
                atomic_write_bytes(path, data, durable=False)  # a cache entry
    return os.path.abspath(path)


def depth_from_buffer(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metres along the optical axis from an OpenGL depth buffer in [0, 1]; 0 where empty."""
    buf = np.asarray(buf, dtype=np.float64)
    z = far * near / (far - (far - near) * buf)
    z[buf >= 1.0 - 1e-7] = 0.0
    return z.astype(np.float32)


class Renderer:
    """A pybullet DIRECT client that renders one scene at a time; use as a context manager.

    ``engine="tiny"`` is the CPU TinyRenderer; ``engine="egl"`` loads pybullet's EGL plugin
    (needs a GPU and its driver) and raises RuntimeError where it cannot. Under EGL each scene
    after the first is loaded into a new client with a newly loaded plugin (module notes), so
    :attr:`client` changes with ``load_scene``.
    """

    def __init__(self, width: int, height: int, engine: str = "tiny"):
        from ._pybullet import import_pybullet

        p = import_pybullet()

        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {tuple(ENGINES)}, got {engine!r}")
        if not (width > 0 and height > 0):
            raise ValueError(f"image size must be positive, got {width} x {height}")
        self.width, self.height, self.engine = int(width), int(height), engine
        self.name = ENGINES[engine]
        self._p = p
        from ._pybullet import connect_direct

        self.client = connect_direct()
        self._plugin = None
        if engine == "egl":
            self._load_egl()
        self._renderer_flag = p.ER_BULLET_HARDWARE_OPENGL if engine == "egl" else p.ER_TINY_RENDERER
        self.spec: SceneSpec | None = None
        self._seg_lut: dict[int, int] = {}
        self._textures: dict[str, int] = {}
        self._scenes_since_reset = 0
        self._client_used = False  # EGL: something was loaded into this client
        self.near, self.far = NEAR_PER_SCALE, FAR_PER_SCALE

    def _load_egl(self) -> None:
        import importlib.util

        p = self._p
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None:
            self.close()
            raise RuntimeError("pybullet's eglRenderer plugin is not installed")
        self._plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=self.client)
        if self._plugin < 0:
            self.close()
            raise RuntimeError("pybullet's EGL plugin did not load (no GPU or EGL driver?)")

    # -- context manager ----------------------------------------------------------------

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.client is not None:
            try:
                if self._plugin is not None and self._plugin >= 0:
                    self._p.unloadPlugin(self._plugin, physicsClientId=self.client)
                self._p.disconnect(self.client)
            except Exception:  # already disconnected
                pass
            self.client = None

    # -- scene ----------------------------------------------------------------------------

    RESET_EVERY = 256
    """TinyRenderer: scenes between full resets of the client. In between, a new scene removes
    the old bodies but keeps loaded textures (decoding one costs a few ms); the reset bounds the
    memory that visual shapes and textures hold. (EGL starts a new client per scene.)"""

    @property
    def max_texture_side(self) -> int:
        """Image textures larger than this load as shrunk copies (see ``texture_path``): twice
        the image's longer side, within [256, 1024]; a texture seen whole fills at most the
        image, so more texels would only be skipped by the renderer's sampling."""
        return max(256, min(1024, 2 * max(self.width, self.height)))

    def _texture_id(self, tex) -> int:
        path = texture_path(tex, self.max_texture_side)
        if path not in self._textures:
            self._textures[path] = self._p.loadTexture(path, physicsClientId=self.client)
        return self._textures[path]

    def _new_egl_client(self) -> None:
        """Replace the client and its EGL plugin by new ones: the only way to reset the
        plugin's texture list (``resetSimulation`` empties the plugin's own list but not its GL
        renderer's, and removing bodies leaves its shapes behind; either way later textures land
        on the wrong shape or image, mostly none). Textures are loaded again."""
        from ._pybullet import connect_direct

        with c_output_discarded(1):  # the plugin prints as it goes and comes
            self.close()
            self.client = connect_direct()
            self._load_egl()
        self._textures.clear()
        self._seg_lut = {}
        self._client_used = False

    def _clear(self) -> None:
        if self.engine == "egl":
            if self._client_used or self._seg_lut:
                self._new_egl_client()
            self._client_used = True
            self._seg_lut = {}
            return
        p, c = self._p, self.client
        if self._scenes_since_reset >= self.RESET_EVERY or not self._seg_lut:
            p.resetSimulation(physicsClientId=c)
            self._textures.clear()
            self._scenes_since_reset = 0
        else:
            for body in self._seg_lut:
                p.removeBody(body, physicsClientId=c)
        self._seg_lut = {}
        self._scenes_since_reset += 1

    def load_scene(self, spec: SceneSpec, catalogs: dict | None = None) -> None:
        """Build ``spec``'s ground and objects (visual bodies only), replacing any scene.

        ``catalogs`` optionally maps catalog names to loaded catalogs (an object's catalog is
        matched by name or manifest path); otherwise :func:`~cnsdata.sim.catalog.load_catalog`
        finds it by the name or path stored in the spec.
        """
        if self.client is None:
            raise RuntimeError("the renderer is closed")
        self._clear()
        p, c = self._p, self.client
        catalogs = dict(catalogs or {})
        for cat in list(catalogs.values()):
            if getattr(cat, "manifest_path", None) is not None:
                catalogs.setdefault(str(cat.manifest_path.resolve()), cat)
        g = spec.ground
        # Textures first, then bodies (module notes: EGL's texture ids).
        ground_tex = None if g.texture is None else self._texture_id(g.texture)
        object_tex = [None if o.texture is None else self._texture_id(o.texture) for o in spec.objects]
        seen: dict[str, int] = {}
        ground_shape = p.createVisualShape(p.GEOM_MESH, fileName=ground_obj(g.size / 2.0, g.texture_repeat),
                                           rgbaColor=list(g.rgba), specularColor=[0.05, 0.05, 0.05],
                                           physicsClientId=c)
        ground = p.createMultiBody(0, -1, ground_shape, [0, 0, 0], physicsClientId=c)
        if ground_tex is not None:
            p.changeVisualShape(ground, -1, textureUniqueId=ground_tex, physicsClientId=c)
        self._seg_lut[ground] = 0
        for k, o in enumerate(spec.objects):
            if o.catalog not in catalogs:
                catalogs[o.catalog] = load_catalog(o.catalog)
            cat = catalogs[o.catalog]
            entry = cat.get(o.mesh_id)
            path = cat.textured_render_path(entry) if o.texture is not None else cat.render_path(entry)
            if self.engine == "egl":  # module notes: a repeated mesh under another name
                seen[path] = repeat = seen.get(path, -1) + 1
                if repeat:
                    path = os.path.join(os.path.dirname(path), *["."] * repeat, os.path.basename(path))
            shape = p.createVisualShape(p.GEOM_MESH, fileName=path, meshScale=[o.scale] * 3,
                                        rgbaColor=list(o.rgba), specularColor=[o.specular] * 3, physicsClientId=c)
            body = p.createMultiBody(0, -1, shape, list(o.position), list(o.orientation), physicsClientId=c)
            # rgbaColor on createVisualShape is ignored for file meshes with materials: set it again.
            kw = {}
            if object_tex[k] is not None:
                kw["textureUniqueId"] = object_tex[k]
            elif not o.keep_mesh_texture:
                kw["textureUniqueId"] = -1
            p.changeVisualShape(body, -1, rgbaColor=list(o.rgba), specularColor=[o.specular] * 3,
                                physicsClientId=c, **kw)
            self._seg_lut[body] = k + 1
        self.spec = spec
        self.near, self.far = NEAR_PER_SCALE * spec.scene_scale, FAR_PER_SCALE * spec.scene_scale

    # -- images ---------------------------------------------------------------------------

    def render(self, T_world_cam: np.ndarray, K: Intrinsics, light: LightSpec | None = None,
               depth: bool = False, segmentation: bool = False) -> RenderOutput:
        """Render the loaded scene from ``T_world_cam`` (OpenCV camera frame) with ``K``.

        ``light`` defaults to the scene's desired-image light. ``K`` must match the
        renderer's image size.
        """
        if self.spec is None:
            raise RuntimeError("load_scene() first")
        if (K.width, K.height) != (self.width, self.height):
            raise ValueError(f"intrinsics are {K.width} x {K.height}, renderer is {self.width} x {self.height}")
        light = self.spec.light if light is None else light
        p = self._p
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, zbuf, seg = p.getCameraImage(
            self.width, self.height,
            viewMatrix=_column_major(view_matrix(T_world_cam)),
            projectionMatrix=_column_major(projection_matrix(K, self.near, self.far, PIXEL_SHIFT[self.engine])),
            lightDirection=list(light.direction), lightColor=list(light.color), lightDistance=light.distance,
            shadow=int(light.shadow), lightAmbientCoeff=light.ambient, lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular, renderer=self._renderer_flag, flags=flags,
            physicsClientId=self.client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[..., :3].copy()
        out = RenderOutput(rgb)
        if depth:
            out.depth = depth_from_buffer(np.asarray(zbuf).reshape(self.height, self.width), self.near, self.far)
        if segmentation:
            raw = np.asarray(seg, dtype=np.int64).reshape(self.height, self.width)
            lut = np.full(max(self._seg_lut) + 2, -1, dtype=np.int32)
            for body, label in self._seg_lut.items():
                lut[body] = label
            ids = np.where(raw >= 0, raw & ((1 << 24) - 1), -1)
            out.seg = np.where(ids >= 0, lut[np.clip(ids, 0, len(lut) - 1)], -1).astype(np.int32)
        return out
