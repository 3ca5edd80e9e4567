"""A map's metadata: its acquisition sun (from the render JSON beside it, a synthetic site's `site.json`
for baked shading, or a PDS3 label for HiRISE) and the site it shows; and `read_metadata`, the one reader
of those JSON files (a map's sidecar, a site's `site.json`), so a damaged one reads the same everywhere."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import UserError
from .fileio import read_json
from .layout import SITE_FILES, SITE_JSON, sidecar_of
from .sun import check_sun

# what `read_metadata` calls a damaged file, and what to do about it
MAP_SIDECAR = "map sidecar"
SITE_METADATA = "site metadata"
_REMEDY = {MAP_SIDECAR: "fix or remove it",  # a map reads without its sidecar
           SITE_METADATA: "fix it or make the site again"}  # a folder is no site without its site.json


def read_metadata(path: str | os.PathLike, what: str = MAP_SIDECAR) -> dict:
    """A JSON object of metadata (`what`: MAP_SIDECAR, a map's <name>.json, or SITE_METADATA, a site's
    site.json), or a one-line UserError where it is damaged: unreadable, not JSON, or not an object."""
    path = Path(path)
    try:
        meta = read_json(path)
    except (OSError, ValueError) as exc:  # ValueError: JSONDecodeError and UnicodeDecodeError
        raise UserError(f"{path}: unreadable {what} ({exc}); {_REMEDY[what]}") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: unreadable {what} (a JSON {type(meta).__name__}, not an object); {_REMEDY[what]}")
    return meta


def required_map_sun(path: str | os.PathLike) -> tuple[float, float]:
    """`map_sun_from_metadata`, or a one-line error saying where it looked and how to give the sun."""
    sun = map_sun_from_metadata(path)
    if sun is None:
        raise UserError(f"{path}: no acquisition sun in its metadata (no sun in {sidecar_of(path).name}, no "
                        f"{SITE_JSON} baked_sun, no PDS3 label); give --map-sun EL,AZ")
    return sun


def map_sun_from_metadata(path: str | os.PathLike) -> tuple[float, float] | None:
    """The acquisition sun (elevation, compass azimuth) of a map, or None where nothing records it.

    Looks, in order, at: the render JSON beside a map (`<map>.json`, "sun": {"elevation_deg",
    "azimuth_deg"}, compass azimuth, as martian_cli.render writes it); the `site.json` beside a
    synthetic site's `ortho.tif` with baked shading (provenance.products.ortho.baked_sun); a PDS3
    label (`path` itself if it is an .LBL/.IMG, else the .LBL beside it) with INCIDENCE_ANGLE and
    SUB_SOLAR_AZIMUTH. PDS defines SUB_SOLAR_AZIMUTH as clockwise from the image's 3 o'clock direction
    (towards the right edge), like NORTH_AZIMUTH, so compass = SUB_SOLAR_AZIMUTH - NORTH_AZIMUTH, with
    NORTH_AZIMUTH = 270 (north up, as on map-projected orthos) when absent; elevation = 90 - incidence.
    """
    path = Path(path)
    side = sidecar_of(path)
    if side.exists() and side != path:
        sun = _json_sun(read_metadata(side).get("sun"), f"{side} sun")
        if sun is not None:
            return sun
    site_json = path.parent / SITE_JSON
    if path.name == SITE_FILES["ortho"][0] and site_json.exists():
        sun = _json_sun(_baked_sun(read_metadata(site_json, SITE_METADATA)), f"{site_json} baked_sun")
        if sun is not None:
            return sun
    labels = [path] if path.suffix.lower() in (".lbl", ".img") else [path.with_suffix(".LBL"), path.with_suffix(".lbl")]
    for label in labels:
        if label.exists():
            return _label_sun(label)
    return None


def map_site(path: str | os.PathLike) -> str | None:
    """The name of the site a map shows, where its metadata says: the render JSON's "site", or for a
    site folder's `ortho.tif` that site's name; None where nothing says (a map from elsewhere)."""
    path = Path(path)
    side = sidecar_of(path)
    sources = [(side, "site")] if side.exists() and side != path else []
    if path.name == SITE_FILES["ortho"][0]:
        sources.append((path.parent / SITE_JSON, "name"))
    for source, key in sources:
        if source.exists():
            meta = read_metadata(source, SITE_METADATA if key == "name" else MAP_SIDECAR)
            if meta.get(key):
                return str(meta[key])
    return None


def _baked_sun(site_meta: dict):
    """provenance.products.ortho.baked_sun of a synthetic site; None elsewhere: an imported site lists
    its products (a list, with no sun)."""
    block = site_meta
    for key in ("provenance", "products", "ortho", "baked_sun"):
        block = block.get(key) if isinstance(block, dict) else None
    return block


def _json_sun(sun, where: str) -> tuple[float, float] | None:
    """A {"elevation_deg", "azimuth_deg"} block as a checked sun; None where there is no such block."""
    if not isinstance(sun, dict) or "elevation_deg" not in sun or "azimuth_deg" not in sun:
        return None
    return check_sun((sun["elevation_deg"], sun["azimuth_deg"]), where)


def _label_sun(label_path: Path) -> tuple[float, float] | None:
    from .hirise import read_pds3_label  # only for HiRISE products

    label = read_pds3_label(label_path)
    inc, ssa, north = (_find_keyword(label, k) for k in ("INCIDENCE_ANGLE", "SUB_SOLAR_AZIMUTH", "NORTH_AZIMUTH"))
    if inc is None or ssa is None:
        return None
    north = 270.0 if north is None else north
    return check_sun((90.0 - inc, ssa - north), f"{label_path} INCIDENCE_ANGLE/SUB_SOLAR_AZIMUTH")


def _find_keyword(obj, key: str) -> float | None:
    """A numeric keyword anywhere in a PDS3 label (HiRISE nests viewing geometry in a GROUP)."""
    v = obj.get(key)
    if isinstance(v, int | float):
        return float(v)
    for child in obj.children:
        found = _find_keyword(child, key)
        if found is not None:
            return found
    return None
