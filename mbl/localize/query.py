"""The query side, prepared once: turned north-up by its yaw prior, resized for the matcher, the canvas
corners a turn leaves black marked, and encoded."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoloftr.preprocess import resize_image

from ..matchers import Matcher
from .config import LocalizeConfig


@dataclass
class PreparedQuery:
    image: np.ndarray  # turned and resized, what the matcher sees
    A_inv: np.ndarray  # 3x3 affine from prepared to original query pixels
    valid: np.ndarray  # bool over `image`: where it shows the query (`query_valid_mask`)
    features: dict | None  # the matcher's query side (None on the per-pair path: recomputed per window)


def query_problem(image: np.ndarray, cfg: LocalizeConfig) -> str | None:
    """Why the query cannot be localized whatever the map (all shadow, featureless), or None."""
    shadow = float(np.mean(image <= cfg.shadow_intensity))
    if shadow >= cfg.query_max_shadow:
        return f"the query is all shadow ({100 * shadow:.0f}% of pixels at intensity <= {cfg.shadow_intensity})"
    if float(image.std()) < cfg.query_min_std:
        return f"the query is featureless (intensity std {image.std():.2f} < {cfg.query_min_std})"
    return None


def prepare(image: np.ndarray, yaw_prior_deg: float | None, m: Matcher, cfg: LocalizeConfig) -> PreparedQuery:
    """The query as `m` matches it against every window."""
    prepared, A = prepare_query(image, cfg.resize_long_side, yaw_prior_deg)
    valid = query_valid_mask(image.shape, A, prepared.shape)  # a turned query's black corners: False
    features = None if cfg.per_pair else m.encode_query(prepared)
    return PreparedQuery(prepared, np.linalg.inv(A), valid, features)


def prepare_query(image: np.ndarray, long_side: int, yaw_deg: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rotate a query to north-up (by its yaw prior) and resize it to `long_side` (map windows: no yaw).

    Returns the prepared image and the 3x3 affine from original to prepared pixel coordinates. A query
    with heading `yaw` (image top towards azimuth yaw, compass) turns clockwise by yaw; the canvas grows
    to hold the whole rotated image, at the scale of an unturned query (long_side / max(h, w): the scale
    the matcher expects), so a turned canvas is larger than long_side; its black corners are marked by
    `query_valid_mask`.
    """
    h, w = image.shape
    A = np.eye(3)
    img = image
    if yaw_deg:
        R = np.vstack([cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -float(yaw_deg), 1.0), [0, 0, 1]])
        corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float) @ R.T
        lo, hi = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
        R[:2, 2] -= lo
        size = np.ceil(hi - lo - 1e-6).astype(int) + 1  # (not one more on rounding noise: 90, 180 deg)
        img = cv2.warpAffine(image, R[:2], (int(size[0]), int(size[1])), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        A = R
    s = long_side / max(h, w)
    if s != 1.0:
        new = (max(8, int(round(img.shape[1] * s))), max(8, int(round(img.shape[0] * s))))
        sx, sy = new[0] / img.shape[1], new[1] / img.shape[0]
        img = resize_image(img, *new)
        # cv2.resize maps pixel centres: u' = (u + 0.5) s - 0.5
        A = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ A
    return img, A


def query_valid_mask(shape: tuple[int, int], A: np.ndarray, prepared_shape: tuple[int, int],
                     edge_px: int = 4) -> np.ndarray:
    """Where the prepared query (`prepare_query`: `shape` -> `prepared_shape` by `A`) shows the image: an
    all-ones image warped by A, eroded by `edge_px` prepared pixels from the black corners of a turned
    query (features there see the edge, not the ground); the canvas border itself is not eroded."""
    ones = np.ones(shape, np.uint8)
    valid = cv2.warpAffine(ones, A[:2], (int(prepared_shape[1]), int(prepared_shape[0])), flags=cv2.INTER_NEAREST,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if edge_px > 0 and not valid.all():
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * edge_px + 1, 2 * edge_px + 1))
        valid = cv2.erode(valid, disk)  # the default border value leaves the canvas border alone
    return valid.astype(bool)
