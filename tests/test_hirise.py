"""HiRISE PDS3 readers on small synthetic products written in the real layout (label + float32 / JP2)."""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from martian_cli import hirise
from martian_cli.errors import UserError
from martian_cli.hirise import (
    BitPattern,
    label_grid,
    parse_pds3_label,
    read_hirise_dtm,
    read_hirise_ortho,
    read_pds3_label,
)

# Jezero-like projection: local radius, true scale at the centre latitude, centre longitude
RADIUS_KM = 3394.839
CENTER_LAT, CENTER_LON = 18.4, 77.45
DTM_SCALE = 1.0096633
LINE_OFF, SAMPLE_OFF = 1090420.5, 15.5  # pixels from the projection origin (lat 0, CENTER_LONGITUDE)
SPECIALS = [0xFF7FFFFB, 0xFF7FFFFC, 0xFF7FFFFD, 0xFF7FFFFE, 0xFF7FFFFF]


def projection_block(scale: float, line_off: float, sample_off: float, ptype: str = "EQUIRECTANGULAR") -> str:
    res = RADIUS_KM * 1000.0 * math.pi / 180.0 / scale
    return f"""OBJECT = IMAGE_MAP_PROJECTION
  ^DATA_SET_MAP_PROJECTION = "DSMAP.CAT"
  MAP_PROJECTION_TYPE = "{ptype}"
  PROJECTION_LATITUDE_TYPE = PLANETOCENTRIC
  A_AXIS_RADIUS = {RADIUS_KM} <KM>
  B_AXIS_RADIUS = {RADIUS_KM} <KM>
  C_AXIS_RADIUS = {RADIUS_KM} <KM>
  COORDINATE_SYSTEM_NAME = PLANETOCENTRIC
  POSITIVE_LONGITUDE_DIRECTION = EAST
  KEYWORD_LATITUDE_TYPE = PLANETOCENTRIC
  /* a comment the parser must skip */
  CENTER_LATITUDE = {CENTER_LAT} <DEG>
  CENTER_LONGITUDE = {CENTER_LON} <DEG>
  LINE_FIRST_PIXEL = 1
  SAMPLE_FIRST_PIXEL = 1
  MAP_RESOLUTION = {res:.6f} <PIX/DEG>
  MAP_SCALE = {scale} <METERS/PIXEL>
  MAXIMUM_LATITUDE = 18.46 <DEG>
  MINIMUM_LATITUDE = 18.45 <DEG>
  LINE_PROJECTION_OFFSET = {line_off} <PIXEL>
  SAMPLE_PROJECTION_OFFSET = {sample_off} <PIXEL>
  EASTERNMOST_LONGITUDE = 77.451 <DEG>
  WESTERNMOST_LONGITUDE = 77.449 <DEG>
END_OBJECT = IMAGE_MAP_PROJECTION
"""


def write_dtm_img(path: Path, raw: np.ndarray, *, scale: float = 0.5, offset: float = -2000.0,
                  valid: tuple[float, float] = (-4000.0, 4000.0), sample_type: str = "PC_REAL",
                  sample_bits: int = 32, map_scale: float = DTM_SCALE, line_off: float = LINE_OFF,
                  sample_off: float = SAMPLE_OFF, projection: bool = True, truncate: int = 0,
                  sparse: bool = False) -> Path:
    """A HiRISE-style DTEEC .IMG: embedded label padded to whole records, then little-endian float32.

    `sparse`: leave the data as a hole of zeros (a large product that costs no disk or memory)."""
    lines, samples = raw.shape
    record_bytes = 4 * samples

    def label(label_records: int) -> str:
        return f"""PDS_VERSION_ID = PDS3
/* HiRISE-style DTM written by the test */
RECORD_TYPE = FIXED_LENGTH
RECORD_BYTES = {record_bytes}
FILE_RECORDS = {lines + label_records}
LABEL_RECORDS = {label_records}
^IMAGE = {label_records + 1}
PRODUCT_ID = "DTEEC_000001_1985_000002_1985_U01"
SOURCE_PRODUCT_ID = (ESP_000001_1985_RED_A_01,
                     ESP_000002_1985_RED_A_01)
NOTE = "A note that wraps
        over two lines"
OBJECT = IMAGE
  LINES = {lines}
  LINE_SAMPLES = {samples}
  BANDS = 1
  OFFSET = {offset}
  SCALING_FACTOR = {scale}
  SAMPLE_BITS = {sample_bits}
  SAMPLE_BIT_MASK = 2#11111111111111111111111111111111#
  SAMPLE_TYPE = {sample_type}
  MISSING_CONSTANT = 16#FF7FFFFB#
  VALID_MINIMUM = {valid[0]}
  VALID_MAXIMUM = {valid[1]}
END_OBJECT = IMAGE
{projection_block(map_scale, line_off, sample_off) if projection else ""}END
"""

    def encoded(n: int) -> bytes:  # PDS labels use CRLF line ends
        return label(n).replace("\n", "\r\n").encode()

    n = 1
    while len(encoded(n)) > n * record_bytes:
        n += 1
    head = encoded(n).ljust(n * record_bytes, b" ")
    if sparse:
        with open(path, "wb") as fh:
            fh.write(head)
            fh.truncate(len(head) + 4 * raw.size)
        return path
    body = np.ascontiguousarray(raw, dtype="<f4").tobytes()
    path.write_bytes((head + body)[:len(head) + len(body) - truncate])
    return path


def write_ortho(path: Path, dn: np.ndarray, *, map_scale: float = DTM_SCALE / 4,
                line_off: float | None = None, sample_off: float | None = None, label_size=None) -> Path:
    """A HiRISE-style *_ORTHO.JP2 (lossless, 8-bit) and its detached .LBL with the nested IMAGE object."""
    lines, samples = label_size or dn.shape
    # default: the same top-left corner as the test DTM, 4 ortho pixels per DTM post
    k = DTM_SCALE / map_scale
    line_off = (LINE_OFF + 0.5) * k - 0.5 if line_off is None else line_off
    sample_off = (SAMPLE_OFF + 0.5) * k - 0.5 if sample_off is None else sample_off
    Image.fromarray(dn.astype(np.uint8)).save(path, irreversible=False)
    path.with_suffix(".LBL").write_text(f"""PDS_VERSION_ID = PDS3
RECORD_TYPE = UNDEFINED
PRODUCT_ID = "ESP_000001_1985_RED_A_01_ORTHO"
OBJECT = COMPRESSED_FILE
  FILE_NAME = "{path.name}"
  RECORD_TYPE = UNDEFINED
  ENCODING_TYPE = "JP2"
END_OBJECT = COMPRESSED_FILE
OBJECT = UNCOMPRESSED_FILE
  FILE_NAME = "{path.stem}.IMG"
  RECORD_TYPE = FIXED_LENGTH
  RECORD_BYTES = {samples}
  FILE_RECORDS = {lines}
  ^IMAGE = "{path.stem}.IMG"
  OBJECT = IMAGE
    LINES = {lines}
    LINE_SAMPLES = {samples}
    BANDS = 1
    SAMPLE_TYPE = MSB_UNSIGNED_INTEGER
    SAMPLE_BITS = 8
    CORE_NULL = 0
    CORE_LOW_REPR_SATURATION = 1
    CORE_HIGH_REPR_SATURATION = 255
  END_OBJECT = IMAGE
END_OBJECT = UNCOMPRESSED_FILE
{projection_block(map_scale, line_off, sample_off)}END
""")
    return path


@pytest.fixture
def raw_dtm() -> np.ndarray:
    """Raw DTM values (elevation = 0.5 * raw - 2000) with every special value and out-of-range values."""
    rng = np.random.default_rng(3)
    raw = rng.uniform(-1000.0, 1000.0, size=(40, 30)).astype(np.float32)
    raw.view(np.uint32)[0, :5] = SPECIALS
    raw[5, 5] = -5000.0  # below VALID_MINIMUM
    raw[6, 6] = 5000.0  # above VALID_MAXIMUM
    return raw


@pytest.fixture
def dtm_img(tmp_path, raw_dtm) -> Path:
    return write_dtm_img(tmp_path / "DTEEC_000001_1985_000002_1985_U01.IMG", raw_dtm)


def test_label_parser_handles_units_strings_wraps_nesting_and_radix():
    label = parse_pds3_label('''PDS_VERSION_ID = PDS3
/* comment = not a keyword */
^IMAGE = ("DATA.IMG", 12 <BYTES>)
NAME = "two
        lines"
LIST = (1, 2.5,
        3)
SYMBOL = 'N/A'
OBJECT = OUTER
  OBJECT = IMAGE
    MISSING_CONSTANT = 16#FF7FFFFB#
    MAP_SCALE = 0.25 <METERS/PIXEL>
    START_TIME = 2016-01-01T12:00:00.5
  END_OBJECT = IMAGE
END_OBJECT
''')
    assert label["NAME"] == "two lines"
    assert label["LIST"] == (1, 2.5, 3)
    assert label["SYMBOL"] == "N/A"
    assert label["^IMAGE"] == ("DATA.IMG", 12) and label.units["^IMAGE"] == "BYTES"
    image = label.find("IMAGE")
    assert isinstance(image["MISSING_CONSTANT"], BitPattern) and image["MISSING_CONSTANT"] == 0xFF7FFFFB
    assert image["MAP_SCALE"] == 0.25 and image.units["MAP_SCALE"] == "METERS/PIXEL"
    assert image["START_TIME"] == "2016-01-01T12:00:00.5"
    assert label.find("OUTER").children[0] is image


def test_label_parser_rejects_unbalanced_objects():
    with pytest.raises(UserError, match="ends inside OBJECT = IMAGE"):
        parse_pds3_label("OBJECT = IMAGE\nLINES = 3\n")


def test_dtm_values_scaling_and_all_special_values(dtm_img, raw_dtm):
    r = read_hirise_dtm(dtm_img)
    assert r.data.dtype == np.float32 and r.data.shape == raw_dtm.shape
    assert np.isnan(r.data[0, :5]).all()  # MISSING and the other four special values
    assert np.isnan(r.data[5, 5]) and np.isnan(r.data[6, 6])  # outside VALID_MINIMUM..VALID_MAXIMUM
    assert np.isnan(r.data).sum() == 7
    ok = np.isfinite(r.data)
    np.testing.assert_allclose(r.data[ok], raw_dtm[ok].astype(np.float64) * 0.5 - 2000.0, atol=1e-3)


def test_dtm_grid_follows_the_pixel_to_map_formulas(dtm_img):
    g = read_hirise_dtm(dtm_img).grid
    assert g.crs.radius_m == pytest.approx(RADIUS_KM * 1000.0)
    assert (g.crs.lat_ts_deg, g.crs.lon0_deg) == (CENTER_LAT, CENTER_LON)
    assert g.res == DTM_SCALE and g.shape == (40, 30)
    i, j = np.array([0, 7, 39]), np.array([0, 11, 29])  # line, sample
    x, y = g.pixel_to_world(j, i)
    np.testing.assert_allclose(x, (j - SAMPLE_OFF) * DTM_SCALE, atol=1e-6)
    np.testing.assert_allclose(y, (LINE_OFF - i) * DTM_SCALE, atol=1e-6)
    lat, lon = g.crs.to_latlon(x, y)
    R = RADIUS_KM * 1000.0
    np.testing.assert_allclose(lat, np.degrees(y / R), atol=1e-12)
    np.testing.assert_allclose(lon, CENTER_LON + np.degrees(x / (R * math.cos(math.radians(CENTER_LAT)))), atol=1e-12)


def test_gdal_reads_the_same_geotransform_and_values(dtm_img, raw_dtm):
    rasterio = pytest.importorskip("rasterio")
    g = read_hirise_dtm(dtm_img).grid
    with rasterio.open(dtm_img) as ds:  # GDAL's PDS driver
        assert ds.driver == "PDS"
        t = ds.transform
        gdal_raw = ds.read(1)
    assert (t.a, t.e) == pytest.approx((DTM_SCALE, -DTM_SCALE))
    assert t.c == pytest.approx(-(SAMPLE_OFF + 0.5) * DTM_SCALE, abs=1e-6)
    assert t.f == pytest.approx((LINE_OFF + 0.5) * DTM_SCALE, abs=1e-6)
    assert (t.c, t.f) == pytest.approx((g.x0, g.y0), abs=1e-6)
    np.testing.assert_array_equal(gdal_raw.view(np.uint32), raw_dtm.view(np.uint32))


def test_window_read_equals_the_slice(dtm_img):
    full = read_hirise_dtm(dtm_img)
    win = read_hirise_dtm(dtm_img, window=(4, 10, 12, 20))
    np.testing.assert_array_equal(win.data, full.data[10:30, 4:16])
    assert win.grid == full.grid.window(4, 10, 12, 20)


def test_window_of_a_large_product_reads_only_its_rows(tmp_path):
    img = write_dtm_img(tmp_path / "big.IMG", np.broadcast_to(np.float32(100.0), (10000, 10000)), sparse=True)
    assert img.stat().st_size > 400e6
    tracemalloc.start()
    win = read_hirise_dtm(img, window=(5000, 9000, 64, 64))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    np.testing.assert_array_equal(win.data, np.float32(-2000.0))  # raw 0 * 0.5 - 2000
    assert peak < 2e6  # a few 64x64 arrays, not the 400 MB product


def test_detached_label_with_file_pointer(tmp_path, raw_dtm):
    img = write_dtm_img(tmp_path / "embedded.IMG", raw_dtm)
    data = tmp_path / "DATA.IMG"
    data.write_bytes(np.ascontiguousarray(raw_dtm, dtype="<f4").tobytes())
    text = img.read_bytes().split(b"\r\nEND\r\n")[0].decode()
    text = text.replace(f"^IMAGE = {text.split('^IMAGE = ')[1].split()[0]}", '^IMAGE = ("DATA.IMG", 1)')
    lbl = tmp_path / "DATA.LBL"
    lbl.write_text(text + "\nEND\n")
    np.testing.assert_array_equal(read_hirise_dtm(lbl).data, read_hirise_dtm(img).data)


def test_bad_dtm_inputs_raise_one_line_user_errors(tmp_path, raw_dtm):
    cases = {
        "no such file": tmp_path / "missing.IMG",
        "truncated": write_dtm_img(tmp_path / "trunc.IMG", raw_dtm, truncate=100),
        "SAMPLE_TYPE LSB_INTEGER": write_dtm_img(tmp_path / "int.IMG", raw_dtm, sample_type="LSB_INTEGER"),
        "SAMPLE_BITS 64": write_dtm_img(tmp_path / "f64.IMG", raw_dtm, sample_bits=64),
        "no IMAGE_MAP_PROJECTION": write_dtm_img(tmp_path / "noproj.IMG", raw_dtm, projection=False),
        "no valid elevation": write_dtm_img(tmp_path / "empty.IMG", np.full((4, 4), -9999.0, np.float32)),
    }
    (tmp_path / "notpds.IMG").write_bytes(b"\x00" * 64)
    cases["not a PDS3 product"] = tmp_path / "notpds.IMG"
    for message, path in cases.items():
        with pytest.raises(UserError, match=message) as exc:
            read_hirise_dtm(path)
        assert "\n" not in str(exc.value)
    with pytest.raises(UserError, match="lies outside"):
        read_hirise_dtm(write_dtm_img(tmp_path / "ok.IMG", raw_dtm), window=(25, 0, 10, 10))


def test_polar_projection_is_refused(tmp_path):
    text = "PDS_VERSION_ID = PDS3\nOBJECT = IMAGE\nLINES = 2\nLINE_SAMPLES = 2\nEND_OBJECT = IMAGE\n"
    text += projection_block(1.0, 0.0, 0.0, ptype="POLAR STEREOGRAPHIC") + "END\n"
    lbl = tmp_path / "polar.LBL"
    lbl.write_text(text)
    with pytest.raises(UserError, match="POLAR STEREOGRAPHIC is not supported"):
        label_grid(read_pds3_label(lbl), lbl)


@pytest.fixture(params=["gdal", "pillow"])
def decoder(request, monkeypatch):
    """Both JPEG 2000 paths: GDAL's region decode (rasterio) and the Pillow fallback."""
    if request.param == "gdal":
        pytest.importorskip("rasterio")
    else:
        monkeypatch.setattr(hirise, "_read_jp2_gdal", lambda *args: None)
    return request.param


@pytest.fixture
def ortho_dn() -> np.ndarray:
    dn = (np.add.outer(np.arange(64), 3 * np.arange(48)) % 200 + 20).astype(np.uint8)
    dn[:3, :] = 0  # CORE_NULL margin, as on a real ortho's edge
    return dn


def test_ortho_values_nodata_and_grid(tmp_path, ortho_dn, decoder):
    jp2 = write_ortho(tmp_path / "ESP_000001_1985_RED_A_01_ORTHO.JP2", ortho_dn)
    r = read_hirise_ortho(jp2)
    assert r.data.dtype == np.float32
    assert np.isnan(r.data[:3]).all()
    np.testing.assert_array_equal(r.data[3:], ortho_dn[3:].astype(np.float32))  # lossless JP2
    s = DTM_SCALE / 4
    x, y = r.grid.pixel_to_world(np.array([0, 5]), np.array([0, 9]))
    np.testing.assert_allclose(x, (np.array([0, 5]) - ((SAMPLE_OFF + 0.5) * 4 - 0.5)) * s, atol=1e-6)
    np.testing.assert_allclose(y, ((LINE_OFF + 0.5) * 4 - 0.5 - np.array([0, 9])) * s, atol=1e-6)
    dtm_grid_x0 = -(SAMPLE_OFF + 0.5) * DTM_SCALE
    assert r.grid.x0 == pytest.approx(dtm_grid_x0, abs=1e-6)  # same corner as the DTM


def test_ortho_window_and_explicit_label(tmp_path, ortho_dn, decoder):
    jp2 = write_ortho(tmp_path / "A_ORTHO.JP2", ortho_dn)
    lbl = jp2.with_suffix(".LBL").rename(tmp_path / "elsewhere.LBL")
    full = read_hirise_ortho(jp2, lbl)
    win = read_hirise_ortho(jp2, lbl, window=(8, 4, 16, 20))
    np.testing.assert_array_equal(win.data, full.data[4:24, 8:24])
    assert win.grid == full.grid.window(8, 4, 16, 20)


def test_bad_ortho_inputs(tmp_path, ortho_dn, decoder):
    jp2 = write_ortho(tmp_path / "B_ORTHO.JP2", ortho_dn, label_size=(60, 48))
    with pytest.raises(UserError, match="says 48x60"):
        read_hirise_ortho(jp2)
    jp2.with_suffix(".LBL").unlink()
    with pytest.raises(UserError, match="no detached label"):
        read_hirise_ortho(jp2)
    with pytest.raises(UserError, match="no such file"):
        read_hirise_ortho(tmp_path / "missing.JP2")
    (tmp_path / "C_ORTHO.JP2").write_bytes(b"not a jpeg 2000 file")
    write_ortho(tmp_path / "D_ORTHO.JP2", ortho_dn).with_suffix(".LBL").rename(tmp_path / "C_ORTHO.LBL")
    with pytest.raises(UserError, match="cannot decode"):
        read_hirise_ortho(tmp_path / "C_ORTHO.JP2")
