"""The map side: every window of the search area read (from the map or its relit area), skipped when its
elevation is invalid or it is mostly shadow, encoded or taken from the feature cache, matched with the
query and back-projected through the map grid and elevation."""

from __future__ import annotations

import functools
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from geoloftr.preprocess import declared_bits, float_white, to_uint8, window_depth
from martian_cli.frames import Grid, PinholeCamera
from martian_cli.geotiff import read_dtype, read_geotiff, sample_max
from martian_cli.progress import progress_bar
from martian_cli.relight_files import relight_map

from ..cache import FeatureCache, key_hash, relit_key
from ..geometry import Elevation, backproject_map, map_sidecar
from ..matchers import Matcher, Matches
from ..search import PixelBox, Window
from .config import LocalizeConfig
from .inputs import RelightSuns
from .query import PreparedQuery, prepare_query


@dataclass
class WindowMatches:
    window: Window
    matches: Matches  # window keypoints in resized window pixels
    pts_world: np.ndarray  # (N, 3)
    uv_query: np.ndarray  # (N, 2) original query pixels
    image: np.ndarray  # resized window image (for the picture)
    scale: tuple[float, float]  # resized / map pixels


@dataclass
class WindowCache:
    """Where window features (and a relit area) are kept across runs; all None: nowhere."""

    store: FeatureCache | None
    namespace: str | None  # this map's features under this matcher (and relit area)
    relit_key: dict | None  # what the relit area depends on


def open_cache(cache, map_path: Path, m: Matcher, elevation: Elevation, cfg: LocalizeConfig,
               suns: RelightSuns | None, box: PixelBox) -> WindowCache:
    """`cache` (a folder, a FeatureCache or None) for this map, matcher and relight; the per-pair path
    caches nothing."""
    store = cache if isinstance(cache, FeatureCache) or cache is None else FeatureCache(cache)
    if cfg.per_pair:
        store = None
    rkey = None
    if suns is not None:
        rkey = relit_key(map_path, elevation, suns.map_sun, suns.query_sun, box, asdict(cfg.relight_config))
    ns = None if store is None else store.namespace(map_path, m, cfg.resize_long_side, elevation,
                                                    relit=None if rkey is None else key_hash(rkey))
    return WindowCache(store, ns, rkey)


def relit_area(map_path: Path, grid: Grid, box: PixelBox, elevation: Elevation, suns: RelightSuns,
               cfg: LocalizeConfig, wc: WindowCache) -> tuple[np.ndarray, bool]:
    """The map's pixels in `box` relit from the map's sun to the query's, and whether the cache had them.

    The elevation is the localizer's own (DTM or map depth) on the map grid; the confidence the relight
    also gives is not used: windows are skipped by their elevation and shadow, as unrelit ones.
    """
    g = box.grid(grid)
    if wc.store is not None:
        cached = wc.store.get_relit(wc.relit_key)
        if cached is not None and cached.shape == g.shape:
            return cached, True
    relit, _, _ = relight_map(map_path, box.origin_size(), elevation.window(g), grid.res, suns.map_sun,
                              suns.query_sun, cfg.relight_config)
    if wc.store is not None:
        wc.store.put_relit(wc.relit_key, relit, g)
    return relit, False


def map_reader(map_path: Path, relit: np.ndarray | None = None, box: PixelBox | None = None,
               intensity: tuple[int, float | None] | None = None):
    """window -> its map pixels as uint8 (one intensity scale for the whole map, `intensity`, default
    `map_intensity(map_path)`), read from the GeoTIFF, or cut from `relit` (the map's pixels in `box`)."""
    bits, white = map_intensity(map_path) if intensity is None else intensity
    if relit is None:
        return lambda w: to_uint8(read_geotiff(map_path, w.box.origin_size()).data, bits, white)
    return lambda w: to_uint8(relit[w.row0 - box.r0:w.row0 - box.r0 + w.height, w.col0 - box.c0:w.col0 - box.c0 + w.width],
                              bits, white)


def map_intensity(map_path: Path) -> tuple[int, float | None]:
    """The map's one intensity scale, as `to_uint8` takes it: (declared or filled bit depth, a float map's white)."""
    dtype = read_dtype(map_path)
    peak = functools.cache(lambda: sample_max(map_path))  # read once, and only where a scale needs it
    bits = declared_bits(map_sidecar(map_path), dtype, peak)
    return bits, float_white(peak()) if np.dtype(dtype).kind == "f" else None


def window_counts(total: int) -> dict:
    """The result's `windows`: how many there were, were skipped (and why) and matched."""
    return {"total": total, "skipped_invalid_elevation": 0, "skipped_shadow": 0, "matched": 0}


def no_match_reason(counts: dict, cfg: LocalizeConfig) -> str:
    """Why no window gave a match; when every window was skipped, what skipped them and what to do."""
    bad_z, dark = counts["skipped_invalid_elevation"], counts["skipped_shadow"]
    if counts["matched"] == 0 and bad_z + dark == counts["total"]:
        why = []
        if bad_z:
            why.append(f"{bad_z} of {counts['total']} skipped for invalid elevation ({cfg.max_invalid_elevation:.0%} "
                       "or more of the window without it: does the DTM, or the map's depth, cover the search area? "
                       "max_invalid_elevation in --config allows more)")
        if dark:
            why.append(f"{dark} of {counts['total']} for shadow ({cfg.max_shadow:.0%} or more of the window at "
                       f"8-bit intensity <= {cfg.shadow_intensity}: max_shadow, shadow_intensity in --config)")
        return "no usable map window: " + "; ".join(why)
    return "no matches between the query and the map windows"


def match_windows(m: Matcher, read_map, grid: Grid, windows: list[Window], elevation: Elevation,
                  cfg: LocalizeConfig, query: PreparedQuery, cam: PinholeCamera, wc: WindowCache, times: dict,
                  progress: bool) -> tuple[list[WindowMatches], dict]:
    """Every window in batches: read and skip, encode or take from the cache, match, back-project; the
    matches off the query's valid canvas are dropped. Returns them with the window counts."""
    counts = window_counts(len(windows))
    found: list[WindowMatches] = []
    times["map_windows"] = times["match"] = 0.0
    with progress_bar(progress) as bar:
        task = bar.add_task(f"matching {m.name}", total=len(windows))
        for k in range(0, len(windows), cfg.batch_size):
            t = time.perf_counter()
            batch = []
            for w in windows[k:k + cfg.batch_size]:
                item = read_window(read_map, grid, w, elevation, cfg, m.uses_depth)
                if isinstance(item, str):
                    counts[item] += 1
                else:
                    batch.append(item)
            if cfg.per_pair:
                times["map_windows"] += time.perf_counter() - t
                t = time.perf_counter()
                matches = [m.match(query.image, b["image"], b["depth"]) for b in batch]
            else:
                feats = [None if wc.store is None else wc.store.get(wc.namespace, b["window"]) for b in batch]
                todo = [i for i, f in enumerate(feats) if f is None]
                if todo:
                    encoded = m.encode_windows([batch[i]["image"] for i in todo], [batch[i]["depth"] for i in todo])
                    for i, f in zip(todo, encoded, strict=True):
                        feats[i] = f
                        if wc.store is not None:
                            wc.store.put(wc.namespace, batch[i]["window"], f)
                times["map_windows"] += time.perf_counter() - t
                t = time.perf_counter()
                matches = m.match_windows(query.features, feats) if batch else []
            for b, mt in zip(batch, matches, strict=True):
                wm = _window_matches(mt.top(cfg.top_k_per_window), b, query.A_inv, cam)
                if wm is not None:
                    found.append(wm)
            times["match"] += time.perf_counter() - t
            bar.advance(task, min(cfg.batch_size, len(windows) - k))
    counts["matched"] = len(found)
    return _keep_valid_query(found, query.valid, counts), counts


def read_window(read_map, grid: Grid, w: Window, elevation: Elevation, cfg: LocalizeConfig,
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


def _window_matches(matches: Matches, b: dict, A_inv: np.ndarray, cam: PinholeCamera) -> WindowMatches | None:
    if len(matches) == 0:
        return None
    sx, sy = b["scale"]
    local = np.stack([(matches.kpts_window[:, 0] + 0.5) / sx - 0.5, (matches.kpts_window[:, 1] + 0.5) / sy - 0.5], 1)
    pts = backproject_map(b["grid"], b["elevation"], local)
    uv = matches.kpts_query @ A_inv[:2, :2].T + A_inv[:2, 2]
    ok = (np.isfinite(pts[:, 2]) & (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5)
          & (uv[:, 0] <= cam.width - 0.5) & (uv[:, 1] <= cam.height - 0.5))
    if not ok.any():
        return None
    kept = Matches(matches.kpts_query[ok], matches.kpts_window[ok], matches.conf[ok])
    return WindowMatches(b["window"], kept, pts[ok], uv[ok], b["image"], (sx, sy))


def _keep_valid_query(found: list[WindowMatches], valid: np.ndarray, counts: dict) -> list[WindowMatches]:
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
