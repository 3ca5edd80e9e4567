"""`mars-mbl bench accuracy`: render what an experiment needs, localize every query with every matcher.

    results/
      renders/site100-512m-<hash>/   site, maps/, queries/ (mbl.bench.renders; shared by experiments)
      <experiment>/config.json       what the rows were made with; a different configuration is refused
      <experiment>/rows/K-of-N.jsonl one line per (condition, query, matcher), appended as they finish
      <experiment>/errors.csv, summary.md, *.png   written by `write_report` (and `bench merge`)
      renders/<...>/cache/relit/<key>.tif  search areas relit for the `+relight` variants, one per map,
                                     query sun and area (shared by every relit matcher and rerun)

Everything resumes: renders are listed in the render folder's manifest when complete, rows are keyed by
(condition, query, matcher) and skipped when present. Shard K/N takes the K-th contiguous block of the
(condition, query) units in condition order, so a shard needs few maps; `render_only` renders the
K-th share of everything instead, so shards can render first and localize after without duplicates.

A matcher named `NAME+relight` (sift+relight, geoloftr+relight, ...) is `NAME` run on the map relit from
its render sun to the query's (`localize(..., relight=True)`); rows, tables and plots carry that name.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import parse_shard, read_json, write_json
from martian_cli.layout import sidecar_of
from mbl.acceptance import RELIGHT_SUFFIX, SFS_SUFFIX, TILT_SUFFIX, position_sigma
from mbl.cache import FeatureCache
from mbl.gravity_pnp import imu_tilt_reading
from mbl.matchers.base import Matcher

from .experiments import (
    Condition,
    Experiment,
    Protocol,
    get_experiment,
    get_protocol,
)
from .renders import BenchRenders
from .report import write_report
from .rows import EVIDENCE_KEYS, RowWriter, judged, read_rows, row_key

FEATURE_MEMORY_BYTES = 4 << 30  # one map's window features per matcher (30 full-size LoFTR windows ~1.3 GB)
RELIT_MEMORY_BYTES = 512 << 20  # relit areas kept in memory (a paper-size 1 km^2 area: 17 MB at 8 bits)
# ------------------------------------------------------------------------------------ configuration

def experiment_config(exp: Experiment, protocol: Protocol, renders: BenchRenders, localize_config) -> dict:
    """What a results folder's rows depend on, besides the matchers (recorded one by one), as JSON has it."""
    return json.loads(json.dumps({
        "experiment": exp.name,
        "protocol": protocol.to_dict(),
        "renders": {"folder": renders.folder.name, **renders.spec},
        "localize": dataclasses.asdict(localize_config),
        "prior": "true camera position (the paper's search area is centred on the query)",
        "azimuth_convention": "compass (clockwise from north) in *_az_deg; paper (counterclockwise from east) "
                              "in *_paper_az_deg",
    }))


def _flat(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def describe_difference(old: dict, new: dict, limit: int = 3) -> str:
    a, b = _flat(old), _flat(new)
    keys = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
    parts = [f"{k} {a.get(k)!r} -> {b.get(k)!r}" for k in keys[:limit]]
    return ", ".join(parts) + (f" and {len(keys) - limit} more" if len(keys) > limit else "")


def open_results(folder: Path, config: dict, matchers: dict[str, str]) -> None:
    """Create `folder/config.json`, or check that the rows in the folder were made with this configuration
    and that each matcher already in it used the same weights; new matchers are added."""
    path = folder / "config.json"
    if path.exists() and read_rows(folder):  # a folder without rows has nothing to mix up
        old = read_json(path)
        base = {k: v for k, v in old.items() if k != "matchers"}
        if base != config:
            raise UserError(f"{folder} holds results of another configuration ({describe_difference(base, config)}); "
                            "refusing to mix them: use another --out or delete that folder")
        known = old.get("matchers", {})
        for name, ident in matchers.items():
            if name in known and known[name] != ident:
                raise UserError(f"{folder} holds {name} results made with other weights ({known[name]} vs "
                                f"{ident}); refusing to mix them: use another --out")
        matchers = {**known, **matchers}
    write_json(path, {**config, "matchers": matchers})


def rotation_error_deg(Ra, Rb) -> float:
    c = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def make_row(exp_name: str, cond: Condition, i: int, query_meta: dict, map_name: str, result: dict,
             matcher: str | None = None) -> dict:
    """One errors.csv row from a localize result and the query's ground truth; `matcher`: the name the
    row carries (a variant's, e.g. sift+relight; default the result's matcher)."""
    truth_c = np.asarray(query_meta["center_world"], float)
    row = {"experiment": exp_name, "condition": cond.key, "query": i, "matcher": matcher or result["matcher"],
           "status": result["status"], "error_m": None, "error_xy_m": None, "error_z_m": None,
           "rotation_error_deg": None, "num_inliers": result.get("num_inliers", 0),
           "num_matches": result.get("num_matches", 0), "runtime_s": result["runtime_s"]["total"],
           "altitude_m": float(query_meta["altitude_agl"]),
           "query_sun_el_deg": cond.query_sun.elevation_deg, "query_sun_az_deg": cond.query_sun.azimuth_deg,
           "query_sun_paper_az_deg": cond.query_sun.paper_azimuth_deg, "query_lmst": cond.query_sun.lmst,
           "map": map_name, "map_sun_el_deg": cond.map_sun.elevation_deg,
           "map_sun_az_deg": cond.map_sun.azimuth_deg, "map_sun_paper_az_deg": cond.map_sun.paper_azimuth_deg,
           "reason": result.get("reason"), "weights": result.get("weights"),
           "relight_cache": result.get("relight", {}).get("cache")}
    ev = result.get("evidence") or {}
    row.update({f"ev_{k}": ev.get(k) for k in EVIDENCE_KEYS})
    cov = result.get("position_covariance_m2")
    row["position_sigma_m"] = position_sigma(cov)
    # every PnP pose, accepted or refused, keeps its errors: acceptance can be recalibrated from the rows
    pose = result.get("center_world", result.get("candidate_center_world"))
    if pose is not None:
        d = np.asarray(pose, float) - truth_c
        R = result.get("R_world_from_cam", result.get("candidate_R_world_from_cam"))
        row.update(pose_error_m=float(np.linalg.norm(d)), pose_error_xy_m=float(np.hypot(d[0], d[1])),
                   pose_error_z_m=float(d[2]),
                   pose_rotation_error_deg=rotation_error_deg(R, query_meta["R_world_from_cam"]))
    look = result.get("second_look")
    if look is not None:  # what the second look changed: the first pass's error beside the final one
        row.update(second_look_used=look["used"], second_look_inliers=look["num_inliers"],
                   first_pose_error_m=float(np.linalg.norm(np.asarray(look["first_center_world"], float) - truth_c)))
    return judged(row)


# ------------------------------------------------------------------------------------------- matchers

# The relit baselines the default run carries beside the plain matchers (issue 7): one per kind of
# matcher (hand-made, learned keypoints, ours), not all five, to keep the default under an hour.
DEFAULT_RELIT = ("sift", "disk-lg", "geoloftr")


def default_matchers(weights: dict[str, str]) -> list[str]:
    """Every registered matcher that can run here (loftr/geoloftr only with weights, given or shipped),
    then the relit variants of DEFAULT_RELIT among them."""
    from mbl.matchers import LEARNED, MATCHERS
    from mbl.matchers.loftr import shipped_checkpoint

    plain = [m for m in MATCHERS if m not in LEARNED or m in weights or shipped_checkpoint(m)]
    return plain + [m + RELIGHT_SUFFIX for m in DEFAULT_RELIT if m in plain]


SFS_RELIGHT_SUFFIX = SFS_SUFFIX + RELIGHT_SUFFIX  # relit from the DTM refined by shape from shading
# TILT_SUFFIX comes last of all: PnP given the camera's attitude as an IMU measures it (the true pitch and
# roll plus Gaussian noise of the protocol's tilt_noise_deg per axis; mbl.gravity_pnp)


def split_variant(name: str) -> tuple[str, bool]:
    """A benchmark matcher name -> (registry name, relight): sift -> (sift, False), sift+relight,
    sift+sfs+relight and sift+relight+tilt -> (sift, True)."""
    base, plus, suffix = name.removesuffix(TILT_SUFFIX).partition("+")
    if not plus:
        return base, False
    if plus + suffix not in (RELIGHT_SUFFIX, SFS_RELIGHT_SUFFIX):
        raise UserError(f"unknown matcher variant {name!r}: the suffixes are {RELIGHT_SUFFIX} and {SFS_RELIGHT_SUFFIX}, "
                        f"then optionally {TILT_SUFFIX} (e.g. sift{RELIGHT_SUFFIX}{TILT_SUFFIX})")
    return base, True


def check_matchers(names: list[str], weights: dict[str, str]) -> None:
    from mbl.matchers import MATCHERS

    for name in weights:
        if name.endswith(RELIGHT_SUFFIX):
            raise UserError(f"--weights {name}=...: name the matcher without {RELIGHT_SUFFIX} "
                            f"({split_variant(name)[0]}=CKPT serves both variants)")
    for name in (*[split_variant(n)[0] for n in names], *weights):
        if name not in MATCHERS:
            raise UserError(f"unknown matcher {name!r}; choose from {', '.join(MATCHERS)} (each also as "
                            f"NAME{RELIGHT_SUFFIX})")
    if len(set(names)) != len(names):
        raise UserError(f"--matchers {','.join(names)} names a matcher twice")
    if not names:
        raise UserError("no matchers to run; name some with --matchers")
    unused = [name for name in weights if name not in {split_variant(n)[0] for n in names}]
    if unused:  # most likely a typo in one of the two options
        raise UserError(f"--weights {unused[0]}=...: {unused[0]} is not among --matchers {','.join(names)}; add it "
                        "there or drop the option")


# -------------------------------------------------------------------------------------------- run

def units_of(exp: Experiment, queries: int, shard: tuple[int, int]) -> list[tuple[Condition, int]]:
    """Shard K of N: the K-th contiguous block of the (condition, query) units, condition-major."""
    units = [(c, i) for c in exp.conditions for i in range(queries)]
    k, n = shard
    return units[len(units) * k // n:len(units) * (k + 1) // n]


def run_accuracy(experiment: str, out: str | os.PathLike = "results", *, matchers: list[str] | None = None,
                 weights: dict[str, str] | None = None, queries: int | None = None, protocol: str = "small",
                 conditions: list[str] | None = None, shard: str | None = None, render_only: bool = False,
                 protocol_overrides: dict | None = None, threads: int | None = None,
                 show_progress: bool = True) -> dict:
    """Run (or resume) one experiment; returns {"folder", "rows", "rendered", "report"}.

    matchers: registry names (default: all that can run here); weights: {matcher: checkpoint};
    queries: per condition (default: the protocol's); conditions: a subset of the experiment's keys;
    shard: "K/N"; render_only: render this shard's share of the renders and stop;
    protocol_overrides: Protocol fields (site_size_m, altitude_m, camera, render, ...) for small runs.
    """
    exp = get_experiment(experiment, conditions)
    proto = get_protocol(protocol, queries, **(protocol_overrides or {}))
    k, n = parse_shard(shard)
    weights = dict(weights or {})
    names = list(matchers) if matchers is not None else default_matchers(weights)
    check_matchers(names, weights)
    if exp.parts:  # altitude: the analysis of two other experiments' rows
        parts = [run_accuracy(part, out, matchers=names, weights=weights, queries=queries, protocol=protocol,
                              shard=shard, render_only=render_only, protocol_overrides=protocol_overrides,
                              threads=threads, show_progress=show_progress) for part in exp.parts]
        folder = Path(out) / exp.name
        report = None
        if not render_only and n == 1:
            report = write_report(folder, [Path(p["folder"]) for p in parts], exp)
        return {"folder": str(folder), "rows": sum(p["rows"] for p in parts),
                "rendered": sum(p["rendered"] for p in parts), "report": report}

    renders = BenchRenders(Path(out) / "renders", proto)
    label = f"{exp.name}-{k}-of-{n}"
    if render_only:
        items = [("map", c.map_sun, 0) for c in exp.conditions]
        items += [("query", c.query_sun, i) for c in exp.conditions for i in range(proto.queries)]
        mine = list(dict.fromkeys(items))[k::n]
        made = renders.ensure([s for kind, s, _ in mine if kind == "map"],
                              [(s, i) for kind, s, i in mine if kind == "query"], label, show_progress)
        return {"folder": str(renders.folder), "rows": 0, "rendered": made, "report": None}

    from mbl.localize import LocalizeConfig

    if threads:
        import torch

        torch.set_num_threads(int(threads))
    # a +tilt variant's attitude is the truth plus the protocol's noise, and PnP is told that accuracy
    lcfg = LocalizeConfig(search_size_m=proto.search_size_m, tilt_prior_sigma_deg=proto.tilt_noise_deg)
    folder = Path(out) / exp.name
    built = _build_variants(names, weights)  # bad weights fail before anything is written
    config, idents = experiment_config(exp, proto, renders, lcfg), {v.name: v.identity() for v in built}
    open_results(folder, config, idents)  # refuse to mix before spending time on renders
    units = units_of(exp, proto.queries, (k, n))
    made = renders.ensure([c.map_sun for c, _ in units], [(c.query_sun, i) for c, i in units], label, show_progress)
    done = {row_key(r) for r in read_rows(folder)}
    writer = RowWriter(folder, f"{k}-of-{n}")
    count = _localize_units(exp, units, built, renders, lcfg, done, writer, show_progress)
    report = None
    if n == 1:
        report = write_report(folder, [folder], exp, asked=tuple(c.key for c in exp.conditions))
    return {"folder": str(folder), "rows": count, "rendered": made, "report": report}


@dataclass(frozen=True)
class Variant:
    """A benchmark matcher: a registry matcher, run on the map as rendered or relit to the query's sun."""

    name: str  # what rows, tables and plots call it: sift, sift+relight
    matcher: Matcher  # shared by a matcher's relit variants (loftr/geoloftr: the weights for relit maps)
    relight: bool

    @property
    def sfs(self) -> bool:
        """Relit from the DTM refined from the map by shape from shading, not from the product DTM."""
        return self.matches_as.endswith(SFS_RELIGHT_SUFFIX)

    @property
    def tilt(self) -> bool:
        """PnP is given the camera's attitude (an IMU's: the truth plus the protocol's noise)."""
        return self.name.endswith(TILT_SUFFIX)

    @property
    def matches_as(self) -> str:
        """The variant whose matches this one's are (NAME+tilt differs from NAME in PnP only)."""
        return self.name.removesuffix(TILT_SUFFIX)

    def identity(self) -> str:
        relit = SFS_RELIGHT_SUFFIX if self.sfs else RELIGHT_SUFFIX if self.relight else ""
        return self.matcher.identity() + relit + (TILT_SUFFIX if self.tilt else "")


def _build_variants(names: list[str], weights: dict[str, str]) -> list[Variant]:
    from mbl.matchers import RELIT_TRAINED, make_matcher

    built, variants = {}, []
    for name in names:
        base, relight = split_variant(name)
        # NAME, NAME+relight and NAME+sfs+relight share one model, unless relit maps take other weights
        key = (base, relight and base in RELIT_TRAINED and base not in weights)
        if key not in built:
            built[key] = make_matcher(base, weights.get(base), relit=relight)
        variants.append(Variant(name, built[key], relight))
    return variants


class RelitStore(FeatureCache):
    """The localize cache for one relit map: window features in memory (a learned matcher's are tens of
    MB per window), relit areas from `relit`, a cache on disk shared by every relit variant, query and
    rerun, so each (map, query sun, area) is relit once."""

    def __init__(self, relit: FeatureCache, memory_bytes: int):
        super().__init__(None, memory_bytes)
        self.relit = relit

    def get_relit(self, key: dict):
        return self.relit.get_relit(key)

    def put_relit(self, key: dict, image, grid) -> None:
        self.relit.put_relit(key, image, grid)


def imu_tilt(query_meta: dict, cond: Condition, i: int, noise_deg: float) -> tuple[float, float]:
    """The query camera's (pitch, roll) as an IMU would give them: the truth plus Gaussian noise of
    `noise_deg` per axis, drawn from a stream fixed by the condition and the query (reruns agree)."""
    pitch, roll = (float(query_meta.get(k, 0.0)) for k in ("pitch_deg", "roll_deg"))
    return imu_tilt_reading(pitch, roll, noise_deg, [zlib.crc32(cond.key.encode()), i])


def _localize_units(exp: Experiment, units, variants: list[Variant], renders: BenchRenders, lcfg, done: set,
                    writer: RowWriter, show_progress: bool) -> int:
    """Localize each unit with each variant (variant, then map, then query: window features stay hot)."""
    from martian_cli.progress import progress_bar
    from mbl.localize import localize

    relit = FeatureCache(renders.folder / "cache", RELIT_MEMORY_BYTES)
    groups = {}  # NAME and NAME+tilt side by side, so they share one map's window features
    for v in variants:
        groups.setdefault(v.matches_as, []).append(v)
    todo = [(v, c, i) for group in groups.values() for c, i in units for v in group if (c.key, i, v.name) not in done]
    with progress_bar(show_progress) as bar:
        task = bar.add_task(f"{exp.name}: localizing", total=len(todo) or 1)
        cache, cache_for = None, None
        for v, c, i in todo:
            # one map's windows at a time; a relit map is another map per query sun
            key = (v.matches_as, c.map_sun.key, c.query_sun.key if v.relight else None)
            if cache_for != key:
                cache = RelitStore(relit, FEATURE_MEMORY_BYTES) if v.relight else FeatureCache(None, FEATURE_MEMORY_BYTES)
                cache_for = key
            qpath = renders.query_path(c.query_sun, i)
            meta = read_json(sidecar_of(qpath))
            suns = {}  # the render suns, as the flight and the map's metadata would give them
            if v.relight or v.matcher.needs_sun:
                suns["query_sun"] = (c.query_sun.elevation_deg, c.query_sun.azimuth_deg)
            if v.relight:
                suns.update(relight=True, map_sun=(c.map_sun.elevation_deg, c.map_sun.azimuth_deg))
            dtm = renders.refined_dtm(c.map_sun) if v.sfs else None  # else the map's product depth
            tilt = imu_tilt(meta, c, i, lcfg.tilt_prior_sigma_deg) if v.tilt else None
            result = localize(qpath, renders.map_path(c.map_sun), dtm=dtm, prior=tuple(meta["center_world"][:2]),
                              yaw_prior_deg=meta.get("yaw_deg"), matcher=v.matcher, cache=cache, config=lcfg,
                              tilt_prior_deg=tilt, **suns)
            writer.add(make_row(exp.name, c, i, meta, renders.map_name(c.map_sun), result, v.name))
            bar.update(task, advance=1, description=f"{exp.name}: {v.name} {c.key} q{i}")
    return len(todo)
