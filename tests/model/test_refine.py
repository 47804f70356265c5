"""The sub-patch refiner and its losses on cases whose answers are known in closed form."""

import math

import pytest
import torch

from cnstrain.losses import in_window, refine_errors, refine_loss, visibility_loss
from cnstrain.model import CNSNet
from cnstrain.model.config import ModelConfig
from cnstrain.model.matching import true_score_matrix
from cnstrain.model.network import ServoOutput
from cnstrain.model.refine import FINE_STRIDE, FineMatcher


def centres(grid):
    H, W = grid
    ys, xs = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    return torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1).float() + 0.5


def positional_code(cells: int, shift=(0, 0), scale: float = 30.0) -> torch.Tensor:
    """[1, 12, cells, cells] features cos/sin(w (c - shift)) along x and y at three low
    frequencies: the dot product of the codes at two points is a sum of cos(w delta), largest
    exactly where they coincide (no alias within a window), and the same for any pair at the
    same delta."""
    c = torch.arange(cells, dtype=torch.float32)
    cy, cx = torch.meshgrid(c - shift[1], c - shift[0], indexing="ij")
    chans = [f(w * a) for w in (0.25, 0.4, 0.55) for a in (cx, cy) for f in (torch.cos, torch.sin)]
    return torch.stack(chans)[None] * scale


@pytest.mark.parametrize("shift", [(1, 0), (0, -2), (-3, 1), (4, 4)])
def test_refine_recovers_a_known_shift_of_the_features(shift):
    """Desired features = current ones moved by (dx, dy) stride-4 cells: every patch's refined
    match is its centre plus (dx, dy) / 4 patches, from the patch centre as the coarse match
    (the window reaches one patch, i.e. 4 cells, each way)."""
    grid, patch = (4, 4), 16
    m = FineMatcher(width=16, radius=4)
    cells = grid[0] * patch // FINE_STRIDE
    refined = m.refine(positional_code(cells), positional_code(cells, shift), centres(grid)[None], grid, patch)[0]
    want = centres(grid) + torch.tensor(shift, dtype=torch.float32) * FINE_STRIDE / patch
    inside = ((want > 0.25) & (want < torch.tensor([grid[1], grid[0]]) - 0.25)).all(-1)
    assert inside.sum() >= 4
    assert torch.allclose(refined[inside], want[inside], atol=1e-4)


def test_window_lattice_spans_one_patch_each_way():
    o = FineMatcher(radius=4).offsets(16)
    assert o.shape == (81, 2)
    assert o.min() == -1.0 and o.max() == 1.0
    assert torch.allclose(o[1] - o[0], torch.tensor([0.25, 0.0]))


def output(S_logits, refined, vis_logit, grid):
    log_S = torch.log_softmax(S_logits, -1)
    return ServoOutput(torch.zeros(1), torch.zeros(1, 6), log_S.exp(), torch.ones(1, S_logits.shape[1]), grid, log_S,
                       refined, vis_logit)


def test_refine_loss_is_the_end_point_error_over_patches_in_reach():
    grid = (2, 2)
    # Every current patch's coarse match: desired patch 0 (centre (0.5, 0.5)).
    S_logits = torch.tensor([[[5.0, 0, 0, 0]] * 4])
    truth = torch.tensor([[[0.9, 0.5], [1.6, 0.5], [float("nan")] * 2, [0.5, 0.2]]])
    refined = torch.tensor([[[0.5, 0.5], [1.0, 1.0], [0.0, 0.0], [0.5, 0.6]]])
    out = output(S_logits, refined, torch.zeros(1, 4), grid)
    # Patch 1's truth is 1.1 patches from the coarse centre (out of reach), patch 2 unseen.
    assert in_window(out, truth).tolist() == [[True, False, False, True]]
    assert float(refine_loss(out, truth)) == pytest.approx((0.4 + 0.4) / 2)
    assert sorted(refine_errors(out, truth).tolist()) == pytest.approx([0.4, 0.4])


def test_visibility_loss_is_binary_cross_entropy_against_seen():
    truth = torch.tensor([[[0.5, 0.5], [float("nan")] * 2]])
    out = output(torch.zeros(1, 2, 4), torch.zeros(1, 2, 2), torch.tensor([[2.0, -1.0]]), (2, 2))
    want = -(math.log(1 / (1 + math.exp(-2.0))) + math.log(1 - 1 / (1 + math.exp(1.0)))) / 2
    assert float(visibility_loss(out, truth)) == pytest.approx(want, rel=1e-6)


def test_the_controller_reads_the_refined_matches_weighted_by_visibility():
    """With model.refine the S the controller sees is the exact-match S (bilinear spread) at
    the refined positions times sigmoid(visibility); with full teacher forcing it is the truth."""
    torch.manual_seed(0)
    net = CNSNet(ModelConfig(image_size=32, width=32, depth=1, heads=2, matching_layers=("self", "cross"), fine_width=8,
                             controller_width=32, controller_depth=1, anchors=2, refine=True, refine_width=8)).eval()
    img = torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8)
    truth = torch.tensor([[[0.7, 0.5], [1.5, 0.6], [float("nan")] * 2, [1.2, 1.4]]])
    with torch.no_grad():
        out = net(img, img.flip(-1), truth)
        S_ref, _ = true_score_matrix(out.refined_xy, out.grid)
        assert torch.allclose(out.scores, S_ref * torch.sigmoid(out.visibility_logit)[..., None], atol=1e-6)
        teach = net(img, img.flip(-1), truth, teacher=1.0)
        assert torch.allclose(teach.scores, true_score_matrix(truth, out.grid)[0], atol=1e-6)
