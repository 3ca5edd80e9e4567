"""The matcher registry: one name per matcher, one interface (`mbl.matchers.base.Matcher`)."""

from __future__ import annotations

from pathlib import Path

from martian_cli.errors import UserError

from .base import Matcher, Matches

MATCHERS = ("geoloftr", "loftr", "sift", "disk-lg", "aliked-lg")


def shipped_weights() -> list[Path]:
    """The checkpoints shipped with the package (geoloftr/weights/*.pt)."""
    import importlib.util

    spec = importlib.util.find_spec("geoloftr")
    roots = [Path(p) / "weights" for p in (spec.submodule_search_locations or [])] if spec else []
    return sorted(p for root in roots if root.is_dir() for p in root.glob("*.pt"))


# SIFT stays the default while the shipped Geo-LoFTR is the short CPU-trained compact model: on the
# benchmark renders it localizes fewer queries than SIFT (docs/results.md, docs/models.md). Switch this
# to "geoloftr" when weights trained at the paper's scale ship.
DEFAULT_MATCHER = "sift"


def default_matcher() -> str:
    """The matcher `localize` uses when none is named (see DEFAULT_MATCHER)."""
    return DEFAULT_MATCHER


def make_matcher(name: str, weights: str | None = None, device=None) -> Matcher:
    """Build a matcher by registry name; `weights` is a checkpoint path (loftr/geoloftr only)."""
    if name == "sift":
        from .sift import SiftMatcher  # CPU only: `device` does not apply

        return SiftMatcher(weights)
    if name in ("disk-lg", "aliked-lg"):
        from .disk_lightglue import KeypointLightGlue

        return KeypointLightGlue(name.split("-")[0], weights, device=device)
    if name in ("loftr", "geoloftr"):
        from .loftr import LoftrMatcher

        return LoftrMatcher(name, weights, device=device)
    raise UserError(f"unknown matcher {name!r}; choose one of {', '.join(MATCHERS)}")


__all__ = ["MATCHERS", "Matcher", "Matches", "default_matcher", "make_matcher", "shipped_weights"]
