"""`mars-mbl bench render`: how fast MARTIAN (Cycles) renders on this machine.

Observations per minute (nadir frames 64-120 m over the site, as a dataset samples them) and map
megapixels per minute, through the same code as `mars-mbl render`. Wall time, the process's CPU time and
the load average are recorded, so a figure measured on a shared machine can be read against an idle
one (idle wall ~ CPU time / cores).

    from mbl.bench.render_speed import run_render_speed
    result = run_render_speed("docs/results", samples=16, frames=3, map_px=1024)  # -> render_speed.json
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError

LENS_MM, SENSOR_MM = 32.0, 80.0  # MARTIAN_CAMERA's lens: other frame sizes keep its field of view
MAX_OFFSET_M = 60.0  # observation centres within this of the site centre (a quarter of a smaller site)
MAX_POSE_TRIES = 1000


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def run_render_speed(out: str | os.PathLike = "results/render", *, site: str | os.PathLike | None = None,
                     samples: int = 16, device: str = "auto", frames: int = 3, map_px: int = 1024,
                     size: tuple[int, int] = (640, 480), altitude_m: tuple[float, float] = (64.0, 120.0),
                     seed: int = 0, show_progress: bool = True) -> dict:
    """Time `frames` observations (after one warm-up) and one map region; writes OUT/render_speed.json.

    site: site folder (default: the built-in site); samples: Cycles samples per pixel; device: auto,
    cpu or gpu; map_px: side of the central map region, pixels (at most the site's ortho); size:
    observation (width, height) pixels with the MARTIAN lens; altitude_m: observation altitudes above
    ground, metres. Returns what the JSON holds.
    """
    from martian_cli.blender import RenderSettings
    from martian_cli.fileio import write_json
    from martian_cli.frames import PinholeCamera
    from martian_cli.progress import progress_bar
    from martian_cli.render import SiteRenderer, make_sun
    from martian_cli.site import load_site

    if frames < 1:
        raise UserError(f"--frames {frames}: need at least 1 timed observation")
    if map_px < 16:
        raise UserError(f"--map-px {map_px}: the map region needs at least 16 pixels a side")
    lo, hi = altitude_m
    if not 0 < lo <= hi:
        raise UserError(f"altitude range {lo}-{hi} m: need 0 < low <= high")
    settings = RenderSettings(samples=samples, device=device)
    settings.check()
    site = load_site(site)
    cam = PinholeCamera.from_lens(size[0], size[1], LENS_MM, SENSOR_MM)
    load_before = os.getloadavg()
    r, init_wall, _ = _timed(lambda: SiteRenderer(site, settings))
    sun = make_sun(site, 40.0, 180.0)
    _, start_wall, _ = _timed(r.start)

    grid = r.map_grid(None, None)
    cx, cy = grid.center
    reach = min(MAX_OFFSET_M, 0.25 * min(grid.width, grid.height) * grid.res)
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(MAX_POSE_TRIES):
        p = r.pose(cx + rng.uniform(-reach, reach), cy + rng.uniform(-reach, reach), rng.uniform(lo, hi),
                   rng.uniform(0, 360))
        if r.footprint_inside(cam, p):
            poses.append(p)
            if len(poses) == frames + 1:
                break
    else:
        raise UserError(f"no {size[0]}x{size[1]} px frame at {lo:g}-{hi:g} m above ground fits inside the site "
                        f"{site.name}; lower the altitudes or use a larger site")

    n = min(map_px, grid.width, grid.height)
    region = grid.window((grid.width - n) // 2, (grid.height - n) // 2, n, n)
    with progress_bar(show_progress) as bar:
        task = bar.add_task("rendering (warm-up, observations, map)", total=frames + 2)
        r.render_observation(sun, cam, poses[0])  # warm-up: scene and kernels
        bar.advance(task)
        obs = []
        for p in poses[1:]:
            obs.append(_timed(lambda p=p: r.render_observation(sun, cam, p)))
            bar.advance(task)
        m, map_wall, map_cpu = _timed(lambda: r.render_map(sun, region, tile_px=1024))
        bar.advance(task)
    obs_wall = sum(t for _, t, _ in obs)
    obs_cpu = sum(c for _, _, c in obs)
    mp = n * n / 1e6
    cores = os.cpu_count() or 1
    result = {
        "machine": {"cpu_count": cores, "processor": platform.processor() or platform.machine(),
                    "load_average_before": load_before, "load_average_after": os.getloadavg()},
        "site": site.name, "engine": settings.engine, "device": r.scene.device, "samples": samples,
        "denoise": settings.denoise, "sun": sun.to_dict(),
        "startup_s": {"site_load": init_wall, "blender": start_wall},
        "observations": {
            "size": [cam.width, cam.height], "frames": len(obs),
            "altitudes_m": [round(p.altitude_agl, 1) for p in poses[1:]],
            "mesh_spacing_m": [o["mesh_spacing_m"] for o, _, _ in obs],
            "wall_s_per_frame": obs_wall / len(obs), "cpu_s_per_frame": obs_cpu / len(obs),
            "frames_per_minute": 60.0 * len(obs) / obs_wall,
            "frames_per_minute_idle_estimate": 60.0 * len(obs) / max(obs_cpu / cores, 1e-9),
        },
        "map": {
            "size": [n, n], "resolution_m": region.res, "tile_px": m["tile_px"], "mesh_spacing_m": m["mesh_spacing_m"],
            "wall_s": map_wall, "cpu_s": map_cpu,
            "megapixels_per_minute": 60.0 * mp / map_wall,
            "megapixels_per_minute_idle_estimate": 60.0 * mp / max(map_cpu / cores, 1e-9),
        },
    }
    write_json(Path(out) / "render_speed.json", result)
    return result


def summary_lines(result: dict) -> list[str]:
    """What `mars-mbl bench render` prints."""
    o, m = result["observations"], result["map"]
    w, h = o["size"]
    n = m["size"][0]
    return [f"observations {w}x{h} @ {result['samples']} spp: {o['frames_per_minute']:.1f} frames/min "
            f"({o['wall_s_per_frame']:.1f} s wall, {o['cpu_s_per_frame']:.1f} s CPU per frame)",
            f"map {n}x{n} @ {result['samples']} spp: {m['megapixels_per_minute']:.2f} MP/min "
            f"({m['wall_s']:.1f} s wall, {m['cpu_s']:.1f} s CPU); load average "
            f"{result['machine']['load_average_before'][0]:.1f}; device {result['device']}"]
