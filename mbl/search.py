"""The search area on the map and its tiling into overlapping map windows."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from martian_cli.errors import UserError
from martian_cli.frames import Grid


@dataclass(frozen=True)
class PixelBox:
    """A box of map pixels by its corners: columns c0..c1, rows r0..r1, half-open (c1 and r1 outside).

    Readers and `Grid.window` take (col0, row0, width, height) instead: `origin_size()`. The JSON form
    (`search_area_px`, the relit `area_px`) is the corners, `to_list()`.
    """

    c0: int
    r0: int
    c1: int
    r1: int

    @classmethod
    def from_origin_size(cls, col0: int, row0: int, width: int, height: int) -> PixelBox:
        return cls(col0, row0, col0 + width, row0 + height)

    @property
    def width(self) -> int:
        return self.c1 - self.c0

    @property
    def height(self) -> int:
        return self.r1 - self.r0

    def origin_size(self) -> tuple[int, int, int, int]:
        return (self.c0, self.r0, self.width, self.height)

    def grid(self, map_grid: Grid) -> Grid:
        """The map grid cropped to the box."""
        return map_grid.window(*self.origin_size())

    def to_list(self) -> list[int]:
        return [int(self.c0), int(self.r0), int(self.c1), int(self.r1)]


@dataclass(frozen=True)
class Window:
    """A map window in map pixels: columns col0..col0+width, rows row0..row0+height (half-open)."""

    col0: int
    row0: int
    width: int
    height: int

    @property
    def box(self) -> PixelBox:
        return PixelBox.from_origin_size(self.col0, self.row0, self.width, self.height)

    def grid(self, map_grid: Grid) -> Grid:
        return self.box.grid(map_grid)

    def to_dict(self) -> dict:
        return {"col0": self.col0, "row0": self.row0, "width": self.width, "height": self.height}


def search_area(grid: Grid, prior_xy: tuple[float, float] | None = None, search_size_m: float = 1000.0,
                prior_sigma_m: tuple[float, float] | None = None) -> PixelBox:
    """The box of map pixels to search, clipped to the map.

    The whole map without a prior; else a square of `search_size_m` around the prior, or the 3-sigma box
    of `prior_sigma_m` (sx, sy) when given.
    """
    if prior_xy is None:
        if prior_sigma_m is not None:  # it would be ignored: the whole map is searched without a prior
            raise UserError("--prior-sigma sizes the search area around --prior: give --prior X,Y too (without a "
                            "prior the whole map is searched)")
        return PixelBox(0, 0, grid.width, grid.height)
    x, y = (float(v) for v in prior_xy)
    xmin, ymin, xmax, ymax = grid.bounds
    if not (xmin <= x <= xmax and ymin <= y <= ymax):
        raise UserError(f"prior ({x:.1f}, {y:.1f}) lies outside the map (x {xmin:.1f}..{xmax:.1f}, "
                        f"y {ymin:.1f}..{ymax:.1f} m); give it in the map's CRS metres")
    if prior_sigma_m is not None:
        sx, sy = (float(v) for v in prior_sigma_m)
        if not (sx > 0 and sy > 0):
            raise UserError(f"--prior-sigma {sx},{sy}: both sigmas must be positive metres")
        hx, hy = 3.0 * sx, 3.0 * sy
    else:
        if not search_size_m > 0:
            raise UserError(f"--search-size {search_size_m}: must be positive metres")
        hx = hy = 0.5 * float(search_size_m)
    c0, r0 = grid.world_to_pixel(x - hx, y + hy)
    c1, r1 = grid.world_to_pixel(x + hx, y - hy)
    # world_to_pixel gives pixel centres: the box edges lie half a pixel outside them
    c0, r0 = max(0, int(math.floor(c0 + 0.5))), max(0, int(math.floor(r0 + 0.5)))
    c1, r1 = min(grid.width, int(math.ceil(c1 + 0.5))), min(grid.height, int(math.ceil(r1 + 0.5)))
    return PixelBox(c0, r0, max(c1, c0 + 1), max(r1, r0 + 1))


def window_shape(query_width: int, query_height: int, width_px: int = 1024) -> tuple[int, int]:
    """Map window (width, height) in map pixels: `width_px` wide, the query's aspect."""
    return width_px, max(1, int(round(width_px * query_height / query_width)))


def _starts(a0: int, a1: int, length: int, size: int, overlap: float) -> list[int]:
    """Window starts covering [a0, a1) with at least `overlap` between neighbours, inside [0, length)."""
    span = a1 - a0
    if span <= size:  # grow the span to one window around its centre, kept inside the map
        start = int(round(0.5 * (a0 + a1 - size)))
        return [min(max(0, start), length - size)]
    n = math.ceil((span - size) / (size * (1.0 - overlap))) + 1
    return sorted({int(round(s)) for s in np.linspace(a0, a1 - size, n)})


def layout_windows(grid: Grid, area: PixelBox, shape: tuple[int, int],
                   overlap: float = 0.10) -> list[Window]:
    """Windows of `shape` (width, height) map pixels tiling `area` with `overlap`.

    A map smaller than one window shrinks the window, keeping its aspect.
    """
    if not 0.0 <= overlap < 1.0:
        raise UserError(f"window overlap {overlap} must be in [0, 1)")
    w, h = shape
    s = min(1.0, grid.width / w, grid.height / h)
    w, h = max(1, int(w * s)), max(1, int(h * s))
    return [Window(c, r, w, h) for r in _starts(area.r0, area.r1, grid.height, h, overlap)
            for c in _starts(area.c0, area.c1, grid.width, w, overlap)]


def windows_box(grid: Grid, windows: list[Window], margin_px: int = 0) -> PixelBox:
    """The box holding all `windows`, grown by `margin_px`, clipped to the map."""
    return PixelBox(max(0, min(w.col0 for w in windows) - margin_px),
                    max(0, min(w.row0 for w in windows) - margin_px),
                    min(grid.width, max(w.col0 + w.width for w in windows) + margin_px),
                    min(grid.height, max(w.row0 + w.height for w in windows) + margin_px))
