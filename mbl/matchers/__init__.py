"""The matcher registry: one name per matcher, one interface (`mbl.matchers.base.Matcher`)."""

from __future__ import annotations

from pathlib import Path

from martian_cli.errors import UserError

from .base import Matcher, Matches


def _sift(name: str, weights: str | None, device, relit: bool) -> Matcher:
    from .sift import SiftMatcher  # CPU only: `device` does not apply

    return SiftMatcher(weights)


def _keypoint_lightglue(name: str, weights: str | None, device, relit: bool) -> Matcher:
    from .disk_lightglue import KeypointLightGlue

    return KeypointLightGlue(name.split("-")[0], weights, device=device)


def _loftr(name: str, weights: str | None, device, relit: bool) -> Matcher:
    from .loftr import LoftrMatcher

    return LoftrMatcher(name, weights, device=device, relit=relit)


# The one table of matchers: registry name -> builder(name, weights, device, relit). The builders import
# lazily so that naming a matcher does not load torch or kornia.
_BUILDERS = {
    "geoloftr": _loftr,
    "loftr": _loftr,
    "sift": _sift,
    "disk-lg": _keypoint_lightglue,
    "aliked-lg": _keypoint_lightglue,
}
MATCHERS = tuple(_BUILDERS)
# The matchers that run a checkpoint: `--weights`, else the shipped one.
LEARNED = ("geoloftr", "loftr")
# The matchers whose shipped weights differ for relit map windows (make_matcher's `relit`).
RELIT_TRAINED = LEARNED
# The matchers that find a query at any heading; the others were trained on upright images and expect
# the query turned within about 10 deg of north-up (`localize --yaw-prior`).
ROTATION_INVARIANT = ("sift",)


def shipped_weights() -> list[Path]:
    """The checkpoints shipped with the package (geoloftr/weights/*.pt)."""
    import importlib.util

    spec = importlib.util.find_spec("geoloftr")
    roots = [Path(p) / "weights" for p in (spec.submodule_search_locations or [])] if spec else []
    return sorted(p for root in roots if root.is_dir() for p in root.glob("*.pt"))


# SIFT stays the default (issue 12, docs/results.md, session 12): at the map's own sun every matcher
# localizes (Geo-LoFTR relit 8 of 8 within 1 m) and SIFT is the cheapest.
DEFAULT_MATCHER = "sift"


# What the numbers recommend once the sun has moved (with --relight). With the second look (session 12),
# the learned pair relit leads at sun-az offsets 90-270, 40 queries within 1 m without the IMU: the LoFTR
# twin 38 on site 100 and 38 on site 102, Geo-LoFTR 32 and 34, DISK+LightGlue 26 (site 100). Geo-LoFTR took
# about a quarter of DISK+LightGlue's time per query (median 13.8 s against 53.8 s, side by side), and the
# twin has no depth branch to run. `fly` uses it by default: a flight's map is nearly always imaged at
# another time of day.
MOVED_SUN_MATCHER = "loftr"


def default_matcher() -> str:
    """The matcher `localize` uses when none is named (see DEFAULT_MATCHER)."""
    return DEFAULT_MATCHER


def make_matcher(name: str, weights: str | None = None, device=None, relit: bool = False) -> Matcher:
    """Build a matcher by registry name; `weights` is a checkpoint path (loftr/geoloftr only); `relit`: it
    will see map windows relit to the query's sun (loftr/geoloftr then take the shipped weights trained
    on such windows, when no `weights` are given)."""
    if name not in _BUILDERS:
        raise UserError(f"unknown matcher {name!r}; choose one of {', '.join(MATCHERS)}")
    return _BUILDERS[name](name, weights, device, relit)


__all__ = ["LEARNED", "MATCHERS", "MOVED_SUN_MATCHER", "RELIT_TRAINED", "Matcher", "Matches", "default_matcher", "make_matcher",
           "shipped_weights"]
