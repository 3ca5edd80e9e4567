"""A site folder: the `Site` handle on its product and truth layers, and `write_site`.

Folder layout (`site.json` lists every file with its role; the names: `layout.SITE_FILES`):
    dtm.tif              product DTM, float32 m, NaN no-data, ~1 m/post     (role "product")
    ortho.tif            product orthoimage, grayscale, ~0.25 m/px          (role "product")
    truth/surface.tif    true surface at the ortho's resolution (synthetic)  (role "truth")
    truth/albedo.tif     true albedo, what renders use (synthetic)           (role "truth")
Localization and the model's depth input see only products; renders and ground truth use truth.
The generator (`synth`) and the importer (`site_import`) write sites with it; `site` opens them.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

from .errors import UserError
from .fileio import read_json, write_json
from .geotiff import Raster, read_geotiff, write_geotiff
from .layout import SITE_FILES, SITE_JSON, site_file


@dataclass
class Site:
    folder: Path
    meta: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.meta.get("name", self.folder.name)

    @property
    def center_latlon(self) -> tuple[float, float]:
        return float(self.meta["center_lat"]), float(self.meta["center_lon"])

    def has(self, layer: str) -> bool:
        return layer in self.meta.get("files", {})

    def path(self, layer: str) -> Path:
        return self.folder / self.meta["files"][layer]["path"]

    def read(self, layer: str, window=None) -> Raster:
        if not self.has(layer):
            raise UserError(f"site {self.folder} has no {layer} layer")
        return read_geotiff(self.path(layer), window)

    def dtm(self) -> Raster:
        return self.read("dtm")

    def ortho(self) -> Raster:
        return self.read("ortho")

    def render_surface(self) -> Raster:
        """What renders are made from: the true surface where the site has one, else the DTM."""
        return self.read("truth_surface") if self.has("truth_surface") else self.dtm()

    def render_albedo(self) -> Raster:
        """The true albedo where the site has one, else the orthoimage."""
        return self.read("truth_albedo") if self.has("truth_albedo") else self.ortho()


_SITE_ENTRIES = {SITE_JSON} | {rel.split("/")[0] for rel, _ in SITE_FILES.values()}


def check_out_folder(folder: str | os.PathLike, recipe: dict) -> None:
    """Refuse an --out that would mix a site into unrelated files or replace another site.

    `recipe`: the provenance entries that determine the site about to be written (a generator and its
    options, or an import's sources and crop). An existing site is rewritten only when its provenance
    holds the same: rerunning a command is fine, but another site's folder may hold an imported crop
    whose products are gone, or the site that renders were made from.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise UserError(f"{folder}: is a file; --out must be a folder")
    if not folder.is_dir():
        return
    if not (folder / SITE_JSON).exists():
        foreign = sorted(p.name for p in folder.iterdir()
                         if p.name not in _SITE_ENTRIES and not p.name.startswith(".tmp-"))
        if foreign:
            raise UserError(f"{folder}: is not empty and not a site (it has {foreign[0]}); choose a new or empty "
                            "--out folder")
        return
    try:
        meta = read_json(folder / SITE_JSON)
    except (OSError, ValueError, UnicodeDecodeError):
        raise UserError(f"{folder}: holds a site whose {SITE_JSON} cannot be read; choose another --out, or "
                        "remove the folder to replace it") from None
    meta = meta if isinstance(meta, dict) else {}
    old = meta.get("provenance") if isinstance(meta.get("provenance"), dict) else {}
    new = json.loads(json.dumps(recipe))  # as site.json holds it (tuples as lists)
    differs = _differences(old, new)
    if not differs:
        return
    old_origin, new_origin = _origin(old), _origin(new)
    if old_origin == new_origin:
        new_origin += f"; its {', '.join(differs)} differ{'s' if len(differs) == 1 else ''}"
    raise UserError(f"{folder}: holds another site, '{meta.get('name', folder.name)}' ({old_origin}), not the one "
                    f"this command makes ({new_origin}); choose another --out, or remove the folder to replace it")


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """The keys of `new` whose values `old` does not hold, one dict level down (`parameters.size_m`)."""
    out = []
    for key, value in new.items():
        was = old.get(key)
        if was == value:
            continue
        if isinstance(was, dict) and isinstance(value, dict):
            out += _differences(was, value, f"{prefix}{key}.") or [f"{prefix}{key}"]
        else:
            out.append(f"{prefix}{key}")
    return out


def _origin(provenance: dict) -> str:
    """Where a site comes from, in words, from its provenance (or the recipe of one to be written)."""
    if provenance.get("source") == "import":
        names = [Path(str(p.get("path"))).name for p in provenance.get("products") or [] if isinstance(p, dict)]
        return "imported from " + (" + ".join(names) or "unrecorded products")
    if "seed" in provenance:
        params = provenance.get("parameters") if isinstance(provenance.get("parameters"), dict) else {}
        size = params.get("size_m")
        return f"synthetic, seed {provenance['seed']}" + (f", {size:g} m" if isinstance(size, (int, float)) else "")
    if "generator" in provenance:
        return f"made by {provenance['generator']}"
    return "of unrecorded origin"


def write_site(folder: str | os.PathLike, name: str, center_lat: float, center_lon: float,
               layers: dict[str, Raster], provenance: dict, extra: dict | None = None,
               nodata: dict[str, float] | None = None) -> Site:
    """Write the rasters and `site.json` (last, so a site without it is incomplete). `nodata`: the
    no-data value of integer layers that have one (GDAL's tag, so every reader masks it)."""
    folder = Path(folder)
    files = {}
    for layer, raster in layers.items():
        rel, role = SITE_FILES[layer]
        write_geotiff(site_file(folder, layer), raster.data, raster.grid, nodata=(nodata or {}).get(layer))
        files[layer] = {"path": rel, "role": role, "grid": raster.grid.to_dict()}
    dtm_grid = layers["dtm"].grid
    xmin, ymin, xmax, ymax = dtm_grid.bounds
    meta = {
        "name": name,
        "center_lat": center_lat,
        "center_lon": center_lon,
        "radius_m": 0.5 * max(xmax - xmin, ymax - ymin),
        "extent_m": [xmax - xmin, ymax - ymin],
        "crs": dtm_grid.crs.to_dict(),
        "provenance": provenance,
        "files": files,
        **(extra or {}),
    }
    write_json(folder / SITE_JSON, meta)
    return Site(folder, meta)
