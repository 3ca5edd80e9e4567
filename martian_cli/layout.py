"""The on-disk layout of docs/formats.md: the file names of sites, renders and their sidecars.

Every reader and writer builds these names here, so a name changes in one place:

    site folder     site.json, dtm.tif, ortho.tif, truth/surface.tif, truth/albedo.tif
    render folder   maps/<name>.tif, maps/<name>_depth.tif, maps/<name>_truth_depth.tif, maps/<name>.json
                    queries/<id>.png, queries/<id>_depth.npz, queries/<id>.json
                    manifest.json listing them complete as maps/<name> and queries/<id>
    any image       <name>.json beside <name>.<ext>: its sidecar (a render's metadata, a camera)

The folders one module writes and reads alone keep their names there: the feature cache (mbl.cache),
triplet parts (geoloftr.triplets), refined elevation (martian_cli.sfs_files), bench rows (mbl.bench.rows).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

SITE_JSON = "site.json"
# site layer -> (path in the site folder, role): products are what a vehicle has, truth only renders see
SITE_FILES = {
    "dtm": ("dtm.tif", "product"),
    "ortho": ("ortho.tif", "product"),
    "truth_surface": ("truth/surface.tif", "truth"),
    "truth_albedo": ("truth/albedo.tif", "truth"),
}


def site_file(folder: str | os.PathLike, layer: str) -> Path:
    """Where a site folder keeps `layer` (a key of SITE_FILES)."""
    return Path(folder) / SITE_FILES[layer][0]


MAPS = "maps"
QUERIES = "queries"


def sidecar_of(path: str | os.PathLike) -> Path:
    """The `<name>.json` beside `<name>.<ext>` (a render's or a map's metadata)."""
    return Path(path).with_suffix(".json")


def _beside(image: Path, suffix: str) -> Path:
    return image.with_name(f"{image.stem}{suffix}")


@dataclass(frozen=True)
class _RenderFiles:
    """An image and the files named from it."""

    image: Path

    @property
    def sidecar(self) -> Path:
        return sidecar_of(self.image)


class MapFiles(_RenderFiles):
    """A rendered map's files, named from its image (maps/<name>.tif)."""

    @property
    def depth(self) -> Path:
        """The product DTM's orthographic depth."""
        return _beside(self.image, "_depth.tif")

    @property
    def truth_depth(self) -> Path:
        """The true surface's depth (evaluation only)."""
        return _beside(self.image, "_truth_depth.tif")


def companions_of(path: str | os.PathLike) -> dict[Path, str]:
    """The files named from an input image, whether they exist yet or not (a reader takes them as the
    image's by name): its sidecar, and as a map its depth and truth depth, as a query its depth."""
    image = Path(path)
    m, q = MapFiles(image), QueryFiles(image)
    return {m.sidecar: "the sidecar", m.depth: "the depth", m.truth_depth: "the truth depth", q.depth: "the depth"}


def map_files(folder: str | os.PathLike, name: str) -> MapFiles:
    """Map `name` of a render folder."""
    return MapFiles(Path(folder) / MAPS / f"{name}.tif")


class QueryFiles(_RenderFiles):
    """A rendered query's files, named from its image (queries/<id>.png)."""

    @property
    def depth(self) -> Path:
        """Its true depth along the optical axis (key 'depth')."""
        return _beside(self.image, "_depth.npz")


def query_files(folder: str | os.PathLike, query_id: str) -> QueryFiles:
    """Query `query_id` of a render folder."""
    return QueryFiles(Path(folder) / QUERIES / f"{query_id}.png")


def map_item(name: str) -> str:
    """Map `name`'s entry in a render folder's manifest."""
    return f"{MAPS}/{name}"


def query_item(query_id: str) -> str:
    """Query `query_id`'s entry in a render folder's manifest."""
    return f"{QUERIES}/{query_id}"
