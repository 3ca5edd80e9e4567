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

import os
from dataclasses import dataclass, field
from pathlib import Path

from .errors import UserError
from .fileio import write_json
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


def write_site(folder: str | os.PathLike, name: str, center_lat: float, center_lon: float,
               layers: dict[str, Raster], provenance: dict, extra: dict | None = None) -> Site:
    """Write the rasters and `site.json` (last, so a site without it is incomplete)."""
    folder = Path(folder)
    files = {}
    for layer, raster in layers.items():
        rel, role = SITE_FILES[layer]
        write_geotiff(site_file(folder, layer), raster.data, raster.grid)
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
