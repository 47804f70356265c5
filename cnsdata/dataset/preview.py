"""``cnsdata preview [RECIPE]``: a contact sheet of rendered pose pairs, to look at a recipe's world.

Each pair shows the current image beside the desired one, with the pose error (translation,
rotation) and the scene's objects written under it. Modes: ``default``, ``textureless``
(flat colours) and ``illumination`` (a different light in the current image).
"""

from __future__ import annotations

import dataclasses
import time

from ..config import add_set_argument
from ..errors import UserError
from ..geometry import Intrinsics, pose_errors

MODES = ("default", "textureless", "illumination")


def mode_config(mode: str, base=None):
    """The scene config of a preview mode, derived from ``base`` (default config)."""
    from ..sim.scene import SceneConfig

    base = SceneConfig() if base is None else base
    if mode == "default":
        return base
    if mode == "textureless":
        return dataclasses.replace(base, textureless=True)
    if mode == "illumination":
        return dataclasses.replace(base, illumination_change=True)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def render_pairs(n_pairs: int, seed: int, size: int, scene_cfg=None, pose_cfg=None, split: str = "train",
                 scene_scale: float = 1.0, engine: str = "tiny", catalog=None, K: Intrinsics | None = None):
    """Render ``n_pairs`` pairs, one scene each, with the canonical camera at ``size`` px (or
    with ``K`` when given). Pair i draws from the purposes ``preview-scene`` and
    ``preview-poses`` at root ``[seed, i]`` (:mod:`cnsdata.sim.draw`).

    Returns a list of dicts with keys scene, T_world_des, T_world_cur, des, cur
    (RenderOutput), rejections, times (seconds: assemble, sample_and_render)."""
    from ..sim.draw import draw_pair, draw_scene, rng_for
    from ..sim.render import Renderer
    from ..sim.sampling import PoseConfig
    from ..sim.scene import SceneConfig

    scene_cfg = SceneConfig() if scene_cfg is None else scene_cfg
    pose_cfg = PoseConfig() if pose_cfg is None else pose_cfg
    catalog = scene_cfg.catalog if catalog is None else catalog
    K = Intrinsics.canonical(size) if K is None else K
    out = []
    with Renderer(K.width, K.height, engine) as renderer:
        for i in range(n_pairs):
            times: dict = {}
            spec = draw_scene(rng_for([seed, i], "preview-scene"), catalog, scene_cfg, scene_scale, split,
                              f"preview-{seed}-{i}", renderer, times=times)
            t1 = time.perf_counter()
            pair = draw_pair(renderer, spec, rng_for([seed, i], "preview-poses"), pose_cfg, K)
            t2 = time.perf_counter()
            out.append({"scene": spec, "T_world_des": pair.T_world_des, "T_world_cur": pair.T_world_cur,
                        "des": pair.desired, "cur": pair.current, "rejections": pair.rejections,
                        "times": {"assemble": times["assemble"], "sample_and_render": times["load"] + t2 - t1}})
    return out


def pair_caption(item) -> str:
    """Pose error and contents of one rendered pair, two lines."""
    dt, dr = pose_errors(item["T_world_des"], item["T_world_cur"])
    spec = item["scene"]
    names = ", ".join(o.mesh_id.replace("random_", "r") for o in spec.objects)
    light = " light changes" if spec.light_current is not None else ""
    line2 = f"{len(spec.objects)} obj: {names}"
    return (f"|dt| {dt * 100:.1f} cm  |dR| {dr:.1f} deg  redraws {item['rejections']['tries'] - 1}{light}\n"
            + (line2 if len(line2) <= 60 else line2[:57] + "..."))


def configure_parser(parser) -> None:
    parser.add_argument("recipe", nargs="?", help="data recipe TOML whose [scene], [poses], [camera], scene_scale "
                        "and renderer to use (default: the built-in defaults)")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--mode", choices=MODES, default="default", help="scene randomisation mode")
    parser.add_argument("--pairs", type=int, default=8, help="number of pairs (one scene each)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=None,
                        help="canonical camera of this side in pixels (default: the recipe's camera, else 224)")
    parser.add_argument("--split", choices=("train", "val", "test"), default="train")
    parser.add_argument("--catalog", default=None, help="catalog name or manifest (default: the recipe's, "
                        "else pybullet_data)")
    parser.add_argument("--engine", choices=("tiny", "egl"), default=None, help="default: the recipe's, else tiny")
    parser.add_argument("--columns", type=int, default=2)
    add_set_argument(parser)


def run(args) -> int:
    from .contact_sheet import contact_sheet
    from ..sim.render import ENGINES

    if args.pairs < 1 or (args.size is not None and args.size < 16):
        raise UserError("--pairs must be >= 1 and --size >= 16")
    scene_cfg = pose_cfg = K = None
    scale, engine = 1.0, "tiny"
    if args.set and not args.recipe:
        raise UserError("--set overrides a recipe's values: name the recipe")
    if args.recipe:
        from .recipe import load_data_recipe

        try:
            recipe = load_data_recipe(args.recipe, sets=args.set)
        except ValueError as exc:  # a config value out of range
            raise UserError(str(exc), args.recipe) from None
        scene_cfg, pose_cfg, scale, engine = recipe.scene, recipe.poses, recipe.scene_scale, recipe.renderer
        K = recipe.camera.intrinsics() if args.size is None else None  # the canonical camera
    size = args.size or 224
    engine = args.engine or engine
    cfg = mode_config(args.mode, scene_cfg)
    if args.catalog:
        cfg = dataclasses.replace(cfg, catalog=args.catalog)
    items = render_pairs(args.pairs, args.seed, size, cfg, pose_cfg, split=args.split, scene_scale=scale,
                         engine=engine, K=K)
    shape = f"{K.width}x{K.height}px" if K is not None else f"{size}px"
    title = (f"cnsdata preview: {args.recipe or 'defaults'}, mode {args.mode}, catalog {cfg.catalog}, "
             f"split {args.split}, seed {args.seed}, {shape}, d* {scale:g}, {ENGINES[engine]}")
    contact_sheet([(it["cur"].rgb, it["des"].rgb, pair_caption(it)) for it in items], args.out,
                  columns=args.columns, labels=("current", "desired"), title=title)
    print(f"{args.out}: {len(items)} pairs")
    return 0
