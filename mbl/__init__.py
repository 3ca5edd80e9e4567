"""mbl: map-based localization for Mars rotorcraft (the application layer of mars-mbl)."""


def localize(*args, **kwargs):
    """Localize one query image against a georeferenced map (see `mbl.localize.localize`)."""
    from .localize import localize as _localize

    return _localize(*args, **kwargs)
