"""`mars-mbl sfs` on files: tiles, blending, resume, shards, outputs (the solver is martian_cli.sfs).

A map of any size runs in bounded memory: each tile (core `tile_px` plus `pad_m` each side) reads its
windows of the maps and the DTM, is solved alone, and is saved under `<out>.tiles/<key>/` (atomic
`.npz`); tiles overlap their neighbours by twice the padding and are blended there with linear ramps, so
no seam shows. A rerun skips the tiles already saved (resume); `--shard K/N` solves every N-th tile from
the K-th, and whichever run finds every tile saved writes the outputs and removes the tiles. The key
hashes the inputs (path, size, mtime), suns and configuration, so a changed input never reuses a tile.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .errors import UserError
from .fileio import (
    atomic_path,
    check_outputs,
    check_tif_path,
    check_writable,
    file_is_whole,
    parse_shard,
    read_json,
    write_json,
)
from .geotiff import covering_window, read_dtm_cover, read_geotiff, read_grid, write_geotiff
from .layout import sidecar_of
from .map_sun import map_site, required_map_sun
from .sfs import SfsConfig, TileResult, as_brightness, solve_tile
from .site import resample_to
from .sun import check_sun


@dataclass(frozen=True)
class Tile:
    """A tile's core (what it is responsible for) and extent (core + padding), in map pixels."""

    index: int
    core: tuple[int, int, int, int]  # row0, row1, col0, col1
    extent: tuple[int, int, int, int]


def tile_layout(height: int, width: int, tile_px: int, pad_px: int) -> list[Tile]:
    tiles = []
    for r0 in range(0, height, tile_px):
        for c0 in range(0, width, tile_px):
            r1, c1 = min(height, r0 + tile_px), min(width, c0 + tile_px)
            ext = (max(0, r0 - pad_px), min(height, r1 + pad_px), max(0, c0 - pad_px), min(width, c1 + pad_px))
            tiles.append(Tile(len(tiles), (r0, r1, c0, c1), ext))
    return tiles


def blend_weight(tile: Tile, height: int, width: int, pad_px: int) -> np.ndarray:
    """1 inside, falling linearly to ~0 over the 2 x pad the tile shares with a neighbour (none at the
    map's edge), so overlapping tiles sum to a smooth partition."""
    r0, r1, c0, c1 = tile.extent

    def ramp(n, lo_open, hi_open):
        x = np.arange(n, dtype=np.float32) + 0.5
        w = np.ones(n, np.float32)
        if pad_px and lo_open:
            w = np.minimum(w, x / (2 * pad_px))
        if pad_px and hi_open:
            w = np.minimum(w, (n - x) / (2 * pad_px))
        return w

    return np.outer(ramp(r1 - r0, r0 > 0, r1 < height), ramp(c1 - c0, c0 > 0, c1 < width))


class Blend:
    """Weighted sums of the tiles' fields over the whole map; NaN elevation stays out of the sums."""

    def __init__(self, shape):
        self.num = {k: np.zeros(shape, np.float32) for k in ("elevation", "albedo", "confidence")}
        self.den = {k: np.zeros(shape, np.float32) for k in self.num}

    def add(self, tile: Tile, result: TileResult, weight: np.ndarray) -> None:
        r0, r1, c0, c1 = tile.extent
        for k in self.num:
            v = getattr(result, k)
            ok = np.isfinite(v)
            self.num[k][r0:r1, c0:c1] += np.where(ok, v * weight, 0.0)
            self.den[k][r0:r1, c0:c1] += np.where(ok, weight, 0.0)

    def result(self) -> TileResult:
        out = {k: np.where(self.den[k] > 0, self.num[k] / np.maximum(self.den[k], 1e-12), np.nan).astype(np.float32)
               for k in self.num}
        out["confidence"] = np.nan_to_num(out["confidence"])
        return TileResult(**out)


def refine(images, suns, dtm: np.ndarray, res: float, config: SfsConfig = SfsConfig()) -> TileResult:
    """Refine `dtm` (on the images' grid) from in-memory maps, tiled and blended as the command does."""
    config.validate()
    h, w = np.asarray(dtm).shape
    pad = int(math.ceil(config.pad_m / res))
    blend = Blend((h, w))
    for tile in tile_layout(h, w, config.tile_px, pad):
        r0, r1, c0, c1 = tile.extent
        result = solve_tile([np.asarray(i)[r0:r1, c0:c1] for i in images], suns, np.asarray(dtm)[r0:r1, c0:c1],
                            res, config)
        blend.add(tile, result, blend_weight(tile, h, w, pad))
    return blend.result()


# ------------------------------------------------------------------------------------------ files

def output_paths(out_path: Path) -> dict[str, Path]:
    """The refined elevation and the rasters and record beside it."""
    return {"elevation": out_path, "confidence": out_path.with_name(out_path.stem + "_confidence.tif"),
            "albedo": out_path.with_name(out_path.stem + "_albedo.tif"), "record": sidecar_of(out_path)}


SCAN_PX = 1 << 22  # map pixels read at a time by `_brightness_span`: bounded memory on a map of any size


def _brightness_span(path: Path, grid) -> tuple[float, float] | None:
    """The least and greatest brightness of the map's pixels with signal (`as_brightness`), None if it has
    none. Read in strips and stopped once two differ: an ordinary map needs its first strip only."""
    rows = max(1, SCAN_PX // grid.width)
    span = None
    for r0 in range(0, grid.height, rows):
        b = as_brightness(read_geotiff(path, (0, r0, grid.width, min(rows, grid.height - r0))).data)
        b = b[np.isfinite(b)]
        if b.size:
            lo, hi = float(b.min()), float(b.max())
            span = (lo, hi) if span is None else (min(span[0], lo), max(span[1], hi))
            if span[0] < span[1]:
                break
    return span


def _check_inputs(map_paths: list[Path], dtm_path: Path, map_suns):
    """Every check before any work: the maps' grids and sites, their suns, the DTM's CRS and cover, the
    maps' pixels. Returns the grids, the suns and the maps without contrast (path, their one brightness)."""
    grid = read_grid(map_paths[0])
    for p in map_paths[1:]:
        g = read_grid(p)
        if not g.crs.same_as(grid.crs):
            raise UserError(f"{p} is in another CRS than {map_paths[0]}: the maps are of different sites; give maps "
                            "of one site")
        if g != grid:
            xmin, ymin, xmax, ymax = g.bounds
            a, b, c, d = grid.bounds
            if xmax <= a or xmin >= c or ymax <= b or ymin >= d:
                raise UserError(f"{p} does not overlap {map_paths[0]}: the maps are of different sites")
            raise UserError(f"{p} is not on the grid of {map_paths[0]} ({g.width}x{g.height} px at {g.res} m from "
                            f"({g.x0:.3f}, {g.y0:.3f}) vs {grid.width}x{grid.height} at {grid.res} m from "
                            f"({grid.x0:.3f}, {grid.y0:.3f})); resample it onto that grid first")
    named = {s for s in map(map_site, map_paths) if s}
    if len(named) > 1:
        raise UserError(f"the maps are of different sites ({', '.join(sorted(named))}, from their .json); give maps "
                        "of one site")
    if map_suns is not None and len(map_suns) not in (0, len(map_paths)):
        raise UserError(f"--map-sun was given {len(map_suns)} times for {len(map_paths)} maps: give it once per map "
                        "(in the order MAP.tif, then each --map), or not at all to read the maps' metadata")
    suns = []
    for i, p in enumerate(map_paths):
        suns.append(check_sun(map_suns[i] if map_suns else required_map_sun(p), f"the sun of {p}"))
    dtm_grid, window = read_dtm_cover(dtm_path, grid, what=f"the map {map_paths[0]}")
    if not np.isfinite(read_geotiff(dtm_path, window, elevation=True).data).any():
        raise UserError(f"--dtm {dtm_path}: no valid elevation over the map (all no-data); give a DTM with "
                        "heights there")
    flat = []
    for p in map_paths:
        span = _brightness_span(p, grid)
        if span is None:  # the solver would hand back the DTM and call it supported
            raise UserError(f"{p}: the map has no valid pixels (all no-data, saturated or not positive); give a "
                            "map with image data")
        if span[0] == span[1]:
            flat.append((p, span[0]))
    return grid, dtm_grid, suns, flat


def _run_key(map_paths, dtm_path, suns, config) -> str:
    def ident(p: Path):
        st = p.stat()
        return [str(p.resolve()), st.st_size, st.st_mtime_ns]

    blob = json.dumps({"maps": [ident(p) for p in map_paths], "dtm": ident(dtm_path), "suns": suns,
                       "config": asdict(config)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def sfs_geotiff(map_path, dtm_path, out_path, *, maps=(), map_suns=None, config: SfsConfig = SfsConfig(),
                shard: str | None = None, show_progress: bool = False,
                warn: Callable[[str], None] | None = None) -> dict:
    """Refine the DTM GeoTIFF from the map GeoTIFF(s) and write the refined elevation, its confidence and
    albedo rasters (martian_cli.sfs_files.output_paths) on the map's grid; returns a summary.

    map_suns: one (EL, AZ) per map (map_path first, then `maps`), or None to read each map's metadata.
    shard: "K/N" solves the K-th share of the tiles; the outputs are written once every tile is saved.
    warn: called with a one-line warning about the inputs (a map without contrast) once they are checked.
    """
    t0 = time.perf_counter()
    config.validate()
    map_paths = [Path(map_path), *(Path(m) for m in maps)]
    dtm_path = Path(dtm_path)
    out_path = check_tif_path(out_path, "--out", "the refined elevation")
    if len({p.resolve() for p in map_paths}) != len(map_paths):
        raise UserError("a map is given twice; give each map once")
    k, n = parse_shard(shard)
    grid, dtm_grid, suns, flat = _check_inputs(map_paths, dtm_path, map_suns)
    outs = output_paths(out_path)
    check_outputs({"--out": outs["elevation"], "the confidence raster": outs["confidence"],
                   "the albedo raster": outs["albedo"], "the record": outs["record"]}, [*map_paths, dtm_path])
    for label, p in outs.items():
        check_writable(p, f"the {label} output")
    for p, value in flat:
        if warn is not None:
            warn(f"{p}: every valid pixel of the map is {value:g}, so it carries no shading; the refined elevation "
                 "will stay the DTM's")

    key = _run_key(map_paths, dtm_path, suns, config)
    done = _finished(outs, key)
    if done is not None:  # a rerun of a finished job (or its twin finished first): nothing to do
        return done
    tiles_dir = out_path.with_name(out_path.name + ".tiles") / key
    pad = int(math.ceil(config.pad_m / grid.res))
    tiles = tile_layout(grid.height, grid.width, config.tile_px, pad)
    mine = [t for t in tiles if t.index % n == k]
    tiles_dir.mkdir(parents=True, exist_ok=True)
    solved, solve_s, cpu_s, solved_px = 0, 0.0, 0.0, 0  # wall and this process's CPU (a shared machine's differ)
    from .progress import progress_bar

    with progress_bar(show_progress) as bar:
        task = bar.add_task("sfs: tiles", total=len(mine))
        for tile in mine:
            path = tiles_dir / f"tile_{tile.index:05d}.npz"
            if not file_is_whole(path):
                done = _finished(outs, key)
                if done is not None:  # a twin run of the same job finished meanwhile: leave no tiles behind
                    _remove_tiles(tiles_dir)
                    return done
                ts, tc = time.perf_counter(), time.process_time()
                result = _solve_file_tile(tile, map_paths, suns, dtm_path, dtm_grid, grid, config)
                with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                    np.savez(fh, elevation=result.elevation, albedo=result.albedo, confidence=result.confidence)
                solved += 1
                solved_px += (tile.core[1] - tile.core[0]) * (tile.core[3] - tile.core[2])
                solve_s += time.perf_counter() - ts
                cpu_s += time.process_time() - tc
            bar.update(task, advance=1)

    summary = {"maps": [str(p) for p in map_paths], "dtm": str(dtm_path), "map_suns": [list(s) for s in suns],
               "size_px": [grid.width, grid.height], "res_m": grid.res, "tiles": len(tiles), "shard": f"{k}/{n}",
               "tiles_solved_now": solved, "solve_seconds": round(solve_s, 2), "solve_cpu_seconds": round(cpu_s, 2),
               "km2": grid.width * grid.height * grid.res ** 2 / 1e6}
    if solved:  # per km^2 of map the tiles solved now are responsible for (their padding is the overhead)
        km2 = solved_px * grid.res ** 2 / 1e6
        summary["seconds_per_km2"] = round(solve_s / km2, 1)
        summary["cpu_seconds_per_km2"] = round(cpu_s / km2, 1)
    missing = [t for t in tiles if not file_is_whole(tiles_dir / f"tile_{t.index:05d}.npz")]
    if missing:
        summary.update(done=False, tiles_missing=len(missing), seconds=time.perf_counter() - t0)
        return summary

    blend = Blend(grid.shape)
    for tile in tiles:
        try:
            with np.load(tiles_dir / f"tile_{tile.index:05d}.npz") as z:
                blend.add(tile, TileResult(z["elevation"], z["albedo"], z["confidence"]),
                          blend_weight(tile, grid.height, grid.width, pad))
        except FileNotFoundError:  # a twin run (another shard) wrote the outputs and removed the tiles
            done = _finished(outs, key)
            if done is None:
                raise
            return done
    result = blend.result()
    write_geotiff(outs["albedo"], result.albedo, grid)
    write_geotiff(outs["confidence"], result.confidence, grid)
    write_geotiff(outs["elevation"], result.elevation, grid)
    summary.update(done=True, outputs={k: str(v) for k, v in outs.items()},
                   # supported: refined from a map's pixels; a pixel no map shows only keeps the DTM's height
                   supported_fraction=float((np.isfinite(result.elevation) & np.isfinite(result.albedo)).mean()),
                   confident_fraction=float((result.confidence > 0.5).mean()), seconds=time.perf_counter() - t0)
    write_json(outs["record"], {"kind": "sfs", "key": key, "config": asdict(config), **summary})
    _remove_tiles(tiles_dir)
    return summary


def _remove_tiles(tiles_dir: Path) -> None:
    shutil.rmtree(tiles_dir, ignore_errors=True)
    with contextlib.suppress(OSError):  # other keys' tiles stay; a twin may have removed it already
        tiles_dir.parent.rmdir()


def _finished(outs: dict[str, Path], key: str) -> dict | None:
    """The record of a finished run with this key whose elevation is whole, else None."""
    try:
        record = read_json(outs["record"])
    except (OSError, ValueError):
        return None
    if record.get("key") != key or not file_is_whole(outs["elevation"]):
        return None
    return {**record, "already_done": True}


def _solve_file_tile(tile: Tile, map_paths, suns, dtm_path, dtm_grid, grid, config) -> TileResult:
    r0, r1, c0, c1 = tile.extent
    window = (c0, r0, c1 - c0, r1 - r0)
    tgrid = grid.window(*window)
    images = [read_geotiff(p, window).data for p in map_paths]
    dwin = covering_window(dtm_grid, tgrid.bounds)
    dtm = resample_to(read_geotiff(dtm_path, dwin, elevation=True), tgrid)
    if not np.isfinite(dtm).any():  # a tile wholly in a DTM hole: no support, NaN out
        nan = np.full(tgrid.shape, np.nan, np.float32)
        return TileResult(nan, nan.copy(), np.zeros(tgrid.shape, np.float32))
    return solve_tile(images, suns, dtm, grid.res, config)
