"""The tiny dataset's samples are those the code made before the "one home for each idea"
restructure (commit 2d5a802): the records of every sample (labels, both poses, K, d*, scene
and split), floats to 10 significant digits, hash to the value that code gave. (Its images were
compared once, byte for byte, when the restructure landed: same sha256 over every payload.)"""

import hashlib
import json

from cnsdata.dataset.manifest import SHARD_DIR, read_manifest
from cnstrain.data.mcap_read import read_pairs

BEFORE_RESTRUCTURE = "cf640cf246d34fa6cd39dead360b4638d92d5cc7a4885fecc053509966158569"


def rounded(x):
    if isinstance(x, float):
        return float(f"{x:.10g}")
    if isinstance(x, list):
        return [rounded(v) for v in x]
    if isinstance(x, dict):
        return {k: rounded(v) for k, v in x.items()}
    return x


def test_tiny_dataset_records_are_those_made_before_the_restructure(tiny_dataset):
    records = []
    for entry in read_manifest(tiny_dataset).shards:
        found, _ = read_pairs(tiny_dataset / SHARD_DIR / entry.name, images=False)
        records += [rounded(found[i][0]) for i in sorted(found)]
    assert len(records) == 32
    assert hashlib.sha256(json.dumps(records, sort_keys=True).encode()).hexdigest() == BEFORE_RESTRUCTURE
