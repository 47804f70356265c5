"""``cnsdata inspect DIR [--out REPORT_DIR]``: what is in a dataset, in numbers and pictures.

Prints a summary (samples, scenes, shards, objects per scene, meshes used and per split, image
size, codec, renderer) and the distributions that matter for servoing: initial rotation and
translation error, in-plane rotation, elevation and radius of both poses, label norms, d*,
focal length (and for DAgger data: episode lengths, share of expert actions). With ``--out``
it writes ``summary.json``, ``contact_sheet.png`` (random pairs, current beside desired, with
the pose error) and ``histograms.png``. ``DIR`` may be an object-store URL: shards are read
through the local shard cache (:mod:`cnsdata.objectcache`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ShardError
from ..fileio import atomic_write_text, save_figure
from ..geometry import relative_pose, rotvec
from ..storage import add_storage_argument, open_root, parse_storage_options
from .manifest import read_manifest, shard_file
from .shards import decode_image, read_shard, read_shard_info

QUANTILES = (0.0, 0.05, 0.5, 0.95, 1.0)


def _pose_stats(T_world_cam: np.ndarray, center: np.ndarray) -> tuple[float, float]:
    """(radius m, elevation deg) of a camera about the scene centre."""
    d = T_world_cam[:3, 3] - center
    r = float(np.linalg.norm(d))
    return r, float(np.degrees(np.arcsin(np.clip(d[2] / max(r, 1e-12), -1, 1))))


def collect(dataset_dir: str | Path) -> dict:
    """Per-sample quantities of a dataset (no image decoding)."""
    root = open_root(dataset_dir)
    d = root.path if root.is_local else root
    m = read_manifest(root)
    cols: dict[str, list] = {k: [] for k in (
        "rotation_error_deg", "translation_error_m", "translation_error_unit", "inplane_rotation_deg",
        "desired_radius_m", "desired_elevation_deg", "current_radius_m", "current_elevation_deg",
        "label_norm", "label_linear_norm", "label_angular_norm", "d_star_m", "focal_px")}
    scenes: dict[str, dict] = {}
    splits: dict[str, int] = {}
    episodes: dict[str, int] = {}
    expert = 0
    sizes, codecs = set(), set()
    refs = []  # (shard, position) of every sample, for the contact sheet
    for entry in m.shards:
        path = shard_file(root, entry)
        info = read_shard_info(path)
        scenes.update(info.scenes)
        for pos, s in enumerate(read_shard(path, decode_images=False)):
            spec = info.scenes.get(s.scene_id, {})
            center = np.asarray(spec.get("center", [0, 0, 0]), dtype=np.float64)
            T = relative_pose(s.T_world_des, s.T_world_cur)
            cols["rotation_error_deg"].append(float(np.degrees(np.linalg.norm(rotvec(T[:3, :3])))))
            cols["translation_error_m"].append(float(np.linalg.norm(T[:3, 3])))
            cols["translation_error_unit"].append(float(np.linalg.norm(T[:3, 3]) / s.d_star))
            cols["inplane_rotation_deg"].append(float(Rotation.from_matrix(T[:3, :3]).as_euler("ZYX", degrees=True)[0]))
            for role, Tw in (("desired", s.T_world_des), ("current", s.T_world_cur)):
                r, el = _pose_stats(Tw, center)
                cols[f"{role}_radius_m"].append(r)
                cols[f"{role}_elevation_deg"].append(el)
            cols["label_norm"].append(float(np.linalg.norm(s.label)))
            cols["label_linear_norm"].append(float(np.linalg.norm(s.label[:3])))
            cols["label_angular_norm"].append(float(np.linalg.norm(s.label[3:])))
            cols["d_star_m"].append(float(s.d_star))
            cols["focal_px"].append(float(s.K.fx))
            splits[s.split] = splits.get(s.split, 0) + 1
            sizes.add((s.K.width, s.K.height))
            codecs.add(s.codec)
            refs.append((entry.name, pos))
            if s.episode is not None:
                eid = str(s.episode.get("episode"))
                episodes[eid] = episodes.get(eid, 0) + 1
                expert += bool(s.episode.get("expert_acted"))
    objects = [len(sc.get("objects", [])) for sc in scenes.values()]
    meshes: dict[str, set] = {}
    for sc in scenes.values():
        for o in sc.get("objects", []):
            meshes.setdefault(sc.get("split", "?"), set()).add(f"{o['catalog']}:{o['mesh_id']}")
    n = len(refs)
    summary = {
        "dataset": str(d),
        "name": m.recipe.get("name"),
        "kind": m.kind,
        "samples": n,
        "scenes": len(scenes),
        "shards": len(m.shards),
        "complete": m.complete,
        "samples_per_split": splits,
        "objects_per_scene": {"mean": float(np.mean(objects)) if objects else 0.0, "min": min(objects, default=0), "max": max(objects, default=0)},
        "meshes_used": len(set().union(*meshes.values())) if meshes else 0,
        "meshes_per_split": {k: len(v) for k, v in sorted(meshes.items())},
        "image_sizes": sorted(f"{w}x{h}" for w, h in sizes),
        "codecs": sorted(codecs),
        "renderer": m.renderer,
        "distributions": {k: _quantiles(v) for k, v in cols.items()},
    }
    if episodes:
        lengths = list(episodes.values())
        summary["dagger"] = {"episodes": len(lengths), "episode_length": _quantiles(lengths), "expert_share": expert / max(n, 1)}
    return {"summary": summary, "columns": cols, "refs": refs, "episode_lengths": list(episodes.values())}


def _quantiles(v) -> dict:
    if not len(v):
        return {}
    a = np.asarray(v, dtype=np.float64)
    q = np.quantile(a, QUANTILES)
    return {"mean": float(a.mean()), "std": float(a.std()), "min": float(q[0]), "p5": float(q[1]), "median": float(q[2]), "p95": float(q[3]), "max": float(q[4])}


def format_summary(s: dict) -> str:
    lines = [
        f"dataset      {s['dataset']}  ({s['name']}, {s['kind']}, {'complete' if s['complete'] else 'still being written'})",
        f"samples      {s['samples']}  per split: " + ", ".join(f"{k} {v}" for k, v in sorted(s["samples_per_split"].items())),
        f"scenes       {s['scenes']}  objects per scene: mean {s['objects_per_scene']['mean']:.2f} "
        f"(min {s['objects_per_scene']['min']}, max {s['objects_per_scene']['max']})",
        f"shards       {s['shards']}",
        f"meshes used  {s['meshes_used']}  per split: " + ", ".join(f"{k} {v}" for k, v in s["meshes_per_split"].items()),
        f"images       {', '.join(s['image_sizes'])}  codec {', '.join(s['codecs'])}  renderer {s['renderer']}",
        "",
        f"{'quantity':28s} {'mean':>9s} {'min':>9s} {'p5':>9s} {'median':>9s} {'p95':>9s} {'max':>9s}",
    ]
    for k, q in s["distributions"].items():
        if q:
            lines.append(f"{k:28s} " + " ".join(f"{q[c]:9.3f}" for c in ("mean", "min", "p5", "median", "p95", "max")))
    if "dagger" in s:
        dg = s["dagger"]
        lines.append(f"{'dagger episode length':28s} " + " ".join(f"{dg['episode_length'][c]:9.1f}" for c in ("mean", "min", "p5", "median", "p95", "max")))
        lines.append(f"dagger episodes {dg['episodes']}, expert share {dg['expert_share']:.1%}")
    return "\n".join(lines)


def write_report(dataset_dir: str | Path, out_dir: str | Path, data: dict, pairs: int = 12, seed: int = 0) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .contact_sheet import contact_sheet

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    p = out / "summary.json"
    atomic_write_text(p, json.dumps(data["summary"], indent=1) + "\n")
    written.append(p)
    refs = data["refs"]
    if refs:
        rng = np.random.default_rng(seed)
        picks = sorted(rng.choice(len(refs), size=min(pairs, len(refs)), replace=False).tolist())
        wanted: dict[str, set] = {}
        for i in picks:
            wanted.setdefault(refs[i][0], set()).add(refs[i][1])
        tiles = []
        entries = {e.name: e for e in read_manifest(dataset_dir).shards}
        for shard, positions in sorted(wanted.items()):
            path = shard_file(dataset_dir, entries[shard])
            for pos, s in enumerate(read_shard(path, decode_images=False, validate_crcs=True)):  # corruption: one line
                if pos in positions:
                    T = relative_pose(s.T_world_des, s.T_world_cur)
                    re = np.degrees(np.linalg.norm(rotvec(T[:3, :3])))
                    te = np.linalg.norm(T[:3, 3])
                    cap = f"{s.sample_id} {s.split}\nt err {te * 1000:.0f} mm  R err {re:.1f} deg"
                    if s.episode:
                        cap += f"\nep {s.episode.get('episode')} step {s.episode.get('step')}"
                    try:
                        tiles.append((decode_image(s.current_image), decode_image(s.desired_image), cap))
                    except ValueError as e:
                        raise ShardError(f"corrupt image in sample {s.sample_id} ({e})", path) from None
        p = out / "contact_sheet.png"
        contact_sheet(tiles, p, columns=3 if len(tiles) >= 6 else 2, labels=("current", "desired"), title=f"{data['summary']['name']}: random pairs")
        written.append(p)
    cols = {k: v for k, v in data["columns"].items() if v}
    if data["episode_lengths"]:
        cols["dagger_episode_length"] = data["episode_lengths"]
    if cols:
        n = len(cols)
        ncol = 4
        nrow = (n + ncol - 1) // ncol
        fig, axes = plt.subplots(nrow, ncol, figsize=(4 * ncol, 2.8 * nrow))
        for ax, (k, v) in zip(np.ravel(axes), cols.items()):
            ax.hist(v, bins=min(40, max(5, len(v) // 5)), color="#4477aa")
            ax.set_title(k, fontsize=9)
            ax.tick_params(labelsize=7)
        for ax in np.ravel(axes)[n:]:
            ax.axis("off")
        fig.suptitle(f"{data['summary']['name']}: {data['summary']['samples']} samples", fontsize=11)
        fig.tight_layout()
        p = out / "histograms.png"
        try:
            save_figure(fig, p, dpi=90)
        finally:
            plt.close(fig)
        written.append(p)
    return written


def configure_parser(p) -> None:
    p.add_argument("dataset", help="dataset directory (holds dataset.json), or object-store URL (s3://bucket/prefix)")
    p.add_argument("--out", default=None, metavar="REPORT_DIR", help="write summary.json, contact_sheet.png, histograms.png")
    p.add_argument("--pairs", type=int, default=12, help="pairs on the contact sheet (default 12)")
    p.add_argument("--seed", type=int, default=0, help="which random pairs are shown")
    add_storage_argument(p)


def run(args) -> int:
    root = open_root(args.dataset, parse_storage_options(args.storage_option))
    data = collect(root)
    print(format_summary(data["summary"]))
    if args.out:
        for p in write_report(root, args.out, data, args.pairs, args.seed):
            print(f"wrote {p}")
    return 0
