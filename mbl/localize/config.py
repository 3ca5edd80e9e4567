"""`LocalizeConfig`: the pipeline's settings, by name (`CONFIGS`) or from a TOML file (`load_config`).

A TOML file holds the fields of the `config` block a pose JSON records: top-level keys are
LocalizeConfig's fields, the tables `[plausibility]` and `[relight_config]` its nested ones. Keys left out
keep the defaults.

    search_size_m = 500.0
    resize_long_side = 480

    [relight_config]
    sky = 0.1
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from martian_cli.errors import UserError
from martian_cli.relight_config import RelightConfig

from ..acceptance import ACCEPT_LEVELS, Plausibility


@dataclass
class LocalizeConfig:
    """Pipeline settings; the defaults are the paper's (see shared/facts/loftr_geoloftr.md)."""

    search_size_m: float = 1000.0  # side of the square search area around a prior
    # map window width on the ground, metres: the paper's 1024 px windows on HiRISE's 0.25 m/px, so that a map
    # of any resolution is cut at the scale the learned matchers were trained at (a 0.5 m/px map in
    # 1024 px windows halves that scale, and LoFTR / Geo-LoFTR find no inliers); height follows the query aspect
    window_width_m: float = 256.0
    window_overlap: float = 0.10
    resize_long_side: int = 640  # query and windows are resized to this long side before matching
    max_invalid_elevation: float = 0.10  # skip windows with at least this fraction of NaN elevation
    max_shadow: float = 0.60  # skip windows with at least this fraction of shadow pixels
    shadow_intensity: int = 5  # 8-bit intensity at or below which a pixel is shadow
    top_k_per_window: int | None = None  # None: the matcher's own (`Matcher.top_k_per_window`)
    conf_threshold: float = 0.95  # global confidence threshold, lowered by conf_step ...
    conf_step: float = 0.05
    min_matches: int | None = None  # ... until at least this many matches remain (or it reaches 0); None: the
    # matcher's own (`Matcher.min_matches`: the paper's 100 for keypoint matchers, more for LoFTR/Geo-LoFTR)
    ransac_iterations: int = 1000
    ransac_reproj_px: float = 1.5  # in query pixels
    ransac_confidence: float = 0.999
    # without a tilt prior, PnP also seeds a pose from a level camera's two-point RANSAC at this looser
    # threshold (query px), then refines it free in six degrees of freedom (mbl.gravity_pnp); cv2's
    # RANSAC (samples of four or more) finds nothing at the 2-5% inlier ratios of a moved sun.
    # 0: cv2's RANSAC alone
    level_seed_px: float = 12.0
    # the second look (mbl.localize.view): the map seen from the pose found, matched once more; its
    # matches farther than view_radius_px (prepared query px) from where the pose puts them are dropped.
    # 0: off (one pass, as the acceptance was calibrated; the second look changes the pose, not the verdict)
    view_radius_px: float = 24.0
    # ... and its pose replaces the first only from at least this many inliers (and more than the first's):
    # started 9-59 m off on purpose, it found poses 7-14 m off from 9-13 inliers (docs/results.md)
    view_min_inliers: int = 24
    tilt_prior_sigma_deg: float = 0.5  # the attitude's accuracy (1 sigma) when a tilt prior is given (IMU)
    # the DTM's vertical error (1 sigma, m) at the footprint's scale, carried into the position covariance;
    # 0: the covariance is PnP's alone, as the acceptance was calibrated (benchmark DTMs: 0.25 m noise)
    dtm_sigma_m: float = 0.0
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

    def window_px(self, map_res_m: float) -> int:
        """The map window's width in pixels of a map at `map_res_m` metres per pixel (at least 64)."""
        if not (math.isfinite(self.window_width_m) and self.window_width_m > 0):
            raise UserError(f"window_width_m = {self.window_width_m}: must be a finite number of metres > 0")
        return max(64, int(round(self.window_width_m / map_res_m)))

    def for_matcher(self, m) -> LocalizeConfig:
        """These settings with the fields left to the matcher (None) taken from `m`: what a result records."""
        return dataclasses.replace(self, **{k: getattr(m, k) for k in MATCHER_FIELDS if getattr(self, k) is None})


MATCHER_FIELDS = ("top_k_per_window", "min_matches")  # None in a config: each matcher's own


# Named configurations: name -> the fields that differ from the defaults.
CONFIGS: dict[str, dict] = {
    "default": {},  # the paper's settings
    "per-pair": {"per_pair": True},  # the paper's own path, for benchmarks against its numbers
}


def load_config(name_or_path: str | os.PathLike) -> LocalizeConfig:
    """A named configuration (see CONFIGS) or a TOML file (a path ending in .toml, or an existing file)."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix.lower() != ".toml" and not path.is_file():
        if text not in CONFIGS:
            raise UserError(f"--config {text!r}: no such named configuration; choose one of {', '.join(CONFIGS)} "
                            "or give a .toml file")
        return config_from_dict(CONFIGS[text], f"configuration {text!r}")
    if not path.is_file():
        raise UserError(f"--config {path}: no such config file")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    return config_from_dict(doc, str(path))


# The numbers a config file may set, each within (lo, hi) (None: unbounded; both ends allowed): a value
# outside makes every query fail in a way that names no setting (shadow_intensity = 300: "all shadow").
RANGES = {
    "search_size_m": (1e-3, None), "window_overlap": (0.0, 0.9), "resize_long_side": (64, 8192),
    "max_invalid_elevation": (0.0, 1.0), "max_shadow": (0.0, 1.0), "shadow_intensity": (0, 254),
    "top_k_per_window": (1, None), "conf_threshold": (0.0, 1.0), "conf_step": (1e-3, 1.0), "min_matches": (1, None),
    "ransac_iterations": (1, None), "ransac_reproj_px": (1e-3, None), "ransac_confidence": (0.5, 0.999999),
    "level_seed_px": (0.0, None), "view_radius_px": (0.0, None), "view_min_inliers": (4, None),
    "tilt_prior_sigma_deg": (1e-3, 45.0), "min_inliers": (4, None), "batch_size": (1, None),
    "min_query_px": (8, None), "query_max_shadow": (0.0, 1.0), "query_min_std": (0.0, 255.0),
    "relight_margin_m": (0.0, None), "dtm_sigma_m": (0.0, 1000.0),
}


def _check_ranges(cfg: LocalizeConfig, where: str) -> None:
    for name, (lo, hi) in RANGES.items():
        v = getattr(cfg, name)
        if v is None:
            continue
        if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            span = f"{lo:g}..{hi:g}" if hi is not None else f"at least {lo:g}"
            raise UserError(f"{where}: {name} = {v}: must be {span}")


def config_from_dict(values: dict, where: str) -> LocalizeConfig:
    """LocalizeConfig with `values` (its fields, nested ones as dicts) over the defaults, each checked."""
    cfg = _replaced(LocalizeConfig(), values, where, "")
    _check_ranges(cfg, where)
    if cfg.accept not in ACCEPT_LEVELS:
        raise UserError(f"{where}: accept = {cfg.accept!r}: choose one of {', '.join(ACCEPT_LEVELS)}")
    cfg.relight_config.validate()
    try:
        cfg.window_px(1.0)  # its range, checked here so a bad file fails before any work
    except UserError as exc:
        raise UserError(f"{where}: {exc}") from None
    return cfg


def _replaced(obj, values: dict, where: str, table: str):
    """`obj` (a dataclass) with `values` in place of its fields; unknown keys and wrong types refused."""
    names = [f.name for f in dataclasses.fields(obj)]
    changes = {}
    for key, value in values.items():
        name = f"{table}.{key}" if table else key
        if key not in names:
            raise UserError(f"{where}: unknown key {name!r}; known{f' in [{table}]' if table else ''}: "
                            f"{', '.join(names)}")
        default = getattr(obj, key)
        if dataclasses.is_dataclass(default):
            if not isinstance(value, dict):
                raise UserError(f"{where}: {name} is a table: write it as [{name}]")
            changes[key] = _replaced(default, value, where, name)
        else:
            changes[key] = _typed(value, default, where, name)
    return dataclasses.replace(obj, **changes)


def _typed(value, default, where: str, name: str):
    """`value` as the type of `default` (an int is a float too; a list of numbers a tuple)."""
    def number(v) -> bool:
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    if default is None and name in MATCHER_FIELDS:  # left to the matcher: a count when given
        ok, want = isinstance(value, int) and not isinstance(value, bool) and value >= 1, "a whole number >= 1"
    elif isinstance(default, bool):
        ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, want = isinstance(value, int) and not isinstance(value, bool), "a whole number"
    elif isinstance(default, float):
        ok, want = number(value), "a number"
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok, want = isinstance(value, str), "a string"
    else:  # a tuple of numbers
        ok, want = isinstance(value, list) and len(value) == len(default) and all(map(number, value)), \
            f"a list of {len(default)} numbers"
        value = tuple(float(v) for v in value) if ok else value
    if not ok:
        raise UserError(f"{where}: {name} = {value!r}: expected {want}")
    return value
