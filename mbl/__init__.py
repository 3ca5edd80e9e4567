"""mbl: map-based localization for Mars rotorcraft (the application layer of mars-mbl)."""

# Bound eagerly: a lazy wrapper named `localize` would be replaced by the submodule `mbl.localize`
# as soon as anything imports it, and `mbl.localize(...)` would stop being callable.
from .localize import LocalizeConfig, localize

__all__ = ["LocalizeConfig", "localize"]
