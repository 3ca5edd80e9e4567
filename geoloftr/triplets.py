"""Training triplets (query I_A, map window I_B, window depth I_C) with their ground-truth geometry.

Made from a renders folder (`maps/`, `queries/`, as `mars-mbl render dataset` writes it):
for every query and every map whose sun offset passes the filter, K windows of the map that overlap
the query footprint, resized to the training size.

Windows are drawn by `geoloftr.triplet_sampling` (overlap and footprint: `geoloftr.triplet_geometry`)
from the folder `geoloftr.triplet_renders` reads; `geoloftr.triplet_dataset` reads the triplets back.

On disk: `parts/part-NNNNNN.npz` (up to `per_file` triplets each: arrays `tKKK/<name>`, and the
query's `query/<id>/<name>` once per file, as one query has a triplet for every window and map) and
`manifest.json` (meta, with what the triplets are made from, and for each part its file and the index
of its triplets: query, map, sun offset, query and map suns, overlap, window in map pixels, split).
Triplet i is the i-th entry over parts in key order. Parts are the unit of work: a part holds a
fixed, ordered slice of the (query, map) pairs, shard K/N makes the parts with index % N == K, a rerun
skips parts already in the manifest, and every window is drawn from a generator seeded by (seed,
query, map), so the output does not depend on sharding or interruptions.

Arrays of one triplet (H x W the triplet size): image0, image1 (uint8), depth1 (float16, I_C: the
PRODUCT depth of the window over its maximum, 0 in DTM holes: `geoloftr.preprocess`) and the ground-truth geometry of
`geoloftr.warp` (true query depth, K0, pose in the window's local frame, true window depth, res1;
depths float32 in 1/1024 m steps), plus `origin1` (world x, y, z of the local frame's origin) to go
back to world coordinates. About 1.1-1.3 MB per 640x480 triplet.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
import zlib
from pathlib import Path

import numpy as np
from rich.console import Console

from martian_cli.errors import UserError
from martian_cli.fileio import Manifest, atomic_path, check_writable, parse_shard, read_json
from martian_cli.geotiff import read_dtm_cover
from martian_cli.layout import MAPS
from martian_cli.progress import progress_bar
from martian_cli.relight_config import RelightConfig

from .triplet_geometry import parse_sun_offsets, sun_offset
from .triplet_renders import MapRender, scan_renders
from .triplet_sampling import TripletQuery, load_triplet_query, sample_windows

FORMAT = "geoloftr-triplets/1"
QUERY_ARRAYS = ("image0", "depth0")  # stored once per query and part file
WINDOW_ARRAYS = ("image1", "depth1", "K0", "R_world_from_cam0", "center0", "truth_depth1", "res1", "origin1")
ARRAY_NAMES = QUERY_ARRAYS + WINDOW_ARRAYS
# --size per side: the models train on sizes down to 16 px (8 px leaves BatchNorm one coarse value), but
# below 64 the 1/8 coarse grid keeps few cells off its border to match and ALIKED's 1/32 block under 2x2;
# above 2048 a part of 256 triplets reaches gigabytes and a batch no longer fits a GPU
SIZE_RANGE = (64, 2048)


def _seed_of(*parts) -> list[int]:
    return [int(p) if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]


def _split_hash(query_id: str) -> float:
    return int(hashlib.sha1(query_id.encode()).hexdigest()[:8], 16) / 2**32


def val_queries(query_ids, val_fraction: float) -> set[str]:
    """The held-out queries (all their triplets): a stable, seed-independent `val_fraction` of them, and
    when that rounds to none of a few queries, the one of lowest hash, so that a fraction above 0 always
    holds one out (with at least two queries)."""
    ids = sorted(set(query_ids))
    val = {q for q in ids if _split_hash(q) < val_fraction}
    if not val and val_fraction > 0 and len(ids) >= 2:
        val = {min(ids, key=_split_hash)}
    return val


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
    manifest are skipped), and must use the same settings and renders (the meta's `made_from`). A render
    dataset that is not fully rendered is refused (`scan_renders`).
    """
    width, height = size
    lo, hi = SIZE_RANGE
    if not (lo <= width <= hi and lo <= height <= hi) or width % 8 or height % 8:
        raise UserError(f"--size {width}x{height}: width and height must be multiples of 8 from {lo} to {hi} pixels")
    if not 0 < min_overlap <= 1:
        raise UserError(f"--min-overlap {min_overlap}: must lie in (0, 1]")
    for option, value in (("--windows-per-query", windows_per_query), ("--per-file", per_file)):
        if value < 1:
            raise UserError(f"{option} {value}: must be at least 1")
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
    out = check_writable(out, "--out", folder=True)
    old = _existing_triplets(out)
    pairs, names = [], {"queries": [], "maps": []}
    for i, folder in enumerate(folders):
        queries, maps = scan_renders(folder)
        if dtms:
            maps = [dataclasses.replace(m, elevation_path=_check_dtm(dtms[i], m)) for m in maps]
        if len(folders) > 1:
            queries = [dataclasses.replace(q, id=f"{folder.resolve().name}/{q.id}") for q in queries]
            maps = [dataclasses.replace(m, name=f"{folder.resolve().name}/{m.name}") for m in maps]
        names["queries"] += [q.id for q in queries]
        names["maps"] += [m.name for m in maps]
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
    meta = {"format": FORMAT, "size": [width, height], "windows_per_query": windows_per_query,
            "min_overlap": min_overlap, "sun_offsets": [list(el_r), list(az_r)],
            "altitude_range": list(altitude_range), "seed": seed, "val_fraction": val_fraction,
            "per_file": per_file, "made_from": _made_from(names)}
    if maps_per_query is not None or len(folders) > 1:  # recorded only when used: older folders still resume
        meta["renders"] = [str(f) for f in folders]
        meta["maps_per_query"] = maps_per_query
    if dtms:  # recorded only when given, so folders made before the option still resume
        meta["dtm"] = [str(d) for d in dtms]
    if relight:  # recorded only when on, so folders made before the option still resume
        meta["relight"] = {"enabled": True, "config": dataclasses.asdict(RelightConfig())}
    done = _check_resume(out, old, meta)
    held_out = val_queries([q.id for q, _, _ in pairs], val_fraction)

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
                                      "split": "val" if q.id in held_out else "train"})
                    bar.advance(task, 1)
            manifest.add(key, {"file": rel, "triplets": index})
            written += len(index)
    merged = manifest.merge()
    total = sum(len(e["triplets"]) for e in merged["items"].values())
    return {"out": str(out), "written": written, "not_found": not_found, "parts": len(mine), "total_triplets": total,
            "pairs": len(pairs), "shard": f"{k_shard}/{n_shard}"}


def _check_dtm(path: Path, m: MapRender) -> Path:
    """An elevation GeoTIFF in map m's CRS that covers it, or a one-line UserError."""
    read_dtm_cover(path, m.grid, what=f"map {m.name}")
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


def not_triplets(meta: dict) -> str:
    """What a folder whose manifest.json is not of triplets is, by its meta (for messages)."""
    if {"site", "config"} <= set(meta):  # what `render dataset` records
        return "a render dataset (its manifest.json lists renders)"
    return "not a triplets folder (its manifest.json is not of triplets)"


def _made_from(names: dict[str, list[str]]) -> dict:
    """What the triplets are made from: the number of queries and maps, and a digest of their names
    (folder-prefixed with several --renders), so that a rerun on renders that changed is refused."""
    digest = hashlib.sha1(json.dumps({k: sorted(v) for k, v in names.items()}).encode()).hexdigest()
    return {"queries": len(names["queries"]), "maps": len(names["maps"]), "names_sha1": digest}


def _existing_triplets(out: Path) -> dict | None:
    """The manifest of the triplets `out` already holds (None: none yet). A folder another command made
    is refused before any work: its files must neither mix with triplets nor be deleted as theirs."""
    if (out / MAPS).is_dir():
        raise UserError(f"--out {out} is a render dataset (it has {MAPS}/); give a new folder for the triplets")
    path = out / "manifest.json"
    if not path.exists():
        # an interrupted first run leaves only parts/ (unfinished files under temporary names): resumable
        if out.exists() and {p.name for p in out.iterdir()} - {"parts", "manifest.d"}:
            raise UserError(f"{out}: exists and is not a triplets folder; choose a new --out")
        return None
    try:
        old = read_json(path)
    except (ValueError, UnicodeDecodeError) as exc:
        # as `render dataset` does for its own: manifest.json is only the merge of the shards' files
        if not any((out / "manifest.d").glob("*.json")):
            raise UserError(f"{path}: not valid JSON ({exc}) and there is no manifest.d/ to rebuild it from; "
                            "give a new --out") from None
        try:
            old = Manifest(out).merge()
        except (ValueError, UnicodeDecodeError) as exc2:
            raise UserError(f"{path}: not valid JSON, and a file of manifest.d/ it is rebuilt from is not either "
                            f"({exc2}); give a new --out") from None
    if old.get("meta", {}).get("format") != FORMAT:
        raise UserError(f"--out {out} is {not_triplets(old.get('meta', {}))}; give a new folder for the triplets")
    return old


def _check_resume(out: Path, old: dict | None, meta: dict) -> set[str]:
    """Parts already made (by any shard) of the triplets manifest `old` (None: none); refuse to mix triplets
    of other settings or other renders into `out`."""
    if old is None:
        return set()
    old_meta = old.get("meta", {})
    if old_meta != meta:
        items = old.get("items", {})
        if not any(item.get("triplets") for item in items.values() if isinstance(item, dict)):
            # a run that made no triplet leaves nothing to keep: start afresh with these settings
            files = [out / item["file"] for item in items.values() if isinstance(item, dict) and item.get("file")]
            for f in [*files, out / "manifest.json", *sorted((out / "manifest.d").glob("*.json"))]:
                f.unlink(missing_ok=True)
            return set()
        differ = sorted(k for k in set(meta) | set(old_meta) if meta.get(k) != old_meta.get(k))
        if differ == ["made_from"]:
            then, now = old_meta.get("made_from"), meta["made_from"]
            if then is None:  # a rerun could add nothing to triplets of other renders, without a word
                raise UserError(f"{out}: holds triplets made before make-triplets recorded the renders they are of, "
                                "so a rerun cannot check they are these; give a new --out")
            raise UserError(f"{out}: holds triplets made from other renders ({then['queries']} queries and "
                            f"{then['maps']} maps then, {now['queries']} and {now['maps']} now, or other names); "
                            "give a new --out for triplets of these renders")
        raise UserError(f"{out}: holds triplets made with other settings ({', '.join(differ)} differ); use a new "
                        "--out or the same options")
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
