"""cnsdata inspect: numbers agree with the shards, and the report files are written."""

import json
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
