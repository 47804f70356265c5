"""cnsdata inspect: numbers agree with the shards, and the report files are written."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np

from cnsdata.dataset.inspect import collect
from cnsdata.dataset.shards import read_shard
from cnsdata.geometry import pose_errors


def test_inspect_summary_and_report(tiny_dataset, tmp_path):
    d = tiny_dataset
    data = collect(d)
    s = data["summary"]
    shards = sorted((d / "shards").glob("*.mcap"))
    samples = [x for p in shards for x in read_shard(p, decode_images=False)]
    assert s["samples"] == len(samples) == 32 and s["shards"] == len(shards) == 4
    assert s["scenes"] == len({x.scene_id for x in samples}) == 16
    assert sum(s["samples_per_split"].values()) == 32
    errs = [pose_errors(x.T_world_des, x.T_world_cur) for x in samples]
    np.testing.assert_allclose(data["columns"]["rotation_error_deg"], [e[1] for e in errs], atol=1e-9)
    np.testing.assert_allclose(s["distributions"]["d_star_m"]["max"], max(x.d_star for x in samples))
    # The default pose protocol: desired elevation within 70-90 degrees.
    assert 70 - 1e-6 <= s["distributions"]["desired_elevation_deg"]["min"] <= s["distributions"]["desired_elevation_deg"]["max"] <= 90 + 1e-6
    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "cnsdata", "inspect", str(d), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and "rotation_error_deg" in r.stdout
    assert json.loads((out / "summary.json").read_text())["samples"] == 32
    for name in ("contact_sheet.png", "histograms.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100 and img.std() > 5


def test_a_corrupt_shard_is_one_line_naming_it(tiny_dataset, tmp_path):
    """Flipped bytes in the middle of every shard (inside image data, which the first pass over
    the records does not decode): the contact sheet's reads check the chunk CRCs."""
    d = tmp_path / "ds"
    shutil.copytree(tiny_dataset, d)
    for p in (d / "shards").glob("*.mcap"):
        data = bytearray(p.read_bytes())
        data[len(data) // 2:len(data) // 2 + 64] = bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 64])
        p.write_bytes(bytes(data))
    r = subprocess.run([sys.executable, "-m", "cnsdata", "inspect", str(d), "--out", str(tmp_path / "report")],
                       capture_output=True, text=True)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1, r.stderr[-2000:]
    assert f"{d / 'shards'}/shard-" in err[0] and ".mcap: corrupt" in err[0]
