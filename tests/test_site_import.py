"""Site import from HiRISE-layout products (and GeoTIFF) onto one consistent DTM/ortho grid pair."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from test_hirise import DTM_SCALE, LINE_OFF, SAMPLE_OFF, write_dtm_img, write_ortho

from martian_cli.errors import UserError
from martian_cli.frames import MARS_RADIUS_M, Grid, MarsCRS
from martian_cli.geotiff import read_nodata, write_geotiff
from martian_cli.hirise import read_hirise_dtm, read_hirise_ortho
from martian_cli.site import load_site
from martian_cli.site_import import bounds_in, grid_window, import_site

DTM_SHAPE = (120, 100)  # lines, samples: ~120 m x 100 m
HOLE = (slice(0, 30), slice(70, 100))  # a no-data corner, as on a real DTM's edge


def plane(x, y):
    """The test terrain: a tilted plane, which bilinear resampling reproduces exactly."""
    return 0.05 * x - 0.02 * (y - LINE_OFF * DTM_SCALE) - 2500.0


@pytest.fixture
def products(tmp_path):
    """A DTM .IMG (plane, scaled raw values, a NaN corner) and a 4x finer ortho .JP2 over the same area."""
    rows, cols = np.mgrid[0:DTM_SHAPE[0], 0:DTM_SHAPE[1]]
    x = (cols - SAMPLE_OFF) * DTM_SCALE
    y = (LINE_OFF - rows) * DTM_SCALE
    raw = ((plane(x, y) + 2000.0) / 0.5).astype(np.float32)
    raw.view(np.uint32)[HOLE] = 0xFF7FFFFB
    dtm = write_dtm_img(tmp_path / "DTEEC_TEST.IMG", raw)
    dn = (np.add.outer(7 * np.arange(480), 3 * np.arange(400)) % 250 + 5).astype(np.uint8)
    ortho = write_ortho(tmp_path / "ESP_TEST_RED_A_01_ORTHO.JP2", dn)
    return dtm, ortho


def centre_latlon(grid: Grid):
    lat, lon = grid.crs.to_latlon(*grid.center)
    return float(lat), float(lon)


def test_crop_is_a_consistent_grid_pair(tmp_path, products):
    dtm_path, ortho_path = products
    src_dtm, src_ortho = read_hirise_dtm(dtm_path), read_hirise_ortho(ortho_path)
    site = import_site(dtm_path, ortho_path, tmp_path / "site", center_latlon=centre_latlon(src_dtm.grid), size_m=50)
    site = load_site(site.folder)
    dtm, ortho = site.dtm(), site.ortho()
    g, go = dtm.grid, ortho.grid

    # one grid pair: same CRS and bounds, 4 ortho pixels per DTM post, ~50 m square
    assert g.crs == go.crs == src_ortho.grid.crs
    assert go.res == src_ortho.grid.res and g.res == pytest.approx(4 * go.res, rel=1e-12)
    assert go.shape == (4 * g.height, 4 * g.width) and g.width == g.height
    np.testing.assert_allclose(g.bounds, go.bounds, atol=1e-6)
    assert abs(g.width * g.res - 50.0) <= g.res

    # the ortho is copied pixel for pixel from the product (its own lattice, no interpolation)
    c0, r0, w, h = grid_window(src_ortho.grid, go.bounds)
    assert (w, h) == (go.width, go.height)
    assert ortho.data.dtype == np.uint8
    np.testing.assert_array_equal(ortho.data, src_ortho.data[r0:r0 + h, c0:c0 + w].astype(np.uint8))

    # the DTM is the terrain at the site's post centres
    x, y = g.pixel_to_world(*np.meshgrid(np.arange(g.width), np.arange(g.height)))
    np.testing.assert_allclose(dtm.data, plane(x, y), atol=2e-3)

    prov = site.meta["provenance"]
    assert [p["path"] for p in prov["products"]] == [str(dtm_path.resolve()), str(ortho_path.resolve())]
    assert prov["products"][0]["product_id"] == "DTEEC_000001_1985_000002_1985_U01"
    assert site.center_latlon == pytest.approx(centre_latlon(src_dtm.grid), abs=1e-5)


def test_without_a_crop_the_site_is_the_overlap(tmp_path, products):
    dtm_path, _ = products
    # an ortho that starts 20 posts in from the DTM's left edge and runs past its right edge
    dn = np.full((200, 400), 90, np.uint8)
    ortho_path = write_ortho(tmp_path / "SHIFTED_ORTHO.JP2", dn,
                             sample_off=(SAMPLE_OFF + 0.5 - 20) * 4 - 0.5)
    site = import_site(dtm_path, ortho_path, tmp_path / "site")
    src_dtm, src_ortho = read_hirise_dtm(dtm_path).grid, read_hirise_ortho(ortho_path).grid
    xmin, ymin, xmax, ymax = site.dtm().grid.bounds
    assert xmin == pytest.approx(src_ortho.x0, abs=1e-6)
    assert xmax == pytest.approx(src_dtm.bounds[2], abs=1e-6)
    assert ymax == pytest.approx(src_ortho.y0, abs=1e-6)
    assert ymin == pytest.approx(src_ortho.bounds[1], abs=1e-6)
    assert site.meta["provenance"]["crop"] == "overlap of both products"


def test_dtm_geotiff_in_another_crs_is_reprojected(tmp_path, products):
    _, ortho_path = products
    ortho_grid = read_hirise_ortho(ortho_path).grid
    mosaic = MarsCRS(MARS_RADIUS_M, 0.0, 0.0)  # the USGS mosaics' CRS
    xmin, ymin, xmax, ymax = bounds_in(ortho_grid.bounds, ortho_grid.crs, mosaic)
    g = Grid(xmin - 10.0, ymax + 10.0, 1.0, 1, 1, mosaic).covering((xmin - 10, ymin - 10, xmax + 10, ymax + 10), 1.0)
    lat_c, lon_c = centre_latlon(ortho_grid)

    def terrain(lat, lon):  # linear in lat and lon, so linear in x and y of either CRS
        return 2000.0 * (lat - lat_c) + 1000.0 * (lon - lon_c) - 2500.0

    x, y = g.pixel_to_world(*np.meshgrid(np.arange(g.width), np.arange(g.height)))
    write_geotiff(tmp_path / "mosaic_dtm.tif", terrain(*mosaic.to_latlon(x, y)).astype(np.float32), g)

    site = import_site(tmp_path / "mosaic_dtm.tif", ortho_path, tmp_path / "site",
                       center_latlon=(lat_c, lon_c - 360.0), size_m=40)  # a west-negative longitude works too
    dtm = site.dtm()
    assert dtm.grid.crs == ortho_grid.crs
    xs, ys = dtm.grid.pixel_to_world(*np.meshgrid(np.arange(dtm.grid.width), np.arange(dtm.grid.height)))
    np.testing.assert_allclose(dtm.data, terrain(*ortho_grid.crs.to_latlon(xs, ys)), atol=2e-3)
    assert site.center_latlon == pytest.approx((lat_c, lon_c), abs=1e-5)


def test_geotiff_orthos_8_bit_and_wider(tmp_path, products):
    dtm_path, ortho_path = products
    src = read_hirise_ortho(ortho_path)
    dn = np.nan_to_num(src.data).astype(np.uint8)
    dn[:40] = 0  # a no-data strip
    write_geotiff(tmp_path / "ortho8.tif", dn, src.grid)
    site = import_site(dtm_path, tmp_path / "ortho8.tif", tmp_path / "site8")
    ortho = site.ortho()
    c0, r0, w, h = grid_window(src.grid, ortho.grid.bounds)
    np.testing.assert_array_equal(ortho.data, dn[r0:r0 + h, c0:c0 + w])  # DNs kept, 0 stays no-data
    assert site.meta["ortho_nodata"] == 0 and site.meta["provenance"]["ortho_stretch"] is None

    wide = (dn.astype(np.uint16) * 16)  # 12-bit-like
    write_geotiff(tmp_path / "ortho16.tif", wide, src.grid)
    site16 = import_site(dtm_path, tmp_path / "ortho16.tif", tmp_path / "site16")
    lo, hi = site16.meta["provenance"]["ortho_stretch"]
    assert (lo, hi) == (float(wide[wide > 0].min()), float(wide.max()))
    o16 = site16.ortho().data
    assert o16.dtype == np.uint8 and o16.max() == 255 and o16[o16 > 0].min() == 1
    assert (o16 == 0).sum() == (ortho.data == 0).sum()


def test_bad_crops_raise_user_errors(tmp_path, products):
    dtm_path, ortho_path = products
    lat, lon = centre_latlon(read_hirise_dtm(dtm_path).grid)
    out = tmp_path / "site"
    with pytest.raises(UserError, match="lies outside the products; the DTM and ortho both cover lat"):
        import_site(dtm_path, ortho_path, out, center_latlon=(lat + 0.01, lon), size_m=50)
    # found by probing: a crop larger than the products was said to lie outside them
    with pytest.raises(UserError, match=r"500 m crop is larger than the products: the DTM and ortho both cover only "
                                        r"101\.0 x 121\.2 m \(lat .*\); choose a --size of at most [0-9.]+ m") as err:
        import_site(dtm_path, ortho_path, out, center_latlon=(lat, lon), size_m=500)
    fits = float(re.search(r"at most ([0-9.]+) m", str(err.value)).group(1))
    assert import_site(dtm_path, ortho_path, tmp_path / "fits", size_m=fits).dtm().grid.width == 100
    with pytest.raises(UserError, match="--center needs --size"):
        import_site(dtm_path, ortho_path, out, center_latlon=(lat, lon))
    with pytest.raises(UserError, match="latitude 95"):
        import_site(dtm_path, ortho_path, out, center_latlon=(95.0, lon), size_m=10)
    # inside the DTM's no-data corner: rows 0..29, samples 70..99
    hole = read_hirise_dtm(dtm_path).grid.pixel_to_world(85, 15)
    hole_latlon = [float(v) for v in read_hirise_dtm(dtm_path).grid.crs.to_latlon(*hole)]
    with pytest.raises(UserError, match="no valid elevation"):
        import_site(dtm_path, ortho_path, out, center_latlon=hole_latlon, size_m=10)
    far = write_ortho(tmp_path / "FAR_ORTHO.JP2", np.ones((8, 8), np.uint8), sample_off=-1e5)
    with pytest.raises(UserError, match="do not overlap"):
        import_site(dtm_path, far, out)
    with pytest.raises(UserError, match="must be a HiRISE ortho .JP2"):
        import_site(dtm_path, dtm_path, out)
    assert not out.exists()  # nothing half-written


def test_out_folder_is_checked(tmp_path, products):
    dtm_path, ortho_path = products
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "thesis.txt").write_text("keep me")
    with pytest.raises(UserError, match="not empty and not a site"):
        import_site(dtm_path, ortho_path, foreign, size_m=20)
    site = import_site(dtm_path, ortho_path, tmp_path / "site", size_m=20)
    again = import_site(dtm_path, ortho_path, site.folder, size_m=20)  # the same import rewrites its site
    assert again.dtm().grid.width == 20


def test_another_site_is_not_replaced(tmp_path, products):
    """Found by probing: an --out holding another site (another crop, or a synthetic one) was replaced
    without a word, losing an imported crop whose products may be gone."""
    dtm_path, ortho_path = products
    site = import_site(dtm_path, ortho_path, tmp_path / "site", size_m=20)
    before = (site.folder / "site.json").read_text()
    with pytest.raises(UserError, match=r"holds another site, 'site' \(imported from DTEEC_TEST.IMG \+ "
                                        r"ESP_TEST_RED_A_01_ORTHO.JP2\), not the one this command makes \(imported "
                                        r"from .*; its crop.size_m differs\); choose another --out, or remove"):
        import_site(dtm_path, ortho_path, site.folder, size_m=30)
    other = write_ortho(tmp_path / "OTHER_ORTHO.JP2", np.full((480, 400), 90, np.uint8))
    with pytest.raises(UserError, match=r"makes \(imported from DTEEC_TEST.IMG \+ OTHER_ORTHO.JP2\)"):
        import_site(dtm_path, other, site.folder, size_m=20)
    assert (site.folder / "site.json").read_text() == before
    meta = json.loads(before)
    meta["provenance"] = {"generator": "martian_cli.synth.synth_site", "seed": 7, "parameters": {"size_m": 64.0}}
    (site.folder / "site.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"'site' \(synthetic, seed 7, 64 m\), not the one this command makes "
                                        r"\(imported from "):
        import_site(dtm_path, ortho_path, site.folder, size_m=20)


def test_imported_ortho_carries_its_no_data_tag(tmp_path, products):
    """Found by probing: the import recorded the ortho's no-data only in site.json, so relight and localize
    read a no-data collar of ortho.tif as image."""
    rasterio = pytest.importorskip("rasterio")
    dtm_path, ortho_path = products
    src = read_hirise_ortho(ortho_path)
    dn = np.nan_to_num(src.data).astype(np.uint8)
    dn[:, : dn.shape[1] // 2] = 0  # a collar over half the map
    write_geotiff(tmp_path / "collar.tif", dn, src.grid, nodata=0)
    site = import_site(dtm_path, tmp_path / "collar.tif", tmp_path / "site")
    assert (site.ortho().data == 0).mean() == pytest.approx(0.5, abs=0.05)
    assert read_nodata(site.path("ortho")) == 0
    assert math.isnan(read_nodata(site.path("dtm")))  # the DTM keeps NaN as no-data
    with rasterio.open(site.path("ortho")) as o, rasterio.open(site.path("dtm")) as d:
        assert o.nodata == 0 and math.isnan(d.nodata)


def test_a_dtm_with_an_untagged_no_data_value_is_refused(tmp_path, products):
    _, ortho_path = products
    grid = read_hirise_ortho(ortho_path).grid
    dtm = np.full((grid.height // 4, grid.width // 4), -2500.0, np.float32)
    dtm[:5] = -9999.0  # no-data without its tag
    write_geotiff(tmp_path / "dtm.tif", dtm, Grid(grid.x0, grid.y0, 4 * grid.res, dtm.shape[1], dtm.shape[0], grid.crs))
    with pytest.raises(UserError, match="holds -9999 m, below any Mars elevation.*gdal_edit.py -a_nodata -9999"):
        import_site(tmp_path / "dtm.tif", ortho_path, tmp_path / "site")
    assert not (tmp_path / "site").exists()
