"""HiRISE PDS3 products: the label parser, the DTM `.IMG` reader and the orthoimage `.JP2` + `.LBL` reader.

Layouts and formulas: ../shared/facts/hirise_pds3.md. Both readers return a `Raster` on the product's own
equirectangular projection (`MarsCRS` with the label's local radius, CENTER_LATITUDE as latitude of true
scale and CENTER_LONGITUDE as central meridian); no-data is NaN in float32 in both. A DTM window is read
through a memory map, so cropping a 400 MB product touches only the rows it needs. An ortho window is
decoded by GDAL (through rasterio, when installed), which decodes only that region; Pillow, the fallback,
cannot decode a region, so it decodes the whole JP2 (memory for all of it) and cuts.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UserError
from .fileio import check_file
from .frames import Grid, MarsCRS
from .geotiff import Raster

# ------------------------------------------------------------------------------------ PDS3 label


class BitPattern(int):
    """A radix literal such as 16#FF7FFFFB#: for a real-valued image it is the float's bit pattern."""


@dataclass
class PDSObject:
    """One OBJECT (or GROUP, or the whole label): its keywords, their units, and nested objects."""

    name: str
    values: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)
    children: list["PDSObject"] = field(default_factory=list)

    def __contains__(self, key: str) -> bool:
        return key in self.values

    def __getitem__(self, key: str):
        return self.values[key]

    def get(self, key: str, default=None):
        return self.values.get(key, default)

    def find(self, name: str) -> "PDSObject | None":
        """The first object called `name`, depth first (the ortho label nests IMAGE in UNCOMPRESSED_FILE)."""
        for child in self.children:
            if child.name == name:
                return child
            found = child.find(name)
            if found is not None:
                return found
        return None


_TOKEN = re.compile(r"""
    (?P<space>\s+)
  | (?P<comment>/\*.*?\*/)
  | "(?P<string>[^"]*)"
  | '(?P<symbol>[^']*)'
  | <(?P<unit>[^>]*)>
  | (?P<punct>[=(),{}])
  | (?P<word>[^\s=(),{}<>"']+)
""", re.VERBOSE | re.DOTALL)
_INT = re.compile(r"[+-]?\d+")
_REAL = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
_RADIX = re.compile(r"([+-]?)(\d+)#([0-9A-Fa-f]+)#")
_END = re.compile(rb"(?m)^[ \t]*END(?=\s)")  # not END_OBJECT; \s, not $, so a chunk cut cannot fake it
_MAX_LABEL_BYTES = 4 << 20


def _word_value(text: str):
    if _INT.fullmatch(text):
        return int(text)
    if _REAL.fullmatch(text):
        return float(text)
    m = _RADIX.fullmatch(text)
    if m:
        value = int(m.group(3), int(m.group(2)))
        return BitPattern(-value if m.group(1) == "-" else value)
    return text


def _tokens(text: str, path) -> list[tuple[str, str]]:
    out, pos = [], 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            raise UserError(f"{path}: malformed PDS3 label near {text[pos:pos + 30]!r}")
        pos = m.end()
        kind = m.lastgroup
        if kind not in ("space", "comment"):
            out.append((kind, m.group(kind)))
    return out


def parse_pds3_label(text: str, path: str | os.PathLike = "label") -> PDSObject:
    """Parse PDS3 label text (up to END) into nested `PDSObject`s.

    Handles units in <...> (kept in `.units`), quoted strings over several lines (whitespace collapsed),
    values and lists that wrap lines, OBJECT/GROUP nesting and radix literals (16#...#).
    """
    toks = _tokens(text, path)
    pos = 0

    def bad(what: str):
        near = " ".join(t for _, t in toks[max(0, pos - 3):pos + 2])
        return UserError(f"{path}: malformed PDS3 label ({what} near {near!r})")

    def value() -> tuple[object, str | None]:
        nonlocal pos
        if pos >= len(toks):
            raise bad("a keyword without a value")
        kind, text_ = toks[pos]
        pos += 1
        if kind == "punct" and text_ in "({":
            close = ")" if text_ == "(" else "}"
            items, unit = [], None
            while True:
                if pos < len(toks) and toks[pos] == ("punct", close):
                    pos += 1
                    return tuple(items), unit
                item, item_unit = value()
                items.append(item)
                unit = unit or item_unit
                if pos < len(toks) and toks[pos] == ("punct", ","):
                    pos += 1
                elif not (pos < len(toks) and toks[pos] == ("punct", close)):
                    raise bad(f"an unclosed {text_}")
        if kind == "punct":
            raise bad(f"an unexpected {text_!r}")
        if kind == "string":
            v: object = " ".join(text_.split())
        elif kind == "symbol":
            v = text_
        elif kind == "unit":
            raise bad("a unit without a value")
        else:
            v = _word_value(text_)
        unit = None
        if pos < len(toks) and toks[pos][0] == "unit":
            unit = " ".join(toks[pos][1].split()).upper()
            pos += 1
        return v, unit

    root = PDSObject("ROOT")
    stack = [root]
    while pos < len(toks):
        kind, key = toks[pos]
        if kind != "word":
            raise bad("a keyword expected")
        pos += 1
        has_value = pos < len(toks) and toks[pos] == ("punct", "=")
        if key == "END" and not has_value:
            break
        if key in ("END_OBJECT", "END_GROUP"):
            if has_value:
                pos += 1
                value()
            if len(stack) == 1:
                raise bad(f"{key} without OBJECT")
            stack.pop()
            continue
        if not has_value:
            raise bad(f"'=' expected after {key}")
        pos += 1
        v, unit = value()
        if key in ("OBJECT", "GROUP"):
            obj = PDSObject(str(v))
            stack[-1].children.append(obj)
            stack.append(obj)
            continue
        stack[-1].values[key] = v
        if unit:
            stack[-1].units[key] = unit
    if len(stack) > 1:
        raise UserError(f"{path}: PDS3 label ends inside OBJECT = {stack[-1].name}")
    return root


def read_pds3_label(path: str | os.PathLike) -> PDSObject:
    """The label of a PDS3 file: embedded at the start of an .IMG, or a detached .LBL."""
    path = check_file(path, "a PDS3 file")
    head, m = b"", None
    with open(path, "rb") as fh:
        # read in chunks until the END line: the label is a few kB, the image behind it may be GBs
        while m is None and len(head) < _MAX_LABEL_BYTES:
            chunk = fh.read(64 << 10)
            head += chunk if chunk else b"\n"  # a detached label may end in END without a newline
            m = _END.search(head)
            if not chunk:
                break
    if not head.lstrip().startswith(b"PDS_VERSION_ID"):
        raise UserError(f"{path}: not a PDS3 product (no PDS_VERSION_ID label at the start)")
    if m is None:
        raise UserError(f"{path}: PDS3 label has no END line; the file is damaged")
    return parse_pds3_label(head[:m.start()].decode("latin-1"), path)


# ---------------------------------------------------------------------------------- projection

def _number(obj: PDSObject, key: str, path, where: str) -> float:
    if key not in obj:
        raise UserError(f"{path}: label has no {key} in {where}")
    v = obj[key]
    if not isinstance(v, int | float):
        raise UserError(f"{path}: label {key} = {v!r} is not a number")
    return float(v)


def _metres(obj: PDSObject, key: str, path, where: str, default_unit: str) -> float:
    unit = obj.units.get(key, default_unit)
    scale = 1000.0 if unit.startswith("KM") or unit.startswith("KILOMETER") else 1.0
    return _number(obj, key, path, where) * scale


def _image_object(label: PDSObject, path) -> PDSObject:
    image = label.find("IMAGE")
    if image is None:
        raise UserError(f"{path}: label has no OBJECT = IMAGE; is this a HiRISE DTM/ortho label?")
    return image


def label_grid(label: PDSObject, path: str | os.PathLike = "label") -> Grid:
    """The `Grid` of a HiRISE map-projected product from its label (no pixels read)."""
    image = _image_object(label, path)
    proj = label.find("IMAGE_MAP_PROJECTION")
    if proj is None:
        raise UserError(f"{path}: label has no IMAGE_MAP_PROJECTION; only map-projected products "
                        "(DTEEC/DTEED DTMs, *_ORTHO) can make a site")
    where = "IMAGE_MAP_PROJECTION"
    ptype = str(proj.get("MAP_PROJECTION_TYPE", "")).upper()
    if ptype != "EQUIRECTANGULAR":
        raise UserError(f"{path}: MAP_PROJECTION_TYPE {ptype or 'missing'} is not supported (only "
                        "EQUIRECTANGULAR); reproject it to equirectangular first, e.g. with gdalwarp")
    if str(proj.get("POSITIVE_LONGITUDE_DIRECTION", "EAST")).upper() != "EAST":
        raise UserError(f"{path}: positive-west longitudes are not supported; convert the product to east")
    radius = _metres(proj, "A_AXIS_RADIUS", path, where, "KM")
    lat_ts = _number(proj, "CENTER_LATITUDE", path, where)
    lon0 = _number(proj, "CENTER_LONGITUDE", path, where)
    if "MAP_SCALE" in proj:
        scale = _metres(proj, "MAP_SCALE", path, where, "METERS/PIXEL")
    else:  # MAP_RESOLUTION is pixels per degree of latitude
        scale = radius * np.pi / 180.0 / _number(proj, "MAP_RESOLUTION", path, where)
    if not scale > 0:
        raise UserError(f"{path}: MAP_SCALE {scale} must be positive")
    line_off = _number(proj, "LINE_PROJECTION_OFFSET", path, where)
    sample_off = _number(proj, "SAMPLE_PROJECTION_OFFSET", path, where)
    lines = int(_number(image, "LINES", path, "IMAGE"))
    samples = int(_number(image, "LINE_SAMPLES", path, "IMAGE"))
    if lines <= 0 or samples <= 0:
        raise UserError(f"{path}: label says the image is {samples}x{lines} pixels")
    # pixel centre (line i, sample j): x = (j - SAMPLE_PROJECTION_OFFSET) * s, y = (LINE_PROJECTION_OFFSET - i) * s
    x0 = -(sample_off + 0.5) * scale
    y0 = (line_off + 0.5) * scale
    return Grid(x0, y0, scale, samples, lines, MarsCRS(radius, lat_ts, lon0))


# ------------------------------------------------------------------------------------------ DTM

_REAL_DTYPES = {"PC_REAL": "<f4", "IEEE_REAL": ">f4", "MAC_REAL": ">f4", "SUN_REAL": ">f4"}
_SPECIAL_MIN_BITS = 0xFF7FFFFB  # 0xFF7FFFFB..0xFF7FFFFF: MISSING, LRS, LIS, HIS, HRS (all no-data)


def _real_constant(image: PDSObject, key: str) -> float | None:
    """A label constant of a float image (radix literals are IEEE bit patterns); None if absent or N/A."""
    v = image.get(key)
    if isinstance(v, BitPattern):
        return float(np.array([int(v) & 0xFFFFFFFF], dtype=np.uint32).view(np.float32)[0])
    return float(v) if isinstance(v, int | float) else None


def _resolve_sibling(label_path: Path, name: str) -> Path:
    """A file named in a label, beside it; PDS names are upper case, file systems may differ."""
    for candidate in (name, name.upper(), name.lower()):
        p = label_path.parent / candidate
        if p.exists():
            return p
    raise UserError(f"{label_path}: the label points to {name}, which is not beside it")


def _data_location(label: PDSObject, path: Path, record_bytes: int) -> tuple[Path, int]:
    """(file, byte offset) of the image data from the ^IMAGE pointer (1-based records or <BYTES>)."""
    pointer = label.get("^IMAGE")
    in_bytes = label.units.get("^IMAGE", "").startswith("BYTE")
    data_path = path
    if isinstance(pointer, tuple):
        data_path = _resolve_sibling(path, str(pointer[0]))
        pointer = pointer[1] if len(pointer) > 1 else 1
    elif isinstance(pointer, str):
        return _resolve_sibling(path, pointer), 0
    if pointer is None:  # data right after the label records
        return data_path, int(label.get("LABEL_RECORDS", 1)) * record_bytes
    if not isinstance(pointer, int):
        raise UserError(f"{path}: ^IMAGE = {pointer!r} is not a record or byte number")
    return data_path, (pointer - 1) if in_bytes else (pointer - 1) * record_bytes


def _check_window(window, width: int, height: int, path) -> tuple[int, int, int, int]:
    if window is None:
        return 0, 0, width, height
    c0, r0, w, h = (int(v) for v in window)
    if w <= 0 or h <= 0 or c0 < 0 or r0 < 0 or c0 + w > width or r0 + h > height:
        raise UserError(f"{path}: crop window (col {c0}, row {r0}, {w}x{h}) lies outside the "
                        f"{width}x{height} product; choose a crop inside it")
    return c0, r0, w, h


def read_hirise_dtm(path: str | os.PathLike, window: tuple[int, int, int, int] | None = None) -> Raster:
    """Read a HiRISE DTM (.IMG with embedded label, or a detached .LBL) or a window (col0, row0, w, h).

    Elevation = value * SCALING_FACTOR + OFFSET (metres above the areoid), float32; the special values
    0xFF7FFFFB..0xFF7FFFFF and values outside VALID_MINIMUM..VALID_MAXIMUM are NaN.
    """
    path = check_file(path, "a HiRISE DTM .IMG")
    label = read_pds3_label(path)
    grid = label_grid(label, path)
    image = _image_object(label, path)
    sample_type = str(image.get("SAMPLE_TYPE", "")).upper()
    bits = int(image.get("SAMPLE_BITS", 0) or 0)
    if sample_type not in _REAL_DTYPES or bits != 32:
        raise UserError(f"{path}: SAMPLE_TYPE {sample_type or 'missing'} with SAMPLE_BITS {bits} is not a "
                        "DTM this reader supports (32-bit PC_REAL or IEEE_REAL)")
    if int(image.get("BANDS", 1)) != 1 or image.get("LINE_PREFIX_BYTES", 0) or image.get("LINE_SUFFIX_BYTES", 0):
        raise UserError(f"{path}: multi-band images or line prefix/suffix bytes are not supported in a DTM")
    record_bytes = int(label.get("RECORD_BYTES", 4 * grid.width))
    data_path, start = _data_location(label, path, record_bytes)
    need = start + 4 * grid.width * grid.height
    have = data_path.stat().st_size
    if have < need:
        raise UserError(f"{data_path}: truncated: the label says {need} bytes but the file has {have}; "
                        "download the product again")
    c0, r0, w, h = _check_window(window, grid.width, grid.height, path)

    # memory-map so a crop reads only its rows of a 100s-of-MB product
    full = np.memmap(data_path, dtype=_REAL_DTYPES[sample_type], mode="r", offset=start,
                     shape=(grid.height, grid.width))
    raw = np.array(full[r0:r0 + h, c0:c0 + w], dtype=np.float32)
    del full
    bad = raw.view(np.uint32) >= _SPECIAL_MIN_BITS  # special values and any negative NaN
    bad |= ~np.isfinite(raw)
    lo, hi, missing = (_real_constant(image, k) for k in ("VALID_MINIMUM", "VALID_MAXIMUM", "MISSING_CONSTANT"))
    with np.errstate(invalid="ignore"):
        if lo is not None:
            bad |= raw < lo
        if hi is not None:
            bad |= raw > hi
    if missing is not None:
        bad |= raw == np.float32(missing)
    scale = np.float32(image.get("SCALING_FACTOR", 1.0))
    offset = np.float32(image.get("OFFSET", 0.0))
    with np.errstate(over="ignore", invalid="ignore"):  # the special values overflow when scaled
        elev = raw * scale + offset
    elev[bad] = np.nan
    if not np.isfinite(elev).any():
        where = "the crop window" if window is not None else "the whole file"
        raise UserError(f"{path}: the DTM has no valid elevation in {where} (all no-data); "
                        "choose a crop inside its valid area")
    return Raster(elev, grid.window(c0, r0, w, h))


# ---------------------------------------------------------------------------------------- ortho

def ortho_label_path(jp2: str | os.PathLike) -> Path:
    """The detached label beside an ortho .JP2 (same stem, .LBL in either case)."""
    jp2 = Path(jp2)
    for suffix in (".LBL", ".lbl"):
        p = jp2.with_suffix(suffix)
        if p.exists():
            return p
    raise UserError(f"{jp2}: no detached label {jp2.with_suffix('.LBL').name} beside it; download the "
                    "product's .LBL and put it next to the .JP2")


def _read_jp2_gdal(jp2: Path, window, size) -> np.ndarray | None:
    """The window through GDAL (rasterio), which decodes only the code-blocks it needs; None without it."""
    try:
        import rasterio
        from rasterio.errors import RasterioIOError
        from rasterio.windows import Window
    except ImportError:
        return None
    c0, r0, w, h = window
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # not georeferenced for GDAL: the .LBL georeferences it
            with rasterio.open(jp2) as ds:
                _check_size(jp2, (ds.width, ds.height), size)
                return ds.read(1, window=Window(c0, r0, w, h))
    except RasterioIOError:
        return None  # a GDAL without JPEG 2000, or a file it cannot read: let Pillow try


def _read_jp2_pillow(jp2: Path, window, size) -> np.ndarray:
    """The window through Pillow (OpenJPEG): decodes the whole image, then cuts."""
    from PIL import Image

    c0, r0, w, h = window
    saved = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # HiRISE orthos exceed the decompression-bomb guard; trusted products
    try:
        with Image.open(jp2) as im:
            _check_size(jp2, im.size, size)
            if im.mode not in ("L", "I;16", "I;16B", "I;16L", "I"):
                im = im.convert("L")
            return np.array(np.asarray(im)[r0:r0 + h, c0:c0 + w])
    except (OSError, SyntaxError, ValueError) as exc:
        raise UserError(f"{jp2}: cannot decode the JPEG 2000 image ({exc})") from None
    finally:
        Image.MAX_IMAGE_PIXELS = saved


def _check_size(jp2: Path, actual, expected) -> None:
    if tuple(actual) != tuple(expected):
        raise UserError(f"{jp2}: the image is {actual[0]}x{actual[1]} but its label says "
                        f"{expected[0]}x{expected[1]}; is the .LBL of another product?")


def read_hirise_ortho(jp2: str | os.PathLike, lbl: str | os.PathLike | None = None,
                      window: tuple[int, int, int, int] | None = None) -> Raster:
    """Read a HiRISE orthoimage (.JP2 + detached .LBL) or a window (col0, row0, w, h) of it.

    Returns float32 digital numbers (0..255 for the 8-bit products) with CORE_NULL (0) as NaN, the same
    no-data convention as the DTM. With rasterio installed GDAL decodes only the window; otherwise
    Pillow decodes the whole image (about 1 s per 3 Mpx here, and memory for all of it) and cuts.
    """
    jp2 = check_file(jp2, "a HiRISE ortho .JP2")
    lbl, label = product_label(jp2, lbl)
    grid = label_grid(label, lbl)
    image = _image_object(label, lbl)
    win = _check_window(window, grid.width, grid.height, jp2)
    size = (grid.width, grid.height)
    data = _read_jp2_gdal(jp2, win, size)
    if data is None:
        data = _read_jp2_pillow(jp2, win, size)
    null = image.get("CORE_NULL", 0)
    out = data.astype(np.float32)
    out[data == int(null)] = np.nan
    return Raster(out, grid.window(*win))


def product_label(path: str | os.PathLike, lbl: str | os.PathLike | None = None) -> tuple[Path, PDSObject]:
    """(label file, parsed label) of a HiRISE product: the .IMG itself, or the .LBL of an ortho .JP2."""
    path = check_file(path, "a HiRISE product")
    if path.suffix.lower() == ".jp2":
        path = check_file(lbl, "a PDS3 .LBL") if lbl is not None else ortho_label_path(path)
    return path, read_pds3_label(path)
