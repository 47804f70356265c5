"""Coarse match accuracy of frozen XFeat descriptors on the patch grid, with no learned matcher.

    .venv/bin/python benchmarks/xfeat_coarse_accuracy.py [--data data/cpu-128-near data/cpu-128-cns ...]
        [--recipe recipes/train/cpu-P-near-error.toml] [--batches 24]

For each dataset, the first ``--batches`` val batches of the recipe (its ``data.sources``
replaced by the dataset, as ``cnstrain val --set`` does): XFeat's dense descriptors of both
images pooled to the model's patch grid, each current patch matched to the desired patch of
highest cosine similarity (plain argmax), scored by :func:`cnstrain.losses.match_accuracy` (share
of seen current patches whose match centre is within one patch of the true landing point along
both axes), as ``cnstrain val`` scores a policy's coarse matcher. Pooling variants:

* ``avg2``: unit descriptors averaged over each patch's 2 x 2 cells, unit length again (what
  ``model.pretrained_kind = "xfeat"`` feeds the matcher);
* ``raw-avg2``: XFeat's raw descriptors averaged, then unit length;
* ``avg4``: unit descriptors averaged over a 4 x 4 window centred on each patch (stride 2);
* ``+turn``: the desired image also turned by 1-3 quarter turns, per pair the turn with the
  highest mean best similarity kept, its matches mapped back to the desired image's own patches.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def pooled(net, x, mode: str):
    """[B, 3, H, W] in [0, 1] -> [B, N, 64] unit descriptors on the patch-16 grid."""
    import torch.nn.functional as F

    raw = net(x)[0]
    if mode == "raw-avg2":
        d = F.avg_pool2d(raw, 2)
    elif mode == "avg2":
        d = F.avg_pool2d(F.normalize(raw, dim=1), 2)
    elif mode == "avg4":
        d = F.avg_pool2d(F.normalize(raw, dim=1), 4, stride=2, padding=1, count_include_pad=False)
    else:
        raise ValueError(mode)
    return F.normalize(d, dim=1).flatten(2).transpose(1, 2)


def accuracy(sim, grid, match_xy):
    """(hits, seen) of argmax matches of a similarity [B, N_c, N_d]."""
    import torch

    from cnstrain.losses import match_accuracy
    from cnstrain.model.network import ServoOutput

    B = sim.shape[0]
    out = ServoOutput(torch.zeros(B), torch.zeros(B, 6), torch.softmax(50.0 * sim, dim=-1), torch.zeros(B, sim.shape[1]), grid)
    acc, n = match_accuracy(out, match_xy)
    return acc * n, n


def best_turn(net, cur, des, mode, grid):
    """The similarity of the current patches to the desired image's own patches under the
    quarter turn (0-3) of highest mean best similarity, per pair."""
    import torch

    f_c = pooled(net, cur, mode)
    index = torch.arange(grid[0] * grid[1]).view(*grid)
    cands = []
    for k in range(4):
        sim = f_c @ pooled(net, torch.rot90(des, k, dims=(-2, -1)), mode).transpose(1, 2)
        back = torch.argsort(torch.rot90(index, k).flatten())  # turned position of each own patch
        cands.append(sim[..., back])
    sims = torch.stack(cands, dim=1)  # [B, 4, N, N]
    pick = sims.amax(dim=-1).mean(dim=-1).argmax(dim=1)
    return sims[torch.arange(len(pick)), pick], pick


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipe", default="recipes/train/cpu-P-near-error.toml")
    ap.add_argument("--data", nargs="+", default=["data/cpu-128-near", "data/cpu-128-cns", "data/cpu-128-default"])
    ap.add_argument("--batches", type=int, default=24)
    ap.add_argument("--modes", nargs="+", default=["avg2", "raw-avg2", "avg4"])
    a = ap.parse_args()
    import torch

    from cnstrain.model.xfeat import XFeatDense
    from cnstrain.recipe import load_train_recipe
    from cnstrain.train import Streams

    torch.set_num_threads(1)
    net = XFeatDense().net  # raw descriptors; the variants pool them
    print("| data | pairs | " + " | ".join(f"{m} | {m} +turn" for m in a.modes) + " | s |")
    print("|---|---|" + "---|---|" * len(a.modes) + "---|")
    for data in a.data:
        recipe = load_train_recipe(REPO / a.recipe if not Path(a.recipe).exists() else a.recipe,
                                   [f'data.sources=[{{path="{data}"}}]'])
        it = Streams(recipe, 0, 1).val_iter()
        t0, pairs = time.perf_counter(), 0
        hits = {(m, t): 0.0 for m in a.modes for t in (0, 1)}
        seen = 0
        with torch.no_grad():
            for i, b in enumerate(it):
                if i >= a.batches:
                    break
                cur, des = b["current"].float() / 255, b["desired"].float() / 255
                grid = (cur.shape[-2] // 16, cur.shape[-1] // 16)
                pairs += cur.shape[0]
                for m in a.modes:
                    h, n = accuracy(pooled(net, cur, m) @ pooled(net, des, m).transpose(1, 2), grid, b["match_xy"])
                    hits[m, 0] += h
                    h, _ = accuracy(best_turn(net, cur, des, m, grid)[0], grid, b["match_xy"])
                    hits[m, 1] += h
                seen += n
        cells = " | ".join(f"{hits[m, 0] / seen:.3f} | {hits[m, 1] / seen:.3f}" for m in a.modes)
        print(f"| {Path(data).name} | {pairs} | {cells} | {time.perf_counter() - t0:.0f} |", flush=True)


if __name__ == "__main__":
    main()
