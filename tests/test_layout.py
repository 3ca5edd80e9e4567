"""The on-disk names of docs/formats.md: what other tools and older folders rely on."""

from __future__ import annotations

from pathlib import Path

from martian_cli.layout import (
    MapFiles,
    QueryFiles,
    map_files,
    map_item,
    query_files,
    query_item,
    sidecar_of,
    site_file,
)


def test_a_map_is_four_files_in_maps(tmp_path):
    f = map_files(tmp_path, "map_el40")
    assert (f.image, f.depth, f.truth_depth, f.sidecar) == tuple(
        tmp_path / "maps" / n for n in ("map_el40.tif", "map_el40_depth.tif", "map_el40_truth_depth.tif", "map_el40.json"))
    assert MapFiles(f.image) == f


def test_a_query_is_three_files_in_queries(tmp_path):
    f = query_files(tmp_path, "obs_0001")
    assert (f.image, f.depth, f.sidecar) == tuple(
        tmp_path / "queries" / n for n in ("obs_0001.png", "obs_0001_depth.npz", "obs_0001.json"))
    assert QueryFiles(f.image) == f


def test_sidecars_and_site_layers():
    assert sidecar_of("a/b.tif") == Path("a/b.json") and sidecar_of("q.png") == Path("q.json")
    assert site_file("s", "dtm") == Path("s/dtm.tif") and site_file("s", "truth_surface") == Path("s/truth/surface.tif")


def test_a_render_folders_manifest_lists_maps_and_queries_by_folder_and_name():
    assert (map_item("map_el40"), query_item("obs_000001")) == ("maps/map_el40", "queries/obs_000001")
