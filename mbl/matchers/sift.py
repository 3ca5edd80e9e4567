"""SIFT + ratio test (OpenCV): the paper's classical baseline, no weights."""

from __future__ import annotations

import cv2
import numpy as np

from martian_cli.errors import UserError

from .base import Features, Matcher, Matches


class SiftMatcher(Matcher):
    """OpenCV SIFT with Lowe's ratio test.

    The confidence of a match is a ratio-test score, 1 - ratio / max_ratio: 1 for a nearest neighbour far
    closer than the second, 0 at the ratio-test limit, so the localizer's confidence threshold works on it.
    """

    name = "sift"

    def __init__(self, weights: str | None = None, max_ratio: float = 0.8, max_features: int = 4000):
        if weights is not None:
            raise UserError("--weights is for loftr/geoloftr; sift uses no weights")
        self.max_ratio = max_ratio
        self.max_features = max_features
        self._sift = cv2.SIFT_create(nfeatures=max_features)
        self._bf = cv2.BFMatcher(cv2.NORM_L2)

    def identity(self) -> str:
        return f"sift:cv{cv2.__version__}:n{self.max_features}"

    def _features(self, image: np.ndarray) -> Features:
        kps, desc = self._sift.detectAndCompute(image, None)
        if desc is None:
            return {"kpts": np.zeros((0, 2), np.float32), "desc": np.zeros((0, 128), np.float32)}
        return {"kpts": np.array([k.pt for k in kps], np.float32).reshape(-1, 2), "desc": desc}

    def encode_query(self, image: np.ndarray) -> Features:
        return self._features(image)

    def encode_window(self, image: np.ndarray, depth_norm: np.ndarray | None = None) -> Features:
        return self._features(image)

    def match_features(self, query: Features, window: Features) -> Matches:
        if len(query["desc"]) < 2 or len(window["desc"]) < 2:
            return Matches.empty()
        knn = self._bf.knnMatch(np.asarray(query["desc"], np.float32), np.asarray(window["desc"], np.float32), k=2)
        pairs = np.array([(m.queryIdx, m.trainIdx, m.distance, n.distance) for m, n in knn if n.distance > 0])
        if len(pairs) == 0:
            return Matches.empty()
        ratio = pairs[:, 2] / pairs[:, 3]
        keep = ratio < self.max_ratio
        qi, wi = pairs[keep, 0].astype(int), pairs[keep, 1].astype(int)
        conf = 1.0 - ratio[keep] / self.max_ratio
        return Matches(np.asarray(query["kpts"])[qi].astype(np.float64),
                       np.asarray(window["kpts"])[wi].astype(np.float64), conf)
