"""Training triplets (query I_A, map window I_B, window depth I_C) with their ground-truth geometry.

Made from a renders folder (`maps/`, `queries/`, as `mars-mbl render dataset` writes it):
for every query and every map whose sun offset passes the filter, K windows of the map that overlap
the query footprint, resized to the training size.

Overlap, as labelled and as filtered on: the fraction of the window's ground area (map x, y) that
lies inside the query footprint, the polygon traced on the true surface by the query image border
(border pixels back-projected with the query's true depth and pose). A window inside the footprint
has overlap 1; training wants every window largely covered, so its cells mostly have a match.

Window scale: the window's ground resolution (metres per triplet pixel) is drawn log-uniformly over
the query ground resolutions of the altitude range (default 64-200 m, nadir: altitude / fx at the
triplet size), so every query meets windows both finer and coarser than itself, which is the scale
change localization sees with its fixed-size windows. It is capped where a window this large could
not be covered by `min_overlap` of the footprint. The window keeps the triplet's aspect ratio.

On disk: `parts/part-NNNNNN.npz` (up to `per_file` triplets each: arrays `tKKK/<name>`, and the
query's `query/<id>/<name>` once per file, as one query has a triplet for every window and map) and
`manifest.json` (meta, and for each part its file and the index of its triplets: query, map, sun
offset, overlap, window in map pixels, split). Triplet i is the i-th entry over parts in key order.
Parts are the unit of work: a part holds a fixed, ordered slice of the (query, map) pairs, shard
K/N makes the parts with index % N == K, a rerun skips parts already in the manifest, and every
window is drawn from a generator seeded by (seed, query, map), so the output does not depend on
sharding or interruptions.

Arrays of one triplet (H x W the triplet size): image0, image1 (uint8), depth1 (float16, I_C: the
PRODUCT depth of the window over its maximum, 0 in DTM holes: `geoloftr.preprocess`) and the ground-truth geometry of
`geoloftr.warp` (true query depth, K0, pose in the window's local frame, true window depth, res1;
depths float32 in 1/1024 m steps), plus `origin1` (world x, y, z of the local frame's origin) to go
back to world coordinates. About 1.1-1.3 MB per 640x480 triplet.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from rich.console import Console

from martian_cli.errors import UserError
from martian_cli.fileio import Manifest, atomic_path, parse_shard, read_json
from martian_cli.frames import Grid, PinholeCamera
from martian_cli.geotiff import check_elevation_raster, read_dtype, read_geotiff, read_grid
from martian_cli.layout import MAPS, QUERIES, map_files, query_files
from martian_cli.progress import progress_bar
from martian_cli.relight import RelightConfig, _covering_window
from martian_cli.relight import relight as relight_image
from martian_cli.site import resample_to

from . import warp
from .preprocess import declared_bits, image_bits, normalize_depth, resize_image, sample_depth, to_uint8

FORMAT = "geoloftr-triplets/1"
MAX_INVALID_DEPTH = 0.10  # windows with more DTM holes are skipped (localization skips them too)
TRIES_PER_WINDOW = 200
BORDER_STEP_PX = 8  # spacing of the footprint polygon's vertices along the query border
QUERY_ARRAYS = ("image0", "depth0")  # stored once per query and part file
WINDOW_ARRAYS = ("image1", "depth1", "K0", "R_world_from_cam0", "center0", "truth_depth1", "res1", "origin1")
ARRAY_NAMES = QUERY_ARRAYS + WINDOW_ARRAYS


# ------------------------------------------------------------------------------ renders folder

@dataclass
class QueryRender:
    id: str
    image_path: Path
    depth_path: Path
    camera: PinholeCamera
    R_world_from_cam: np.ndarray
    center_world: np.ndarray
    sun: tuple[float, float]  # (el, az) degrees, compass azimuth


@dataclass
class MapRender:
    name: str
    image_path: Path
    depth_path: Path
    truth_depth_path: Path
    sun: tuple[float, float]
    z_top: float
    grid: Grid = field(repr=False)
    bits: int = 8  # the map image's declared bit depth (preprocess.declared_bits)
    elevation_path: Path | None = None  # an elevation GeoTIFF (e.g. `mars-mbl sfs`'s) instead of depth_path


def map_depth(m: MapRender, window) -> np.ndarray:
    """Map m's product depth below z_top over `window` (col0, row0, width, height): its render's, or the
    map's `elevation_path` resampled onto the window."""
    if m.elevation_path is None:
        return read_geotiff(m.depth_path, window).data
    wgrid = m.grid.window(*window)
    cover = _covering_window(read_grid(m.elevation_path), wgrid.bounds)
    return m.z_top - resample_to(read_geotiff(m.elevation_path, cover, elevation=True), wgrid)


def _sun_of(meta: dict, path: Path) -> tuple[float, float]:
    """(elevation, compass azimuth) in degrees from the renderer's sun block."""
    sun = meta.get("sun")
    try:
        return float(sun["elevation_deg"]), float(sun["azimuth_deg"])
    except (TypeError, KeyError, ValueError):
        raise UserError(f"{path}: no sun block (elevation_deg, azimuth_deg); re-render it with `mars-mbl render`") from None


def scan_renders(folder: str | Path) -> tuple[list[QueryRender], list[MapRender]]:
    """Queries and maps of a renders folder, sorted by id/name; every file they need checked."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: no such renders folder; make one with `mars-mbl render dataset`")
    maps = []
    for js in sorted((folder / MAPS).glob("*.json")):
        name = js.stem
        files = map_files(folder, name)
        paths = [files.image, files.depth, files.truth_depth]
        missing = [p.name for p in paths if not p.exists()]
        if missing:
            raise UserError(f"{js.parent}: map {name} lacks {', '.join(missing)}; re-render it")
        meta = read_json(js)
        if "z_top" not in meta:
            raise UserError(f"{js}: no z_top (height the map depth is measured from); re-render it")
        grid = read_grid(paths[0])
        maps.append(MapRender(name, *paths, _sun_of(meta, js), float(meta["z_top"]), grid,
                              declared_bits(meta, read_dtype(paths[0]))))
    if not maps:
        raise UserError(f"{folder}: no maps (maps/<name>.json + .tif); render some with `mars-mbl render dataset`")
    queries = []
    for js in sorted((folder / QUERIES).glob("*.json")):
        qid = js.stem
        files = query_files(folder, qid)
        image, depth = files.image, files.depth
        if not image.exists():
            raise UserError(f"{js.parent}: query {qid} has no image {image.name}; re-render it")
        if not depth.exists():
            raise UserError(f"{js.parent}: query {qid} has no depth {depth.name}; ground truth needs it, re-render it")
        meta = read_json(js)
        try:
            cam = PinholeCamera.from_dict(meta["camera"])
            R = np.asarray(meta["R_world_from_cam"], dtype=np.float64).reshape(3, 3)
            C = np.asarray(meta["center_world"], dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError):
            raise UserError(f"{js}: needs camera, R_world_from_cam and center_world; re-render it") from None
        queries.append(QueryRender(qid, image, depth, cam, R, C, _sun_of(meta, js)))
    if not queries:
        raise UserError(f"{folder}: no queries (queries/<id>.json + .png); render some with `mars-mbl render dataset`")
    return queries, maps


# ----------------------------------------------------------------------------------- geometry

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


# ------------------------------------------------------------------------------------ sampling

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


def _seed_of(*parts) -> list[int]:
    return [int(p) if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]


def split_of(query_id: str, val_fraction: float) -> str:
    """'val' for a stable, seed-independent fraction of queries (all their triplets), else 'train'."""
    h = int(hashlib.sha1(query_id.encode()).hexdigest()[:8], 16) / 2**32
    return "val" if h < val_fraction else "train"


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
    relit, _ = relight_image(read_geotiff(m.image_path, area).data, elevation, m.grid.res, m.sun, relight_to, cfg)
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


# -------------------------------------------------------------------------------------- writer

def make_triplets(renders: str | Path | list, out: str | Path, *, size: tuple[int, int] = (640, 480),
                  windows_per_query: int = 2, min_overlap: float = 0.25, sun_offsets: str | None = None,
                  altitude_range: tuple[float, float] = (64.0, 200.0), seed: int = 0, shard: str | None = None,
                  val_fraction: float = 0.02, per_file: int = 256, relight: bool = False,
                  maps_per_query: int | None = None, dtm: list | None = None, progress: bool = True) -> dict:
    """Write triplets for every (query, map) pair into `out`; returns a summary.

    renders: one renders folder, or several (sites): queries pair only with maps of their own folder, and
    with several folders query ids and map names carry their folder's name (`renders3/obs_000012`).
    relight: I_B is the map window relit to the query's sun from the map's product DTM (issue 7: train
    Geo-LoFTR for `localize --relight`), not the map as rendered.
    maps_per_query: pair each query with this many of the maps its sun-offset filter leaves (default:
    all), drawn so every illumination change (|dAZ| in 45 deg bins x the map's elevation) is as likely.
    dtm: one elevation GeoTIFF per renders folder (e.g. refined by `mars-mbl sfs`) that gives every map of
    that folder its depth I_C (and the relit windows' elevation) instead of the render's product depth.

    Everything is checked before anything is written; a rerun resumes (parts already listed in the
    manifest are skipped), and must use the same settings.
    """
    width, height = size
    if width <= 0 or height <= 0 or width % 8 or height % 8:
        raise UserError(f"--size {width}x{height}: width and height must be positive multiples of 8")
    if not 0 < min_overlap <= 1:
        raise UserError(f"--min-overlap {min_overlap}: must lie in (0, 1]")
    if windows_per_query < 1 or per_file < 1:
        raise UserError("--windows-per-query and --per-file must be at least 1")
    if not 0 <= val_fraction < 1:
        raise UserError(f"--val-fraction {val_fraction}: must lie in [0, 1)")
    if not 0 < altitude_range[0] <= altitude_range[1]:
        raise UserError(f"--altitude-range {altitude_range}: need 0 < MIN <= MAX metres")
    if maps_per_query is not None and maps_per_query < 1:
        raise UserError(f"--maps-per-query {maps_per_query}: need at least 1")
    k_shard, n_shard = parse_shard(shard)
    el_r, az_r = parse_sun_offsets(sun_offsets)
    folders = [Path(r) for r in renders] if isinstance(renders, (list, tuple)) else [Path(renders)]
    if not folders:
        raise UserError("give at least one --renders folder")
    if len({f.resolve().name for f in folders}) != len(folders):
        raise UserError("--renders folders must have different names: triplets name queries by their folder")
    dtms = [Path(d) for d in dtm] if dtm else []
    if dtms and len(dtms) != len(folders):
        raise UserError(f"--dtm was given {len(dtms)} times for {len(folders)} --renders folders: give one per folder, "
                        "in the same order")
    pairs = []
    for i, folder in enumerate(folders):
        queries, maps = scan_renders(folder)
        if dtms:
            maps = [dataclasses.replace(m, elevation_path=_check_dtm(dtms[i], m)) for m in maps]
        if len(folders) > 1:
            queries = [dataclasses.replace(q, id=f"{folder.resolve().name}/{q.id}") for q in queries]
            maps = [dataclasses.replace(m, name=f"{folder.resolve().name}/{m.name}") for m in maps]
        for q in queries:
            mine = []
            for m in maps:
                d_el, d_az = sun_offset(q.sun, m.sun)
                if el_r[0] <= d_el <= el_r[1] and az_r[0] <= abs(d_az) <= az_r[1]:
                    mine.append((q, m, (d_el, d_az)))
            if maps_per_query is not None:
                mine = _spread_over_sun_changes(mine, maps_per_query, np.random.default_rng(_seed_of(seed, q.id)))
            pairs += mine
    if not pairs:
        raise UserError(f"--sun-offsets {sun_offsets!r} leaves no (query, map) pair; widen it")
    out = Path(out)
    meta = {"format": FORMAT, "size": [width, height], "windows_per_query": windows_per_query,
            "min_overlap": min_overlap, "sun_offsets": [list(el_r), list(az_r)],
            "altitude_range": list(altitude_range), "seed": seed, "val_fraction": val_fraction,
            "per_file": per_file}
    if maps_per_query is not None or len(folders) > 1:  # recorded only when used: older folders still resume
        meta["renders"] = [str(f) for f in folders]
        meta["maps_per_query"] = maps_per_query
    if dtms:  # recorded only when given, so folders made before the option still resume
        meta["dtm"] = [str(d) for d in dtms]
    if relight:  # recorded only when on, so folders made before the option still resume
        meta["relight"] = {"enabled": True, "config": dataclasses.asdict(RelightConfig())}
    done = _check_resume(out, meta)

    per_part = max(1, per_file // windows_per_query)
    n_parts = -(-len(pairs) // per_part)
    mine = [p for p in range(n_parts) if p % n_shard == k_shard and f"part-{p:06d}" not in done]
    manifest = Manifest(out, f"{k_shard}/{n_shard}", meta)
    written = not_found = 0
    with progress_bar(progress, transient=False) as bar:
        task = bar.add_task("pairs", total=sum(len(pairs[p * per_part:(p + 1) * per_part]) for p in mine))
        cache: dict[str, TripletQuery] = {}
        for p in mine:
            key, rel = f"part-{p:06d}", f"parts/part-{p:06d}.npz"
            index = []
            # arrays go to the part file as they are made (memory stays at one pair's windows); the
            # file appears under its name only once complete
            with atomic_path(out / rel) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
                stored: set[str] = set()
                for q, m, (d_el, d_az) in pairs[p * per_part:(p + 1) * per_part]:
                    if q.id not in cache:
                        cache = {q.id: load_triplet_query(q, width, height)}  # pairs are query-major
                    rng = np.random.default_rng(_seed_of(seed, q.id, m.name))
                    found = sample_windows(cache[q.id], m, windows_per_query, min_overlap, altitude_range, rng,
                                           relight)
                    not_found += windows_per_query - len(found)
                    for trip in found:
                        if q.id not in stored:
                            for n in QUERY_ARRAYS:
                                _write_array(zf, f"query/{q.id}/{n}", trip[n])
                            stored.add(q.id)
                        for n in WINDOW_ARRAYS:
                            _write_array(zf, f"t{len(index):03d}/{n}", trip[n])
                        index.append({"query": q.id, "map": m.name, "sun_offset": {"el": d_el, "az": d_az},
                                      "query_sun": list(q.sun), "map_sun": list(m.sun),
                                      "overlap": round(float(trip["overlap"]), 4),
                                      "window": [int(v) for v in trip["window"]],
                                      "res_m": [round(float(v), 5) for v in trip["res1"]],
                                      "split": split_of(q.id, val_fraction)})
                    bar.advance(task, 1)
            manifest.add(key, {"file": rel, "triplets": index})
            written += len(index)
    merged = manifest.merge()
    total = sum(len(e["triplets"]) for e in merged["items"].values())
    return {"out": str(out), "written": written, "not_found": not_found, "parts": len(mine), "total_triplets": total,
            "pairs": len(pairs), "shard": f"{k_shard}/{n_shard}"}


def _check_dtm(path: Path, m: MapRender) -> Path:
    """An elevation GeoTIFF in map m's CRS that covers it, or a one-line UserError."""
    check_elevation_raster(path)
    grid = read_grid(path)
    if not grid.crs.same_as(m.grid.crs):
        raise UserError(f"--dtm {path} is in another CRS than map {m.name}; reproject it onto the map's CRS first")
    if _covering_window(grid, m.grid.bounds) is None:
        raise UserError(f"--dtm {path} does not cover map {m.name}; give an elevation of the whole map area")
    return path


def sun_change_bin(d_az: float, map_el: float) -> tuple[int, float]:
    """The illumination-change cell of a (query, map) pair: |dAZ| to the nearest 45 deg, and the map EL."""
    return int(45 * round(abs(d_az) / 45.0)), float(map_el)


def _spread_over_sun_changes(pairs: list, k: int, rng: np.random.Generator) -> list:
    """k of one query's (query, map, offset) pairs, without replacement, each sun-change cell
    (`sun_change_bin`) as likely as any other whatever its number of maps; kept in map order."""
    if len(pairs) <= k:
        return pairs
    cells = [sun_change_bin(off[1], m.sun[0]) for _, m, off in pairs]
    count = {c: cells.count(c) for c in cells}
    w = np.array([1.0 / count[c] for c in cells])
    pick = rng.choice(len(pairs), size=k, replace=False, p=w / w.sum())
    return [pairs[i] for i in sorted(pick)]


def _write_array(zf: zipfile.ZipFile, name: str, arr: np.ndarray) -> None:
    """One array of an .npz (np.load reads it). Deflate level 1: 3-5x quicker than the level 6 of
    np.savez_compressed, within a few % of its size on these arrays."""
    with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
        np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)


_console = Console(stderr=True)  # resume notices, beside the progress bar


def _check_resume(out: Path, meta: dict) -> set[str]:
    """Parts already made (by any shard); refuse to mix triplets of other settings into `out`."""
    path = out / "manifest.json"
    if not path.exists():
        # an interrupted first run leaves only parts/ (unfinished files under temporary names): resumable
        if out.exists() and {p.name for p in out.iterdir()} - {"parts", "manifest.d"}:
            raise UserError(f"{out}: exists and is not a triplets folder; choose a new --out")
        return set()
    old = read_json(path)
    if old.get("meta") != meta:
        raise UserError(f"{out}: holds triplets made with other settings; use a new --out or the same options")
    done = set()
    for key, item in old.get("items", {}).items():
        problem = _part_problem(out, item)
        if problem is None:
            done.add(key)
        else:  # the manifest is not trusted: a part it lists that does not read is made again
            file = item.get("file", key) if isinstance(item, dict) else key
            _console.print(f"{out / file}: {problem}; not counted as done, so it is made again",
                           highlight=False, soft_wrap=True, markup=False)
    return done


def _part_names(item: dict) -> set[str]:
    """The zip members a manifest entry says its part file holds."""
    names = set()
    for t, entry in enumerate(item["triplets"]):
        names |= {f"t{t:03d}/{n}.npy" for n in WINDOW_ARRAYS}
        names |= {f"query/{entry['query']}/{n}.npy" for n in QUERY_ARRAYS}
    return names


def _part_problem(out: Path, item) -> str | None:
    """Why a part the manifest lists is not whole (None: it is): missing, not a readable zip directory,
    members past the end of the file, or arrays the manifest lists but the file lacks. Cheap: reads the
    zip directory only (testzip, which decompresses everything, is too slow for GB parts)."""
    try:
        path = out / item["file"]
        need = _part_names(item)
    except (KeyError, TypeError):
        return "listed in manifest.json without its file and triplets"
    if not path.is_file():
        return "missing"
    try:
        size = path.stat().st_size
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
    except (OSError, EOFError, ValueError, zipfile.BadZipFile):
        return "truncated or damaged (its zip directory does not read)"
    if any(i.header_offset + i.compress_size > size for i in infos):
        return "truncated (members run past the end of the file)"
    lacking = need - {i.filename for i in infos}
    if lacking:
        return f"lacks {len(lacking)} of the arrays manifest.json lists (e.g. {min(lacking)})"
    return None


# ------------------------------------------------------------------------------------- reading

class TripletDataset(torch.utils.data.Dataset):
    """Triplets of a folder as dicts of tensors, for training.

    image0, image1: (1, H, W) float32 in [0, 1]; depth1: (1, H, W) float32 I_C with DTM holes as 0;
    the ground-truth geometry of `geoloftr.warp` (depth0, K0, R_world_from_cam0, center0,
    truth_depth1, res1) as float32 tensors; `index`: the triplet's index in the folder.
    split: 'train', 'val' (held-out queries) or 'all'.
    """

    def __init__(self, folder: str | Path, split: str = "train"):
        self.folder = Path(folder)
        if split not in ("train", "val", "all"):
            raise UserError(f"split {split!r}: expected train, val or all")
        path = self.folder / "manifest.json"
        if not path.exists():
            raise UserError(f"{self.folder}: no manifest.json; make triplets with `mars-mbl make-triplets`")
        manifest = read_json(path)
        self.meta = manifest.get("meta", {})
        self.entries: list[dict] = []  # index, file, slot in file, manifest entry
        i = 0
        for key in sorted(manifest.get("items", {})):
            item = manifest["items"][key]
            for t, entry in enumerate(item["triplets"]):
                if split == "all" or entry["split"] == split:
                    self.entries.append({"index": i, "file": item["file"], "slot": t, **entry})
                i += 1
        if not self.entries:
            raise UserError(f"{self.folder}: no {split} triplets; make more (or lower --val-fraction)")

    def __len__(self) -> int:
        return len(self.entries)

    def arrays(self, i: int) -> dict[str, np.ndarray]:
        e = self.entries[i]
        path = self.folder / e["file"]
        try:
            with np.load(path, allow_pickle=False) as z:
                return ({n: z[f"query/{e['query']}/{n}"] for n in QUERY_ARRAYS}
                        | {n: z[f"t{e['slot']:03d}/{n}"] for n in WINDOW_ARRAYS})
        except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error) as err:
            if isinstance(err, FileNotFoundError):
                raise UserError(f"{path}: triplet part missing; rerun `mars-mbl make-triplets` with the same "
                                "options to make it again") from None
            kind = type(err).__name__ if type(err).__module__ == "builtins" else \
                f"{type(err).__module__}.{type(err).__name__}"
            raise UserError(f"{path}: triplet part truncated or damaged ({kind}); delete it and rerun "
                            "`mars-mbl make-triplets` with the same options to make it again") from None

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        a = self.arrays(i)
        out = {
            "image0": torch.from_numpy(a["image0"].astype(np.float32) / 255.0)[None],
            "image1": torch.from_numpy(a["image1"].astype(np.float32) / 255.0)[None],
            "depth1": torch.from_numpy(np.nan_to_num(a["depth1"].astype(np.float32), nan=0.0))[None],
        }
        for n in warp.GEOMETRY_KEYS:
            out[n] = torch.from_numpy(np.asarray(a[n], dtype=np.float32))
        out["index"] = torch.tensor(self.entries[i]["index"])
        return out


# ------------------------------------------------------------------------------------- inspect

def inspect_triplet(folder: str | Path, index: int, out_png: str | Path, n_lines: int = 40) -> dict:
    """Picture of one triplet: query | window | depth, with ground-truth correspondences drawn."""
    ds = TripletDataset(folder, split="all")
    if not 0 <= index < len(ds):
        raise UserError(f"--index {index}: the folder holds triplets 0..{len(ds) - 1}")
    a = ds.arrays(index)
    entry = ds.entries[index]
    h, w = a["image0"].shape
    step = 8
    vv, uu = np.mgrid[step // 2:h:step, step // 2:w:step]
    uv0 = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    uv1, valid = warp.warp_query_to_window(a, uv0)
    uv1, valid = uv1.numpy(), valid.numpy()
    rng = np.random.default_rng(index)
    picks = rng.permutation(np.flatnonzero(valid))[:n_lines]
    depth = np.nan_to_num(a["depth1"].astype(np.float32), nan=0.0)
    lo = float(depth[depth > 0].min()) if (depth > 0).any() else 0.0
    depth_u8 = np.clip((depth - lo) / max(1e-6, 1 - lo) * 255, 0, 255).astype(np.uint8)
    zoom = max(1, 480 // w)  # small triplets are drawn larger so the lines can be followed
    panels = [cv2.cvtColor(a["image0"], cv2.COLOR_GRAY2BGR), cv2.cvtColor(a["image1"], cv2.COLOR_GRAY2BGR),
              cv2.applyColorMap(depth_u8, cv2.COLORMAP_VIRIDIS)]
    canvas = cv2.resize(np.concatenate(panels, axis=1), (3 * w * zoom, h * zoom), interpolation=cv2.INTER_NEAREST)

    def px(uv, panel):  # pixel-centre coordinates -> canvas point
        return (int(round((uv[0] + 0.5 + panel * w) * zoom - 0.5)), int(round((uv[1] + 0.5) * zoom - 0.5)))

    hues = cv2.applyColorMap(np.arange(0, 256, dtype=np.uint8)[:, None], cv2.COLORMAP_HSV)[:, 0]
    for n, k in enumerate(picks):
        col = tuple(int(x) for x in hues[n * 255 // max(1, len(picks))])
        p0, p1, p2 = px(uv0[k], 0), px(uv1[k], 1), px(uv1[k], 2)
        cv2.line(canvas, p0, p1, col, 1, cv2.LINE_AA)
        for p in (p0, p1, p2):
            cv2.circle(canvas, p, 3, col, 1, cv2.LINE_AA)
    label = (f"#{index} {entry['query']} | {entry['map']} | sun offset el {entry['sun_offset']['el']:+.0f} "
             f"az {entry['sun_offset']['az']:+.0f} | overlap {entry['overlap']:.2f} | window {entry['window']}")
    header = np.zeros((22, canvas.shape[1], 3), np.uint8)
    cv2.putText(header, label, (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    canvas = np.concatenate([header, canvas], axis=0)
    ok, png = cv2.imencode(".png", canvas)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    with atomic_path(out_png) as tmp:
        tmp.write_bytes(png.tobytes())
    return {"out": str(out_png), "index": index, "matches_drawn": int(len(picks)),
            "valid_fraction": float(valid.mean()), **{k: entry[k] for k in ("query", "map", "overlap")}}
