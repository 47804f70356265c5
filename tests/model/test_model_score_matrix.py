"""The score matrix and the dual-softmax confidence against cnsdata's numpy implementation."""

import math

import numpy as np
import torch

from cnsdata.geometry import dual_softmax_confidence
from cnstrain.model.matching import score_matrix


def test_matches_numpy_dual_softmax():
    gen = torch.Generator().manual_seed(0)
    f_cur = torch.randn(2, 12, 16, dtype=torch.float64, generator=gen)
    f_des = torch.randn(2, 20, 16, dtype=torch.float64, generator=gen)
    T = 0.5
    S, conf = score_matrix(f_cur.float(), f_des.float(), temperature=T)
    assert S.shape == (2, 12, 20) and conf.shape == (2, 12)
    for b in range(2):
        logits = (f_cur[b] @ f_des[b].T).numpy() / (math.sqrt(16) * T)
        e = np.exp(logits - logits.max(1, keepdims=True))
        np.testing.assert_allclose(S[b].numpy(), e / e.sum(1, keepdims=True), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(conf[b].numpy(), dual_softmax_confidence(logits), rtol=1e-4, atol=1e-6)


def test_fp32_under_autocast():
    f = torch.randn(1, 8, 16).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        S, conf = score_matrix(f, f)
    assert S.dtype == torch.float32 and conf.dtype == torch.float32
