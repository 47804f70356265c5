"""``cnsdata validate DIR``: is this dataset sound? One line per problem, exit 1 if any.

Checks, per shard listed in ``dataset.json`` (finished shards only, so a dataset still being
written can be validated):

- manifest against files: missing and unlisted shards, sha256, sample counts, leftover
  ``.partial`` files (reported as warnings, never counted);
- MCAP structure: a readable summary, chunk CRCs, a truncated or overwritten file;
- the documented topics and schemas, and every sample complete;
- images decode, are not blank and match their calibration's size; K is plausible and equal in
  the record and the calibrations; the camera transforms equal the recorded poses; rotations
  are orthonormal; d* > 0 and equal to the depth of the scene centre in the desired view;
- the stored label equals the PBVS of the stored poses (to 1e-6);
- no scene or mesh appears in two splits, and each sample's split is its scene's;
- DAgger shards: episodes have contiguous steps and consistent fields;
- ``--deep N``: N random samples are re-rendered from their scene specs and compared with the
  stored images.

A dataset in an object store (``s3://bucket/prefix``) is checked the same way: each listed
shard is downloaded as it is (not from the shard cache, whose copies hold the manifest's bytes
by construction) into a temporary folder and checked there; objects under ``shards/`` are
listed for the missing and unlisted ones.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ShardError
from ..fileio import file_sha256
from ..geometry import Intrinsics, is_rotation, normalized_label, relative_pose
from ..storage import add_storage_argument, open_root, parse_storage_options
from .manifest import SHARD_DIR, read_manifest, shard_file, shard_rel
from .shards import LIBRARY, REQUIRED_TOPICS, SCHEMAS, read_shard_info

LABEL_TOL = 1e-6
POSE_TOL = 1e-9
BLANK_STD = 2.0


@dataclass
class Problem:
    shard: str
    message: str
    sample: int | None = None

    def line(self) -> str:
        where = self.shard + (f": sample {self.sample}" if self.sample is not None else "")
        return f"{where}: {self.message}"


@dataclass
class ShardReport:
    name: str
    samples: int = 0
    problems: list[Problem] = field(default_factory=list)
    scenes: dict = field(default_factory=dict)  # scene_id -> (split, [mesh keys])
    sample_splits: list = field(default_factory=list)  # (index, scene_id, split)
    episodes: dict = field(default_factory=dict)  # episode id -> list of (step, fields)


def _plausible_K(K: Intrinsics) -> str | None:
    fov = K.fov_deg()
    if not (0 <= K.cx <= K.width and 0 <= K.cy <= K.height):
        return f"principal point ({K.cx}, {K.cy}) outside the {K.width} x {K.height} image"
    if not (5.0 <= fov[0] <= 170.0 and 5.0 <= fov[1] <= 170.0):
        return f"implausible field of view {fov[0]:.1f} x {fov[1]:.1f} deg"
    return None


def check_shard(path: str, expected_samples: int | None, expected_sha: str | None, check_sha: bool = True) -> ShardReport:
    """Every per-shard check; never raises for a bad shard, reports instead."""
    import cv2
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    from .shards import iter_raw_groups, transform_to_matrix

    p = Path(path)
    rep = ShardReport(p.name)
    bad = lambda msg, sample=None: rep.problems.append(Problem(p.name, msg, sample))  # noqa: E731
    if check_sha and expected_sha is not None:
        sha = file_sha256(p)
        if sha != expected_sha:
            bad(f"sha256 {sha[:12]}... differs from the manifest's {expected_sha[:12]}... (file changed after it was listed)")
    try:
        info = read_shard_info(p)
    except ShardError as exc:
        bad(str(exc).split(": ", 1)[-1])
        return rep
    if not info.library.startswith(LIBRARY.split("/")[0]):
        bad(f"written by {info.library!r}, not by this pipeline")
    for topic in REQUIRED_TOPICS:
        if topic not in info.channels:
            bad(f"topic {topic} is missing")
    for topic, schema in info.channels.items():
        if topic not in SCHEMAS:
            bad(f"undocumented topic {topic}")
        elif schema != SCHEMAS[topic]:
            bad(f"topic {topic} has schema {schema}, expected {SCHEMAS[topic]}")
    for scene_id, spec in info.scenes.items():
        meshes = [f"{o['catalog']}:{o['mesh_id']}" for o in spec.get("objects", [])]
        rep.scenes[scene_id] = (spec.get("split"), meshes)
    count = 0
    try:
        for rec, msgs, tfs in iter_raw_groups(p, validate_crcs=True):
            count += 1
            idx = rec.get("index")
            for topic in ("/desired/image", "/current/image", "/desired/calibration", "/current/calibration"):
                if topic not in msgs:
                    bad(f"incomplete: no {topic} message", idx)
            if any(t not in msgs for t in ("/desired/image", "/current/image", "/desired/calibration", "/current/calibration")):
                continue
            try:
                K = Intrinsics.from_dict(rec["K"])
                T_des = np.array(rec["T_world_des"], dtype=np.float64).reshape(4, 4)
                T_cur = np.array(rec["T_world_cur"], dtype=np.float64).reshape(4, 4)
                label = np.array(rec["label"], dtype=np.float64)
                d_star = float(rec["d_star"])
                split, scene_id = rec["split"], rec["scene_id"]
            except (KeyError, TypeError, ValueError) as exc:
                bad(f"malformed sample record ({exc})", idx)
                continue
            rep.sample_splits.append((idx, scene_id, split))
            msg = _plausible_K(K)
            if msg:
                bad(msg, idx)
            for role, T in (("desired", T_des), ("current", T_cur)):
                cal = CameraCalibration.FromString(msgs[f"/{role}/calibration"])
                if (cal.width, cal.height) != (K.width, K.height) or not np.allclose(np.array(cal.K).reshape(3, 3), K.K, atol=1e-9):
                    bad(f"{role} calibration ({cal.width} x {cal.height}) disagrees with the sample's K", idx)
                img = CompressedImage.FromString(msgs[f"/{role}/image"])
                arr = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
                if arr is None:
                    bad(f"{role} image does not decode ({img.format})", idx)
                else:
                    if arr.shape[:2] != (cal.height, cal.width):
                        bad(f"{role} image is {arr.shape[1]} x {arr.shape[0]}, its calibration says {cal.width} x {cal.height}", idx)
                    if arr.reshape(-1, 3).std(0).max() < BLANK_STD:
                        bad(f"{role} image is blank", idx)
                if not (np.all(np.isfinite(T)) and is_rotation(T[:3, :3], 1e-6) and np.allclose(T[3], [0, 0, 0, 1])):
                    bad(f"{role} pose is not a rigid transform (rotation not orthonormal)", idx)
            frames = {}
            for data in tfs.values():
                m = FrameTransform.FromString(data)
                frames[m.child_frame_id] = transform_to_matrix(m)
            for role, T in (("desired", T_des), ("current", T_cur)):
                tf = frames.get(f"{role}_camera")
                if tf is None:
                    bad(f"no /tf transform for {role}_camera", idx)
                elif not np.allclose(tf, T, atol=1e-6):
                    bad(f"/tf transform of {role}_camera disagrees with the recorded pose", idx)
            if not (np.isfinite(d_star) and d_star > 0):
                bad(f"d* = {d_star} is not positive", idx)
                continue
            spec = info.scenes.get(scene_id)
            if spec is None:
                bad(f"scene {scene_id} has no spec attached to the shard", idx)
            else:
                depth = float((np.linalg.inv(T_des) @ np.append(np.asarray(spec["center"], float), 1.0))[2])
                if abs(depth - d_star) > 1e-6 * max(1.0, d_star):
                    bad(f"d* = {d_star:.6g} but the scene centre is at depth {depth:.6g} in the desired view", idx)
            if is_rotation(T_des[:3, :3], 1e-6) and is_rotation(T_cur[:3, :3], 1e-6):
                canonical = abs(K.fx - K.width) < 1e-9 and abs(K.fy - K.width) < 1e-9
                want = normalized_label(relative_pose(T_des, T_cur), d_star, None if canonical else K)
                diff = float(np.max(np.abs(want - label))) if label.shape == (6,) else float("inf")
                if not diff <= LABEL_TOL:
                    bad(f"label disagrees with the PBVS of its poses (max difference {diff:.3g})", idx)
            ep = rec.get("episode")
            if ep is not None:
                rep.episodes.setdefault(str(ep.get("episode")), []).append((idx, ep, scene_id, rec["T_world_des"]))
    except ShardError as exc:
        bad(str(exc).split(": ", 1)[-1])
    rep.samples = count
    if expected_samples is not None and count != expected_samples:
        bad(f"holds {count} samples, the manifest says {expected_samples}")
    _check_episodes(rep, bad)
    return rep


def _check_episodes(rep: ShardReport, bad) -> None:
    for eid, steps in rep.episodes.items():
        got = [int(ep.get("step", -1)) for _, ep, _, _ in steps]
        if got != list(range(len(got))):
            bad(f"episode {eid}: steps {got[:8]}{'...' if len(got) > 8 else ''} are not contiguous from 0")
        if len({s for _, _, s, _ in steps}) > 1 or len({tuple(d) for _, _, _, d in steps}) > 1:
            bad(f"episode {eid}: scene or desired pose changes within the episode")
        for idx, ep, _, _ in steps:
            beta = ep.get("beta")
            if not (isinstance(beta, (int, float)) and 0.0 <= beta <= 1.0):
                bad(f"episode {eid}: beta {beta!r} is not in [0, 1]", idx)
            if not isinstance(ep.get("expert_acted"), bool) or not isinstance(ep.get("checkpoint_step"), int):
                bad(f"episode {eid}: expert_acted / checkpoint_step missing or of the wrong type", idx)


def _check_shard_star(args):
    return check_shard(*args)


def check_store_shard(root, name: str, expected_samples: int | None, expected_sha: str | None) -> ShardReport:
    """:func:`check_shard` of a shard in an object store: its object downloaded as it is into a
    temporary folder (removed afterwards). A store that cannot be read is a UserError."""
    with tempfile.TemporaryDirectory(prefix="cnsv2-validate-") as tmp:
        path = Path(tmp) / name
        root.fetch(shard_rel(name), path)
        return check_shard(str(path), expected_samples, expected_sha)


def _check_store_shard_star(args):
    return check_store_shard(*args)


def deep_check(dataset_dir: Path, manifest, n: int, seed: int = 0) -> list[Problem]:
    """Re-render ``n`` random samples from their scene specs; compare with the stored images."""
    from ..sim.render import Renderer
    from ..sim.scene import SceneSpec
    from .shards import decode_image, read_shard

    problems: list[Problem] = []
    total = manifest.num_samples
    if total == 0 or n <= 0:
        return problems
    rng = np.random.default_rng(seed)
    picks = sorted(rng.choice(total, size=min(n, total), replace=False).tolist())
    renderer = None
    try:
        for entry in manifest.shards:
            lo, hi = entry.first_index, entry.first_index + entry.samples
            wanted = {i for i in picks if lo <= i < hi} if manifest.kind == "offline" else None
            if wanted is not None and not wanted:
                continue
            path = shard_file(dataset_dir, entry)
            info = read_shard_info(path)
            for pos, s in enumerate(read_shard(path, decode_images=False)):
                if wanted is not None and s.index not in wanted:
                    continue
                if wanted is None and (entry.first_index + pos) not in picks:
                    continue
                spec = SceneSpec.from_dict(info.scenes[s.scene_id])
                if renderer is None or (renderer.width, renderer.height) != (s.K.width, s.K.height):
                    if renderer is not None:
                        renderer.close()
                    renderer = Renderer(s.K.width, s.K.height, engine="tiny")
                if renderer.name != manifest.renderer:
                    problems.append(Problem(entry.name, f"cannot re-render: built with {manifest.renderer}, this machine renders with {renderer.name}", s.index))
                    return problems
                renderer.load_scene(spec)
                for role, T, stored in (("desired", s.T_world_des, s.desired_image), ("current", s.T_world_cur, s.current_image)):
                    out = renderer.render(T, s.K, spec.light_for(role))
                    ref = decode_image(stored)
                    diff = np.abs(out.rgb.astype(np.int16) - ref.astype(np.int16))
                    limit = 0 if s.codec == "png" else 4.0
                    if (diff.max() if s.codec == "png" else diff.mean()) > limit:
                        from .generate import git_revision

                        note = "" if manifest.git_revision in (git_revision(), "unknown") else (
                            f"; the dataset was built at revision {manifest.git_revision[:10]}, this code is {git_revision()[:10]}")
                        problems.append(Problem(entry.name, f"re-rendered {role} image differs from the stored one (mean |diff| {diff.mean():.2f}){note}", s.index))
    finally:
        if renderer is not None:
            renderer.close()
    return problems


def validate(dataset_dir, deep: int = 0, workers: int = 2) -> dict:
    """Run every check; returns ``{"ok", "problems", "warnings", ...}`` (problems as dicts).
    ``dataset_dir``: a folder, an object-store URL or a root (:func:`cnsdata.storage.open_root`)."""
    root = open_root(dataset_dir)
    d = root.path if root.is_local else root
    manifest = read_manifest(root)
    problems: list[Problem] = []
    warnings: list[Problem] = []
    files = root.list_files(SHARD_DIR)
    on_disk = {n for n in files if n.endswith(".mcap")}
    for name in sorted(n for n in files if n.endswith(".partial")):
        warnings.append(Problem(name, "leftover .partial file (an unfinished shard; not counted)"))
    listed = [e.name for e in manifest.shards]
    for name in sorted(on_disk - set(listed)):
        target = problems if manifest.complete else warnings
        target.append(Problem(name, "shard file is not listed in dataset.json" + ("" if manifest.complete else " (not finished yet?)")))
    jobs = []
    for e in manifest.shards:
        if e.name not in on_disk:
            problems.append(Problem(e.name, "listed in dataset.json but the file is missing"))
        elif root.is_local:
            jobs.append((str(root.path / SHARD_DIR / e.name), e.samples, e.sha256))
        else:
            jobs.append((root, e.name, e.samples, e.sha256))
    check, check_star = (check_shard, _check_shard_star) if root.is_local else (check_store_shard, _check_store_shard_star)
    if workers > 1 and len(jobs) > 1:
        from ..sim._pybullet import quiet_worker

        with mp.get_context("spawn").Pool(min(workers, len(jobs)), initializer=quiet_worker) as pool:
            reports = pool.map(check_star, jobs)
    else:
        reports = [check(*j) for j in jobs]
    # Dataset-wide: splits of scenes and meshes, and sample indices.
    scene_split: dict[str, tuple[str, str]] = {}
    mesh_split: dict[str, tuple[str, str]] = {}
    for rep in reports:
        problems.extend(rep.problems)
        for scene_id, (split, meshes) in rep.scenes.items():
            prev = scene_split.setdefault(scene_id, (split, rep.name))
            if prev[0] != split:
                problems.append(Problem(rep.name, f"scene {scene_id} is {split} here and {prev[0]} in {prev[1]}"))
            for mesh in meshes:
                prev = mesh_split.setdefault(mesh, (split, rep.name))
                if prev[0] != split:
                    problems.append(Problem(rep.name, f"mesh {mesh} is used by a {split} scene here and a {prev[0]} scene in {prev[1]} (leaks across splits)"))
        for idx, scene_id, split in rep.sample_splits:
            spec_split = rep.scenes.get(scene_id, (split, None))[0]
            if spec_split != split:
                problems.append(Problem(rep.name, f"sample split {split} but its scene {scene_id} is {spec_split}", idx))
    if deep:
        problems.extend(deep_check(d, manifest, deep))
    checked = sum(r.samples for r in reports)
    return {
        "ok": not problems,
        "dataset": str(d),
        "kind": manifest.kind,
        "shards_checked": len(reports),
        "samples_checked": checked,
        "complete": manifest.complete,
        "problems": [asdict(p) for p in problems],
        "warnings": [asdict(p) for p in warnings],
    }


def configure_parser(p) -> None:
    p.add_argument("dataset", help="dataset directory (holds dataset.json), or object-store URL (s3://bucket/prefix)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of lines")
    p.add_argument("--deep", type=int, default=0, metavar="N", help="re-render N random samples and compare")
    p.add_argument("--workers", type=int, default=2, help="processes checking shards in parallel (default 2)")
    add_storage_argument(p)


def run(args) -> int:
    root = open_root(args.dataset, parse_storage_options(args.storage_option))
    result = validate(root, deep=args.deep, workers=args.workers)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for w in result["warnings"]:
            print(f"warning: {Problem(**w).line()}")
        for prob in result["problems"]:
            print(Problem(**prob).line())
        state = "complete" if result["complete"] else "still being written"
        verdict = "ok" if result["ok"] else f"{len(result['problems'])} problem(s)"
        print(
            f"cnsdata validate: {result['dataset']}: {verdict}; {result['samples_checked']} samples in "
            f"{result['shards_checked']} shards checked ({state})",
            file=sys.stderr if not result["ok"] else sys.stdout,
        )
    return 0 if result["ok"] else 1
