"""A model's weights with its matching transformer cut to its first K layers: the start of a
training stage whose matcher is shallower than its source's (train.init_from loads every
module whole, so a source with more matcher layers than the recipe's model does not fit).

    .venv/bin/python scripts/drop_matcher_layers.py policies/cpu-P-near-error-short-plane runs/init/pred-m2 --keep 2

Writes OUT/model.safetensors: the source's tensors but those of matcher layers K and above,
and its model config with ``matching_layers`` cut to the first K kinds (the rest of the
metadata as it was). Experiment tooling (recipes/experiments/train/cpu-P-wide1-m2.toml).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

CONFIG_KEY = "cnstrain.model_config"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", help="run, checkpoint, policy folder or model.safetensors")
    p.add_argument("out", help="folder to write model.safetensors into")
    p.add_argument("--keep", type=int, required=True, help="matcher layers to keep (the first K)")
    a = p.parse_args(argv)

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from cnstrain.checkpoint import model_file
    from cnsdata.errors import UserError

    try:
        src = model_file(a.source)
    except UserError as e:
        print(f"drop_matcher_layers: {e}", file=sys.stderr)
        return 2
    with safe_open(str(src), "pt") as f:
        meta = dict(f.metadata() or {})
    config = json.loads(meta.get(CONFIG_KEY, "{}"))
    kinds = list(config.get("matching_layers", []))
    if not 1 <= a.keep <= len(kinds):
        print(f"drop_matcher_layers: {src}: --keep must be 1..{len(kinds)} (its matcher has {len(kinds)} layers)",
              file=sys.stderr)
        return 2
    config["matching_layers"] = kinds[:a.keep]
    meta[CONFIG_KEY] = json.dumps(config)
    state = {k: v for k, v in load_file(str(src)).items()
             if not (k.startswith("matcher.layers.") and int(k.split(".")[2]) >= a.keep)}
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    save_file(state, str(out / "model.safetensors"), metadata=meta)
    print(f"{out / 'model.safetensors'}: matcher {kinds} -> {kinds[:a.keep]}, {len(state)} tensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
