"""Geometry of a triplet: sun offsets between a query and a map, the query footprint and a window's
overlap with it, and the query's camera and depth at the triplet size.

Overlap, as labelled and as filtered on: the fraction of the window's ground area (map x, y) that
lies inside the query footprint, the polygon traced on the true surface by the query image border
(border pixels back-projected with the query's true depth and pose). A window inside the footprint
has overlap 1; training wants every window largely covered, so its cells mostly have a match.
"""

from __future__ import annotations

import numpy as np

from martian_cli.errors import UserError
from martian_cli.frames import PinholeCamera

BORDER_STEP_PX = 8  # spacing of the footprint polygon's vertices along the query border


def sun_offset(query_sun: tuple[float, float], map_sun: tuple[float, float]) -> tuple[float, float]:
    """Map sun minus query sun: (elevation difference, azimuth difference wrapped to [-180, 180))."""
    d_el = map_sun[0] - query_sun[0]
    d_az = (map_sun[1] - query_sun[1] + 180.0) % 360.0 - 180.0
    return d_el, d_az


def parse_sun_offsets(text: str | None) -> tuple[tuple[float, float], tuple[float, float]]:
    """'ELMIN:ELMAX,AZMIN:AZMAX' (degrees; AZ bounds the absolute azimuth offset) -> ranges."""
    if text is None or text == "":
        return (-180.0, 180.0), (0.0, 180.0)
    try:
        el, az = text.split(",")
        el_r = tuple(float(v) for v in el.split(":"))
        az_r = tuple(float(v) for v in az.split(":"))
        assert len(el_r) == 2 and len(az_r) == 2
    except (ValueError, AssertionError):
        raise UserError(f"--sun-offsets {text!r}: expected ELMIN:ELMAX,AZMIN:AZMAX in degrees, e.g. -10:60,0:90") from None
    if el_r[0] > el_r[1] or az_r[0] > az_r[1]:
        raise UserError(f"--sun-offsets {text!r}: each range must be MIN:MAX with MIN <= MAX")
    if not 0.0 <= az_r[0] <= az_r[1] <= 180.0:  # |dAZ|: 0 (the same side) to 180 (the opposite one)
        raise UserError(f"--sun-offsets {text!r}: the AZ bounds are of the absolute azimuth offset, within 0..180")
    return el_r, az_r


def _clip_half(poly: np.ndarray, axis: int, bound: float, keep_below: bool) -> np.ndarray:
    """Sutherland-Hodgman step: keep the part of a polygon on one side of x[axis] = bound."""
    if len(poly) == 0:
        return poly
    nxt = np.roll(poly, -1, axis=0)
    s_p = bound - poly[:, axis] if keep_below else poly[:, axis] - bound
    s_q = np.roll(s_p, -1)
    in_p, in_q = s_p >= 0, s_q >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(in_p != in_q, s_p / (s_p - s_q), 0.0)
    cross = poly + (nxt - poly) * t[:, None]
    first = np.where((in_p & in_q)[:, None], nxt, cross)
    pts = np.stack([first, nxt], axis=1).reshape(-1, 2)
    keep = np.stack([in_p | in_q, ~in_p & in_q], axis=1).reshape(-1)
    return pts[keep]


def polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def overlap_fraction(footprint: np.ndarray, rect: tuple[float, float, float, float]) -> float:
    """Fraction of the rectangle (xmin, ymin, xmax, ymax) inside the footprint polygon (N, 2)."""
    xmin, ymin, xmax, ymax = rect
    poly = np.asarray(footprint, dtype=np.float64)
    for axis, bound, below in ((0, xmin, False), (0, xmax, True), (1, ymin, False), (1, ymax, True)):
        poly = _clip_half(poly, axis, bound, below)
    return polygon_area(poly) / ((xmax - xmin) * (ymax - ymin))


def scaled_camera(cam: PinholeCamera, width: int, height: int) -> PinholeCamera:
    """The camera of an image resized to width x height (pixel-centre convention)."""
    sx, sy = width / cam.width, height / cam.height
    return PinholeCamera(width, height, cam.fx * sx, cam.fy * sy, (cam.cx + 0.5) * sx - 0.5, (cam.cy + 0.5) * sy - 0.5)


def quantize_depth(depth: np.ndarray) -> np.ndarray:
    """Depth (float32 m) in steps of 1/1024 m: 0.5 mm at most off, far below what the ground truth
    needs, and the zeroed low bits halve the compressed size."""
    return (np.round(depth.astype(np.float64) * 1024.0) / 1024.0).astype(np.float32)


def footprint_polygon(cam: PinholeCamera, R: np.ndarray, C: np.ndarray, depth: np.ndarray,
                      step: int = BORDER_STEP_PX) -> np.ndarray:
    """World x, y (N, 2) of the query image border back-projected on its true depth, in order.

    Border pixels without depth take the median depth: they see nothing to measure against anyway.
    """
    w, h = cam.width, cam.height
    us = np.arange(-0.5, w - 0.5, step, dtype=np.float64)
    vs = np.arange(-0.5, h - 0.5, step, dtype=np.float64)
    uv = np.concatenate([  # along the outer pixel edges: the footprint is the ground the image covers
        np.stack([us, np.full_like(us, -0.5)], 1), np.stack([np.full_like(vs, w - 0.5), vs], 1),
        np.stack([w - 1 - us, np.full_like(us, h - 0.5)], 1), np.stack([np.full_like(vs, -0.5), h - 1 - vs], 1)])
    if not np.isfinite(depth).any():
        raise UserError("a query has no valid depth at all; re-render it")
    cols = np.clip(np.round(uv[:, 0]), 0, w - 1).astype(int)
    rows = np.clip(np.round(uv[:, 1]), 0, h - 1).astype(int)
    d = depth[rows, cols].astype(np.float64)  # the nearest pixel's depth, half a pixel inside
    d = np.where(np.isfinite(d), d, np.nanmedian(depth))
    return cam.backproject(R, C, uv, d)[:, :2]
