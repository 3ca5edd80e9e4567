"""The renders folder triplets are made from (`maps/`, `queries/`, as `mars-mbl render dataset` writes it):
its queries (image, true depth, camera, pose, sun) and maps (image, product and true depth, sun, grid),
every file they need checked (and, for a render dataset, that all it plans is rendered), and a map's
product depth over a window.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from martian_cli.dataset import DatasetConfig, map_suns
from martian_cli.errors import UserError
from martian_cli.fileio import read_json
from martian_cli.frames import Grid, PinholeCamera
from martian_cli.geotiff import covering_window, read_dtype, read_geotiff, read_grid, sample_max
from martian_cli.layout import MAPS, QUERIES, map_files, query_files
from martian_cli.site import resample_to

from .preprocess import declared_bits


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
    cover = covering_window(read_grid(m.elevation_path), wgrid.bounds)
    return m.z_top - resample_to(read_geotiff(m.elevation_path, cover, elevation=True), wgrid)


def _sun_of(meta: dict, path: Path) -> tuple[float, float]:
    """(elevation, compass azimuth) in degrees from the renderer's sun block."""
    sun = meta.get("sun")
    try:
        return float(sun["elevation_deg"]), float(sun["azimuth_deg"])
    except (TypeError, KeyError, ValueError):
        raise UserError(f"{path}: no sun block (elevation_deg, azimuth_deg); re-render it with `mars-mbl render`") from None


def check_rendered(folder: Path) -> None:
    """Refuse a render dataset that its manifest.json shows unfinished: items its config plans that are
    not rendered yet (shards still running, or stopped), or listed ones whose files are gone. Triplets of
    the rest would train on a part of it without a word. A folder without manifest.json (`mars-mbl render`
    frames) plans nothing to compare."""
    path = folder / "manifest.json"
    if not path.exists():
        return
    try:
        manifest = read_json(path)
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid JSON ({exc}); rerun `mars-mbl render dataset` with the same options "
                        "to rebuild it") from None
    items = manifest.get("items", {})
    config = manifest.get("meta", {}).get("config")
    try:  # the maps and observations `render dataset` renders for this config
        plan = DatasetConfig(observations=int(config["observations"]), az_convention=config["az_convention"],
                             map_sun_el_deg=tuple(config["map_sun_el_deg"]),
                             map_sun_az_deg=tuple(config["map_sun_az_deg"]))
        planned = len(map_suns(plan)) + plan.observations
    except (KeyError, TypeError, ValueError):  # no config (not made by `render dataset`): the listed items
        planned = len(items)
    gone = sum(not all((folder / f).is_file() for f in item.get("files", [])) for item in items.values())
    missing = max(0, planned - len(items)) + gone
    if missing:
        raise UserError(f"{folder}: {missing} of the {max(planned, len(items))} maps and queries of this render "
                        f"dataset are missing ({missing - gone} not rendered yet, {gone} listed but with files gone); "
                        "finish them by rerunning `mars-mbl render dataset` with the same options (every shard)")


def scan_renders(folder: str | Path) -> tuple[list[QueryRender], list[MapRender]]:
    """Queries and maps of a renders folder, sorted by id/name; every file they need checked."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: no such renders folder; make one with `mars-mbl render dataset`")
    check_rendered(folder)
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
                              declared_bits(meta, read_dtype(paths[0]), lambda p=paths[0]: sample_max(p))))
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
