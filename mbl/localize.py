"""Map-based localization of one query image: windows over the search area, matching, RANSAC-PnP.

    result = localize("q.png", "maps/m.tif", dtm="site/dtm.tif", prior=(x, y), matcher="sift")

The query side is encoded once; each map window is read, skipped when its elevation is invalid or it is
mostly shadow, encoded (or taken from the feature cache) and matched; the most confident matches of all
windows go through RANSAC-PnP with the map points back-projected through the map grid and elevation.
The result is a JSON-ready dict; failing to localize is a result (`status` "failed" with a `reason`),
bad input raises `UserError`.

With `relight=True` the search area (plus a margin) is first re-shaded from the elevation to the query's
sun (martian_cli.relight, docs/relight.md) and the windows are cut from it, for any matcher: the map's
sun from its metadata or `map_sun`, the query's from `query_sun` (angles, or a time through Mars24)
or the query's own render JSON.
"""

from __future__ import annotations

import math
import os
import resource
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from geoloftr.preprocess import declared_bits, image_bits, resize_image, to_uint8, window_depth
from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, check_outputs, check_writable, read_json, read_user_json, write_json
from martian_cli.frames import Grid, PinholeCamera, camera_from_dict
from martian_cli.geotiff import Raster, read_dtype, read_geotiff, read_grid
from martian_cli.layout import SITE_JSON, MapFiles, sidecar_of
from martian_cli.progress import progress_bar
from martian_cli.relight import RelightConfig, map_sun_from_metadata
from martian_cli.relight import relight as relight_image
from martian_cli.sun import check_sun, daytime_sun

from .acceptance import ACCEPT_LEVELS, Plausibility, judge, pose_evidence, position_covariance
from .cache import FeatureCache, key_hash, relit_key
from .geometry import Elevation, backproject_map, intersect_terrain, map_sidecar, open_elevation, solve_pnp
from .matchers import Matcher, Matches, default_matcher, make_matcher
from .search import PixelBox, Window, layout_windows, search_area, window_shape, windows_box


@dataclass
class LocalizeConfig:
    """Pipeline settings; the defaults are the paper's (see shared/facts/loftr_geoloftr.md)."""

    search_size_m: float = 1000.0  # side of the square search area around a prior
    window_width_px: int = 1024  # map window width in map pixels; height follows the query aspect
    window_overlap: float = 0.10
    resize_long_side: int = 640  # query and windows are resized to this long side before matching
    max_invalid_elevation: float = 0.10  # skip windows with at least this fraction of NaN elevation
    max_shadow: float = 0.60  # skip windows with at least this fraction of shadow pixels
    shadow_intensity: int = 5  # 8-bit intensity at or below which a pixel is shadow
    top_k_per_window: int = 500
    conf_threshold: float = 0.95  # global confidence threshold, lowered by conf_step ...
    conf_step: float = 0.05
    min_matches: int = 100  # ... until at least this many matches remain (or it reaches 0)
    ransac_iterations: int = 1000
    ransac_reproj_px: float = 1.5  # in query pixels
    ransac_confidence: float = 0.999
    min_inliers: int = 8  # RANSAC-PnP's floor; whether a pose is ok is `accept`'s decision
    accept: str = "default"  # acceptance level (mbl.acceptance): strict | default | permissive, calibrated
    # so that at most 0.1% / 1% / 5% of the poses marked ok are more than 5 m off (docs/results.md)
    plausibility: Plausibility = field(default_factory=Plausibility)
    batch_size: int = 4  # map windows encoded and matched together (learned matchers)
    per_pair: bool = False  # the paper's path, for benchmarks: each (query, window) pair through the whole
    # matcher, the query side recomputed per window, nothing cached
    min_query_px: int = 64  # smallest query side accepted
    query_max_shadow: float = 0.95  # a query darker than this is "all shadow"
    query_min_std: float = 2.0  # a query flatter than this (8-bit levels) is "featureless"
    relight_margin_m: float = RelightConfig().reach_m  # relight this much map around the windows: cast
    # shadows and the relight's filters reach in from outside the area (16 m at the defaults)
    relight_config: RelightConfig = field(default_factory=RelightConfig)


# ------------------------------------------------------------------------------------- inputs


def read_query(path: str | os.PathLike) -> np.ndarray:
    """A grayscale query image as uint8 (8/16-bit PNG or TIFF, colour averaged)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such query image")
    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise UserError(f"{path}: not a readable image (PNG or TIFF expected)")
    return to_uint8(img, image_bits(img))


def load_camera(camera, query_path: str | os.PathLike | None) -> PinholeCamera:
    """`camera` as a PinholeCamera, a dict, or a JSON path; None: QUERY.json beside the query image."""
    if isinstance(camera, PinholeCamera):
        return camera
    if isinstance(camera, dict):
        return camera_from_dict(camera, "camera")
    if camera is None:
        if query_path is None:
            raise UserError("no camera given: pass camera=PinholeCamera(...) or a camera JSON")
        camera = sidecar_of(query_path)
        if not camera.exists():
            raise UserError(f"no camera: pass --camera CAM.json (there is no {camera.name} beside the query)")
    d = read_user_json(camera, "camera JSON")
    if not isinstance(d, dict):
        raise UserError(f"{camera}: expected a JSON object with the camera intrinsics")
    return camera_from_dict(d, str(camera))


def resolve_map_sun(map_path: str | os.PathLike, map_sun=None) -> tuple[tuple[float, float], str]:
    """The map's acquisition sun (elevation, compass azimuth; degrees) and where it came from."""
    if map_sun is not None:
        return check_sun(map_sun, "--map-sun"), "given"
    sun = map_sun_from_metadata(map_path)
    if sun is None:
        raise UserError(f"{map_path}: relighting needs the map's sun and its metadata records none (no sun in "
                        f"{sidecar_of(map_path).name}, no {SITE_JSON} baked_sun, no PDS3 label); "
                        "give --map-sun EL,AZ")
    return sun, f"metadata of {map_path}"


def resolve_query_sun(query_sun, query_path: str | os.PathLike | None, grid: Grid) -> tuple[tuple[float, float], dict]:
    """The flight's sun (elevation, compass azimuth; degrees) and where it came from.

    query_sun: (EL, AZ); or a time, {"utc": ISO 8601} or {"date": YYYY-MM-DD, "lmst": HH:MM[:SS]}, through
    Mars24 at the map's centre; or None: the "sun" block of the query's render JSON (QUERY.json).
    """
    if isinstance(query_sun, dict):
        return _sun_from_time(query_sun, grid)
    if query_sun is not None:
        return check_sun(query_sun, "--query-sun"), {"source": "given"}
    side = None if query_path is None else sidecar_of(query_path)
    if side is not None and side.is_file():
        try:
            meta = read_json(side)
        except ValueError as exc:
            raise UserError(f"{side}: not valid JSON ({exc})") from None
        sun = meta.get("sun") if isinstance(meta, dict) else None
        if isinstance(sun, dict) and "elevation_deg" in sun and "azimuth_deg" in sun:
            return (check_sun((sun["elevation_deg"], sun["azimuth_deg"]), f"{side} sun"),
                    {"source": f"query render json {side}"})
    where = f" ({side.name} has no sun block)" if side is not None else ""
    raise UserError(f"relighting needs the flight's sun: give --query-sun EL,AZ, --utc, or --date with --lmst{where}")


def _sun_from_time(when: dict, grid: Grid) -> tuple[tuple[float, float], dict]:
    unknown = sorted(set(when) - {"utc", "date", "lmst"})
    if unknown:
        raise UserError(f"query sun time: unknown keys {unknown}; give {{'utc': ...}} or {{'date': ..., 'lmst': ...}}")
    lat, lon = (float(v) for v in grid.crs.to_latlon(*grid.center))
    sun = daytime_sun(lat, lon, utc=when.get("utc"), date=when.get("date"), lmst=when.get("lmst"),
                      where=f", {lat:.3f} N {lon:.3f} E, the map's centre")
    return (check_sun(sun.el_az, "query sun"),
            {"source": "mars24", "utc": sun.when["utc"], "lmst": sun.when["lmst"], "lat_deg": lat, "lon_east_deg": lon})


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


def _keep_valid_query(found: list[_WindowMatches], valid: np.ndarray, counts: dict) -> list[_WindowMatches]:
    """Drop the matches whose prepared query keypoint lies off `valid` (see `query_valid_mask`)."""
    if valid.all():
        return found
    h, w = valid.shape
    kept = []
    for f in found:
        q = np.rint(f.matches.kpts_query).astype(int)
        ok = valid[np.clip(q[:, 1], 0, h - 1), np.clip(q[:, 0], 0, w - 1)]
        if ok.any():
            mt = Matches(f.matches.kpts_query[ok], f.matches.kpts_window[ok], f.matches.conf[ok])
            kept.append(replace(f, matches=mt, pts_world=f.pts_world[ok], uv_query=f.uv_query[ok]))
    counts["matched"] = len(kept)
    return kept


def _apply(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ A[:2, :2].T + A[:2, 2]


def select_confident(conf: np.ndarray, start: float, step: float, min_count: int) -> tuple[np.ndarray, float]:
    """Mask of conf >= t for the highest t in start, start - step, ... (down to 0) keeping >= min_count."""
    t = start
    while t > 1e-9 and np.count_nonzero(conf >= t) < min_count:
        t -= step
    t = max(t, 0.0)
    return conf >= t, round(t, 6)


# ------------------------------------------------------------------------------------ pipeline


@dataclass
class _WindowMatches:
    window: Window
    matches: Matches  # window keypoints in resized window pixels
    pts_world: np.ndarray  # (N, 3)
    uv_query: np.ndarray  # (N, 2) original query pixels
    image: np.ndarray  # resized window image (for the picture)
    scale: tuple[float, float]  # resized / map pixels


def localize(query, map_path: str | os.PathLike, *, dtm: str | os.PathLike | None = None, camera=None,
             prior: tuple[float, ...] | None = None, prior_sigma: tuple[float, float] | None = None,
             yaw_prior_deg: float | None = None, matcher: str | Matcher | None = None,
             weights: str | os.PathLike | None = None, cache: str | os.PathLike | FeatureCache | None = None,
             config: LocalizeConfig | None = None, out: str | os.PathLike | None = None,
             viz: str | os.PathLike | None = None, progress: bool = False, relight: bool = False,
             map_sun: tuple[float, float] | None = None, query_sun=None) -> dict:
    """Localize one query image against a georeferenced map; returns the pose result (see module doc).

    query: image path or array (then `camera` is required); map_path: grayscale GeoTIFF; dtm: elevation
    GeoTIFF (else the map's `_depth.tif` + `z_top` of its json); camera: PinholeCamera, dict or JSON path
    (default QUERY.json); prior: (x, y[, z]) map-CRS metres; prior_sigma: (sx, sy) metres, search the
    3-sigma box; yaw_prior_deg: query heading (compass), the query is turned north-up before matching;
    matcher: registry name or a Matcher (default: `default_matcher()`); weights: checkpoint for
    loftr/geoloftr; cache: folder or FeatureCache for map-window features (and relit areas); out: write
    the result JSON; viz: write a picture of the inlier matches; relight: re-shade the search area to the
    query's sun first (`config.relight_config`); map_sun: (EL, AZ) degrees, default from the map's
    metadata; query_sun: see `resolve_query_sun`.
    """
    cfg = config or LocalizeConfig()
    if cfg.accept not in ACCEPT_LEVELS:
        raise UserError(f"--accept {cfg.accept!r}: choose one of {', '.join(ACCEPT_LEVELS)}")
    t_start = time.perf_counter()
    times: dict[str, float] = {}

    # -- inputs (all checks before any work, so bad input fails fast with one line)
    query_path = None if isinstance(query, np.ndarray) else Path(query)
    image = to_uint8(query, image_bits(query)) if query_path is None else read_query(query_path)
    cam = load_camera(camera, query_path)
    if image.shape != (cam.height, cam.width):
        raise UserError(f"the camera is {cam.width}x{cam.height} px but the query image is "
                        f"{image.shape[1]}x{image.shape[0]}; pass the camera of this image")
    if min(image.shape) < cfg.min_query_px:
        raise UserError(f"the query is {image.shape[1]}x{image.shape[0]} px; it needs at least "
                        f"{cfg.min_query_px} px on each side")
    if yaw_prior_deg is not None and not math.isfinite(yaw_prior_deg):
        raise UserError(f"--yaw-prior {yaw_prior_deg}: must be a finite heading in degrees (clockwise from north)")
    map_path = Path(map_path)
    _check_outputs(out, viz, query_path, map_path, dtm, camera)
    grid = read_grid(map_path)
    if prior is not None and len(prior) not in (2, 3):
        raise UserError(f"prior {prior}: expected X,Y or X,Y,Z in map-CRS metres")
    area = search_area(grid, None if prior is None else prior[:2], cfg.search_size_m, prior_sigma)
    shape = window_shape(cam.width, cam.height, cfg.window_width_px)
    windows = layout_windows(grid, area, shape, cfg.window_overlap)
    box = windows_box(grid, windows)
    if relight:
        cfg.relight_config.validate()
        msun, msun_from = resolve_map_sun(map_path, map_sun)
        qsun, qsun_from = resolve_query_sun(query_sun, query_path, grid)
        box = windows_box(grid, windows, int(math.ceil(cfg.relight_margin_m / grid.res)))
    elif map_sun is not None or query_sun is not None:
        raise UserError("a map or query sun is only used to relight the map: add --relight (relight=True)")
    elevation = open_elevation(map_path, grid, box.grid(grid).bounds, dtm)
    if isinstance(matcher, Matcher):
        if weights is not None:
            raise UserError("pass weights when naming the matcher, not with a Matcher instance")
        m = matcher
    else:
        m = make_matcher(matcher or default_matcher(), None if weights is None else str(weights))
    store = cache if isinstance(cache, FeatureCache) or cache is None else FeatureCache(cache)
    if cfg.per_pair:
        store = None
    rkey = None
    if relight:
        rkey = relit_key(map_path, elevation, msun, qsun, box, asdict(cfg.relight_config))
    ns = None if store is None else store.namespace(map_path, m, cfg.resize_long_side, elevation,
                                                    relit=None if rkey is None else key_hash(rkey))
    times["load"] = time.perf_counter() - t_start

    result = {
        "query": None if query_path is None else str(query_path),
        "map": str(map_path),
        "elevation": elevation.source,
        "camera": cam.to_dict(),
        "prior": None if prior is None else [float(v) for v in prior],
        "prior_sigma": None if prior_sigma is None else [float(v) for v in prior_sigma],
        "yaw_prior_deg": None if yaw_prior_deg is None else float(yaw_prior_deg),
        "matcher": m.name,
        "weights": m.weights,
        "crs": grid.crs.to_dict(),
        "search_area_px": area.to_list(),
        "relight": {"enabled": False},
        "config": asdict(cfg),
    }
    if relight:
        result["relight"] = {"enabled": True, "map_sun": {"elevation_deg": msun[0], "azimuth_deg": msun[1],
                                                          "source": msun_from},
                             "query_sun": {"elevation_deg": qsun[0], "azimuth_deg": qsun[1], **qsun_from},
                             "area_px": box.to_list()}

    def finish(reason: str | None = None, **fields) -> dict:
        times["total"] = time.perf_counter() - t_start
        # the answer first, then what it was computed from
        head = {"status": "failed" if reason is not None else "ok"}
        if reason is not None:
            head["reason"] = reason
        final = {**head, **fields, **result, "runtime_s": {k: round(v, 4) for k, v in times.items()},
                 "process_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}
        if out is not None:
            write_json(out, final)
        return final

    # -- query side, once
    t = time.perf_counter()
    reason = _query_problem(image, cfg)
    if reason:
        return finish(reason, num_matches=0, num_inliers=0, windows=_counts(len(windows)))
    prepared, A = prepare_query(image, cfg.resize_long_side, yaw_prior_deg)
    valid = query_valid_mask(image.shape, A, prepared.shape)  # a turned query's black corners: False
    qfeats = None if cfg.per_pair else m.encode_query(prepared)
    A_inv = np.linalg.inv(A)
    times["query"] = time.perf_counter() - t

    # -- relight the search area once, for every window (or take it from the cache)
    read_map = _map_reader(map_path)
    if relight:
        t = time.perf_counter()
        relit, hit = _relit_area(map_path, grid, box, elevation, (msun, qsun), cfg.relight_config, store, rkey)
        read_map = _map_reader(map_path, relit, box)
        result["relight"]["cache"] = "off" if store is None else "hit" if hit else "miss"
        times["relight"] = time.perf_counter() - t

    # -- map windows: read, skip, encode (or take from the cache), match
    found, counts = _match_windows(m, read_map, grid, windows, elevation, cfg, qfeats, prepared, A_inv, cam,
                                   store, ns, times, progress)
    found = _keep_valid_query(found, valid, counts)

    # -- global confidence threshold, then PnP
    t = time.perf_counter()
    n_candidates = sum(len(f.matches) for f in found)
    if n_candidates == 0:
        return finish(_no_match_reason(counts), num_matches=0, num_inliers=0, windows=counts)
    conf = np.concatenate([f.matches.conf for f in found])
    keep, threshold = select_confident(conf, cfg.conf_threshold, cfg.conf_step, cfg.min_matches)
    pts = np.concatenate([f.pts_world for f in found])[keep]
    uv = np.concatenate([f.uv_query for f in found])[keep]
    owner_all = np.concatenate([np.full(len(f.matches), i) for i, f in enumerate(found)])
    owner = owner_all[keep]
    pnp = solve_pnp(pts, uv, cam, cfg.ransac_iterations, cfg.ransac_reproj_px, cfg.ransac_confidence,
                    cfg.min_inliers)
    times["pnp"] = time.perf_counter() - t
    inliers = pnp.inliers if pnp.inliers is not None else np.zeros(len(uv), bool)
    used = []
    for i, f in enumerate(found):
        n_keep = int(np.count_nonzero(owner == i))
        if n_keep:
            used.append({**f.window.to_dict(), "num_matches": n_keep,
                         "num_inliers": int(np.count_nonzero(inliers & (owner == i)))})
    fields = {"num_matches": len(uv), "num_inliers": int(inliers.sum()), "num_candidates": n_candidates,
              "conf_threshold_used": threshold, "windows": counts, "windows_used": used}
    if viz is not None and len(used):
        _draw(viz, image, cam, found, owner_all, keep, inliers, pnp, grid, elevation)
    if pnp.R_world_from_cam is not None:  # a pose, accepted or not: what speaks for and against it
        fields["evidence"] = pose_evidence(pnp, pts, uv, owner, cam, cfg.ransac_reproj_px,
                                           _ground_z(grid, elevation, pnp.center_world))
        cov = position_covariance(pnp.R_world_from_cam, pnp.center_world, pts[inliers], uv[inliers], cam)
        fields["position_covariance_m2"] = None if cov is None else [[float(f"{v:.6g}") for v in r] for r in cov]
    if not pnp.ok:
        return finish(pnp.reason, **fields)
    prior_box = None if prior is None else area.grid(grid).bounds
    refused = judge(fields["evidence"], m.name + ("+relight" if relight else ""), cfg.accept,
                    pnp.center_world, prior_box, cfg.plausibility)
    if refused:  # the pose stays in the result, apart from an accepted one, for a user who wants to look
        return finish(refused, candidate_center_world=[float(v) for v in pnp.center_world],
                      candidate_R_world_from_cam=[[float(v) for v in row] for row in pnp.R_world_from_cam], **fields)
    lat, lon = grid.crs.to_latlon(pnp.center_world[0], pnp.center_world[1])
    return finish(None, center_world=[float(v) for v in pnp.center_world],
                  R_world_from_cam=[[float(v) for v in row] for row in pnp.R_world_from_cam],
                  lat=float(lat), lon=float(lon), reprojection_rms_px=round(pnp.rms_px, 4), **fields)


def _check_outputs(out, viz, query_path, map_path: Path, dtm, camera) -> None:
    """--out and --viz must be writable and must not overwrite an input (or an input's sidecar)."""
    if out is not None:
        check_writable(out, "--out")
    if viz is not None:
        check_writable(viz, "--viz")
    cam_path = camera if isinstance(camera, (str, os.PathLike)) else None
    check_outputs({"--out": out, "--viz": viz},
                  [query_path, map_path, MapFiles.of(map_path).depth, dtm, cam_path])


def _ground_z(grid: Grid, elevation: Elevation, center_world) -> float | None:
    """The elevation under a camera centre, where the elevation the localizer read covers it."""
    col, row = grid.world_to_pixel(float(center_world[0]), float(center_world[1]))
    col, row = int(round(float(col))), int(round(float(row)))
    if not (0 <= col < grid.width and 0 <= row < grid.height):
        return None
    try:
        z = float(elevation.window(grid.window(col, row, 1, 1))[0, 0])
    except (UserError, IndexError, ValueError):
        return None
    return z if np.isfinite(z) else None


def _counts(total: int) -> dict:
    return {"total": total, "skipped_invalid_elevation": 0, "skipped_shadow": 0, "matched": 0}


def _match_windows(m: Matcher, read_map, grid: Grid, windows: list[Window], elevation: Elevation,
                   cfg: LocalizeConfig, qfeats, prepared: np.ndarray, A_inv: np.ndarray, cam: PinholeCamera,
                   store: FeatureCache | None, ns: str | None, times: dict, progress: bool):
    """Every window in batches: read and skip, encode or take from the cache, match, back-project."""
    counts = _counts(len(windows))
    found: list[_WindowMatches] = []
    times["map_windows"] = times["match"] = 0.0
    with progress_bar(progress) as bar:
        task = bar.add_task(f"matching {m.name}", total=len(windows))
        for k in range(0, len(windows), cfg.batch_size):
            t = time.perf_counter()
            batch = []
            for w in windows[k:k + cfg.batch_size]:
                item = _read_window(read_map, grid, w, elevation, cfg, m.uses_depth)
                if isinstance(item, str):
                    counts[item] += 1
                else:
                    batch.append(item)
            if cfg.per_pair:
                times["map_windows"] += time.perf_counter() - t
                t = time.perf_counter()
                matches = [m.match(prepared, b["image"], b["depth"]) for b in batch]
            else:
                feats = [None if store is None else store.get(ns, b["window"]) for b in batch]
                todo = [i for i, f in enumerate(feats) if f is None]
                if todo:
                    encoded = m.encode_windows([batch[i]["image"] for i in todo], [batch[i]["depth"] for i in todo])
                    for i, f in zip(todo, encoded, strict=True):
                        feats[i] = f
                        if store is not None:
                            store.put(ns, batch[i]["window"], f)
                times["map_windows"] += time.perf_counter() - t
                t = time.perf_counter()
                matches = m.match_windows(qfeats, feats) if batch else []
            for b, mt in zip(batch, matches, strict=True):
                wm = _window_matches(mt.top(cfg.top_k_per_window), b, A_inv, cam)
                if wm is not None:
                    found.append(wm)
            times["match"] += time.perf_counter() - t
            bar.advance(task, min(cfg.batch_size, len(windows) - k))
    counts["matched"] = len(found)
    return found, counts


def _relit_area(map_path: Path, grid: Grid, box: PixelBox, elevation: Elevation, suns, rcfg: RelightConfig,
                store: FeatureCache | None, key: dict) -> tuple[np.ndarray, bool]:
    """The map's pixels in `box` relit from the map's sun to the query's, and whether the cache had them.

    The elevation is the localizer's own (DTM or map depth) on the map grid; the confidence the relight
    also gives is not used: windows are skipped by their elevation and shadow, as unrelit ones.
    """
    g = box.grid(grid)
    if store is not None:
        cached = store.get_relit(key)
        if cached is not None and cached.shape == g.shape:
            return cached, True
    image = read_geotiff(map_path, box.origin_size()).data
    relit, _ = relight_image(image, elevation.window(g), grid.res, *suns, rcfg)
    if store is not None:
        store.put_relit(key, relit, g)
    return relit, False


def _map_reader(map_path: Path, relit: np.ndarray | None = None, box: PixelBox | None = None):
    """window -> its map pixels as uint8 (one intensity scale for the whole map: its declared bit depth),
    read from the GeoTIFF, or cut from `relit` (the map's pixels in `box`)."""
    bits = declared_bits(map_sidecar(map_path), read_dtype(map_path))
    if relit is None:
        return lambda w: to_uint8(read_geotiff(map_path, w.box.origin_size()).data, bits)
    return lambda w: to_uint8(relit[w.row0 - box.r0:w.row0 - box.r0 + w.height, w.col0 - box.c0:w.col0 - box.c0 + w.width],
                              bits)


def _query_problem(image: np.ndarray, cfg: LocalizeConfig) -> str | None:
    shadow = float(np.mean(image <= cfg.shadow_intensity))
    if shadow >= cfg.query_max_shadow:
        return f"the query is all shadow ({100 * shadow:.0f}% of pixels at intensity <= {cfg.shadow_intensity})"
    if float(image.std()) < cfg.query_min_std:
        return f"the query is featureless (intensity std {image.std():.2f} < {cfg.query_min_std})"
    return None


def _no_match_reason(counts: dict) -> str:
    if counts["matched"] == 0 and counts["skipped_invalid_elevation"] + counts["skipped_shadow"] == counts["total"]:
        return (f"no usable map window: {counts['skipped_invalid_elevation']} of {counts['total']} skipped for "
                f"invalid elevation, {counts['skipped_shadow']} for shadow")
    return "no matches between the query and the map windows"


def _read_window(read_map, grid: Grid, w: Window, elevation: Elevation, cfg: LocalizeConfig,
                 uses_depth: bool) -> dict | str:
    """A window ready to encode (made as geoloftr.preprocess makes triplets), or the name of the counter
    it is skipped under."""
    wgrid = w.grid(grid)
    elev = elevation.window(wgrid)
    if np.mean(~np.isfinite(elev)) >= cfg.max_invalid_elevation:
        return "skipped_invalid_elevation"
    img = read_map(w)
    if np.mean(img <= cfg.shadow_intensity) >= cfg.max_shadow:
        return "skipped_shadow"
    small, A = prepare_query(img, cfg.resize_long_side)  # the same resize as the query's
    sx, sy = A[0, 0], A[1, 1]
    depth = window_depth(elev, elevation.z_top, small.shape[1], small.shape[0]) if uses_depth else None
    return {"window": w, "grid": wgrid, "elevation": elev, "image": small, "depth": depth, "scale": (sx, sy)}


def _window_matches(matches: Matches, b: dict, A_inv: np.ndarray, cam: PinholeCamera) -> _WindowMatches | None:
    if len(matches) == 0:
        return None
    sx, sy = b["scale"]
    local = np.stack([(matches.kpts_window[:, 0] + 0.5) / sx - 0.5, (matches.kpts_window[:, 1] + 0.5) / sy - 0.5], 1)
    pts = backproject_map(b["grid"], b["elevation"], local)
    uv = _apply(A_inv, matches.kpts_query)
    ok = (np.isfinite(pts[:, 2]) & (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5)
          & (uv[:, 0] <= cam.width - 0.5) & (uv[:, 1] <= cam.height - 0.5))
    if not ok.any():
        return None
    kept = Matches(matches.kpts_query[ok], matches.kpts_window[ok], matches.conf[ok])
    return _WindowMatches(b["window"], kept, pts[ok], uv[ok], b["image"], (sx, sy))


def _footprint(cam: PinholeCamera, R: np.ndarray, C: np.ndarray, ground_z: float, grid: Grid,
               elevation: Elevation, window: Window) -> np.ndarray | None:
    """The query's corners on the terrain, in pixels of `window` (None where the terrain is unknown)."""
    corners = np.array([[0, 0], [cam.width - 1, 0], [cam.width - 1, cam.height - 1], [0, cam.height - 1]], float)
    # a first guess on the plane z = ground_z tells which part of the terrain to read
    rays = np.stack([(corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy, np.ones(4)], 1) @ R.T
    guess = C + ((ground_z - C[2]) / rays[:, 2])[:, None] * rays
    c, r = grid.world_to_pixel(guess[:, 0], guess[:, 1])
    pad = 0.5 * max(c.max() - c.min(), r.max() - r.min()) + 2
    c0, r0 = max(0, int(c.min() - pad)), max(0, int(r.min() - pad))
    c1, r1 = min(grid.width, int(c.max() + pad) + 1), min(grid.height, int(r.max() + pad) + 1)
    if c1 <= c0 + 1 or r1 <= r0 + 1:
        return None
    g = grid.window(c0, r0, c1 - c0, r1 - r0)
    ground = intersect_terrain(cam, R, C, corners, Raster(elevation.window(g), g))
    if not np.isfinite(ground).all():
        return None
    col, row = grid.world_to_pixel(ground[:, 0], ground[:, 1])
    return np.stack([col - window.col0, row - window.row0], 1)


def _draw(path, image: np.ndarray, cam: PinholeCamera, found: list[_WindowMatches], owner_all: np.ndarray,
          keep: np.ndarray, inliers: np.ndarray, pnp, grid: Grid, elevation: Elevation) -> None:
    """Query (left) beside the window with most inliers (right): inliers green, other kept matches red,
    and the query footprint on the window in yellow when a pose was found."""
    owner = owner_all[keep]
    best = int(np.argmax([np.count_nonzero(inliers & (owner == i)) + 1e-3 * np.count_nonzero(owner == i)
                          for i in range(len(found))]))
    f = found[best]
    keep_f = keep[owner_all == best]
    kq, kw, inl = f.uv_query[keep_f], f.matches.kpts_window[keep_f], inliers[owner == best]
    left = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    right = cv2.cvtColor(f.image, cv2.COLOR_GRAY2BGR)
    h = max(left.shape[0], right.shape[0])
    canvas = np.zeros((h, left.shape[1] + right.shape[1], 3), np.uint8)
    canvas[:left.shape[0], :left.shape[1]] = left
    canvas[:right.shape[0], left.shape[1]:] = right
    off = np.array([left.shape[1], 0])
    for (p, q, good) in sorted(zip(kq, kw, inl, strict=True), key=lambda r: r[2]):
        color = (0, 200, 0) if good else (0, 0, 220)
        cv2.line(canvas, tuple(np.round(p).astype(int)), tuple(np.round(q + off).astype(int)), color, 1, cv2.LINE_AA)
    if pnp.ok:
        ground_z = float(np.median(f.pts_world[keep_f][inl, 2])) if inl.any() else float(np.median(f.pts_world[:, 2]))
        poly = _footprint(cam, pnp.R_world_from_cam, pnp.center_world, ground_z, grid, elevation, f.window)
        if poly is not None:
            sx, sy = f.scale
            poly = np.stack([(poly[:, 0] + 0.5) * sx - 0.5, (poly[:, 1] + 0.5) * sy - 0.5], 1) + off
            cv2.polylines(canvas, [np.round(poly).astype(np.int32)], True, (0, 220, 220), 2, cv2.LINE_AA)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), canvas):
            raise UserError(f"{path}: cannot write the picture (use a .png or .jpg name)")
