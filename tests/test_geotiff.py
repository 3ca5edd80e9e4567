"""GeoTIFF with a Mars CRS: what we write GDAL reads back exactly; windows of large files; bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

from martian_cli.errors import UserError
from martian_cli.frames import MARS_RADIUS_M, Grid, MarsCRS
from martian_cli.geotiff import TAG_TRANSFORM, read_geotiff, read_grid, write_geotiff

rasterio = pytest.importorskip("rasterio")

CRS = MarsCRS(MARS_RADIUS_M, 18.4, 77.45)


@pytest.fixture
def dtm_tif(tmp_path):
    grid = Grid(-1234.5, 1091234.25, 0.5, 40, 30, CRS)
    data = np.linspace(-2600.0, -2500.0, 1200, dtype=np.float32).reshape(30, 40)
    data[3, 4] = np.nan
    return write_geotiff(tmp_path / "dtm.tif", data, grid), data, grid


def test_gdal_reads_transform_mars_sphere_and_nan_nodata(dtm_tif):
    path, data, grid = dtm_tif
    with rasterio.open(path) as ds:
        t, crs, nodata, band = ds.transform, ds.crs, ds.nodata, ds.read(1)
    assert (t.a, t.b, t.c, t.d, t.e, t.f) == (grid.res, 0.0, grid.x0, 0.0, -grid.res, grid.y0)
    proj = crs.to_dict()
    assert proj["proj"] == "eqc" and proj["R"] == MARS_RADIUS_M
    assert (proj["lat_ts"], proj["lon_0"]) == (CRS.lat_ts_deg, CRS.lon0_deg)
    assert 'SPHEROID["unnamed",3396190,0]' in crs.to_wkt()  # semi-major 3396190 m, inverse flattening 0
    assert np.isnan(nodata)
    np.testing.assert_array_equal(band, data)  # NaN where NaN


def test_round_trip_keeps_grid_and_values(dtm_tif, tmp_path):
    path, data, grid = dtm_tif
    r = read_geotiff(path)
    assert r.grid == grid and read_grid(path) == grid
    np.testing.assert_array_equal(r.data, data)
    dn = np.arange(1200, dtype=np.uint16).reshape(30, 40).astype(np.uint8)
    r8 = read_geotiff(write_geotiff(tmp_path / "ortho.tif", dn, grid))
    assert r8.data.dtype == np.uint8 and r8.grid == grid
    np.testing.assert_array_equal(r8.data, dn)
    with rasterio.open(tmp_path / "ortho.tif") as ds:
        assert ds.nodata is None


def test_window_of_a_tiled_compressed_file_equals_the_slice(tmp_path):
    grid = Grid(0.0, 5000.0, 1.0, 1030, 1100, CRS)
    rng = np.random.default_rng(0)
    data = rng.standard_normal(grid.shape).astype(np.float32)
    path = write_geotiff(tmp_path / "big.tif", data, grid)
    with tifffile.TiffFile(path) as tif:
        page = tif.pages[0]
        assert page.is_tiled and page.compression != 1 and not page.is_memmappable
    window = (300, 500, 400, 260)  # spans tiles in both directions
    r = read_geotiff(path, window)
    np.testing.assert_array_equal(r.data, data[500:760, 300:700])
    assert r.grid == grid.window(*window)
    with rasterio.open(path) as ds:
        np.testing.assert_array_equal(ds.read(1, window=((500, 760), (300, 700))), r.data)
    with pytest.raises(UserError, match="outside"):
        read_geotiff(path, (1000, 0, 100, 10))


def test_geotiff_without_georeferencing_is_a_user_error(tmp_path):
    path = tmp_path / "plain.tif"
    tifffile.imwrite(path, np.zeros((8, 8), np.uint8))
    for reader in (read_geotiff, read_grid):
        with pytest.raises(UserError, match="no georeferencing") as exc:
            reader(path)
        assert "\n" not in str(exc.value)
    with pytest.raises(UserError, match="no such file"):
        read_geotiff(tmp_path / "missing.tif")


def test_model_transformation_only_file_reads(tmp_path):
    res, x0, y0 = 0.25, 4590000.0, 1092000.0
    matrix = [res, 0, 0, x0, 0, -res, 0, y0, 0, 0, 0, 0, 0, 0, 0, 1]
    path = tmp_path / "mt.tif"
    tifffile.imwrite(path, np.ones((16, 24), np.uint8), extratags=[(TAG_TRANSFORM, "d", 16, matrix, True)])
    # no GeoKeys: the CRS comes from the sidecar, as a render's records it
    (tmp_path / "mt.json").write_text(json.dumps({"grid": {"crs": {"projection": "equirectangular",
                                                                   "lat_ts_deg": 18.4, "lon0_deg": 77.45}}}))
    g = read_grid(path)
    assert (g.x0, g.y0, g.res, g.width, g.height) == (x0, y0, res, 24, 16)
    assert (g.crs.lat_ts_deg, g.crs.lon0_deg) == (18.4, 77.45)
    with rasterio.open(path) as ds:
        assert (ds.transform.c, ds.transform.f, ds.transform.a) == (x0, y0, res)
    rotated = [res, 0.1, 0, x0, 0.1, -res, 0, y0, 0, 0, 0, 0, 0, 0, 0, 1]
    tifffile.imwrite(path, np.ones((4, 4), np.uint8), extratags=[(TAG_TRANSFORM, "d", 16, rotated, True)])
    with pytest.raises(UserError, match="rotated"):
        read_grid(path)
    noise = [res, 1e-9, 0, x0, -1e-9, -res, 0, y0, 0, 0, 0, 0, 0, 0, 0, 1]  # float noise of a reprojection
    tifffile.imwrite(path, np.ones((4, 4), np.uint8), extratags=[(TAG_TRANSFORM, "d", 16, noise, True)])
    assert read_grid(path).res == res


def test_a_geotiff_without_a_crs_is_refused_not_read_at_longitude_0(tmp_path):
    """Read as lat_ts 0, lon0 0, a map without GeoKeys gave every pose a wrong longitude, marked ok."""
    path = tmp_path / "nocrs.tif"
    matrix = [0.5, 0, 0, 10.0, 0, -0.5, 0, 20.0, 0, 0, 0, 0, 0, 0, 0, 1]
    tifffile.imwrite(path, np.ones((4, 4), np.float32), extratags=[(TAG_TRANSFORM, "d", 16, matrix, True)])
    with pytest.raises(UserError, match="has no CRS .* gdal_edit.py -a_srs"):
        read_grid(path)
    (tmp_path / "nocrs.json").write_text(json.dumps({"note": "a sidecar without a grid"}))
    with pytest.raises(UserError, match="has no CRS"):
        read_grid(path)


def test_geographic_degrees_are_named_before_their_pixels_shape(tmp_path):
    """Degree pixels are seldom square: the message says to reproject, not to resample."""
    from rasterio.transform import from_origin

    path = tmp_path / "geo.tif"
    with rasterio.open(path, "w", driver="GTiff", width=4, height=4, count=1, dtype="float32",
                       crs="+proj=longlat +R=3396190 +no_defs", transform=from_origin(77.0, 18.5, 0.001, 0.0008)) as ds:
        ds.write(np.ones((1, 4, 4), np.float32))
    with pytest.raises(UserError, match="geographic .* reproject"):
        read_grid(path)


def test_bands_stored_band_by_band_are_refused_not_read_as_three_rows(tmp_path):
    path = tmp_path / "rgb.tif"
    write_geotiff(tmp_path / "one.tif", np.ones((8, 8), np.uint8), Grid(0.0, 8.0, 1.0, 8, 8))
    with rasterio.open(tmp_path / "one.tif") as src:
        profile = {**src.profile, "count": 3, "interleave": "band"}
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(np.ones((3, 8, 8), np.uint8))
    with pytest.raises(UserError, match="3 bands stored band by band.*gdal_translate -b 1"):
        read_grid(path)


# ------------------------------------------------------------------- corrupt files (issue 14)

def _damaged(tmp_path, shape, kind):
    """A GeoTIFF (tiled+deflate when large, else striped) truncated or with bytes flipped in its data."""
    rng = np.random.default_rng(1)
    path = tmp_path / f"{kind}.tif"
    write_geotiff(path, rng.random(shape).astype(np.float32), Grid(0.0, 0.0, 1.0, shape[1], shape[0], MarsCRS()))
    raw = bytearray(path.read_bytes())
    if kind == "truncated":
        raw = raw[:len(raw) // 2]
    else:
        for i in range(len(raw) // 3, len(raw) // 3 + 2000, 7):
            raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))
    return path


@pytest.mark.parametrize("shape, kind, window", [
    ((1100, 1100), "truncated", None), ((1100, 1100), "flipped", None),
    ((1100, 1100), "truncated", (0, 900, 600, 200)),
    ((300, 300), "truncated", None), ((300, 300), "truncated", (10, 10, 100, 100)),
])
def test_a_corrupt_or_truncated_geotiff_is_a_user_error_naming_the_file(tmp_path, shape, kind, window):
    path = _damaged(tmp_path, shape, kind)
    with pytest.raises(UserError, match="corrupt or truncated GeoTIFF") as err:
        read_geotiff(path, window)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_unsigned_integer_no_data_is_nan_when_read_as_elevation(tmp_path):
    from martian_cli.geotiff import TAG_GDAL_NODATA, TAG_PIXEL_SCALE, TAG_TIEPOINT, _geokeys

    z = np.array([[100, 65535], [200, 300]], np.uint16)
    path = tmp_path / "dtm_u16.tif"
    d, dbl, asc = _geokeys(MarsCRS())
    tifffile.imwrite(path, z, extratags=[(TAG_PIXEL_SCALE, "d", 3, (1.0, 1.0, 0.0), True),
                                         (TAG_TIEPOINT, "d", 6, (0, 0, 0, 0.0, 2.0, 0.0), True),
                                         (34735, "H", len(d), d, True), (34736, "d", len(dbl), dbl, True),
                                         (34737, "s", 0, asc, True),
                                         (TAG_GDAL_NODATA, "s", 0, "65535", True)])
    heights = read_geotiff(path, elevation=True).data
    assert heights.dtype == np.float32 and np.isnan(heights[0, 1])
    assert heights[[0, 1, 1], [0, 0, 1]].tolist() == [100.0, 200.0, 300.0]
    image = read_geotiff(path).data  # as an image: the values as stored
    assert image.dtype == np.uint16 and image[0, 1] == 65535


def test_sample_max_reads_a_small_raster_whole_and_a_large_one_in_windows(tmp_path, monkeypatch):
    import martian_cli.geotiff as geotiff_mod

    data = np.zeros((300, 400), np.uint16)
    data[5, 7], data[150, 200] = 4000, 900
    path = write_geotiff(tmp_path / "m.tif", data, Grid(0.0, 300.0, 1.0, 400, 300, MarsCRS()))
    assert geotiff_mod.sample_max(path) == 4000.0
    monkeypatch.setattr(geotiff_mod, "SAMPLE_MAX_PIXELS", 1000)  # now sampled: 8 x 8 windows of 16 px
    monkeypatch.setattr(geotiff_mod, "SAMPLE_MAX_WINDOW_PX", 16)
    assert geotiff_mod.sample_max(path) == 4000.0  # the first window covers the corner
    data[5, 7] = 0
    path = write_geotiff(tmp_path / "m2.tif", data, Grid(0.0, 300.0, 1.0, 400, 300, MarsCRS()))
    assert geotiff_mod.sample_max(path) == 0.0  # (200, 150) lies between the windows: a sample, not a read


def _gdal_written(path, crs: str, x0=-1234.5, y0=1091234.25, res=0.5):
    from rasterio.transform import from_origin

    profile = dict(driver="GTiff", width=40, height=30, count=1, dtype="float32", crs=crs,
                   transform=from_origin(x0, y0, res, res))
    with rasterio.open(path, "w", **profile) as ds:
        ds.write(np.zeros((1, 30, 40), np.float32))
    return path


@pytest.mark.parametrize("crs, named", [
    ("+proj=stere +lat_0=90 +lat_ts=90 +lon_0=0 +R=3396190 +units=m", "polar stereographic"),
    ("+proj=sinu +lon_0=77.45 +R=3396190 +units=m", "sinusoidal"),
    ("EPSG:32633", "EPSG:32633"),
    ("+proj=longlat +R=3396190 +no_defs", "geographic"),
])
def test_a_raster_in_another_projection_is_refused_not_read_as_equirectangular(tmp_path, crs, named):
    """Read as equirectangular, a polar-stereographic HiRISE product would give every pose a wrong
    latitude and longitude marked ok."""
    path = _gdal_written(tmp_path / "other.tif", crs, *((0.0, 10.0, 0.01) if "longlat" in crs else ()))
    with pytest.raises(UserError, match=named) as err:
        read_grid(path)
    assert "gdalwarp" in str(err.value) and "+proj=eqc" in str(err.value)


def test_a_gdal_written_equirectangular_raster_is_read_with_its_parameters(tmp_path):
    path = _gdal_written(tmp_path / "eqc.tif", "+proj=eqc +lat_ts=18.4 +lon_0=77.45 +R=3396190 +units=m")
    assert read_grid(path).crs == CRS
    shifted = _gdal_written(tmp_path / "fe.tif", "+proj=eqc +lat_ts=18.4 +lon_0=77.45 +x_0=5000 +R=3396190 +units=m")
    with pytest.raises(UserError, match="false easting"):
        read_grid(shifted)


@pytest.mark.parametrize("compress, exact", [("lzw", True), ("zstd", True), ("jpeg", False)])
def test_gdal_compressions_are_read(tmp_path, compress, exact):
    """Found by probing: LZW and JPEG (GDAL's and QGIS's usual choices) were called corrupt, ZSTD crashed."""
    from rasterio.transform import from_origin

    data = (np.add.outer(np.arange(64), np.arange(64)) % 256).astype(np.uint8)
    profile = dict(driver="GTiff", width=64, height=64, count=1, dtype="uint8", compress=compress, tiled=True,
                   blockxsize=32, blockysize=32, transform=from_origin(0.0, 64.0, 1.0, 1.0),
                   crs="+proj=eqc +lat_ts=0 +lon_0=0 +R=3396190 +units=m")
    with rasterio.open(tmp_path / "c.tif", "w", **profile) as ds:
        ds.write(data[None])
    got = read_geotiff(tmp_path / "c.tif").data
    if exact:
        np.testing.assert_array_equal(got, data)
    else:
        assert np.abs(got.astype(int) - data).mean() < 8
    np.testing.assert_array_equal(read_geotiff(tmp_path / "c.tif", (32, 16, 20, 30)).data, got[16:46, 32:52])


@pytest.mark.parametrize("dtype, hole, side", [(np.float32, -9999, "below"), (np.int16, -32768, "below"),
                                               (np.float32, -3.4028235e38, "below"), (np.int16, 30000, "above")])
def test_elevations_no_mars_dtm_holds_are_refused(tmp_path, dtype, hole, side):
    """Found by probing: a DTM whose no-data (-9999, int16 -32768) had no tag was read as ground, and
    relight left bright and dark blobs at its holes with high confidence."""
    grid = Grid(0.0, 30.0, 1.0, 40, 30, CRS)
    data = np.full((30, 40), -2500, dtype)
    data[10:14, 5:9] = hole
    path = write_geotiff(tmp_path / "dtm.tif", data, grid)
    with pytest.raises(UserError) as err:
        read_geotiff(path, elevation=True)
    text = f"{float(np.asarray(hole, dtype)):.10g}"
    assert str(err.value) == (f"{path}: holds {text} m, {side} any Mars elevation: a no-data value without its tag? "
                              f"tag it: gdal_edit.py -a_nodata {text} {path}")
    assert read_geotiff(path, (20, 0, 20, 30), elevation=True).data.max() == -2500  # a window without holes reads
    if dtype is np.int16:
        assert read_geotiff(path).data.min() == min(hole, -2500)  # not as elevation: the values as stored
    from martian_cli.geotiff import TAG_GDAL_NODATA, TAG_PIXEL_SCALE, TAG_TIEPOINT, _geokeys

    d, dbl, asc = _geokeys(CRS)  # write_geotiff tags floats' no-data as NaN: this tag is the one a user set
    tagged = tmp_path / "tagged.tif"
    tifffile.imwrite(tagged, data, extratags=[(TAG_PIXEL_SCALE, "d", 3, (1.0, 1.0, 0.0), True),
                                              (TAG_TIEPOINT, "d", 6, (0, 0, 0, 0.0, 30.0, 0.0), True),
                                              (34735, "H", len(d), d, True), (34736, "d", len(dbl), dbl, True),
                                              (34737, "s", 0, asc, True), (TAG_GDAL_NODATA, "s", 0, text, True)])
    heights = read_geotiff(tagged, elevation=True).data
    assert np.isnan(heights[10:14, 5:9]).all() and np.nanmax(heights) == -2500
