"""The windows of one (query, map) pair: the query read and resized to the triplet size, K windows of the
map that overlap its footprint, and the arrays of each triplet (the window optionally relit to the
query's sun).

Window scale: the window's ground resolution (metres per triplet pixel) is drawn log-uniformly over
the query ground resolutions of the altitude range (default 64-200 m, nadir: altitude / fx at the
triplet size), so every query meets windows both finer and coarser than itself, which is the scale
change localization sees with its fixed-size windows. It is capped where a window this large could
not be covered by `min_overlap` of the footprint. The window keeps the triplet's aspect ratio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from martian_cli.errors import UserError
from martian_cli.frames import PinholeCamera
from martian_cli.geotiff import read_geotiff
from martian_cli.relight_config import RelightConfig
from martian_cli.relight_files import relight_map

from .preprocess import image_bits, normalize_depth, resize_image, sample_depth, to_uint8
from .triplet_geometry import footprint_polygon, overlap_fraction, polygon_area, quantize_depth, scaled_camera
from .triplet_renders import MapRender, QueryRender, map_depth

MAX_INVALID_DEPTH = 0.10  # windows with more DTM holes are skipped (localization skips them too)
TRIES_PER_WINDOW = 200


@dataclass
class TripletQuery:
    render: QueryRender
    image: np.ndarray  # uint8 at the triplet size
    depth: np.ndarray  # float32 at the triplet size
    camera: PinholeCamera  # at the triplet size
    footprint: np.ndarray  # world x, y polygon


def load_triplet_query(q: QueryRender, width: int, height: int) -> TripletQuery:
    """A rendered query read from its files and resized to the triplet size (image, depth, camera, footprint)."""
    img = cv2.imread(str(q.image_path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UserError(f"{q.image_path}: not a readable image; re-render it")
    with np.load(q.depth_path) as z:
        depth = z["depth"] if "depth" in z.files else z[z.files[0]]
    depth = np.asarray(depth, dtype=np.float32)
    if depth.shape != img.shape[:2] or (q.camera.width, q.camera.height) != (img.shape[1], img.shape[0]):
        raise UserError(f"{q.depth_path}: depth {depth.shape}, image {img.shape[:2]} and camera "
                        f"{q.camera.width}x{q.camera.height} disagree; re-render query {q.id}")
    cam = scaled_camera(q.camera, width, height)
    depth_t = quantize_depth(sample_depth(depth, width, height))
    return TripletQuery(q, resize_image(to_uint8(img, image_bits(img)), width, height), depth_t, cam,
                         footprint_polygon(cam, q.R_world_from_cam, q.center_world, depth_t))


def sample_windows(pq: TripletQuery, m: MapRender, k: int, min_overlap: float,
                   altitude_range: tuple[float, float], rng: np.random.Generator,
                   relit: bool = False) -> list[dict]:
    """Up to k windows of map m overlapping the query footprint by >= min_overlap, with arrays;
    relit: the window image re-shaded from the map's sun to the query's (`window_image`)."""
    width, height = pq.camera.width, pq.camera.height
    grid, res = m.grid, m.grid.res
    fp = pq.footprint
    fp_area = polygon_area(fp)
    gsd_lo, gsd_hi = (a / pq.camera.fx for a in altitude_range)
    # a window larger than footprint/min_overlap can never be covered enough
    gsd_hi = min(gsd_hi, math.sqrt(fp_area / (min_overlap * width * height)))
    gsd_lo = min(gsd_lo, gsd_hi)
    (fx0, fy0), (fx1, fy1) = fp.min(axis=0), fp.max(axis=0)
    out = []
    for _ in range(k):
        for _try in range(TRIES_PER_WINDOW):
            gsd = math.exp(rng.uniform(math.log(gsd_lo), math.log(gsd_hi)))
            w_px = max(8, round(width * gsd / res))
            h_px = max(8, round(w_px * height / width))
            if w_px > grid.width or h_px > grid.height:
                continue
            half_w, half_h = 0.5 * w_px * res, 0.5 * h_px * res
            cx = rng.uniform(fx0 - half_w, fx1 + half_w)
            cy = rng.uniform(fy0 - half_h, fy1 + half_h)
            col0 = round((cx - grid.x0) / res - 0.5 * w_px)
            row0 = round((grid.y0 - cy) / res - 0.5 * h_px)
            if col0 < 0 or row0 < 0 or col0 + w_px > grid.width or row0 + h_px > grid.height:
                continue
            x0, y0 = grid.x0 + col0 * res, grid.y0 - row0 * res
            ov = overlap_fraction(fp, (x0, y0 - h_px * res, x0 + w_px * res, y0))
            if ov < min_overlap:
                continue
            window = (col0, row0, w_px, h_px)
            product = sample_depth(map_depth(m, window), width, height)
            truth = quantize_depth(sample_depth(read_geotiff(m.truth_depth_path, window).data, width, height))
            if np.isnan(product).mean() > MAX_INVALID_DEPTH or np.isnan(truth).mean() > MAX_INVALID_DEPTH:
                continue
            out.append(_triplet_arrays(pq, m, window, product, truth, relit) | {"overlap": ov})
            break
    return out


def window_image(m: MapRender, window, relight_to: tuple[float, float] | None = None) -> np.ndarray:
    """The map's pixels in `window` (col0, row0, width, height); with `relight_to` (EL, AZ degrees),
    re-shaded from the map's sun to that one from the map's product DTM, as `localize --relight` does
    at flight time (the relit area carries a margin, as cast shadows and filters reach in from outside)."""
    if relight_to is None:
        return read_geotiff(m.image_path, window).data
    col0, row0, w_px, h_px = window
    cfg = RelightConfig()
    pad = math.ceil(cfg.reach_m / m.grid.res)
    c0, r0 = max(0, col0 - pad), max(0, row0 - pad)
    c1, r1 = min(m.grid.width, col0 + w_px + pad), min(m.grid.height, row0 + h_px + pad)
    area = (c0, r0, c1 - c0, r1 - r0)
    elevation = m.z_top - map_depth(m, area).astype(np.float32)
    relit, _, _ = relight_map(m.image_path, area, elevation, m.grid.res, m.sun, relight_to, cfg)
    return relit[row0 - r0:row0 - r0 + h_px, col0 - c0:col0 - c0 + w_px]


def _triplet_arrays(pq: TripletQuery, m: MapRender, window, product: np.ndarray, truth: np.ndarray,
                    relit: bool = False) -> dict:
    width, height = pq.camera.width, pq.camera.height
    col0, row0, w_px, h_px = window
    grid = m.grid
    image1 = resize_image(to_uint8(window_image(m, window, pq.render.sun if relit else None), m.bits), width, height)
    origin = np.array([grid.x0 + col0 * grid.res, grid.y0 - row0 * grid.res, m.z_top])
    return {
        "window": window,
        "image0": pq.image,
        "image1": image1,
        "depth1": normalize_depth(product).astype(np.float16),
        "depth0": pq.depth,
        "K0": pq.camera.K,
        "R_world_from_cam0": pq.render.R_world_from_cam,
        "center0": pq.render.center_world - origin,
        "truth_depth1": truth,
        "res1": np.array([w_px * grid.res / width, h_px * grid.res / height]),
        "origin1": origin,
    }
