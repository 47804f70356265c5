"""Resolution agnostic: the same scene at two image sizes gives P with the same K x K channels
and (N16-scaled) the same values at corresponding interior patches.

The scene is a match field in image-fraction units (a translation by 1/8 of the width and
-1/16 of the height, and a soft bump a tenth of the image wide), sampled on an 8 x 8 and a
16 x 16 patch grid. Patch (h, w) of the coarse grid covers the 2 x 2 block (2h.., 2w..) of the
fine one, whose mean is compared. Without the N16 scale the values differ by about 4x.
"""

import torch
import torch.nn.functional as F

from cnstrain.model.representation import representation_P, splat_to_anchors


def scene_scores(n):
    ys, xs = torch.meshgrid(torch.arange(n, dtype=torch.float64), torch.arange(n, dtype=torch.float64), indexing="ij")
    xc, yc = (xs.flatten() + 0.5) / n, (ys.flatten() + 0.5) / n  # image fractions
    mx, my = xc + 1 / 8, yc - 1 / 16
    d2 = (xc[None] - mx[:, None]) ** 2 + (yc[None] - my[:, None]) ** 2
    return torch.softmax(-d2 / (2 * 0.1**2), dim=-1)[None]


def test_same_channels_and_values_at_two_sizes():
    K = 8
    coarse = representation_P(scene_scores(8), (8, 8), K)
    fine = representation_P(scene_scores(16), (16, 16), K)
    assert coarse.shape == (1, K * K, 8, 8) and fine.shape == (1, K * K, 16, 16)
    fine_on_coarse = F.avg_pool2d(fine, 2)
    # Patches whose match and its bump stay away from the borders (the match moves right by 1/8).
    inner = (slice(None), slice(None), slice(2, 7), slice(1, 5))
    scale = coarse[inner].abs().max()
    assert (coarse[inner] - fine_on_coarse[inner]).abs().max() < 0.01 * scale
    # The scale is what makes the values comparable: the raw splat shrinks as 1 / N16.
    raw_c = splat_to_anchors(scene_scores(8), (8, 8), K)[inner]
    raw_f = F.avg_pool2d(splat_to_anchors(scene_scores(16), (16, 16), K), 2)[inner]
    assert 3.5 < float(raw_c.sum() / raw_f.sum()) < 4.5
