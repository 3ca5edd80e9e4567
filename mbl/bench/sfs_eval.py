"""Shape from shading against the truth on a benchmark site (issue #16, docs/sfs.md).

For each refined DTM (made by `mars-mbl sfs`, e.g. the `+sfs+relight` bench variants' cache
`renders/<site>/cache/sfs/<map>.tif`), compares the product DTM and the refined one with the site's true
surface at the map's resolution (0.25 m), over the pixels where both are defined:
  height_rms_m      RMS of (elevation - truth)
  slope_rms         RMS of the slope vector error (central differences, dz/dx and dz/dy)
  sub3m_recovered   1 - E[(hp(z) - hp(truth))^2] / E[hp(truth)^2], hp = z minus its 3 m FWHM Gaussian:
                    the share of the true sub-3 m relief energy recovered (negative: more error than relief)
  sub3m_corr        correlation of hp(z) with hp(truth) (how much of that relief is there, noise aside)
  relit_corr        correlation of hillshade(z) with hillshade(truth) under suns the map never saw
each over all those pixels and, apart, over the lit ground and the cast shadows of the map's sun (on the
product DTM, as the solver masks them: there it has no signal and keeps the product), and the solver's cost per km^2 from the refined DTM's record. With `--relit-to NAME` (a map of the same
folder rendered under the sun a flight would see), also what localization sees: the map relit to that
sun from each DTM (martian_cli.relight, default configuration, a central crop) against that render,
as correlation and as band-pass (2-8 px) correlation, the scales a matcher's features see. Draws product / refined / truth, hillshaded
under a moved sun, side by side on a crop.

    .venv/bin/python -m mbl.bench.sfs_eval RENDERS_SITE_FOLDER MAP_NAME [MAP_NAME ...] [--relit-to MAP_NAME]
        [--out docs/results/sfs_eval.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy import ndimage

from martian_cli.fileio import read_json, write_json
from martian_cli.geotiff import read_geotiff, read_grid
from martian_cli.layout import sidecar_of, site_file
from martian_cli.shading import cast_shadows, hillshade
from martian_cli.site import resample_to
from martian_cli.synth_products import DTM_SMOOTH_SIGMA_M

ROOT = Path(__file__).resolve().parents[2]  # the checkout: results and pictures are committed under docs/

MOVED_SUNS = ((10.0, 90.0), (10.0, 0.0), (40.0, 180.0), (40.0, 270.0))  # (EL, compass AZ); the last: sun-el's queries


def metrics(z: np.ndarray, truth: np.ndarray, ok: np.ndarray, res: float) -> dict:
    zf = np.where(np.isfinite(z), z, np.nanmean(z))
    gz, gt = np.gradient(zf, res), np.gradient(truth, res)
    slope_err = np.sqrt(((gz[0] - gt[0]) ** 2 + (gz[1] - gt[1]) ** 2)[ok].mean())
    sigma = DTM_SMOOTH_SIGMA_M / res
    hz, ht = zf - ndimage.gaussian_filter(zf, sigma), truth - ndimage.gaussian_filter(truth, sigma)
    out = {"height_rms_m": float(np.sqrt(((zf - truth)[ok] ** 2).mean())), "slope_rms": float(slope_err),
           "sub3m_recovered": float(1.0 - ((hz - ht)[ok] ** 2).mean() / (ht[ok] ** 2).mean()),
           "sub3m_corr": float(np.corrcoef(hz[ok], ht[ok])[0, 1])}
    for el, az in MOVED_SUNS:
        a, b = hillshade(zf, res, el, az)[ok], hillshade(truth, res, el, az)[ok]
        out[f"relit_corr_el{el:g}_az{az:g}"] = float(np.corrcoef(a, b)[0, 1])
    return out


def relit_agreement(map_img: np.ndarray, z: np.ndarray, res: float, map_sun, target: np.ndarray, target_sun,
                    crop_px: int = 1024) -> dict:
    """The map relit from `z` to `target_sun` against `target` (the render under that sun), on a central crop."""
    from martian_cli.relight import relight
    from martian_cli.relight_config import RelightConfig

    h, w = map_img.shape
    r0, c0 = max(0, (h - crop_px) // 2), max(0, (w - crop_px) // 2)
    s = (slice(r0, r0 + crop_px), slice(c0, c0 + crop_px))
    a = relight(map_img[s], z[s], res, map_sun, target_sun, RelightConfig())[0].astype(np.float32)
    b = target[s].astype(np.float32)
    ok = np.isfinite(a) & np.isfinite(b)

    def band(x):
        return ndimage.gaussian_filter(x, 2.0) - ndimage.gaussian_filter(x, 8.0)

    return {"ncc": float(np.corrcoef(a[ok], b[ok])[0, 1]),
            "bandpass_ncc": float(np.corrcoef(band(np.where(ok, a, 0))[ok], band(np.where(ok, b, 0))[ok])[0, 1])}


def picture(path: Path, panels: dict, res: float, sun=(20.0, 90.0), crop_px: int = 480) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = next(iter(panels.values())).shape
    r0, c0 = (h - crop_px) // 2, (w - crop_px) // 2
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.4))
    for ax, (title, z) in zip(axes, panels.items(), strict=True):
        zc = z[r0:r0 + crop_px, c0:c0 + crop_px]
        zc = np.where(np.isfinite(zc), zc, np.nanmean(zc))
        ax.imshow(hillshade(zc, res, *sun), cmap="gray", vmin=0, vmax=1)
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    fig.suptitle(f"{crop_px * res:g} m crop hillshaded under EL {sun[0]:g} AZ {sun[1]:g} (compass)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("renders", type=Path, help="a bench renders site folder (site/, maps/, cache/sfs/)")
    ap.add_argument("maps", nargs="+", help="map names with a refined DTM in cache/sfs/")
    ap.add_argument("--relit-to", help="a map name of the folder under the flight's sun: score the relit maps")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "sfs_eval.json")
    ap.add_argument("--pictures", type=Path, default=ROOT / "docs" / "sfs")
    args = ap.parse_args()
    results = {}
    truth_raster = read_geotiff(site_file(args.renders / "site", "truth_surface"))
    product_raster = read_geotiff(site_file(args.renders / "site", "dtm"), elevation=True)
    for name in args.maps:
        refined_path = args.renders / "cache" / "sfs" / f"{name}.tif"
        grid = read_grid(refined_path)
        truth = resample_to(truth_raster, grid)
        product = resample_to(product_raster, grid)
        refined = read_geotiff(refined_path).data
        ok = np.isfinite(truth) & np.isfinite(product) & np.isfinite(refined)
        ok = ndimage.binary_erosion(ok, iterations=8)  # keep the edges' differences out
        record = read_json(sidecar_of(refined_path))
        el, az = record["map_suns"][0]
        lit = ~cast_shadows(np.where(np.isfinite(product), product, np.nanmean(product)), grid.res, el, az)
        parts = {"all": ok, "lit": ok & lit, "shadow": ok & ~lit}
        results[name] = {"map_sun": record["map_suns"][0], "pixels": int(ok.sum()),
                         "lit_share": float(parts["lit"].sum() / ok.sum()),
                         **{dtm: {part: metrics(z, truth, m, grid.res) for part, m in parts.items() if m.any()}
                            for dtm, z in (("product", product), ("refined", refined))},
                         "seconds_per_km2": record.get("seconds_per_km2"), "solve_seconds": record["solve_seconds"],
                         "tiles": record["tiles"], "km2": record["km2"], "config": record["config"]}
        if args.relit_to:
            target_path = args.renders / "maps" / f"{args.relit_to}.tif"
            target_sun = read_json(sidecar_of(target_path))["sun"]
            target_sun = (target_sun["elevation_deg"], target_sun["azimuth_deg"])
            map_img, target = read_geotiff(args.renders / "maps" / f"{name}.tif").data, read_geotiff(target_path).data
            results[name]["relit_to"] = {"map": args.relit_to, "sun": list(target_sun), **{
                dtm: relit_agreement(map_img, z, grid.res, (el, az), target, target_sun)
                for dtm, z in (("product", product), ("refined", refined))}}
        picture(args.pictures / f"{name}.png", {"product DTM": product, "refined (sfs)": refined, "truth": truth},
                grid.res)
        print(name, {k: {part: {m: round(v, 3) for m, v in d.items()} for part, d in results[name][k].items()}
                     for k in ("product", "refined")}, flush=True)
    write_json(args.out, results)


if __name__ == "__main__":
    main()
