"""Classical, detector-based servo policies with OpenCV: the baselines the paper compares with.

Both start from the same matcher: keypoints and descriptors (SIFT, or ORB) of the desired
image are computed once per episode (``reset``) on the image upscaled (bilinear) to at least
256 px on its short side (detectors find few keypoints in 128 px images: 2x upscaling gives
~5x the ratio-test matches on the benchmark's images); every step detects on the current image,
matches with a brute-force k = 2 search and Lowe's ratio test, and rejects outliers with a
RANSAC essential matrix (``cv2.findEssentialMat`` with the real K, 1 px threshold). Keypoints
are moved +0.5 px into the project's pixel convention (docs/geometry.md).

- :class:`FeaturePBVS`: ``cv2.recoverPose`` gives (R, unit t) of the current camera in the
  desired frame (``T_des_cur``); the translation is scaled so that the median triangulated
  depth of the inliers in the desired view equals d* (the unit world scaled to metres), then
  PBVS.
- :class:`FeatureIBVS`: the point-feature law v = -L^+ (s - s*) on the inliers' normalised
  coordinates, with every depth approximated by d* and the interaction matrix the mean of
  L(s, d*) and L(s*, d*) (Malis's choice, which behaves better than either alone for large
  motions).

The policies take any :class:`KeypointMatcher` (``matcher=``): the learned-feature ones
(XFeat, which needs torch) are in :mod:`cnstrain.evaluate.learned` and reuse this pipeline.

When too few matches survive (``min_matches``), a policy returns zero velocity and sets
``last_failed``; the closed loop counts those steps, and an episode that never recovers fails
by the step limit.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry import make_pose, pbvs_velocity
from ..geometry.denormalize import triangulate_depths
from ..geometry.hybrid import point_interaction_matrix
from .policy import Observation

DETECTORS = ("sift", "orb")


class KeypointMatcher:
    """What the feature policies need of a matcher: ``set_desired(rgb)`` once an episode,
    ``match(rgb)`` each step (pixel coordinates [N, 2] of matched points in the current and the
    desired image, the project's pixel convention), and the RANSAC essential-matrix inliers
    (OpenCV), which every matcher shares. ``name`` prefixes the policy's (``NAME-pbvs``).
    Learned matchers live in cnstrain (they need torch): :mod:`cnstrain.evaluate.learned`."""

    name = "keypoints"
    ransac_px = 1.0

    def set_desired(self, rgb: np.ndarray) -> None:
        raise NotImplementedError

    def match(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def essential_inliers(self, p_c: np.ndarray, p_d: np.ndarray, K: np.ndarray):
        """(E, inlier mask) of x_d^T E x_c = 0, or (None, None) when RANSAC finds nothing."""
        if len(p_c) < 5:
            return None, None
        try:
            E, mask = cv2.findEssentialMat(p_c, p_d, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=self.ransac_px)
        except cv2.error:  # degenerate samples (e.g. all points nearly identical)
            return None, None
        if E is None or E.shape != (3, 3) or mask is None:  # several solutions come stacked: keep the first
            if E is not None and E.shape[0] > 3 and E.shape[1] == 3:
                E = E[:3]
            else:
                return None, None
        return E, mask.ravel().astype(bool)


class FeatureMatcher(KeypointMatcher):
    """SIFT or ORB keypoints and ratio-test matches."""

    def __init__(self, detector: str = "sift", ratio: float = 0.8, max_features: int = 2000,
                 ransac_px: float = 1.0, min_side: int = 256):
        if detector not in DETECTORS:
            raise ValueError(f"detector must be one of {DETECTORS}, got {detector!r}")
        self.name = self.detector_name = detector
        self.ratio = ratio
        self.ransac_px, self.min_side = ransac_px, min_side
        if detector == "sift":
            self.detector = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=0.02)
            self.norm = cv2.NORM_L2
        else:
            self.detector = cv2.ORB_create(nfeatures=max_features, edgeThreshold=15, patchSize=15, fastThreshold=10)
            self.norm = cv2.NORM_HAMMING
        self.matcher = cv2.BFMatcher(self.norm)
        self._des = None

    def detect(self, rgb: np.ndarray):
        grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        f = max(1, int(np.ceil(self.min_side / min(grey.shape))))
        if f > 1:
            grey = cv2.resize(grey, None, fx=f, fy=f, interpolation=cv2.INTER_LINEAR)
        kp, desc = self.detector.detectAndCompute(grey, None)
        # OpenCV pixel centres are at integers; ours at +0.5, and the upscaled image is f times ours.
        pts = (np.array([k.pt for k in kp], dtype=np.float64).reshape(-1, 2) + 0.5) / f
        return pts, desc

    def set_desired(self, rgb: np.ndarray) -> None:
        self._des = self.detect(rgb)

    def match(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test matches: pixel coordinates [N, 2] in the current and desired images."""
        pts_c, desc_c = self.detect(rgb)
        pts_d, desc_d = self._des
        if desc_c is None or desc_d is None or len(pts_c) < 2 or len(pts_d) < 2:
            return np.zeros((0, 2)), np.zeros((0, 2))
        ic, id_ = [], []
        for pair in self.matcher.knnMatch(desc_c, desc_d, k=2):
            if len(pair) == 2 and pair[0].distance < self.ratio * pair[1].distance:
                ic.append(pair[0].queryIdx)
                id_.append(pair[0].trainIdx)
        return pts_c[ic].reshape(-1, 2), pts_d[id_].reshape(-1, 2)


class _FeaturePolicy:
    uses_images = True

    def __init__(self, detector: str = "sift", min_matches: int = 8, matcher: KeypointMatcher | None = None,
                 **matcher_kw):
        self.matcher = FeatureMatcher(detector, **matcher_kw) if matcher is None else matcher
        self.min_matches = min_matches
        self.last_failed = False
        self.last_matches = 0

    def reset(self, obs: Observation) -> None:
        # RANSAC draws from OpenCV's global RNG: seed it per episode, so an episode's result
        # does not depend on which episodes a worker ran before.
        cv2.setRNGSeed(0)
        self.matcher.set_desired(obs.desired_rgb)
        self.last_failed = False

    def _fail(self) -> np.ndarray:
        self.last_failed = True
        return np.zeros(6)


class FeaturePBVS(_FeaturePolicy):
    """Matches -> essential matrix -> recoverPose -> scale from d* -> PBVS (gain 1)."""

    def __init__(self, detector: str = "sift", min_matches: int = 8, **kw):
        super().__init__(detector, min_matches, **kw)
        self.name = f"{self.matcher.name}-pbvs"

    def estimate_pose(self, obs: Observation) -> np.ndarray | None:
        """``T_des_cur`` in metres, or None without enough inliers."""
        p_c, p_d = self.matcher.match(obs.current_rgb)
        self.last_matches = len(p_c)
        if len(p_c) < self.min_matches:
            return None
        K = obs.K.K
        E, inl = self.matcher.essential_inliers(p_c, p_d, K)
        if E is None or inl.sum() < self.min_matches:
            return None
        try:
            n, R, t, pose_mask = cv2.recoverPose(E, p_c[inl], p_d[inl], K)
        except cv2.error:
            return None
        keep = pose_mask.ravel() > 0
        if n < self.min_matches // 2 or keep.sum() < 3:
            return None
        t = t.ravel()
        x_c = obs.K.normalized(p_c[inl][keep])
        x_d = obs.K.normalized(p_d[inl][keep])
        _, Z_d = triangulate_depths(R, t, x_c, x_d)
        Z_d = Z_d[Z_d > 0]
        if len(Z_d) == 0 or not np.isfinite(np.median(Z_d)):
            return None
        return make_pose(R, t * (obs.d_star / float(np.median(Z_d))))

    def act(self, obs: Observation) -> np.ndarray:
        self.last_failed = False
        T = self.estimate_pose(obs)
        if T is None:
            return self._fail()
        return pbvs_velocity(T)


class FeatureIBVS(_FeaturePolicy):
    """Matches -> RANSAC inliers -> v = -L^+ (s - s*) with L = (L(s, d*) + L(s*, d*)) / 2."""

    def __init__(self, detector: str = "sift", min_matches: int = 8, **kw):
        super().__init__(detector, min_matches, **kw)
        self.name = f"{self.matcher.name}-ibvs"

    def act(self, obs: Observation) -> np.ndarray:
        self.last_failed = False
        p_c, p_d = self.matcher.match(obs.current_rgb)
        self.last_matches = len(p_c)
        if len(p_c) < self.min_matches:
            return self._fail()
        _, inl = self.matcher.essential_inliers(p_c, p_d, obs.K.K)
        if inl is not None and inl.sum() >= self.min_matches:
            p_c, p_d = p_c[inl], p_d[inl]
        x_c, x_d = obs.K.normalized(p_c), obs.K.normalized(p_d)
        Z = obs.d_star
        L = np.concatenate([0.5 * (point_interaction_matrix(a[0], a[1], Z) + point_interaction_matrix(b[0], b[1], Z))
                            for a, b in zip(x_c, x_d)])
        e = (x_c - x_d).ravel()
        v = -np.linalg.pinv(L) @ e
        return v if np.all(np.isfinite(v)) else self._fail()


BASELINES = {
    "sift-pbvs": lambda: FeaturePBVS("sift"),
    "orb-pbvs": lambda: FeaturePBVS("orb"),
    "sift-ibvs": lambda: FeatureIBVS("sift"),
    "orb-ibvs": lambda: FeatureIBVS("orb"),
}
"""Classical baselines by benchmark name."""
