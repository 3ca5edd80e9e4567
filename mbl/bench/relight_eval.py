"""What each step of the relighting method buys, measured on synthetic sites (issue #7).

For each (map sun -> target sun) pair: a site from `synth_site(bake_sun=map sun)` supplies the map
(its ortho: truth albedo with the true surface's acquisition shading baked in, 8-bit) and the product
DTM (smoothed, noisy, with holes), resampled onto the map grid. The target is the truth rendering
under the target sun: `shading.shade` of the TRUE surface times the truth albedo, in the ortho's DN
scale. Each variant relights the map and is compared with the target:
  ncc        normalised cross-correlation over all valid pixels (and over target-lit pixels)
  ncc_lf     the same after a 2 m Gaussian blur of both: the scales the DTM resolves
  grad       gradient-orientation agreement: sum |g1||g2| cos(angle) / sum |g1||g2| (1 same, -1 inverted)
  sift       OpenCV SIFT + ratio test (0.8) + RANSAC homography between relit map and target, on
             256 x 256 px windows: success when >= 12 inliers and the homography keeps the window's
             corners within 3 px of the truth (the identity)
Variants: the unrelit map, the method's steps in order (martian_cli.relight_config.STEPS, each adding one),
the default configuration (fields on the 0.5 m work grid), and two references: the naive ratio with the
TRUE surface as DTM (the ceiling: exact up to 8-bit rounding) and, on a site whose render surface is its
DTM, naive vs robust (the issue's >0.95 check). Also times the default configuration on a 4000 x 4000 map.

    .venv/bin/python -m mbl.bench.relight_eval [--size 256] [--seed 3] [--out docs/results/relight_eval.json]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from martian_cli.fileio import read_json, write_json
from martian_cli.filters import fill_nearest
from martian_cli.layout import SITE_JSON
from martian_cli.relight import relight
from martian_cli.relight_config import NAIVE, STEPS, RelightConfig
from martian_cli.shading import cast_shadows, hillshade, shade
from martian_cli.site import load_site, resample_to
from martian_cli.synth import BAKE_SKY, synth_site
from martian_cli.synth_products import ORTHO_DN_PER_ALBEDO

ROOT = Path(__file__).resolve().parents[2]  # the checkout: results are committed under docs/results/

PAIRS = [((10.0, 0.0), (40.0, 180.0)),  # the issue's experiment: low sun from the north -> afternoon
         ((45.0, 260.0), (20.0, 95.0)),  # a HiRISE-like 3 pm map -> a morning flight (near-opposite)
         ((30.0, 180.0), (30.0, 270.0)),  # azimuth turned by 90 deg
         ((40.0, 260.0), (40.0, 200.0)),  # azimuth turned by 60 deg
         ((40.0, 260.0), (25.0, 220.0)),  # lower and turned by 40 deg
         ((40.0, 260.0), (15.0, 260.0))]  # same azimuth, much lower
SWEEP_PAIRS = (0, 3)  # parameter sweeps around the default on these pairs
SKY_MISMATCH = 0.2  # sky term the relight assumes in the robustness check (the truth has BAKE_SKY)
WINDOW = 256
SKY = BAKE_SKY


def render_dn(albedo, elev, res, sun):
    """albedo * shading in the ortho's DN scale (flat lit ground keeps its albedo DN), 8-bit."""
    s = shade(elev, res, sun[0], sun[1], sky=SKY) / (math.sin(math.radians(sun[0])) + SKY)
    return np.clip(np.round(albedo * s * ORTHO_DN_PER_ALBEDO), 0, 255).astype(np.uint8)


def ncc(a, b, mask=None):
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    m = np.isfinite(a) & np.isfinite(b)
    if mask is not None:
        m &= mask
    a, b = a[m] - a[m].mean(), b[m] - b[m].mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


def grad_agreement(a, b):
    def grad(x):
        x = cv2.GaussianBlur(np.nan_to_num(x.astype(np.float32)), (0, 0), 1.0)
        return cv2.Sobel(x, cv2.CV_32F, 1, 0), cv2.Sobel(x, cv2.CV_32F, 0, 1)

    ax, ay = grad(a)
    bx, by = grad(b)
    dot = ax * bx + ay * by
    norm = np.hypot(ax, ay) * np.hypot(bx, by)
    return float(dot.sum() / max(norm.sum(), 1e-12))


def sift_windows(a, b, sift):
    """Per window: SIFT matches between a and b, RANSAC homography; success near the identity."""
    h, w = a.shape
    corners = np.array([[0, 0], [WINDOW, 0], [WINDOW, WINDOW], [0, WINDOW]], np.float32).reshape(-1, 1, 2)
    results = []
    for r0 in range(0, h - WINDOW + 1, WINDOW):
        for c0 in range(0, w - WINDOW + 1, WINDOW):
            wa = a[r0:r0 + WINDOW, c0:c0 + WINDOW]
            wb = b[r0:r0 + WINDOW, c0:c0 + WINDOW]
            ka, da = sift.detectAndCompute(wa, None)
            kb, db = sift.detectAndCompute(wb, None)
            inliers, ok = 0, False
            if da is not None and db is not None and len(ka) >= 4 and len(kb) >= 4:
                pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
                good = [p[0] for p in pairs if len(p) == 2 and p[0].distance < 0.8 * p[1].distance]
                if len(good) >= 4:
                    pa = np.float32([ka[m.queryIdx].pt for m in good])
                    pb = np.float32([kb[m.trainIdx].pt for m in good])
                    H, mask = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)
                    if H is not None:
                        inliers = int(mask.sum())
                        err = np.linalg.norm(cv2.perspectiveTransform(corners, H) - corners, axis=-1).max()
                        ok = inliers >= 12 and err <= 3.0
            results.append((inliers, ok))
    return results


def low_pass(img, sigma_px: float = 8.0):
    return cv2.GaussianBlur(np.nan_to_num(img.astype(np.float32)), (0, 0), sigma_px)


def to_u8(img):
    return np.clip(np.round(np.nan_to_num(img)), 0, 255).astype(np.uint8)


def evaluate(relit, conf, target, target_lit, sift):
    sw = sift_windows(to_u8(relit), target, sift)
    confident = conf > 0.5
    return {
        "ncc": round(ncc(relit, target), 4),
        "ncc_target_lit": round(ncc(relit, target, target_lit), 4),
        "ncc_lf": round(ncc(low_pass(relit), low_pass(target)), 4),
        "ncc_confident": round(ncc(relit, target, confident), 4) if confident.any() else None,
        "confident_fraction": round(float(confident.mean()), 4),
        "grad": round(grad_agreement(relit, target), 4),
        "sift_success": round(float(np.mean([ok for _, ok in sw])), 4),
        "sift_median_inliers": int(np.median([n for n, _ in sw])),
    }


def load_case(site_dir: Path, map_sun, target_sun, seed: int, size: float) -> dict:
    """The map (baked ortho), product DTM on its grid, and the truth target under the target sun."""
    if not (site_dir / SITE_JSON).exists():
        synth_site(site_dir, seed=seed, size_m=size, bake_sun=map_sun)
    site = load_site(site_dir)
    ortho = site.ortho()
    res = ortho.grid.res
    surface = site.read("truth_surface").data
    albedo = site.read("truth_albedo").data
    return {"map": ortho.data, "res": res, "dtm": resample_to(site.dtm(), ortho.grid), "surface": surface,
            "albedo": albedo, "target": render_dn(albedo, surface, res, target_sun),
            "target_lit": (hillshade(surface, res, *target_sun) > 0) & ~cast_shadows(surface, res, *target_sun)}


def run_variants(case, map_sun, target_sun, configs: dict, sift, dtm=None) -> dict:
    rows = {}
    for name, cfg in configs.items():
        t0 = time.perf_counter()
        if cfg is None:
            img, conf = case["map"].astype(np.float32), np.ones(case["map"].shape, np.float32)
        else:
            img, conf = relight(case["map"], case["dtm"] if dtm is None else dtm, case["res"], map_sun, target_sun, cfg)
        seconds = time.perf_counter() - t0
        rows[name] = evaluate(img, conf, case["target"], case["target_lit"], sift)
        if cfg is not None:
            rows[name]["relight_s"] = round(seconds, 3)
    return rows


def dtm_is_render_surface(case, map_sun, target_sun) -> dict:
    """The issue's check: a map rendered from the DTM itself, relit, against a direct render from it."""
    dtm, res, albedo = case["dtm"], case["res"], case["albedo"]
    z = fill_nearest(dtm)  # holes filled with the nearest elevation
    source, target = render_dn(albedo, z, res, map_sun), render_dn(albedo, z, res, target_sun)
    lit = np.ones(z.shape, bool)
    for sun in (map_sun, target_sun):
        lit &= (hillshade(z, res, *sun) > 0) & ~cast_shadows(z, res, *sun)
    out = {}
    for name, cfg in (("unrelit", None), ("naive", NAIVE), ("default", RelightConfig())):
        img = source if cfg is None else relight(source, z, res, map_sun, target_sun, cfg)[0]
        out[name] = round(ncc(img, target, lit), 4)
    return {"ncc_lit_in_both": out, "lit_fraction": round(float(lit.mean()), 4)}


def sweeps() -> dict:
    d = RelightConfig()
    out = {f"dtm_sigma_m={v}": replace(d, dtm_sigma_m=v) for v in (0.0, 1.5, 3.0)}
    out.update({f"split_sigma_m={v}": replace(d, split_sigma_m=v) for v in (0.5, 1.0, 4.0)})
    out.update({f"slope_sigma_deg={v}": replace(d, slope_sigma_deg=v) for v in (0.0, 3.0)})
    out.update({f"hf_gain_max={v}": replace(d, hf_gain_max=v) for v in (1.0,)})
    out["model=lommel_seeliger"] = replace(d, model="lommel_seeliger")
    return out


def time_large(n: int = 4000) -> dict:
    """Seconds for the default configuration on an n x n map at 0.25 m (smooth random terrain)."""
    rng = np.random.default_rng(0)
    z = cv2.GaussianBlur(rng.standard_normal((n // 4, n // 4)).astype(np.float32), (0, 0), 4.0) * 40.0
    z = cv2.resize(z, (n, n), interpolation=cv2.INTER_LINEAR)
    img = rng.integers(40, 200, (n, n), dtype=np.uint8)
    t0 = time.perf_counter()
    relight(img, z, 0.25, (15.0, 45.0), (40.0, 200.0), RelightConfig())
    return {"size_px": [n, n], "res_m": 0.25, "config": "default", "seconds": round(time.perf_counter() - t0, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=float, default=256.0, help="site side, metres")
    ap.add_argument("--seed", type=int, default=3, help="site seed")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "relight_eval.json")
    ap.add_argument("--no-timing", action="store_true", help="skip the 4000 x 4000 timing")
    ap.add_argument("--table", type=Path, help="only print the tables of an earlier run's JSON")
    args = ap.parse_args(argv)
    if args.table:
        print_table(read_json(args.table))
        return 0
    cv2.setNumThreads(1)
    sift = cv2.SIFT_create()
    main_configs = {"unrelit": None, **STEPS, "default (0.5 m work grid)": RelightConfig()}
    pairs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (map_sun, target_sun) in enumerate(PAIRS):
            t0 = time.perf_counter()
            site_dir = Path(tmp) / f"site-{map_sun[0]:g}-{map_sun[1]:g}"  # one site per map sun
            case = load_case(site_dir, map_sun, target_sun, args.seed, args.size)
            entry = {"map_sun": list(map_sun), "target_sun": list(target_sun),
                     "variants": run_variants(case, map_sun, target_sun, main_configs, sift)}
            entry["variants"].update(run_variants(case, map_sun, target_sun, {"reference: naive, DTM = true surface": NAIVE},
                                                  sift, dtm=case["surface"]))
            entry["render_surface_is_dtm"] = dtm_is_render_surface(case, map_sun, target_sun)
            if k in SWEEP_PAIRS:
                entry["sweeps"] = run_variants(case, map_sun, target_sun, sweeps(), sift)
                mismatch = {f"{name}, sky={SKY_MISMATCH}": replace(STEPS[name], sky=SKY_MISMATCH)
                            for name in ("+slope_weighting", "+shadow_handling")}
                entry["sky_mismatch"] = run_variants(case, map_sun, target_sun, mismatch, sift)
            pairs.append(entry)
            print(f"pair {map_sun} -> {target_sun}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    result = {"site": {"generator": "martian_cli.synth.synth_site", "seed": args.seed, "size_m": args.size,
                       "map_res_m": 0.25, "sky": SKY,
                       "dtm": "product: 1 m/post, 3 m effective, 0.25 m correlated noise, holes; bilinear to 0.25 m"},
              "configs": {name: cfg.__dict__ for name, cfg in {**STEPS, "default": RelightConfig()}.items()},
              "sift": {"window_px": WINDOW, "ratio": 0.8, "ransac_px": 3.0, "success": ">= 12 inliers, corners within 3 px"},
              "pairs": pairs}
    if not args.no_timing:
        result["timing"] = time_large()
    write_json(args.out, result)
    print_table(result)
    return 0


def print_table(result: dict) -> None:
    """Markdown tables (docs/relight.md): one cell per pair and variant, then sweeps and checks."""
    pairs = result["pairs"]
    head = " | ".join(f"{p['map_sun'][0]:g}/{p['map_sun'][1]:g} -> {p['target_sun'][0]:g}/{p['target_sun'][1]:g}"
                      for p in pairs)
    for title, cell in (
            ("NCC with the target (full resolution) / at the DTM's scales (2 m blur)",
             lambda r: f"{r['ncc']:.2f} / {r['ncc_lf']:.2f}"),
            ("gradient-orientation agreement / SIFT windows matched (of 16) / median inliers",
             lambda r: f"{r['grad']:+.2f} / {round(16 * r['sift_success'])} / {r['sift_median_inliers']}")):
        print(f"\n{title}; columns: map sun -> target sun (EL/AZ deg)\n")
        print(f"| variant | {head} |")
        print("|---" * (len(pairs) + 1) + "|")
        for name in pairs[0]["variants"]:
            print(f"| {name} | " + " | ".join(cell(p["variants"][name]) for p in pairs) + " |")
    swept = [p for p in pairs if "sweeps" in p]
    head = " | ".join(f"{p['map_sun'][0]:g}/{p['map_sun'][1]:g} -> {p['target_sun'][0]:g}/{p['target_sun'][1]:g}"
                      for p in swept)
    print("\nAround the default: NCC / NCC 2 m / SIFT windows (of 16)\n")
    print(f"| variant | {head} |")
    print("|---" * (len(swept) + 1) + "|")
    rows = {"default": [p["variants"]["default (0.5 m work grid)"] for p in swept]}
    for group in ("sweeps", "sky_mismatch"):
        for name in swept[0][group]:
            rows[name] = [p[group][name] for p in swept]
    for name, rs in rows.items():
        print(f"| {name} | " + " | ".join(f"{r['ncc']:.2f} / {r['ncc_lf']:.2f} / {round(16 * r['sift_success'])}"
                                          for r in rs) + " |")
    print("\nMap rendered from the DTM itself, relit, vs a direct render (NCC where lit under both suns)\n")
    print("| pair | unrelit | naive | default |")
    print("|---|---|---|---|")
    for p in pairs:
        c = p["render_surface_is_dtm"]["ncc_lit_in_both"]
        print(f"| {p['map_sun'][0]:g}/{p['map_sun'][1]:g} -> {p['target_sun'][0]:g}/{p['target_sun'][1]:g} | "
              f"{c['unrelit']:.3f} | {c['naive']:.4f} | {c['default']:.4f} |")
    if "timing" in result:
        print(f"\ntiming: {result['timing']}")


if __name__ == "__main__":
    raise SystemExit(main())
