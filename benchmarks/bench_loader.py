"""Streaming-loader throughput beside two references measured in the same run, same samples.

    .venv/bin/python benchmarks/bench_loader.py [--root /tmp/cnsv2-bench-loader] [--epochs 1] [--repeats 3] [--copies 10]
                                                [--sizes 128,224] [--no-store]

For each resolution (128 and 224 px) it builds, once, a dataset of 320 samples under
``--root`` (tiny recipe, 10 shards of 32, png) and lists it ``--copies`` times per epoch (the
same shards as several sources, so an epoch is long enough that starting workers does not
dominate). Then it prints samples per second of

* ``decode ceiling``: OpenCV decoding the two images of every sample in a tight loop, one
  thread, bytes already in memory (no I/O, no container, no tensors); and the same with the
  project's png decoder (``cnsdata.png.sub_png_rows``: inflate and un-filter into RGB
  planes), which the loader uses for png of the generator's kind;
* ``webdataset``: the same samples written once to one tar per shard, read by webdataset
  with the same collation, through a DataLoader with W workers, once decoding with OpenCV and
  once with the project's decoder;
* ``cnstrain``: ShardStream + StreamLoader with W workers (shuffled, CRCs checked);
* ``cnstrain, store``: the same dataset uploaded to a local S3-compatible server (SeaweedFS
  from the test extra, started by this script on loopback ports, tests/s3server.py) and read
  through the loader's shard cache: *warm* (the cache filled by an earlier run, as every epoch
  after a run's first) over the same long epoch as the local rows, and *cold* (a fresh cache
  each run: every shard downloaded) over a single pass of the dataset, beside the local loader
  over that same single pass (the listed copies share their bytes, hence their cache entries,
  so a long epoch would be cold for its first tenth only);

each over ``--epochs`` epochs with fresh workers per epoch (both loaders pay the same start
cost). Columns: *x ceiling* over the OpenCV ceiling; *x own ceil.* over the project decoder's;
*x wds* over webdataset with the project's decoder (the same decode: the containers compared)
and *x wds cv* over webdataset with OpenCV's; the time to the first batch and the rate after
it over the OpenCV ceiling ("steady": what a long training epoch sees once its workers run;
an epoch here is a few seconds, so start-up weighs more than in training); CPU microseconds
per sample (main process plus workers): on a shared machine the CPU figures are the steadier
ones. All runs are repeated in interleaved rounds and the best of each is shown, so a burst
of load elsewhere hits every column alike. Every loader run happens in its own subprocess so
its peak memory (main process, and the largest worker) is its own. A last block shows peak
memory as the epoch grows 4 times: it should stay flat.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import resource
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BATCH = 32


def build(root: Path, px: int) -> Path:
    out = root / f"ds{px}"
    if (out / "dataset.json").exists():
        return out
    from cnsdata.dataset.generate import generate
    from cnsdata.dataset.recipe import load_data_recipe

    overrides = {"camera": {"width": px, "height": px}, "output": {"num_shards": 10, "samples_per_shard": 32, "samples_per_scene": 4}}
    generate(load_data_recipe(REPO / "recipes/data/tiny.toml", overrides), out, progress=False)
    return out


def raw_samples(ds: Path):
    """(record, current bytes, desired bytes) per sample, per shard, in file order."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from cnsdata.dataset.manifest import read_manifest
    from cnsdata.dataset.shards import iter_raw_groups

    shards = []
    for e in read_manifest(ds).shards:
        rows = []
        for rec, msgs, _ in iter_raw_groups(ds / "shards" / e.name):
            rows.append((rec, CompressedImage.FromString(msgs["/current/image"]).data, CompressedImage.FromString(msgs["/desired/image"]).data))
        shards.append(rows)
    return shards


def decode_ceiling(shards, decoder: str = "opencv", repeats: int = 1) -> tuple[float, float]:
    """(samples per second, CPU microseconds per sample) of decoding both images, 1 thread.

    ``decoder="opencv"``: ``cv2.imdecode`` (the issue's ceiling). ``"project"``: what the
    loader does with png of the generator's kind, inflate and un-filter into RGB planes."""
    import cv2

    from cnsdata.png import sub_png_rows, unfilter_sub

    cv2.setNumThreads(1)
    if decoder == "opencv":
        flat = [(np.frombuffer(c, np.uint8), np.frombuffer(d, np.uint8)) for rows in shards for _r, c, d in rows]
        t, c0 = time.perf_counter(), time.process_time()
        for _ in range(repeats):
            for c, d in flat:
                cv2.imdecode(c, cv2.IMREAD_COLOR)
                cv2.imdecode(d, cv2.IMREAD_COLOR)
    else:
        flat = [(c, d) for rows in shards for _r, c, d in rows]
        h, w = sub_png_rows(flat[0][0]).shape[:2]
        planes = np.empty((3, h, w), np.uint8).transpose(1, 2, 0)
        t, c0 = time.perf_counter(), time.process_time()
        for _ in range(repeats):
            for c, d in flat:
                unfilter_sub(sub_png_rows(c), planes)
                unfilter_sub(sub_png_rows(d), planes)
    n = repeats * len(flat)
    return n / (time.perf_counter() - t), (time.process_time() - c0) / n * 1e6


def write_tars(shards, out: Path) -> list[str]:
    out.mkdir(parents=True, exist_ok=True)
    urls = []
    for k, rows in enumerate(shards):
        path = out / f"shard-{k:05d}.tar"
        urls.append(str(path))
        if path.exists():
            continue
        with tarfile.open(path, "w") as tar:
            for rec, cur, des in rows:
                meta = {key: rec[key] for key in ("sample_id", "index", "split", "d_star", "label", "K")}
                for ext, data in (("current.png", cur), ("desired.png", des), ("json", json.dumps(meta).encode())):
                    info = tarfile.TarInfo(f"{rec['sample_id']}.{ext}")
                    info.size = len(data)
                    tar.addfile(info, io.BytesIO(data))
    return urls


# ------------------------------------------------------------------ one loader run (child)


def _wds_decode(sample):
    import cv2

    meta = json.loads(sample["json"])
    imgs = [cv2.imdecode(np.frombuffer(sample[k], np.uint8), cv2.IMREAD_COLOR).transpose(2, 0, 1)[::-1] for k in ("current.png", "desired.png")]
    return imgs[0], imgs[1], meta


def _wds_decode_project(sample):
    """The same with the project's png decoder (the loader's), for a container-only comparison."""
    from cnsdata.png import sub_png_rows, unfilter_sub

    meta = json.loads(sample["json"])
    imgs = []
    for k in ("current.png", "desired.png"):
        rows = sub_png_rows(sample[k])
        planes = np.empty((3,) + rows.shape[:2], np.uint8)
        unfilter_sub(rows, planes.transpose(1, 2, 0))
        imgs.append(planes)
    return imgs[0], imgs[1], meta


def _wds_collate(samples):
    import torch

    n = len(samples)
    h, w = samples[0][0].shape[1:]
    cur, des = np.empty((n, 3, h, w), np.uint8), np.empty((n, 3, h, w), np.uint8)
    for i, (c, d, _m) in enumerate(samples):
        cur[i], des[i] = c, d
    metas = [m for _c, _d, m in samples]
    K = np.array([[[m["K"]["fx"], 0, m["K"]["cx"]], [0, m["K"]["fy"], m["K"]["cy"]], [0, 0, 1]] for m in metas], np.float32)
    return {
        "current": torch.from_numpy(cur),
        "desired": torch.from_numpy(des),
        "K": torch.from_numpy(K),
        "label": torch.tensor([m["label"] for m in metas], dtype=torch.float32),
        "d_star": torch.tensor([m["d_star"] for m in metas], dtype=torch.float32),
        "sample_id": [m["sample_id"] for m in metas],
    }


def _cpu_seconds() -> float:
    """CPU time of this process and its finished children (the DataLoader workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _peak_rss_kib() -> float:
    """This process's peak resident set (VmHWM). Not ru_maxrss: Linux carries the parent's
    peak across fork + exec into it, so a child started by a big parent would report the
    parent's."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return float(line.split()[1])
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def child(spec: dict) -> dict:
    import shutil

    import torch
    import webdataset as wds
    from torch.utils.data import DataLoader

    from cnstrain.data import LoaderConfig, ShardStream, StreamLoader

    torch.set_num_threads(1)
    workers, epochs = spec["workers"], spec["epochs"]
    n, first = 0, None  # first: (time, samples) at the first batch of the first epoch
    cpu0 = _cpu_seconds()
    t = time.perf_counter()  # imports above, start-up of workers and first reads below
    if spec["kind"].startswith("webdataset"):
        decode = _wds_decode_project if spec["kind"] == "webdataset-project" else _wds_decode
        ds = wds.WebDataset(spec["urls"], shardshuffle=False, empty_check=False).map(decode).batched(BATCH, collation_fn=_wds_collate)
        for _ in range(epochs):
            for batch in DataLoader(ds, batch_size=None, num_workers=workers):
                n += len(batch["sample_id"])
                first = first or (time.perf_counter(), n)
    else:
        size = tuple(spec["size"]) if spec.get("size") else None
        if spec.get("fresh_cache"):
            shutil.rmtree(spec["cache_dir"], ignore_errors=True)
        cfg = LoaderConfig(tuple(spec["datasets"]), batch_size=BATCH, image_size=size, seed=0, cache_dir=spec.get("cache_dir"))
        loader = StreamLoader(ShardStream(cfg, split=None), num_workers=workers)
        for _ in range(epochs):
            for batch in loader:
                n += len(batch["sample_id"])
                first = first or (time.perf_counter(), n)
    wall = time.perf_counter() - t
    mib = 1024.0  # ru_maxrss is in KiB on Linux
    return {
        "samples": n,
        "rate": n / wall,
        # Past the first batch: throughput without the start-up (workers, first reads).
        "steady": (n - first[1]) / (t + wall - first[0]),
        "first_ms": (first[0] - t) * 1e3,
        "cpu_us": (_cpu_seconds() - cpu0) / n * 1e6,
        "main_mib": _peak_rss_kib() / mib,
        "worker_mib": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / mib,
    }


def run_child(spec: dict) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True, check=True,
                         env={**os.environ, **spec.get("env", {})})
    return json.loads(out.stdout.strip().splitlines()[-1])


def start_store(root: Path):
    """A SeaweedFS S3 server for the store rows (None when the store extra or the server is
    missing: the rows are left out, with the reason)."""
    sys.path.insert(0, str(REPO / "tests"))
    from s3server import S3Server, missing_requirements

    why = missing_requirements()
    if why:
        print(f"store rows left out: {why}")
        return None
    import shutil

    shutil.rmtree(root, ignore_errors=True)
    server = S3Server(root)
    server.start()
    os.environ.update(server.env())  # this process uploads; the children read
    return server


def store_runs(server, ds: Path, px: int, root: Path, copies: int) -> dict:
    """Upload ``ds`` and fill a warm cache once; the store rows of one resolution."""
    from s3server import upload_dataset

    url = upload_dataset(ds, f"s3://cnsv2-test/bench{px}")
    warm, cold = str(root / f"cache{px}-warm"), str(root / f"cache{px}-cold")
    env = server.env()
    run_child({"kind": "cnstrain", "datasets": [url], "workers": 0, "epochs": 1, "cache_dir": warm, "env": env})
    return {
        ("cnstrain, store, warm cache", 0): {"kind": "cnstrain", "datasets": [url] * copies, "workers": 0, "cache_dir": warm, "env": env},
        ("cnstrain, store, warm cache", 2): {"kind": "cnstrain", "datasets": [url] * copies, "workers": 2, "cache_dir": warm, "env": env},
        ("cnstrain ShardStream, 1 pass", 2): {"kind": "cnstrain", "datasets": [str(ds)], "workers": 2},
        ("cnstrain, store, cold, 1 pass", 2): {"kind": "cnstrain", "datasets": [url], "workers": 2, "cache_dir": cold,
                                               "fresh_cache": True, "env": env},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", default="/tmp/cnsv2-bench-loader")
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--copies", type=int, default=10, help="list each dataset this many times per epoch (longer epochs)")
    p.add_argument("--sizes", default="128,224", help="image resolutions to run, comma-separated (default 128,224)")
    p.add_argument("--no-store", action="store_true", help="leave out the object-store rows")
    p.add_argument("--child", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print(json.dumps(child(json.loads(a.child))))
        return
    import cv2
    import torch

    root = Path(a.root)
    server = None if a.no_store else start_store(root / "s3")
    print(
        f"machine: {os.cpu_count()} cores, torch {torch.__version__}, opencv {cv2.__version__}; batch {BATCH}, "
        f"{a.epochs} epochs per run, best of {a.repeats} interleaved rounds; load average {os.getloadavg()[0]:.1f}"
    )
    for px in [int(x) for x in a.sizes.split(",")]:
        ds = build(root, px)
        shards = raw_samples(ds)
        n = sum(len(r) for r in shards)
        urls = write_tars(shards, root / f"tar{px}")
        kb = sum(len(c) + len(d) for rows in shards for _r, c, d in rows) / n / 1e3
        runs = {
            ("cnstrain ShardStream", 0): {"kind": "cnstrain", "datasets": [str(ds)] * a.copies, "workers": 0},
            ("webdataset, OpenCV decode", 1): {"kind": "webdataset", "urls": urls * a.copies, "workers": 1},
            ("webdataset, project decode", 1): {"kind": "webdataset-project", "urls": urls * a.copies, "workers": 1},
            ("cnstrain ShardStream", 1): {"kind": "cnstrain", "datasets": [str(ds)] * a.copies, "workers": 1},
            ("webdataset, OpenCV decode", 2): {"kind": "webdataset", "urls": urls * a.copies, "workers": 2},
            ("webdataset, project decode", 2): {"kind": "webdataset-project", "urls": urls * a.copies, "workers": 2},
            ("cnstrain ShardStream", 2): {"kind": "cnstrain", "datasets": [str(ds)] * a.copies, "workers": 2},
        }
        if px == 224:
            runs[("cnstrain, resized to 128", 2)] = {"kind": "cnstrain", "datasets": [str(ds)] * a.copies, "workers": 2, "size": [128, 128]}
        if server is not None:
            runs.update(store_runs(server, ds, px, root, a.copies))
        best: dict = {}
        ceiling, ceiling_cpu, own, own_cpu = 0.0, float("inf"), 0.0, float("inf")
        for _ in range(a.repeats):  # interleaved, so load changes on a shared machine hit all alike
            rate, cpu = decode_ceiling(shards)
            ceiling, ceiling_cpu = max(ceiling, rate), min(ceiling_cpu, cpu)
            rate, cpu = decode_ceiling(shards, "project")
            own, own_cpu = max(own, rate), min(own_cpu, cpu)
            for key, spec in runs.items():
                r = run_child(dict(spec, epochs=a.epochs))
                if key not in best or r["rate"] > best[key]["rate"]:
                    best[key] = r
        print(
            f"\n{px} px: {n} samples x {a.copies} per epoch, {kb:.1f} kB of png per pair; decode ceiling (OpenCV) "
            f"{ceiling:.0f} samples/s, {ceiling_cpu:.0f} CPU us/sample; with the project's png decoder {own:.0f} "
            f"samples/s, {own_cpu:.0f} CPU us/sample (1 thread)"
        )
        print(
            f"  {'loader':<28}{'workers':>8}{'samples/s':>11}{'x ceiling':>11}{'x own ceil.':>12}{'x wds':>8}{'x wds cv':>9}"
            f"{'CPU us/s.':>11}{'main MiB':>10}{'worker MiB':>12}{'first batch ms':>16}{'steady x ceil.':>16}"
        )
        for (name, workers), r in best.items():
            cells = []
            for ref in ("webdataset, project decode", "webdataset, OpenCV decode"):
                wds_rate = best.get((ref, workers), {}).get("rate")
                cells.append(r["rate"] / wds_rate if wds_rate and name.startswith("cnstrain ShardStream") else None)
            vs = "".join(f"{c:>{k}.2f}" if c else " " * k for c, k in zip(cells, (8, 9)))
            print(
                f"  {name:<28}{workers:>8}{r['rate']:>11.0f}{r['rate'] / ceiling:>11.2f}{r['rate'] / own:>12.2f}{vs}"
                f"{r['cpu_us']:>11.0f}{r['main_mib']:>10.0f}{r['worker_mib']:>12.0f}"
                f"{r['first_ms']:>16.0f}{r['steady'] / ceiling:>16.2f}"
            )
        if server is not None:
            local = {w: best[("cnstrain ShardStream", w)]["rate"] for w in (0, 2)}
            warm = {w: best[("cnstrain, store, warm cache", w)]["rate"] for w in (0, 2)}
            cold, one = best[("cnstrain, store, cold, 1 pass", 2)]["rate"], best[("cnstrain ShardStream, 1 pass", 2)]["rate"]
            print(f"  store / local disk, same decoder: warm cache {warm[0] / local[0]:.2f} (0 workers), "
                  f"{warm[2] / local[2]:.2f} (2 workers); cold cache, one pass, 2 workers: {cold / one:.2f} "
                  f"({cold:.0f} against {one:.0f} samples/s)")
    ds = build(root, 224)
    print("\npeak memory as the epoch grows (224 px, 2 workers, 1 epoch):")
    for copies in (1, 4):
        r = run_child({"kind": "cnstrain", "datasets": [str(ds)] * copies, "workers": 2, "epochs": 1})
        print(f"  {r['samples']:>6} samples per epoch: main {r['main_mib']:.0f} MiB, largest worker {r['worker_mib']:.0f} MiB")
    if server is not None:
        server.close()


if __name__ == "__main__":
    main()
