"""cnsdata inspect: numbers agree with the shards, and the report files are written."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from cnsdata.dataset.generate import generate
from cnsdata.geometry import pose_errors
from cnsdata.dataset.inspect import collect
from cnsdata.dataset.recipe import load_data_recipe
from cnsdata.dataset.shards import read_shard

ROOT = Path(__file__).resolve().parents[1]


def test_inspect_summary_and_report(tmp_path):
    d = tmp_path / "ds"
    recipe = load_data_recipe(ROOT / "recipes/data/tiny.toml", {"output": {"num_shards": 2, "samples_per_shard": 4, "samples_per_scene": 2}})
    generate(recipe, d, progress=False)
    data = collect(d)
    s = data["summary"]
    samples = [x for p in sorted((d / "shards").glob("*.mcap")) for x in read_shard(p, decode_images=False)]
    assert s["samples"] == len(samples) == 8 and s["scenes"] == 4 and s["shards"] == 2
    assert sum(s["samples_per_split"].values()) == 8
    errs = [pose_errors(x.T_world_des, x.T_world_cur) for x in samples]
    np.testing.assert_allclose(data["columns"]["rotation_error_deg"], [e[1] for e in errs], atol=1e-9)
    np.testing.assert_allclose(s["distributions"]["d_star_m"]["max"], max(x.d_star for x in samples))
    # The default pose protocol: desired elevation within 70-90 degrees.
    assert 70 - 1e-6 <= s["distributions"]["desired_elevation_deg"]["min"] <= s["distributions"]["desired_elevation_deg"]["max"] <= 90 + 1e-6
    out = tmp_path / "report"
    r = subprocess.run([sys.executable, "-m", "cnsdata", "inspect", str(d), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and "rotation_error_deg" in r.stdout
    assert json.loads((out / "summary.json").read_text())["samples"] == 8
    for name in ("contact_sheet.png", "histograms.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100 and img.std() > 5
