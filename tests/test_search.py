"""Search area and map windows: the box a prior gives, the tiling, the overlap, the map's edges."""

from __future__ import annotations

import pytest

from martian_cli.errors import UserError
from martian_cli.frames import Grid, MarsCRS
from mbl.search import PixelBox, Window, layout_windows, search_area, window_shape, windows_box


@pytest.fixture
def grid():
    """A 2 km x 1.5 km map at 0.25 m/px, far from the CRS origin like a real product."""
    return Grid(-1000.0, 1_090_000.0, 0.25, 8000, 6000, MarsCRS(lat_ts_deg=18.4))


def test_no_prior_searches_the_whole_map(grid):
    assert search_area(grid) == PixelBox(0, 0, 8000, 6000)


def test_prior_gives_a_square_of_search_size(grid):
    x, y = grid.center
    box = search_area(grid, (x, y), search_size_m=500.0)
    assert (box.width, box.height) == (2000, 2000)  # 500 m at 0.25 m/px
    assert abs(0.5 * (box.c0 + box.c1) - 4000) <= 1 and abs(0.5 * (box.r0 + box.r1) - 3000) <= 1


def test_prior_sigma_gives_the_three_sigma_box(grid):
    x, y = grid.center
    box = search_area(grid, (x, y), prior_sigma_m=(10.0, 20.0))
    assert (box.width, box.height) == (240, 480)  # 6 sigma wide, tall


def test_search_area_is_clipped_to_the_map(grid):
    xmin, ymin, xmax, ymax = grid.bounds
    assert search_area(grid, (xmin + 10.0, ymax - 10.0), search_size_m=1000.0) == PixelBox(0, 0, 2040, 2040)


@pytest.mark.parametrize("prior", [(-2000.0, 1_089_500.0), (0.0, 1_091_000.0)])
def test_prior_outside_the_map_is_refused(grid, prior):
    with pytest.raises(UserError, match="outside the map"):
        search_area(grid, prior)


def test_window_height_follows_the_query_aspect():
    assert window_shape(640, 480) == (1024, 768)
    assert window_shape(512, 512) == (1024, 1024)


def test_windows_tile_the_area_with_the_overlap(grid):
    area = PixelBox(100, 200, 4100, 3200)
    windows = layout_windows(grid, area, (1024, 768), overlap=0.10)
    cols = sorted({w.col0 for w in windows})
    rows = sorted({w.row0 for w in windows})
    assert len(windows) == len(cols) * len(rows)
    assert all((w.width, w.height) == (1024, 768) for w in windows)
    assert cols[0] == 100 and cols[-1] + 1024 == 4100 and rows[0] == 200 and rows[-1] + 768 == 3200
    assert all(b - a <= 0.9 * 1024 for a, b in zip(cols, cols[1:], strict=False))  # >= 10% overlap
    assert all(b - a <= 0.9 * 768 for a, b in zip(rows, rows[1:], strict=False))
    assert len(cols) == 5  # no more windows than the overlap needs: ceil((4000-1024)/921.6) + 1


def test_small_area_gets_one_full_window_inside_the_map(grid):
    (w,) = layout_windows(grid, PixelBox(10, 5, 110, 85), (1024, 768))
    assert w == Window(0, 0, 1024, 768)
    (w,) = layout_windows(grid, PixelBox(7950, 5990, 8000, 6000), (1024, 768))
    assert (w.col0 + w.width, w.row0 + w.height) == (8000, 6000)


def test_map_smaller_than_a_window_shrinks_it_keeping_the_aspect():
    small = Grid(0.0, 0.0, 0.25, 640, 640)
    windows = layout_windows(small, PixelBox(0, 0, 640, 640), (1024, 768))
    assert {(w.width, w.height) for w in windows} == {(640, 480)}
    assert [w.row0 for w in windows] == [0, 160]


def test_window_grid_is_the_map_grid_cropped(grid):
    g = Window(40, 80, 1024, 768).grid(grid)
    assert (g.x0, g.y0, g.width, g.height) == (grid.x0 + 10.0, grid.y0 - 20.0, 1024, 768)


def test_a_window_and_its_box_name_the_same_pixels(grid):
    w = Window(40, 80, 1024, 768)
    assert w.box == PixelBox(40, 80, 1064, 848) == PixelBox.from_origin_size(40, 80, 1024, 768)
    assert w.box.origin_size() == (40, 80, 1024, 768) and w.box.to_list() == [40, 80, 1064, 848]
    assert (w.box.width, w.box.height) == (1024, 768)


def test_windows_box_holds_the_windows_plus_the_margin_inside_the_map(grid):
    windows = [Window(10, 20, 100, 50), Window(90, 60, 100, 50)]
    assert windows_box(grid, windows) == PixelBox(10, 20, 190, 110)
    assert windows_box(grid, windows, margin_px=15) == PixelBox(0, 5, 205, 125)
