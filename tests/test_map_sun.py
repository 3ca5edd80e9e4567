"""A map's metadata read by `martian_cli.map_sun`: an imported site's ortho records no sun, and a damaged
site.json or map sidecar is one line, the same in every command."""

from __future__ import annotations

import pytest
from test_site_cli import assert_one_line_error
from typer.testing import CliRunner

from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.geotiff import read_geotiff, write_geotiff
from martian_cli.map_sun import map_site, map_sun_from_metadata, read_metadata, required_map_sun
from martian_cli.site import load_site
from mbl.cli import app
from mbl.geometry import map_sidecar

runner = CliRunner()

# provenance as `site import` writes it: its products are a list, with no sun
IMPORTED = {"source": "import", "products": [{"role": "dtm", "path": "/data/DTEEC.IMG", "format": "pds3"},
                                             {"role": "ortho", "path": "/data/ORTHO.JP2", "format": "jp2"}]}


def _site_copy(tiny_site, folder, site_json: str | None = None, provenance: dict | None = None):
    """The tiny site's DTM and ortho in `folder` with its site.json: as given (`site_json` text), or the
    site's own with `provenance` replaced."""
    folder.mkdir()
    for layer in ("dtm", "ortho"):
        r = read_geotiff(tiny_site.path(layer))
        write_geotiff(folder / f"{layer}.tif", r.data, r.grid)
    if site_json is not None:
        (folder / "site.json").write_text(site_json)
    else:
        files = {layer: tiny_site.meta["files"][layer] for layer in ("dtm", "ortho")}
        write_json(folder / "site.json", {**tiny_site.meta, "files": files, "provenance": provenance})
    return folder


def test_an_imported_sites_ortho_has_no_recorded_sun(tiny_site, tmp_path):
    """Found by probing: its provenance.products is a list, read as a dict (AttributeError)."""
    folder = _site_copy(tiny_site, tmp_path / "imp", provenance=IMPORTED)
    assert map_sun_from_metadata(folder / "ortho.tif") is None
    with pytest.raises(UserError, match="no acquisition sun in its metadata .*give --map-sun EL,AZ"):
        required_map_sun(folder / "ortho.tif")
    res = runner.invoke(app, ["relight", str(folder / "ortho.tif"), "--dtm", str(folder / "dtm.tif"),
                              "--query-sun", "20,270", "--out", str(tmp_path / "relit.tif")])
    assert_one_line_error(res, "give --map-sun EL,AZ")
    assert not (tmp_path / "relit.tif").exists()


@pytest.mark.parametrize("baked", [[30, 135], {"elevation_deg": 30}, "30,135"])
def test_a_malformed_baked_sun_is_no_sun(tiny_site, tmp_path, baked):
    folder = _site_copy(tiny_site, tmp_path / "s", provenance={"products": {"ortho": {"baked_sun": baked}}})
    assert map_sun_from_metadata(folder / "ortho.tif") is None


@pytest.mark.parametrize("text", ["{", "[1, 2]"])
def test_a_damaged_site_json_is_one_line_in_every_reader(tiny_site, tmp_path, text):
    """Found by probing: relight, render and fly showed the JSONDecodeError's traceback."""
    folder = _site_copy(tiny_site, tmp_path / "bad", site_json=text)
    expected = f"{folder / 'site.json'}: unreadable site metadata"
    for read in (load_site, lambda f: map_sun_from_metadata(f / "ortho.tif"), lambda f: map_site(f / "ortho.tif")):
        with pytest.raises(UserError, match="fix it or make the site again") as err:
            read(folder)
        assert str(err.value).startswith(expected) and "\n" not in str(err.value)


def test_a_damaged_site_json_stops_relight_render_and_fly(tiny_site, tmp_path, no_blender):
    folder = _site_copy(tiny_site, tmp_path / "bad", site_json="{")
    for args in (["relight", str(folder / "ortho.tif"), "--dtm", str(folder / "dtm.tif"), "--query-sun", "20,90",
                  "--out", str(tmp_path / "relit.tif")],
                 ["render", "--site", str(folder), "--out", str(tmp_path / "r"), "--size", "160x120", "--alt", "40"],
                 ["fly", "--site", str(folder), "--sun", "30,135", "--out", str(tmp_path / "f")]):
        assert_one_line_error(runner.invoke(app, args), "site.json: unreadable site metadata")
    assert not any(p.name in ("relit.tif", "r", "f") for p in tmp_path.iterdir())


@pytest.mark.parametrize("text", ["{broken", "3"])
def test_a_damaged_map_sidecar_reads_as_localize_reads_it(tiny_site, tmp_path, text):
    """One line, the same as localize's and sfs's (`mbl.geometry.map_sidecar`) where it is not JSON."""
    ortho = read_geotiff(tiny_site.path("ortho"))
    m = write_geotiff(tmp_path / "map.tif", ortho.data, ortho.grid)
    (tmp_path / "map.json").write_text(text)
    with pytest.raises(UserError, match=r"map.json: unreadable map sidecar \(.*\); fix or remove it") as err:
        map_sun_from_metadata(m)
    if text == "{broken":
        with pytest.raises(UserError) as theirs:
            map_sidecar(m)
        assert str(err.value) == str(theirs.value)
    res = runner.invoke(app, ["relight", str(m), "--dtm", str(tiny_site.path("dtm")), "--query-sun", "20,90",
                              "--out", str(tmp_path / "relit.tif")])
    assert_one_line_error(res, "map.json: unreadable map sidecar")


def test_read_metadata_gives_the_object(tmp_path):
    write_json(tmp_path / "m.json", {"sun": {"elevation_deg": 30, "azimuth_deg": 135}})
    assert read_metadata(tmp_path / "m.json")["sun"]["azimuth_deg"] == 135
