"""Render the contact sheets of docs/images/scenes-*.png (built-in catalog, default recipe).

    .venv/bin/python scripts/make_scene_sheets.py [--pairs 8] [--size 224] [--seed 0]

One sheet per mode: default, textureless, illumination (the light changes between the
desired and the current image). Each pair is current | desired with the pose error below.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cnsdata.dataset.contact_sheet import contact_sheet
from cnsdata.dataset.preview import MODES, mode_config, pair_caption, render_pairs

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out-dir", default=str(ROOT / "docs" / "images"))
    args = ap.parse_args()
    for mode in MODES:
        items = render_pairs(args.pairs, args.seed, args.size, mode_config(mode))
        out = Path(args.out_dir) / f"scenes-{mode}.png"
        title = (f"mode {mode}: built-in catalog pybullet_data, default recipe, seed {args.seed}, "
                 f"{args.size} px canonical camera, pybullet-tinyrenderer")
        contact_sheet([(it["cur"].rgb, it["des"].rgb, pair_caption(it)) for it in items], out, columns=2,
                      labels=("current", "desired"), title=title)
        print(out)


if __name__ == "__main__":
    main()
