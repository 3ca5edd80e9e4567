"""Render speed of MARTIAN (Cycles) on this machine: 640x480 observations per minute, map megapixels
per minute. Uses the built-in default site (or --site), renders through the same code as
`mars-mbl render`, and records wall time, the process's CPU time and the load average, so a figure
measured on a shared machine can be read against an idle one (idle wall ~ CPU time / cores).

    .venv/bin/python bench/render_speed.py [--samples 16] [--frames 3] [--map-px 1024] \
        [--out bench/results/render_speed.json]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from martian_cli.blender import RenderSettings  # noqa: E402
from martian_cli.fileio import write_json  # noqa: E402
from martian_cli.frames import MARTIAN_CAMERA  # noqa: E402
from martian_cli.render import SiteRenderer, make_sun  # noqa: E402
from martian_cli.site import load_site  # noqa: E402


def timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--site", default=None, help="site folder (default: the built-in site)")
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--device", default="auto", help="auto | cpu | gpu")
    ap.add_argument("--frames", type=int, default=3, help="observations to time (after one warm-up)")
    ap.add_argument("--map-px", type=int, default=1024, help="side of the timed map region, pixels")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "render_speed.json"))
    a = ap.parse_args()

    site = load_site(a.site)
    settings = RenderSettings(samples=a.samples, device=a.device)
    load_before = os.getloadavg()
    r, init_wall, _ = timed(lambda: SiteRenderer(site, settings))
    sun = make_sun(site, 40.0, 180.0)
    _, start_wall, _ = timed(r.start)

    # observations: nadir at 64-200 m over the site, as a dataset samples them
    cx, cy = site.dtm().grid.center
    rng = np.random.default_rng(0)
    poses = []
    while len(poses) < a.frames + 1:
        p = r.pose(cx + rng.uniform(-60, 60), cy + rng.uniform(-60, 60), rng.uniform(64, 120), rng.uniform(0, 360))
        if r.footprint_inside(MARTIAN_CAMERA, p):
            poses.append(p)
    r.render_observation(sun, MARTIAN_CAMERA, poses[0])  # warm-up
    obs = [timed(lambda p=p: r.render_observation(sun, MARTIAN_CAMERA, p)) for p in poses[1:]]
    obs_wall = sum(t for _, t, _ in obs)
    obs_cpu = sum(c for _, _, c in obs)

    grid = r.map_grid(None, None)
    n = min(a.map_px, grid.width, grid.height)
    region = grid.window((grid.width - n) // 2, (grid.height - n) // 2, n, n)
    m, map_wall, map_cpu = timed(lambda: r.render_map(sun, region, tile_px=1024))
    mp = n * n / 1e6
    cores = os.cpu_count() or 1
    result = {
        "machine": {"cpu_count": cores, "processor": platform.processor() or platform.machine(),
                    "load_average_before": load_before, "load_average_after": os.getloadavg()},
        "site": site.name, "engine": "cycles", "device": r.scene.device, "samples": a.samples,
        "denoise": False, "sun": sun.to_dict(),
        "startup_s": {"site_load": init_wall, "blender": start_wall},
        "observations": {
            "size": [MARTIAN_CAMERA.width, MARTIAN_CAMERA.height], "frames": len(obs),
            "altitudes_m": [round(p.altitude_agl, 1) for p in poses[1:]],
            "mesh_spacing_m": [o["mesh_spacing_m"] for o, _, _ in obs],
            "wall_s_per_frame": obs_wall / len(obs), "cpu_s_per_frame": obs_cpu / len(obs),
            "frames_per_minute": 60.0 * len(obs) / obs_wall,
            "frames_per_minute_idle_estimate": 60.0 * len(obs) / (obs_cpu / cores),
        },
        "map": {
            "size": [n, n], "resolution_m": region.res, "tile_px": m["tile_px"], "mesh_spacing_m": m["mesh_spacing_m"],
            "wall_s": map_wall, "cpu_s": map_cpu,
            "megapixels_per_minute": 60.0 * mp / map_wall,
            "megapixels_per_minute_idle_estimate": 60.0 * mp / (map_cpu / cores),
        },
    }
    write_json(a.out, result)
    o, mm = result["observations"], result["map"]
    print(f"observations 640x480 @ {a.samples} spp: {o['frames_per_minute']:.1f} frames/min "
          f"({o['wall_s_per_frame']:.1f} s wall, {o['cpu_s_per_frame']:.1f} s CPU per frame)")
    print(f"map {n}x{n} @ {a.samples} spp: {mm['megapixels_per_minute']:.2f} MP/min "
          f"({mm['wall_s']:.1f} s wall, {mm['cpu_s']:.1f} s CPU); load average {load_before[0]:.1f}")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
