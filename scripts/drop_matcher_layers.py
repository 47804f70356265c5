"""A model's weights with its matching transformer cut to its first K layers: the start of a
training stage whose matcher is shallower than its source's (train.init_from loads every
module whole, so a source with more matcher layers than the recipe's model does not fit).

    .venv/bin/python scripts/drop_matcher_layers.py policies/cpu-P-near-error-short-plane runs/init/pred-m2 --keep 2

Writes OUT/model.safetensors (cnstrain.model.save_model): the source's tensors but those of
matcher layers K and above, in fp32, with its model config's ``matching_layers`` cut to the
first K kinds. Experiment tooling (recipes/experiments/train/cpu-P-wide1-m2.toml).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("source", help="run, checkpoint, policy folder or model.safetensors")
    p.add_argument("out", help="folder to write model.safetensors into")
    p.add_argument("--keep", type=int, required=True, help="matcher layers to keep (the first K)")
    a = p.parse_args(argv)

    from safetensors.torch import load_file

    from cnsdata.errors import UserError
    from cnstrain.checkpoint import model_file
    from cnstrain.model import CNSNet
    from cnstrain.model.serialization import read_model_config, save_model

    try:
        src = model_file(a.source)
        config = read_model_config(src)
    except UserError as e:
        print(f"drop_matcher_layers: {e}", file=sys.stderr)
        return 2
    kinds = list(config.matching_layers)
    if not 1 <= a.keep <= len(kinds):
        print(f"drop_matcher_layers: {src}: --keep must be 1..{len(kinds)} (its matcher has {len(kinds)} layers)",
              file=sys.stderr)
        return 2
    model = CNSNet(dataclasses.replace(config, matching_layers=tuple(kinds[:a.keep])), load_pretrained=False)
    state = {k: v for k, v in load_file(str(src)).items()
             if not (k.startswith("matcher.layers.") and int(k.split(".")[2]) >= a.keep)}
    model.load_state_dict(state, strict=True)  # every other tensor as the source holds it
    out = save_model(model, Path(a.out) / "model.safetensors")
    print(f"{out}: matcher {kinds} -> {kinds[:a.keep]}, {len(state)} tensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
