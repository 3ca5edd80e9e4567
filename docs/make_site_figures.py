"""Make the pictures of docs/site.md from the default synthetic site (seed 0, 512 m).

    .venv/bin/python docs/make_site_figures.py [--out docs/img] [--seed 0] [--size 512]

Generates the site twice into a temporary folder (albedo ortho, and the ortho with the paper's
Jezero afternoon sun baked in), shades truth and product DTM under that same sun, and writes
side-by-side panels: the whole site, a 96 m crop at full resolution, and a 24 m detail.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from martian_cli.shading import shade
from martian_cli.synth import synth_site

SUN = (39.9, 275.0)  # the paper's day at Jezero, 15:00 LMST (elevation, compass azimuth)


def _to_u8(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    a = np.nan_to_num(a.astype(np.float32), nan=lo)  # DTM holes show black
    return (np.clip((a - lo) / (hi - lo), 0.0, 1.0) * 255).astype(np.uint8)


def _resize(a: np.ndarray, size: int) -> np.ndarray:
    """Area-average down, nearest up (so a reader sees the real pixels of a product)."""
    img = Image.fromarray(a)
    method = Image.Resampling.BOX if size < a.shape[0] else Image.Resampling.NEAREST
    return np.asarray(img.resize((size, size), method))


def _panels(images: list[np.ndarray], titles: list[str], size: int, path: Path, columns: int = 4) -> None:
    pad, head = 6, 18
    rows = -(-len(images) // columns)
    canvas = Image.new("L", (columns * (size + pad) + pad, rows * (size + head + pad) + pad), 255)
    draw = ImageDraw.Draw(canvas)
    for k, (img, title) in enumerate(zip(images, titles, strict=True)):
        x = pad + (k % columns) * (size + pad)
        y = pad + (k // columns) * (size + head + pad)
        canvas.paste(Image.fromarray(_resize(img, size)), (x, y + head))
        draw.text((x, y + 3), title, fill=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path, optimize=True)
    print(f"wrote {path} ({path.stat().st_size // 1024} KB)")


def make_figures(out: Path, seed: int = 0, size_m: float = 512.0) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        plain = synth_site(Path(tmp) / "plain", seed=seed, size_m=size_m)
        t1 = time.perf_counter()
        baked = synth_site(Path(tmp) / "baked", seed=seed, size_m=size_m, bake_sun=SUN)
        print(f"generated the {size_m:g} m site in {t1 - t0:.1f} s")
        craters = np.array(plain.meta["truth_craters"]["rows"])
        truth = plain.read("truth_surface")
        dtm = plain.dtm()
        ortho = plain.ortho().data
        ortho_sun = baked.ortho().data
    hs_truth = _to_u8(shade(truth.data, truth.grid.res, *SUN), 0.0, 1.2)
    hs_dtm = _to_u8(shade(dtm.data, dtm.grid.res, *SUN), 0.0, 1.2)
    hs_dtm_up = np.kron(hs_dtm, np.ones((4, 4), np.uint8))  # onto the 0.25 m grid, for crops
    sun = f"sun el {SUN[0]:g}, az {SUN[1]:g}"
    titles = [f"truth surface, hillshade ({sun})", f"product DTM 1 m, hillshade ({sun})",
              "product ortho (albedo, default)", f"product ortho, --bake-sun {SUN[0]:g},{SUN[1]:g}"]
    layers = [hs_truth, hs_dtm_up, ortho, ortho_sun]
    _panels([hs_truth, hs_dtm, ortho, ortho_sun], titles, 600, out / "site_overview.png", columns=2)
    # crops centred on craters from the truth catalogue: the largest well-kept one, a fresh small one
    kept = craters[craters[:, 3] < 0.5]
    big = kept[np.argmax(kept[:, 2])]
    small = craters[(craters[:, 2] >= 8) & (craters[:, 2] <= 20)]
    fresh = small[np.argmin(small[:, 3])]
    for name, crater, width_m in (("site_crop.png", big, 128.0), ("site_detail.png", fresh, 32.0)):
        w = int(width_m / truth.grid.res)
        col, row = truth.grid.world_to_pixel(crater[0], crater[1])
        r0 = int(np.clip(row - w / 2, 0, truth.grid.height - w)) // 4 * 4
        c0 = int(np.clip(col - w / 2, 0, truth.grid.width - w)) // 4 * 4
        crops = [a[r0:r0 + w, c0:c0 + w] for a in layers]
        _panels(crops, [f"{t.split(' (')[0].split(', --')[0]} ({width_m:g} m)" for t in titles], 512, out / name,
                columns=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "img")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=float, default=512.0)
    args = ap.parse_args()
    make_figures(args.out, args.seed, args.size)


if __name__ == "__main__":
    main()
