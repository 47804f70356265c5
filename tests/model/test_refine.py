"""The sub-patch refiner and its losses on cases whose answers are known in closed form."""

import math

import pytest
import torch

from cnstrain.losses import in_window, refine_errors, refine_loss, visibility_loss
from cnstrain.model import CNSNet
from cnstrain.model.config import ModelConfig
from cnstrain.model.matching import true_score_matrix
from cnstrain.model.network import ServoOutput
from cnstrain.model.refine import FineMatcher, argmax_centres, local_expectation
from cnstrain.model.rope import patch_positions


def test_crops_are_the_pixels_around_a_point_on_a_pixel_corner():
    torch.manual_seed(0)
    img = torch.randn(2, 3, 64, 64)
    m = FineMatcher(width=16, crop=8)
    xy = torch.tensor([[[1.0, 2.0], [2.5, 0.75]], [[3.0, 3.0], [0.25, 3.75]]])  # patch units of a 4 x 4 grid
    got = m.crops(img, xy, (4, 4))
    for b in range(2):
        for n in range(2):
            x, y = (xy[b, n] * 16).long().tolist()
            want = torch.zeros(3, 8, 8)  # zeros outside the image
            y0, x0 = y - 4, x - 4
            ys, xs = slice(max(y0, 0), min(y0 + 8, 64)), slice(max(x0, 0), min(x0 + 8, 64))
            want[:, ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0] = img[b, :, ys, xs]
            assert torch.allclose(got[b, n], want, atol=1e-5)


def test_an_untrained_refiner_returns_the_coarse_matches():
    m = FineMatcher(width=16, crop=16)
    img = torch.randn(1, 3, 32, 32)
    coarse = torch.tensor([[[0.5, 0.5], [1.2, 0.7], [0.9, 1.5], [1.5, 1.5]]])
    assert torch.equal(m(img, img, coarse, (2, 2)), coarse)


def test_local_expectation_is_the_mean_of_the_centres_near_the_argmax():
    grid = (3, 3)
    S = torch.zeros(1, 1, 9)
    S[0, 0, 4], S[0, 0, 5], S[0, 0, 0], S[0, 0, 2] = 0.5, 0.3, 0.1, 0.1  # argmax: centre patch (1.5, 1.5)
    got = local_expectation(S, grid)[0, 0]
    # All four are within one patch of (1.5, 1.5): 0.5 (1.5,1.5) + 0.3 (2.5,1.5) + 0.1 (0.5,0.5) + 0.1 (2.5,0.5).
    assert torch.allclose(got, torch.tensor([1.5 * 0.5 + 2.5 * 0.3 + 0.05 + 0.25, 0.75 + 0.45 + 0.05 + 0.05]))
    S2 = torch.zeros(1, 1, 9)
    S2[0, 0, 0], S2[0, 0, 8] = 0.6, 0.4  # the far one is out of the 3 x 3 window
    assert torch.allclose(local_expectation(S2, grid)[0, 0], torch.tensor([0.5, 0.5]))
    assert torch.allclose(argmax_centres(S2, grid)[0, 0], torch.tensor([0.5, 0.5]))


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
                             controller_width=32, controller_depth=1, anchors=2, refine=True, refine_width=8, refine_crop=16)).eval()
    img = torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8)
    truth = torch.tensor([[[0.7, 0.5], [1.5, 0.6], [float("nan")] * 2, [1.2, 1.4]]])
    with torch.no_grad():
        out = net(img, img.flip(-1), truth)
        S_ref, _ = true_score_matrix(out.refined_xy, out.grid)
        assert torch.allclose(out.scores, S_ref * torch.sigmoid(out.visibility_logit)[..., None], atol=1e-6)
        teach = net(img, img.flip(-1), truth, teacher=1.0)
        assert torch.allclose(teach.scores, true_score_matrix(truth, out.grid)[0], atol=1e-6)


def test_certainty_loss_is_binary_cross_entropy_against_in_reach():
    """Patch 0: seen, coarse match (argmax centre 0.5, 0.5) within a patch of the truth: in
    reach; patch 1: seen but two patches away; patch 2: not seen."""
    from cnstrain.losses import certainty_loss
    truth = torch.tensor([[[0.9, 0.4], [2.5, 0.5], [float("nan")] * 2]])
    S = torch.zeros(1, 3, 9)
    S[0, :, 0] = 1.0  # every row's argmax: desired patch 0, centre (0.5, 0.5)
    logits = torch.tensor([[1.5, -0.5, 2.0]])
    out = ServoOutput(torch.zeros(1), torch.zeros(1, 6), S, torch.ones(1, 3), (3, 3), None, torch.zeros(1, 3, 2),
                      torch.zeros(1, 3), logits)
    sig = lambda z: 1 / (1 + math.exp(-z))
    want = -(math.log(sig(1.5)) + math.log(1 - sig(-0.5)) + math.log(1 - sig(2.0))) / 3
    assert float(certainty_loss(out, truth)) == pytest.approx(want, rel=1e-6)


def test_the_controller_weighs_refined_matches_by_their_certainty():
    """With match_certainty the controller's S rows are weighted by sigmoid(certainty), not by
    the visibility; the refiner's offsets are unchanged by adding the head."""
    torch.manual_seed(0)
    kw = dict(image_size=32, width=32, depth=1, heads=2, matching_layers=("self", "cross"), fine_width=8,
              controller_width=32, controller_depth=1, anchors=2, refine=True, refine_width=8, refine_crop=16)
    net = CNSNet(ModelConfig(match_certainty=True, **kw)).eval()
    torch.nn.init.normal_(net.refiner.net[-1].weight, std=0.1)
    img = torch.randint(0, 255, (1, 3, 32, 32), dtype=torch.uint8)
    with torch.no_grad():
        out = net(img, img.flip(-1))
        S_ref, _ = true_score_matrix(out.refined_xy, out.grid)
        assert torch.allclose(out.scores, S_ref * torch.sigmoid(out.certainty_logit)[..., None], atol=1e-6)
        plain = CNSNet(ModelConfig(**kw)).eval()
        plain.load_state_dict({k: v for k, v in net.state_dict().items() if not k.startswith("certainty.")})
        assert torch.equal(plain(img, img.flip(-1)).refined_xy, out.refined_xy)


def test_match_certainty_needs_the_refiner():
    with pytest.raises(ValueError, match="match_certainty needs refine"):
        ModelConfig(match_certainty=True)


def _similarity(theta_deg: float, zoom: float) -> torch.Tensor:
    c, s = math.cos(math.radians(theta_deg)) * zoom, math.sin(math.radians(theta_deg)) * zoom
    return torch.tensor([[c, -s], [s, c]])


def test_fit_similarity_recovers_rotation_and_zoom_despite_outliers_and_unseen_points():
    from cnstrain.model.refine import fit_similarity
    from cnstrain.model.rope import patch_positions

    g = torch.Generator().manual_seed(0)
    src = patch_positions(8, 8)[None]  # [1, 64, 2]
    A = _similarity(30.0, 1.2)
    dst = src @ A.T + torch.tensor([0.3, -0.2])
    dst[0, :6] = torch.rand(6, 2, generator=g) * 8  # six wrong matches
    dst[0, 6:10] = float("nan")  # four unseen patches
    got = fit_similarity(src, dst)[0]
    assert torch.allclose(got, A, atol=1e-2)
    plain = fit_similarity(src, dst, iterations=1)[0]  # one pass: plain least squares, pulled by the outliers
    assert (plain - A).abs().max() > 2 * (got - A).abs().max()
    # Zoom clamped to [0.5, 2]; no weight at all gives the identity.
    big = fit_similarity(src, src @ _similarity(10.0, 3.0).T)[0]
    assert torch.allclose(big, _similarity(10.0, 2.0), atol=1e-5)
    assert torch.equal(fit_similarity(src, dst, torch.zeros(1, 64))[0], torch.eye(2))


def test_aligned_crops_turn_with_the_sampling_frame():
    """With A a quarter turn the crop at a pixel corner is the plain crop turned: exact pixels."""
    torch.manual_seed(0)
    img = torch.randn(1, 3, 64, 64)
    m = FineMatcher(width=16, crop=8)
    xy = torch.tensor([[[2.0, 1.5]]])  # on a pixel corner of a 4 x 4 grid of 16 px patches
    plain = m.crops(img, xy, (4, 4))[0, 0]
    assert torch.equal(m.crops(img, xy, (4, 4), torch.eye(2)[None]), m.crops(img, xy, (4, 4)))
    turned = m.crops(img, xy, (4, 4), _similarity(90.0, 1.0)[None].round())[0, 0]
    assert torch.allclose(turned, plain.flip(-1).transpose(-1, -2), atol=1e-5)


def test_an_aligned_refiner_is_equivariant_to_turning_the_desired_image():
    """Desired = current turned a quarter (a known map of every point): at the true matches the
    aligned crops show the same pixels as a current-current pair, so the refiner's offset is that
    pair's offset turned into the desired image's frame."""
    torch.manual_seed(0)
    cur = torch.randn(1, 3, 64, 64)
    des = torch.rot90(cur, 1, dims=(-2, -1))  # des[i, j] = cur[j, W - 1 - i]: (x, y) -> (y, W - x)
    m = FineMatcher(width=16, crop=16, align=True)
    torch.nn.init.normal_(m.net[-1].weight, std=0.1)  # a head that does not start at zero
    from cnstrain.model.rope import patch_positions

    src = patch_positions(4, 4)[None]  # [1, 16, 2] patch centres, patch units
    A = torch.tensor([[0.0, 1.0], [-1.0, 0.0]])
    true = src @ A.T + torch.tensor([0.0, 4.0])
    with torch.no_grad():
        turned = m(cur, des, true, (4, 4)) - true
        same = m(cur, cur, src, (4, 4)) - src
    assert same.abs().max() > 1e-3
    assert torch.allclose(turned, same @ A.T, atol=1e-4)
    m.align = False  # without alignment the crops differ and so do the offsets
    with torch.no_grad():
        assert not torch.allclose(m(cur, des, true, (4, 4)) - true, same @ A.T, atol=1e-2)


def test_refine_align_needs_the_refiner():
    with pytest.raises(ValueError, match="refine_align needs refine"):
        ModelConfig(refine_align=True)
    with pytest.raises(ValueError, match="refine_align must be true or false"):
        ModelConfig(refine=True, refine_align=1)


def test_rotation_search_makes_the_matches_equivariant_to_quarter_turns_of_the_desired_image():
    """With the quarter-turn search (and no preference for the given orientation: margin 0) the
    network sees the same four candidates whether or not the desired image was turned first, so
    it keeps the same one: S re-indexed by the turn's patch permutation, and (with refine_align)
    the refined matches mapped by the turn's point map. With an unbeatable margin it is the
    network without the search."""
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"), anchors=4,
                      fine_width=8, controller_width=32, controller_depth=1, refine=True, refine_width=8,
                      refine_crop=16, refine_align=True, rotation_search=True)
    net = CNSNet(cfg).eval()
    net.TURN_MARGIN = 0.0
    torch.nn.init.normal_(net.refiner.net[-1].weight, std=0.1)
    cur = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    des = torch.roll(cur, shifts=(5, -3), dims=(-2, -1))
    turned = torch.rot90(des, 1, dims=(-2, -1))  # (x, y) -> (y, 4 - x) in patch units
    with torch.no_grad():
        a, b = net(cur, des), net(cur, turned)
    perm = torch.rot90(torch.arange(16).view(4, 4), 1).flatten()  # own patch at each turned position
    assert torch.allclose(b.log_scores[..., torch.argsort(perm)], a.log_scores, atol=1e-4)
    want = torch.stack([a.refined_xy[..., 1], 4 - a.refined_xy[..., 0]], dim=-1)
    assert torch.allclose(b.refined_xy, want, atol=1e-3)
    plain = CNSNet(ModelConfig(**{**cfg.to_dict(), "rotation_search": False}))
    plain.load_state_dict(net.state_dict())
    with torch.no_grad():
        c = plain.eval()(cur, turned)
    assert not torch.allclose(c.refined_xy, want, atol=1e-2)
    net.TURN_MARGIN = 1e9
    with torch.no_grad():
        d = net(cur, turned)
    assert torch.allclose(d.log_scores, c.log_scores, atol=1e-5) and torch.allclose(d.refined_xy, c.refined_xy, atol=1e-5)
    with pytest.raises(ValueError, match="square patch grid"):
        net(torch.zeros(1, 3, 64, 32, dtype=torch.uint8), torch.zeros(1, 3, 64, 32, dtype=torch.uint8))


def textured(size: int = 128, seed: int = 0):
    """A uint8 RGB image with texture at every scale (blurred noise at three scales)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float64)
    for sigma, amp in ((1.5, 60.0), (4.0, 80.0), (10.0, 90.0)):
        img += amp * cv2.GaussianBlur(rng.standard_normal((size, size)), (0, 0), sigma) * sigma
    img = np.clip(128 + img, 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def test_lucas_kanade_polish_recovers_a_known_similarity_to_a_fraction_of_a_pixel():
    """The desired image is the current one under a known similarity (20 deg, zoom 1.1, a
    sub-pixel shift), so the true landing point of every patch centre is known in closed form;
    matches started up to 5 px off are brought within a fraction of a pixel, and none is moved
    beyond the reach."""
    import cv2
    import numpy as np

    from cnstrain.model.refine import lucas_kanade_polish
    from cnstrain.model.rope import patch_positions

    cur = textured()
    th, s, t = math.radians(20.0), 1.1, np.array([3.3, -2.7])
    A = s * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    c = np.array([63.5, 63.5])  # turn about the image centre (OpenCV pixel coordinates)
    M = np.concatenate([A, (c - A @ c + t)[:, None]], axis=1)
    des = cv2.warpAffine(cur, M, (128, 128), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    grid = (8, 8)
    p = patch_positions(*grid).double().numpy() * 16 - 0.5  # current patch centres, OpenCV pixels
    truth = torch.from_numpy(((p @ M[:, :2].T + M[:, 2]) + 0.5) / 16).float()[None]  # desired patch units
    inside = ((truth > 0.6) & (truth < 7.4)).all(dim=-1)[0]  # windows wholly inside the image
    rng = np.random.default_rng(1)
    start = truth + torch.from_numpy(rng.uniform(-5, 5, truth.shape) / 16).float()
    to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1)[None]  # noqa: E731
    got = lucas_kanade_polish(to_t(cur), to_t(des), start, grid)
    before = ((start - truth).norm(dim=-1) * 16)[0, inside]
    after = ((got - truth).norm(dim=-1) * 16)[0, inside]
    assert before.median() > 2.5
    assert after.median() < 0.3 and after.max() < 1.0, after
    assert ((got - start).abs() <= 1.0 + 1e-5).all()
    # A reach of a hundredth of a patch leaves every match within it.
    tight = lucas_kanade_polish(to_t(cur), to_t(des), start, grid, reach=0.01)
    assert ((tight - start).abs() <= 0.01 + 1e-5).all()
    # The same on float images and a batch of two (the second pair: identical images, exact matches stay put).
    both = lucas_kanade_polish(torch.cat([to_t(cur), to_t(cur)]).float(), torch.cat([to_t(des), to_t(cur)]).float(),
                               torch.cat([start, patch_positions(*grid)[None]]), grid)
    assert torch.allclose(both[0], got[0], atol=1e-4)
    assert (both[1] - patch_positions(*grid)).abs().max() < 0.01


def polishing_net(**keys):
    """A small seeded refined-match network with the "error" head and ``refine_lk`` (plus
    ``keys``), and a textured 64 px pair shifted by (3, -2) px: (config, net, current, desired)."""
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=64, width=32, depth=1, heads=2, matching_layers=("self", "cross"), fine_width=8,
                      controller_width=32, controller_depth=1, anchors=2, refine=True, refine_width=8, refine_crop=16,
                      controller_head="error", refine_lk=True, **keys)
    cur = torch.from_numpy(textured(64, seed=3)).permute(2, 0, 1)[None]
    return cfg, CNSNet(cfg).eval(), cur, torch.roll(cur, shifts=(3, -2), dims=(-2, -1))


def test_the_controller_reads_the_polished_matches_with_refine_lk():
    """With model.refine_lk the network's polished matches are lucas_kanade_polish of its refined
    ones (weighted by the visibility it gives them), and its velocity is the controller's on them."""
    from cnstrain.model.refine import lucas_kanade_polish

    cfg, net, cur, des = polishing_net()
    with torch.no_grad():
        out = net(cur, des)
        w = torch.sigmoid(out.visibility_logit)
        assert torch.equal(out.polished_xy, lucas_kanade_polish(cur, des, out.refined_xy, out.grid, w))
        assert not torch.allclose(out.polished_xy, out.refined_xy)
        _, direction = net.control(cur, des, out.polished_xy, w)
        assert torch.allclose(out.direction, direction, atol=1e-6)
        plain = CNSNet(ModelConfig(**{**cfg.to_dict(), "refine_lk": False}))
        plain.load_state_dict(net.state_dict())
        p = plain.eval()(cur, des)
        assert p.polished_xy is None and torch.equal(p.refined_xy, out.refined_xy)
    with pytest.raises(ValueError, match="refine_lk needs refine"):
        ModelConfig(refine_lk=True)
    with pytest.raises(ValueError, match="refine_lk must be true or false"):
        ModelConfig(refine=True, refine_lk="yes")


def a_perspective_homography():
    """A homography with zoom, turn, shift and a perspective tilt, in OpenCV pixel coordinates
    of a 128 px image (about what a few degrees of out-of-plane camera rotation give)."""
    import numpy as np

    th = math.radians(12.0)
    c = np.array([63.5, 63.5])
    A = 1.08 * np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    H = np.eye(3)
    H[:2, :2], H[:2, 2] = A, c - A @ c + np.array([2.6, -1.9])
    P = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [6e-4, -4e-4, 1.0]])
    T = np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, 1.0]])
    H = H @ np.linalg.inv(T) @ P @ T  # the tilt about the image centre
    return H / H[2, 2]


def test_fit_homography_recovers_a_known_homography_despite_outliers():
    """Exact correspondences of a known homography: recovered to 1e-6 px with the outliers'
    weights at zero, to a fraction of a pixel on the inliers with outliers weighted like them,
    and no fit from fewer than four weighted points."""
    import numpy as np

    from cnstrain.model.refine import apply_homography, fit_homography

    H = a_perspective_homography()
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 127, (64, 2))
    dst = apply_homography(H, src)
    bad = np.zeros(64, bool)
    bad[rng.choice(64, 10, replace=False)] = True
    noisy = dst.copy()
    noisy[bad] += rng.choice([-1.0, 1.0], (10, 2)) * rng.uniform(15, 30, (10, 2))
    exact = fit_homography(src, noisy, (~bad).astype(float))
    assert np.abs(apply_homography(exact, src) - dst).max() < 1e-6
    robust = fit_homography(src, noisy, np.ones(64))
    assert np.linalg.norm(apply_homography(robust, src[~bad]) - dst[~bad], axis=1).max() < 0.5
    plain = fit_homography(src, noisy, np.ones(64), scales=())  # no reweighting: the outliers pull it
    assert np.linalg.norm(apply_homography(plain, src[~bad]) - dst[~bad], axis=1).max() > 1.0
    assert fit_homography(src, dst, (np.arange(64) < 3).astype(float)) is None


def plane_pair():
    """A textured current image and the desired one it becomes under a known perspective
    homography H (desired(H x) = current(x)): (cur, des, H, the true landing points [1, 64, 2]
    of the 8 x 8 patch centres in desired patch units)."""
    import cv2

    from cnstrain.model.refine import apply_homography
    from cnstrain.model.rope import patch_positions

    cur = textured(seed=4)
    H = a_perspective_homography()
    des = cv2.warpPerspective(cur, H, (128, 128), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    p = patch_positions(8, 8).double().numpy() * 16 - 0.5
    return cur, des, H, torch.from_numpy((apply_homography(H, p) + 0.5) / 16).float()[None]


def test_plane_polish_recovers_a_plane_homography_from_matches_a_period_off():
    """The desired image is the current one under a known perspective homography (a textured
    plane seen from a second pose), so every patch centre's landing point is known in closed
    form. Matches started 5 px off, and a quarter of them 20 px off with low confidence (a
    repetitive texture's wrong period), are all brought within a fraction of a pixel, and the
    alignment's coefficient says the pair aligned."""
    import numpy as np

    from cnstrain.model.refine import PLANE_MIN_CC, plane_polish

    cur, des, H, truth = plane_pair()
    grid = (8, 8)
    rng = np.random.default_rng(2)
    start = truth + torch.from_numpy(rng.uniform(-5, 5, truth.shape) / 16).float()
    off = torch.from_numpy(rng.random(64) < 0.25)
    start[0, off] += torch.tensor([20.0, 0.0]) / 16
    confidence = torch.where(off, 0.1, 0.9)[None]
    inside = ((truth > 0.6) & (truth < 7.4)).all(dim=-1)[0]
    to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1)[None]  # noqa: E731
    got, cc = plane_polish(to_t(cur), to_t(des), start, grid, torch.ones(1, 64), confidence)
    assert float(cc[0]) > max(PLANE_MIN_CC, 0.9)
    err = ((got - truth).norm(dim=-1) * 16)[0]
    assert err[inside].median() < 0.3 and err[inside].max() < 1.0, err
    assert ((start - truth).norm(dim=-1) * 16)[0, off & inside].min() > 14.0


def test_plane_polish_from_a_warm_start_lands_on_the_plane_and_a_bad_start_changes_nothing():
    """model.track_plane: ECC started from a homography near the true one (the previous step's,
    a few pixels off) on the image alone brings every patch within a fraction of a pixel of its
    closed-form landing point with matches far worse than a period off, and returns the plane's
    homography; a start that does not align (a wrong one) leaves the result exactly that of no
    start. A pair that takes the similarity fallback returns no homography (NaN)."""
    import numpy as np

    from cnstrain.model.refine import PLANE_MIN_CC, apply_homography, plane_polish

    cur, des, H, truth = plane_pair()
    grid = (8, 8)
    inside = ((truth > 0.6) & (truth < 7.4)).all(dim=-1)[0]
    to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1)[None]  # noqa: E731
    nudge = np.array([[1.0, 0.01, 3.0], [-0.01, 1.0, -2.0], [0.0, 0.0, 1.0]])  # 2-4 px off
    warm = torch.from_numpy(nudge @ H)[None]
    rng = np.random.default_rng(5)
    bad_matches = truth + torch.from_numpy(rng.uniform(-1.5, 1.5, truth.shape)).float()  # +-24 px
    got, cc, maps = plane_polish(to_t(cur), to_t(des), bad_matches, grid, starts=warm, return_maps=True)
    assert float(cc[0]) > max(PLANE_MIN_CC, 0.9)
    err = ((got - truth).norm(dim=-1) * 16)[0]
    assert err[inside].median() < 0.3 and err[inside].max() < 1.0, err
    corners = np.array([[0.0, 0.0], [127.0, 0.0], [0.0, 127.0], [127.0, 127.0]])
    assert np.abs(apply_homography(maps[0].numpy(), corners) - apply_homography(H, corners)).max() < 0.5
    # a start that does not align: exactly the cold result
    start = truth + torch.from_numpy(rng.uniform(-4, 4, truth.shape) / 16).float()
    wrong = torch.from_numpy(np.array([[0.0, -1.0, 127.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))[None]  # a quarter turn
    cold = plane_polish(to_t(cur), to_t(des), start, grid, return_maps=True)
    hot = plane_polish(to_t(cur), to_t(des), start, grid, starts=wrong, return_maps=True)
    for a, b in zip(cold, hot):
        assert torch.equal(torch.nan_to_num(a, nan=-7.0), torch.nan_to_num(b, nan=-7.0))
    # unrelated images: the fallback, and no homography
    other = textured(seed=9)
    _, cc2, maps2 = plane_polish(to_t(cur), to_t(other), start, grid, return_maps=True)
    assert float(cc2[0]) < PLANE_MIN_CC and torch.isnan(maps2).all()


def test_plane_polish_falls_back_to_the_similarity_polish_where_the_images_do_not_align():
    """Two unrelated images do not align (coefficient below PLANE_MIN_CC): the pair gets exactly
    lucas_kanade_polish's matches, while an aligning pair in the same batch does not."""
    from cnstrain.model.refine import PLANE_MIN_CC, lucas_kanade_polish, plane_polish
    from cnstrain.model.rope import patch_positions

    to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1)[None]  # noqa: E731
    cur = torch.cat([to_t(textured(seed=5)), to_t(textured(seed=5))])
    des = torch.cat([to_t(textured(seed=6)), torch.roll(to_t(textured(seed=5)), shifts=(2, -3), dims=(-2, -1))])
    grid = (8, 8)
    xy = patch_positions(*grid)[None].repeat(2, 1, 1) + 0.1
    w = torch.full((2, 64), 0.8)
    got, cc = plane_polish(cur, des, xy, grid, w, torch.full((2, 64), 0.5))
    assert float(cc[0]) < PLANE_MIN_CC < float(cc[1])
    assert torch.equal(got[0], lucas_kanade_polish(cur[:1], des[:1], xy[:1], grid, w[:1])[0])
    shifted = patch_positions(*grid) + torch.tensor([-3.0, 2.0]) / 16
    inner = ((shifted > 1.0) & (shifted < 7.0)).all(dim=-1)
    assert ((got[1] - shifted).norm(dim=-1)[inner] * 16).max() < 0.3


def test_the_controller_reads_the_plane_polished_matches_with_refine_plane():
    """With model.refine_plane the network's polished matches are plane_polish of its refined
    ones (weighted by visibility and confidence), and its velocity is the controller's on them;
    the key needs refine_lk."""
    from cnstrain.model.refine import plane_polish

    _, net, cur, des = polishing_net(refine_plane=True)
    with torch.no_grad():
        out = net(cur, des)
        w = torch.sigmoid(out.visibility_logit)
        assert torch.equal(out.polished_xy, plane_polish(cur, des, out.refined_xy, out.grid, w, out.confidence)[0])
        _, direction = net.control(cur, des, out.polished_xy, w)
        assert torch.allclose(out.direction, direction, atol=1e-6)
    with pytest.raises(ValueError, match="refine_plane needs refine_lk"):
        ModelConfig(refine=True, refine_plane=True)
    with pytest.raises(ValueError, match="refine_plane must be true or false"):
        ModelConfig(refine=True, refine_lk=True, refine_plane=1)


def test_plane_polish_aligns_a_fine_texture_that_the_pyramid_loses():
    """A texture of one-pixel grain, shifted by a pixel: ECC's coarse pyramid levels see only
    blur and fail; the image alone aligns, so the pair is still polished on the plane."""
    import cv2
    import numpy as np

    from cnstrain.model.refine import PLANE_MIN_CC, ecc_homography, plane_polish
    from cnstrain.model.rope import patch_positions

    rng = np.random.default_rng(0)
    grey = np.clip(128 + 100 * cv2.GaussianBlur(rng.standard_normal((128, 128)), (0, 0), 1.0), 0, 255).astype(np.uint8)
    H = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, -1.0], [0.0, 0.0, 1.0]])
    moved = cv2.warpPerspective(grey, H, (128, 128), flags=cv2.INTER_CUBIC)
    assert ecc_homography(grey, moved, np.eye(3))[1] < PLANE_MIN_CC < ecc_homography(grey, moved, np.eye(3), levels=0)[1]
    to_t = lambda im: torch.from_numpy(np.repeat(im[..., None], 3, axis=2)).permute(2, 0, 1)[None]  # noqa: E731
    grid = (8, 8)
    truth = patch_positions(*grid)[None] + torch.tensor([1.0, -1.0]) / 16
    got, cc = plane_polish(to_t(grey), to_t(moved), patch_positions(*grid)[None], grid)
    assert float(cc[0]) > 0.9
    inner = ((truth > 1.0) & (truth < 7.0)).all(dim=-1)
    assert ((got - truth).norm(dim=-1)[inner] * 16).max() < 0.2


def test_plane_polish_leaves_patches_that_land_outside_the_desired_image_to_the_similarity_polish():
    """Under a 2.2x zoom the outer patch centres land outside the desired image: those more than
    PLANE_MARGIN patches out keep lucas_kanade_polish's matches (the plane would send them
    anywhere beyond its horizon), the others are placed on the plane. (The rule reads the
    tracked point, within one patch of the plane's, i.e. 2.2 patches of the truth here.)"""
    import cv2
    import numpy as np

    from cnstrain.model.refine import PLANE_MARGIN, apply_homography, lucas_kanade_polish, plane_polish
    from cnstrain.model.rope import patch_positions

    cur = textured(seed=7)
    c = 63.5
    z = 2.2
    H = np.array([[z, 0.0, c - z * c], [0.0, z, c - z * c], [0.0, 0.0, 1.0]])
    des = cv2.warpPerspective(cur, H, (128, 128), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    grid = (8, 8)
    p = patch_positions(*grid).double().numpy() * 16 - 0.5
    truth = torch.from_numpy((apply_homography(H, p) + 0.5) / 16).float()[None]
    start = truth.clamp(0.2, 7.8)  # what a matcher gives: inside the image
    to_t = lambda im: torch.from_numpy(im).permute(2, 0, 1)[None]  # noqa: E731
    seen = ((truth > 0) & (truth < 8)).all(dim=-1).float()  # the visibility a matcher would give
    got, cc = plane_polish(to_t(cur), to_t(des), start, grid, seen, torch.ones(1, 64))
    out = ((truth < -PLANE_MARGIN - z) | (truth > 8 + PLANE_MARGIN + z)).any(dim=-1)[0]
    assert 0 < int(out.sum()) < 64 and float(cc[0]) > 0.9
    lk = lucas_kanade_polish(to_t(cur), to_t(des), start, grid, seen)
    assert torch.equal(got[0, out], lk[0, out])
    inner = ((truth > 1.0) & (truth < 7.0)).all(dim=-1)[0]
    assert ((got - truth).norm(dim=-1)[0, inner] * 16).max() < 0.3


@pytest.mark.parametrize("size, grid, crop", [(128, (8, 8), 40), (64, (4, 4), 8), (64, (4, 4), 20)])
def test_crops_at_pixel_centres_are_read_by_indexing_bit_for_bit_as_grid_sampling_gives_them(size, grid, crop):
    """The current image's crops around the patch centres (an even crop at even pixel positions:
    every sample at a pixel centre) come from indexing (refine.pixel_crops); a frame given as the
    identity takes the grid-sampling path: the two are equal, zeros outside the image included,
    and so is the layout. Crops whose points are not on whole pixels are still grid-sampled."""
    from cnstrain.model.refine import pixel_crops

    torch.manual_seed(0)
    img = torch.randn(2, 3, size, size)
    m = FineMatcher(width=16, crop=crop)
    src = patch_positions(*grid).expand(2, -1, -1)
    eye = torch.eye(2).expand(2, 2, 2)
    fast, slow = m.crops(img, src, grid), m.crops(img, src, grid, eye)
    assert torch.equal(fast, slow) and fast.stride() == slow.stride()
    # whole-pixel corners anywhere, off the image too
    px = size / grid[0]
    corner = torch.randint(-crop - 3, size + 3, (2, 5, 2))
    xy = (corner.float() + crop / 2.0) / px
    assert torch.equal(m.crops(img, xy, grid), m.crops(img, xy, grid, eye))
    assert torch.equal(pixel_crops(img, corner, crop), m.crops(img, xy, grid, eye))
    off = xy + 0.3 / px  # between pixel centres: bilinear
    assert not torch.equal(m.crops(img, off, grid), m.crops(img, xy, grid))
