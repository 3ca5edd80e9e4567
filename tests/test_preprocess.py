"""The one preprocessing of training and flight: intensity by a fixed per-image scale, resizing, and
Geo-LoFTR's depth input; a stored triplet's (image1, depth1) is what `localize` feeds the matcher."""

from __future__ import annotations

import numpy as np
import pytest
from test_triplets import BASE, run_cli, write_fake_renders

from geoloftr.preprocess import declared_bits, image_bits, normalize_depth, sample_depth, to_uint8
from geoloftr.triplet_dataset import TripletDataset
from martian_cli.errors import UserError
from martian_cli.fileio import read_json, write_json
from martian_cli.geotiff import read_geotiff, read_grid, write_geotiff
from mbl.geometry import open_elevation
from mbl.localize import LocalizeConfig
from mbl.localize.windows import map_reader, read_window
from mbl.search import Window


def test_to_uint8_scale_is_fixed_by_dtype_or_declared_bits():
    assert to_uint8(np.array([[0, 65535]], np.uint16)).tolist() == [[0, 255]]
    dark = np.array([[0, 1000]], np.uint16)  # a dark window of a 16-bit map stays dark
    assert to_uint8(dark).tolist() == [[0, 4]]
    assert to_uint8(np.array([[0, 512, 1023]], np.uint16), bits=10).tolist() == [[0, 128, 255]]
    assert to_uint8(np.array([[0.0, 0.5, 1.0]], np.float32)).tolist() == [[0, 128, 255]]
    assert to_uint8(np.array([[3.0, 300.0, np.nan]])).tolist() == [[3, 255, 0]]
    rgb = np.zeros((2, 2, 3), np.uint8)
    rgb[..., 1] = 90
    assert to_uint8(rgb).tolist() == [[30, 30], [30, 30]]


def test_a_float_maps_white_is_fixed_for_the_whole_map_relit_windows_included(tmp_path):
    """Found by probing: a [0, 1] float map relit past 1 was read per window as [0, 255], i.e. black."""
    from martian_cli.frames import Grid, MarsCRS
    from mbl.search import PixelBox

    assert to_uint8(np.array([[0.5, 1.3]], np.float32), white=1.0).tolist() == [[128, 255]]
    assert to_uint8(np.array([[0.5, 1.3]], np.float32)).tolist() == [[0, 1]]  # this array alone: [0, 255]
    data = np.linspace(0.0, 1.0, 64 * 64, dtype=np.float32).reshape(64, 64)
    path = write_geotiff(tmp_path / "m.tif", data, Grid(0.0, 64.0, 1.0, 64, 64, MarsCRS()))
    relit = np.clip(data * 1.5, 0, None)  # brighter than the map's own white
    window = Window(0, 32, 32, 32)
    plain = map_reader(path)(window)
    lit = map_reader(path, relit, PixelBox(0, 0, 64, 64))(window)
    np.testing.assert_array_equal(plain, to_uint8(data[32:, :32], white=1.0))
    np.testing.assert_array_equal(lit, to_uint8(relit[32:, :32], white=1.0))
    assert lit.mean() > plain.mean() > 100


def test_bit_depth_of_a_whole_image_and_of_a_map():
    assert image_bits(np.array([[0, 1023]], np.uint16)) == 10  # a 10-bit camera in a 16-bit file
    assert image_bits(np.array([[0, 40000]], np.uint16)) == 16
    assert image_bits(np.array([[0, 3]], np.uint8)) == 8
    assert declared_bits({"exposure": {"bits": 12}}, np.uint16) == 12
    assert declared_bits(None, np.uint16) == 16
    assert declared_bits({"exposure": {"bits": 16}}, np.uint8) == 8  # a claim the file cannot hold
    # undeclared: the depth its values fill (gdal_translate -ot UInt16 of an 8-bit map), asked only then
    assert declared_bits(None, np.uint16, lambda: 255.0) == 8
    assert declared_bits(None, np.uint16, lambda: 4000.0) == 12
    assert declared_bits({"exposure": {"bits": 16}}, np.uint16, lambda: 1 / 0) == 16
    assert declared_bits(None, np.uint8, lambda: 1 / 0) == 8
    assert declared_bits({"exposure": {"bits": 10}}, np.uint16, lambda: 1023.0) == 10
    with pytest.raises(UserError, match="declares 8-bit data .* up to 40000"):  # a stale sidecar, found by probing
        declared_bits({"exposure": {"bits": 8}}, np.uint16, lambda: 40000.0)


def test_normalize_depth_divides_by_the_largest_and_zeroes_holes():
    n = normalize_depth(np.array([[10.0, 20.0], [np.nan, 40.0]]))
    assert n.dtype == np.float32 and n.tolist() == [[0.25, 0.5], [0.0, 1.0]]
    assert normalize_depth(np.full((2, 2), np.nan)).tolist() == [[0.0, 0.0], [0.0, 0.0]]


@pytest.mark.parametrize("shape,size", [((480, 640), (160, 120)), ((301, 401), (640, 480)), ((750, 1000), (640, 480))])
def test_depth_resampling_is_bilinear_point_sampling(shape, size):
    """Window depths are sampled at the resized pixel centres, NaN next to a hole, never averaged."""
    from martian_cli.site import sample_pixels

    rng = np.random.default_rng(2)
    depth = (rng.normal(size=shape) + 30.0).astype(np.float32)
    depth[40:50, 60:64] = np.nan
    got = sample_depth(depth, *size)
    h, w = shape
    cols = np.clip((np.arange(size[0]) + 0.5) * w / size[0] - 0.5, 0, w - 1)
    rows = np.clip((np.arange(size[1]) + 0.5) * h / size[1] - 0.5, 0, h - 1)
    ref = sample_pixels(depth, *np.meshgrid(cols, rows))
    assert np.array_equal(np.isnan(got), np.isnan(ref))
    np.testing.assert_allclose(got[~np.isnan(ref)], ref[~np.isnan(ref)], atol=1e-4)


@pytest.fixture(scope="module", params=["8bit", "16bit-dark"])
def fake_triplets(request, tmp_path_factory):
    """Triplets of the analytic renders; '16bit-dark': the maps as 16-bit files, darkened to a tenth."""
    renders = write_fake_renders(tmp_path_factory.mktemp("renders"))
    if request.param == "16bit-dark":
        for js in (renders / "maps").glob("*.json"):
            tif = js.with_suffix(".tif")
            r = read_geotiff(tif)
            write_geotiff(tif, np.round(r.data.astype(np.float64) * 257 * 0.1).astype(np.uint16), r.grid)
            write_json(js, {**read_json(js), "exposure": {"bits": 16}})
    out = tmp_path_factory.mktemp("trip") / "triplets"
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0, res.output
    return renders, out


def test_a_stored_triplet_is_what_localize_feeds_the_matcher(fake_triplets):
    renders, folder = fake_triplets
    ds = TripletDataset(folder, split="all")
    width, height = ds.meta["size"]
    cfg = LocalizeConfig(resize_long_side=width)
    checked = 0
    for i, e in enumerate(ds.entries):
        a = ds.arrays(i)
        map_path = renders / "maps" / f"{e['map']}.tif"
        grid = read_grid(map_path)
        elevation = open_elevation(map_path, grid, grid.bounds)
        feed = read_window(map_reader(map_path), grid, Window(*e["window"]), elevation, cfg, uses_depth=True)
        assert isinstance(feed, dict), feed
        assert feed["image"].shape == (height, width)
        np.testing.assert_array_equal(feed["image"], a["image1"])
        stored = np.nan_to_num(a["depth1"].astype(np.float32), nan=0.0)
        np.testing.assert_allclose(feed["depth"], stored, atol=2e-3)  # float16 storage
        checked += 1
    assert checked >= 6
