"""One map or several (photometric stereo) on one 144 m window of a benchmark site (issue #16, docs/sfs.md).

Solves `martian_cli.sfs.solve_tile` with the default configuration on the window (one tile) from each
combination of the site's map renders below and measures it against the true surface as
`mbl.bench.sfs_eval` does (height, slope, sub-3 m relief, relit correlation).

    .venv/bin/python -m mbl.bench.sfs_stereo_eval [RENDERS_SITE_FOLDER] [--out docs/results/sfs_window.json]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from martian_cli.fileio import read_json, write_json
from martian_cli.geotiff import read_geotiff, read_grid
from martian_cli.layout import map_files, site_file
from martian_cli.sfs import SfsConfig, solve_tile
from martian_cli.site import resample_to

from .sfs_eval import metrics

ROOT = Path(__file__).resolve().parents[2]  # the checkout: its work-data/ and docs/results/

WINDOW = (864, 864, 576, 576)  # col0, row0, width, height: the 144 m at the site's centre
COMBOS = (["map_el10_az270"], ["map_el40_az270"], ["map_el10_az270", "map_el10_az0"],
          ["map_el10_az270", "map_el10_az0", "map_el10_az90", "map_el10_az180"], ["map_el40_az270", "map_lmst15-00"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("renders", type=Path, nargs="?",
                    default=ROOT / "work-data" / "bench" / "renders" / "site100-576m-6783c4100f")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "sfs_window.json")
    args = ap.parse_args()
    R = args.renders
    grid = read_grid(map_files(R, COMBOS[0][0]).image).window(*WINDOW)
    truth = resample_to(read_geotiff(site_file(R / "site", "truth_surface")), grid)
    dtm = resample_to(read_geotiff(site_file(R / "site", "dtm"), elevation=True), grid)
    ok = ndimage.binary_erosion(np.isfinite(dtm), iterations=16)

    def load(name):
        files = map_files(R, name)
        sun = read_json(files.sidecar)["sun"]
        return read_geotiff(files.image, WINDOW).data, (sun["elevation_deg"], sun["azimuth_deg"])

    out = {"window_px": list(WINDOW), "product": metrics(dtm, truth, ok, grid.res)}
    print("product", {k: round(v, 3) for k, v in out["product"].items()}, flush=True)
    for combo in COMBOS:
        maps = [load(n) for n in combo]
        t = time.time()
        r = solve_tile([m for m, _ in maps], [s for _, s in maps], dtm, grid.res, SfsConfig())
        dt = time.time() - t
        m = metrics(r.elevation, truth, ok & np.isfinite(r.elevation), grid.res)
        out["+".join(combo)] = m | {"seconds": round(dt, 1)}
        print("+".join(combo), {k: round(v, 3) for k, v in m.items()}, f"{dt:.0f}s", flush=True)
    write_json(args.out, out)


if __name__ == "__main__":
    main()
