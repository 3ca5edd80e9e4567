"""The benchmark's renders: one synthetic site per protocol, its maps per sun and its queries per (sun,
index), cached under `results/renders/<site>-<hash>/` and shared by every experiment with the same render
spec; complete renders are listed in the folder's manifest, so a run resumes where it stopped."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import Manifest, write_json
from martian_cli.layout import SITE_JSON, map_files, map_item, query_files, query_item, site_file

from .experiments import JEZERO_LAT, JEZERO_LON, MARTIAN_DAY_MAP_LMST, Protocol, SunSpec, lmst_sun

POSE_STREAM = 8  # the poses' random stream, apart from the site generator's own
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
MAX_POSE_TRIES = 4000


def render_spec(protocol: Protocol) -> dict:
    """Everything the renders depend on (not the query count: pose i depends only on the seed and i)."""
    return {
        "site": {"generator": "martian_cli.synth.synth_site", "seed": protocol.site_seed,
                 "size_m": protocol.site_size_m, "center_lat": JEZERO_LAT, "center_lon": JEZERO_LON,
                 "bake_sun": lmst_sun(MARTIAN_DAY_MAP_LMST).to_dict()},
        "camera": protocol.camera.to_dict(),
        "altitude_m": list(protocol.altitude_m),
        "map_res_m": protocol.map_res_m,
        "render": dataclasses.asdict(protocol.render),
        "poses": "nadir, north-up; altitude i = lo + frac(0.5 + i * golden) * (hi - lo); x, y uniform "
                 "where the footprint fits, pose_margin_m inside the site",
        "pose_margin_m": protocol.pose_margin_m,
    }


class BenchRenders:
    """The benchmark site and its renders: maps per sun, queries per (sun, index); cached, resumable.

    The site is synthetic with a benchmark seed (100+, never trained on), centred on Jezero, with its
    ortho baked at the paper's HiRISE-like 15:00 LMST sun. Maps cover the whole site.
    """

    def __init__(self, root: str | os.PathLike, protocol: Protocol):
        self.protocol = protocol
        self.spec = render_spec(protocol)
        digest = hashlib.sha256(json.dumps(self.spec, sort_keys=True).encode()).hexdigest()[:10]
        self.folder = Path(root) / f"site{protocol.site_seed}-{protocol.site_size_m:g}m-{digest}"
        self._renderer = None

    def site(self):
        from martian_cli.site import load_site
        from martian_cli.synth import synth_site

        folder = self.folder / "site"
        if not (folder / SITE_JSON).exists():
            write_json(self.folder / "render.json", self.spec)  # what the folder holds, for people
            bake = lmst_sun(MARTIAN_DAY_MAP_LMST)
            synth_site(folder, seed=self.protocol.site_seed, size_m=self.protocol.site_size_m,
                       bake_sun=(bake.elevation_deg, bake.azimuth_deg), center_lat=JEZERO_LAT,
                       center_lon=JEZERO_LON, name=f"bench-seed{self.protocol.site_seed}")
        return load_site(folder)

    def renderer(self):
        if self._renderer is None:
            from martian_cli.render import SiteRenderer

            self._renderer = SiteRenderer(self.site(), self.protocol.render)
        return self._renderer

    @staticmethod
    def map_name(sun: SunSpec) -> str:
        return f"map_{sun.key}"

    @staticmethod
    def query_id(sun: SunSpec, i: int) -> str:
        return f"{sun.key}_q{i:05d}"

    def map_path(self, sun: SunSpec) -> Path:
        return map_files(self.folder, self.map_name(sun)).image

    def query_path(self, sun: SunSpec, i: int) -> Path:
        return query_files(self.folder, self.query_id(sun, i)).image

    def refined_dtm(self, sun: SunSpec) -> Path:
        """The site's product DTM refined from the map of `sun` by shape from shading (martian_cli.sfs),
        made once into the cache (its elevation file is written last, atomically: present means whole)."""
        from martian_cli.sfs_files import sfs_geotiff

        path = self.folder / "cache" / "sfs" / f"{self.map_name(sun)}.tif"
        if not path.exists():
            sfs_geotiff(self.map_path(sun), site_file(self.folder / "site", "dtm"), path,
                        map_suns=[(sun.elevation_deg, sun.azimuth_deg)])
        return path

    def pose(self, i: int):
        """Query pose i: nadir, north-up, at a low-discrepancy altitude (any first n spread evenly)."""
        p, r = self.protocol, self.renderer()
        cam = p.camera
        lo, hi = p.altitude_m
        alt = lo + ((0.5 + i * GOLDEN) % 1.0) * (hi - lo)
        rng = np.random.default_rng([p.site_seed, POSE_STREAM, i])
        b = r.bounds
        a = alt * min(cam.width, cam.height) / (2.0 * max(cam.fx, cam.fy))  # inscribed half-footprint
        a = max(a, p.pose_margin_m)
        if 2 * a < min(b[2] - b[0], b[3] - b[1]):
            for _ in range(MAX_POSE_TRIES):
                try:
                    pose = r.pose(rng.uniform(b[0] + a, b[2] - a), rng.uniform(b[1] + a, b[3] - a), alt)
                except UserError:  # no terrain under (x, y)
                    continue
                if r.footprint_inside(cam, pose):
                    return pose
        raise UserError(f"query {i}: no pose at {alt:.0f} m above ground has its footprint inside the "
                        f"{p.site_size_m:g} m site; lower the altitude range or use a larger site")

    def ensure(self, maps: list[SunSpec], queries: list[tuple[SunSpec, int]], label: str,
               show_progress: bool = True) -> int:
        """Render whichever of these maps and queries are not complete yet; returns how many were made."""
        from martian_cli.progress import progress_bar
        from martian_cli.render_files import write_map, write_observation

        manifest = Manifest(self.folder, label, meta={"render": self.spec})
        done = set(manifest.merge()["items"]) if (self.folder / "manifest.d").exists() else set()
        todo_maps = [s for s in dict.fromkeys(maps) if map_item(self.map_name(s)) not in done]
        todo_queries = [(s, i) for s, i in dict.fromkeys(queries) if query_item(self.query_id(s, i)) not in done]
        if not todo_maps and not todo_queries:
            return 0
        r = self.renderer()
        p = self.protocol
        grid = r.map_grid(None, p.map_res_m)
        poses = {i: self.pose(i) for i in sorted({i for _, i in todo_queries})}  # fail before rendering
        cam = p.camera

        with progress_bar(show_progress) as bar:
            task = bar.add_task("rendering maps and queries", total=len(todo_maps) + len(todo_queries))
            for s in todo_maps:
                result = r.render_map(s.to_sun(), grid)
                paths = write_map(self.folder, self.map_name(s), r, s.to_sun(), result)
                manifest.add(map_item(self.map_name(s)), {"kind": "map", "sun": s.to_dict(),
                                                          "files": [str(q.relative_to(self.folder)) for q in paths]})
                bar.advance(task, 1)
            for s, i in todo_queries:
                result = r.render_observation(s.to_sun(), cam, poses[i])
                paths = write_observation(self.folder, self.query_id(s, i), r, s.to_sun(), cam, poses[i], result)
                manifest.add(query_item(self.query_id(s, i)), {
                    "kind": "observation", "sun": s.to_dict(), "altitude_agl": poses[i].altitude_agl,
                    "files": [str(q.relative_to(self.folder)) for q in paths]})
                bar.advance(task, 1)
        return len(todo_maps) + len(todo_queries)
