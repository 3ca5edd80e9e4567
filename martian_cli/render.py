"""MARTIAN renders of a site: orthographic maps, perspective observations, and datasets of both.

No `bpy` here: `martian_cli.blender` owns Blender. This module checks the sun, chooses what to build
(terrain crops at the resolution a frame needs, a coarse far field that still casts shadows into the
crop; the sampling is `martian_cli.render_terrain`, as is the one conversion between the world frame W
and Blender's local frame) and renders in one shot (`render`); `martian_cli.render_files` writes the
on-disk contracts of DESIGN.md.

Renders are made from the site's true surface and albedo where it has them (synthetic sites), else from
the DTM and orthoimage.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from .blender import BlenderScene, HeightField, RenderSettings
from .errors import UserError
from .frames import (
    MARTIAN_CAMERA,
    AzConvention,
    Grid,
    PinholeCamera,
    rotation_from_ypr,
)
from .geotiff import read_grid
from .progress import progress_bar
from .render_files import check_name, write_map, write_observation
from .render_terrain import LocalFrame, _intersect, coarser_spacing, mesh_spacing, sample_lattice, texture_crop
from .site import load_site, resample_to, sample_bilinear
from .site_folder import Site
from .sun import Sun, daytime_sun

DEFAULT_MAX_VERTICES = 1_500_000  # terrain vertices per frame: about 2 GB peak RSS with Blender and Cycles
FAR_FIELD_VERTICES = 512  # far-field lattice per side at most


# ---------------------------------------------------------------------------------------------- sun

def check_elevation(el: float) -> None:
    """One rule for every sun that lights a map or a view (render, dataset, relight): 0 < el <= 90."""
    if not 0.0 < el <= 90.0:
        raise UserError(f"sun elevation {el} deg is outside 0..90 deg: elevation must be > 0 (a sun at or below "
                        "the horizon cannot light a map) and at most 90")


def check_azimuth(az: float) -> None:
    """One rule for every sun azimuth a user gives (render, dataset), in either convention: finite and within
    one turn either way, then taken modulo 360 (-90 is 270, 360 is 0); beyond a turn is likely a typo."""
    if not math.isfinite(az):
        raise UserError(f"sun azimuth {az} deg: must be a finite number of degrees")
    if not -360.0 <= az <= 360.0:
        raise UserError(f"sun azimuth {az} deg is outside -360..360 deg: give an azimuth within one turn")


TILE_PX_RANGE = (64, 8192)


MIN_FRAME_PX = 4  # Blender renders no frame narrower than this


def even_tiles(n: int, tile_px: int) -> list[tuple[int, int]]:
    """(start, size) of the fewest tiles of at most `tile_px` covering n pixels, their sizes within one of
    each other: no sliver of a few pixels at the end, which Blender cannot render."""
    count = max(1, math.ceil(n / tile_px))
    edges = [round(k * n / count) for k in range(count + 1)]
    return [(a, b - a) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def check_tile(tile_px: int, option: str = "--tile") -> int:
    """A map tile size in pixels within TILE_PX_RANGE."""
    lo, hi = TILE_PX_RANGE
    if not isinstance(tile_px, (int, np.integer)) or not lo <= tile_px <= hi:
        raise UserError(f"{option} {tile_px}: map tiles must be {lo}..{hi} px (default 1024)")
    return tile_px


def make_sun(site: Site | None = None, el: float | None = None, az: float | None = None,
             az_convention: str | AzConvention = AzConvention.compass, utc: str | None = None,
             date: str | None = None, lmst: str | None = None) -> Sun:
    """The sun from --el/--az (AZ in `az_convention`), or from --utc or --date + --lmst at the site's
    latitude/longitude."""
    convention = AzConvention.parse(az_convention)
    timed = utc is not None or date is not None or lmst is not None
    if timed:
        if el is not None or az is not None:
            raise UserError("give the sun either as --el/--az or as a time (--utc, or --date with --lmst), not both")
        if site is None:
            raise UserError("a sun from a time needs the site's latitude/longitude: pass a site")
        return daytime_sun(*site.center_latlon, utc=utc, date=date, lmst=lmst)
    if el is None or az is None:
        raise UserError("give the sun as --el and --az (degrees), or as --utc, or as --date with --lmst")
    check_elevation(el)
    check_azimuth(az)
    return Sun(float(el), float(convention.to_compass(az)))


# ---------------------------------------------------------------------------------------- renderer

@dataclass(frozen=True)
class Pose:
    R_world_from_cam: np.ndarray
    center_world: np.ndarray
    altitude_agl: float
    ground_elevation: float
    attitude: dict  # yaw/pitch/roll in degrees


class SiteRenderer:
    """A site ready to render: surface, albedo, product DTM and one Blender scene (made on first render)."""

    def __init__(self, site: Site, settings: RenderSettings | None = None,
                 max_vertices: int = DEFAULT_MAX_VERTICES):
        self.settings = settings or RenderSettings()
        self.settings.check()
        self.site = site
        self.max_vertices = max_vertices
        self.surface = site.render_surface()
        self.albedo = site.render_albedo()
        self.dtm = site.dtm()
        self.layers = {"surface": "truth_surface" if site.has("truth_surface") else "dtm",
                       "albedo": "truth_albedo" if site.has("truth_albedo") else "ortho"}
        z = self.surface.data
        if not np.isfinite(z).any():
            raise UserError(f"site {site.folder}: the {self.layers['surface']} layer has no data")
        g = self.surface.grid
        self.bounds = g.bounds
        cx, cy = g.center
        self.frame = LocalFrame(np.array([cx, cy, float(np.round(np.nanmedian(z)))]))
        self.z_min = float(np.nanmin(z))
        self.z_top = float(np.ceil(max(np.nanmax(z), np.nanmax(self.dtm.data)) + 1.0))
        # coarse lattice of the whole site: shadows and bounce light from outside a frame's crop
        k = max(4, math.ceil(max(g.width, g.height) / FAR_FIELD_VERTICES))
        self.far_spacing = k * g.res
        self.margin = max(16.0, 3.0 * self.far_spacing)
        self._far = sample_lattice(self.surface, self.bounds, self.far_spacing)
        # conservative footprints: the lowest ground within a block of each block (holes as the site's lowest)
        self._floor_blocks = ndimage.minimum_filter(np.nan_to_num(_block_reduce(z, k, np.nanmin), nan=self.z_min), 3)
        self._block = k
        self._scene: BlenderScene | None = None

    @property
    def scene(self) -> BlenderScene:
        if self._scene is None:
            self._scene = BlenderScene(self.settings)
        return self._scene

    def start(self) -> None:
        """Start Blender now (it starts on the first render otherwise): device errors come early."""
        self.scene  # noqa: B018

    # ----------------------------------------------------------------------------------- terrain
    def _use_terrain(self, view_bounds, spacing: float) -> None:
        """Near mesh over the view plus margin at `spacing`, far field elsewhere (hole under the near)."""
        near_bounds = _intersect(_grow(view_bounds, self.margin), self.bounds)
        key = (near_bounds, spacing)
        if self.scene._terrain_key == key:
            return
        near = sample_lattice(self.surface, near_bounds, spacing)
        far = None
        if near_bounds != self.bounds:  # the near mesh does not cover the site: far field around it
            far = HeightField(self._far.z.copy(), self._far.x0, self._far.y0, self._far.spacing)
            hole = _grow(view_bounds, self.margin - 2.0 * self.far_spacing)
            xs = far.x0 + np.arange(far.z.shape[1]) * far.spacing
            ys = far.y0 - np.arange(far.z.shape[0]) * far.spacing
            inside_x = (xs > hole[0]) & (xs < hole[2])
            inside_y = (ys > hole[1]) & (ys < hole[3])
            far.z[np.ix_(inside_y, inside_x)] = np.nan
            far = self.frame.heightfield(far)
        tex = texture_crop(self.albedo, near_bounds)
        self.scene.set_terrain(self.frame.heightfield(near), self.frame.texture(tex), far, key=key)

    def _vertices(self, bounds, spacing: float) -> float:
        b = _intersect(_grow(bounds, self.margin), self.bounds)
        return ((b[2] - b[0]) / spacing + 1) * ((b[3] - b[1]) / spacing + 1)

    # -------------------------------------------------------------------------------------- maps
    def map_grid(self, region=None, res: float | None = None) -> Grid:
        """The map grid: the site's ortho grid (or one of pixel `res` anchored on it), cropped to `region`
        (xmin, ymin, xmax, ymax in world metres) and snapped outward to whole pixels."""
        g0 = read_grid(self.site.path("ortho"))
        res = float(g0.res if res is None else res)
        if not res > 0:
            raise UserError(f"--res {res}: map resolution must be positive (metres per pixel)")
        sb = self.bounds
        region = region or sb
        xmin, ymin, xmax, ymax = region
        if not (xmin < xmax and ymin < ymax):  # so written, NaN bounds are refused too
            raise UserError(f"--region {region}: need xmin < xmax and ymin < ymax (world metres)")
        if xmin < sb[0] - 1e-6 or ymin < sb[1] - 1e-6 or xmax > sb[2] + 1e-6 or ymax > sb[3] + 1e-6:
            raise UserError(f"--region {_fmt_bounds(region)} leaves the site {_fmt_bounds(sb)} (world metres)")
        c0 = math.floor((xmin - g0.x0) / res + 1e-6)
        c1 = math.ceil((xmax - g0.x0) / res - 1e-6)
        r0 = math.floor((g0.y0 - ymax) / res + 1e-6)
        r1 = math.ceil((g0.y0 - ymin) / res - 1e-6)
        if min(c1 - c0, r1 - r0) < MIN_FRAME_PX:
            raise UserError(f"a map of {c1 - c0}x{r1 - r0} px is too small to render: at least {MIN_FRAME_PX} px "
                            "each way (widen --region or lower --res)")
        return Grid(g0.x0 + c0 * res, g0.y0 - r0 * res, res, c1 - c0, r1 - r0, g0.crs)

    def render_map(self, sun: Sun, grid: Grid, tile_px: int = 1024, progress=None) -> dict:
        """Orthographic nadir map on `grid`, in tiles. Returns radiance, truth depth, product depth."""
        check_tile(tile_px, "tile_px")
        spacing = mesh_spacing(self.surface.grid.res, grid.res)
        while tile_px > 64 and self._vertices((0, 0, tile_px * grid.res, tile_px * grid.res), spacing) > self.max_vertices:
            tile_px //= 2
        radiance = np.zeros(grid.shape, np.float32)
        truth = np.full(grid.shape, np.nan, np.float32)
        self.scene.set_sun(sun.elevation_deg, sun.azimuth_deg, sun.irradiance_w_m2)
        z_top_local = self.z_top - self.frame.origin[2]
        clip = self.z_top - self.z_min + 10.0
        for r0, h in even_tiles(grid.height, tile_px):
            for c0, w in even_tiles(grid.width, tile_px):
                t = grid.window(c0, r0, w, h)
                self._use_terrain(t.bounds, spacing)
                cx, cy, _ = self.frame.to_local([*t.center, 0.0])
                f = self.scene.render_ortho(cx, cy, z_top_local, t.width, t.height, t.res, clip)
                radiance[r0:r0 + t.height, c0:c0 + t.width] = f.radiance
                truth[r0:r0 + t.height, c0:c0 + t.width] = f.depth
                if progress is not None:
                    progress(t.width * t.height)
        product = (self.z_top - resample_to(self.dtm, grid, hold_edges=True)).astype(np.float32)
        return {"radiance": radiance, "truth_depth": truth, "depth": product, "grid": grid,
                "mesh_spacing_m": spacing, "tile_px": tile_px}

    # ------------------------------------------------------------------------------ observations
    def pose(self, x: float | None = None, y: float | None = None, altitude_agl: float = 100.0,
             yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> Pose:
        """Camera at (x, y) world metres (default the site centre), `altitude_agl` above the surface."""
        for option, v in (("--alt", altitude_agl), ("--yaw", yaw), ("--pitch", pitch), ("--roll", roll)):
            if not math.isfinite(v):
                raise UserError(f"{option} {v}: must be a finite number")
        if not all(math.isfinite(v) for v in (x, y) if v is not None):  # before numpy warns on sampling
            raise UserError(f"--xy {x},{y}: the camera position must be finite world metres")
        if altitude_agl <= 0:
            raise UserError(f"altitude {altitude_agl} m above ground puts the camera at or below the terrain; "
                            "give a positive --alt")
        cx, cy = self.surface.grid.center
        x = cx if x is None else float(x)
        y = cy if y is None else float(y)
        ground = float(sample_bilinear(self.surface, x, y))
        if not math.isfinite(ground):
            x0, y0, x1, y1 = self.bounds
            if x0 <= x <= x1 and y0 <= y <= y1:  # inside the site: a hole in its surface (an imported DTM's)
                raise UserError(f"the site's surface has no data under the camera at ({x:.2f}, {y:.2f}) (a DTM hole); "
                                "place the camera elsewhere with --xy")
            raise UserError(f"no terrain under the camera at ({x:.2f}, {y:.2f}); the site covers "
                            f"{_fmt_bounds(self.bounds)} (world metres)")
        R = rotation_from_ypr(yaw, pitch, roll)
        # the heading is recorded in [0, 360) as sun azimuths are (--yaw 720 is north)
        return Pose(R, np.array([x, y, ground + altitude_agl]), float(altitude_agl), ground,
                    {"yaw_deg": float(yaw) % 360.0, "pitch_deg": pitch, "roll_deg": roll})

    def footprint(self, cam: PinholeCamera, pose: Pose) -> tuple[np.ndarray, np.ndarray] | None:
        """Image corners on the ground, conservative: where each corner ray is first under the lowest
        ground near it (so the ray met the ground by then), marched in steps of half a block, else on
        the site's lowest plane. A crater elsewhere in view no longer widens every corner. Returns
        (corners (4, 3) world, corner ray directions per unit depth (4, 3)), or None if a corner ray
        does not go down (the image sees the horizon)."""
        uv = np.array([[-0.5, -0.5], [cam.width - 0.5, -0.5], [cam.width - 0.5, cam.height - 0.5],
                       [-0.5, cam.height - 0.5]])
        d = np.stack([(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(4)], 1)
        d = d @ pose.R_world_from_cam.T  # world direction per unit depth along the optical axis
        if (d[:, 2] > -1e-3).any():
            return None
        C = pose.center_world
        g, k = self.surface.grid, self._block
        t_floor = (self.z_min - C[2]) / d[:, 2]  # on the site's lowest plane every ray is under ground
        t_hit = t_floor.copy()
        for i, ray in enumerate(d):
            step = min(0.5 * k * g.res / max(math.hypot(ray[0], ray[1]), 1e-9), 0.25 / -ray[2])
            ts = np.arange(step, t_floor[i], step)
            P = C + ts[:, None] * ray
            cols, rows = g.world_to_pixel(P[:, 0], P[:, 1])
            bc, br = np.floor(np.asarray(cols) / k).astype(int), np.floor(np.asarray(rows) / k).astype(int)
            on = (br >= 0) & (br < self._floor_blocks.shape[0]) & (bc >= 0) & (bc < self._floor_blocks.shape[1])
            under = np.zeros(len(ts), bool)
            under[on] = P[on, 2] <= self._floor_blocks[br[on], bc[on]]
            if under.any():
                t_hit[i] = ts[np.argmax(under)]
        return C + t_hit[:, None] * d, d

    def footprint_inside(self, cam: PinholeCamera, pose: Pose) -> bool:
        fp = self.footprint(cam, pose)
        if fp is None:
            return False
        P = fp[0]
        b = self.bounds
        return bool((P[:, 0] >= b[0]).all() and (P[:, 0] <= b[2]).all() and (P[:, 1] >= b[1]).all()
                    and (P[:, 1] <= b[3]).all())

    def check_observation(self, cam: PinholeCamera, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """The footprint (as `footprint`), or a UserError if it is not all on the site's ground."""
        fp = self.footprint(cam, pose)
        if fp is None:
            raise UserError("the camera sees the horizon (pitch too high for a ground footprint); use a smaller --pitch")
        if not self.footprint_inside(cam, pose):
            P = fp[0]
            raise UserError(f"the camera footprint {_fmt_bounds((P[:, 0].min(), P[:, 1].min(), P[:, 0].max(), P[:, 1].max()))}"
                            f" leaves the site {_fmt_bounds(self.bounds)} (world metres); lower --alt or move --xy inward")
        return fp

    def render_observation(self, sun: Sun, cam: PinholeCamera, pose: Pose) -> dict:
        """A perspective frame: radiance and depth along the optical axis (NaN where no surface)."""
        P, d = self.check_observation(cam, pose)
        view = (P[:, 0].min(), P[:, 1].min(), P[:, 0].max(), P[:, 1].max())
        # finest ground sample: the smallest planar depth to the highest ground in view, over the focal
        # length (planar depth is affine on a plane, so its minimum is at a corner)
        zmax = float(np.nanmax(self.surface.data[_window(self.surface.grid, view)]))
        C = pose.center_world
        nearest = max(float(np.min((zmax - C[2]) / d[:, 2])), 1.0)
        res = self.surface.grid.res
        spacing = mesh_spacing(res, nearest / max(cam.fx, cam.fy))
        while self._vertices(view, spacing) > self.max_vertices:
            spacing = coarser_spacing(res, spacing)
        self._use_terrain(view, spacing)
        self.scene.set_sun(sun.elevation_deg, sun.azimuth_deg, sun.irradiance_w_m2)
        b = self.bounds
        clip = 3.0 * (math.hypot(b[2] - b[0], b[3] - b[1]) + pose.altitude_agl)
        f = self.scene.render_pinhole(cam, pose.R_world_from_cam, self.frame.to_local(C), clip)
        return {"radiance": f.radiance, "depth": f.depth, "mesh_spacing_m": spacing}

    def render_meta(self) -> dict:
        s = self.settings
        return {"engine": s.engine, "device": self.scene.device, "samples": s.samples, "denoise": s.denoise,
                "sky_fraction": s.sky_fraction, "surface": self.layers["surface"], "albedo": self.layers["albedo"]}


def _grow(b, m: float):
    return (b[0] - m, b[1] - m, b[2] + m, b[3] + m)


def _fmt_bounds(b) -> str:
    return f"x {b[0]:.3f}..{b[2]:.3f}, y {b[1]:.3f}..{b[3]:.3f}"  # to the mm: a region just outside must show it


def _window(g: Grid, b) -> tuple[slice, slice]:
    c0, r0 = g.world_to_pixel(b[0], b[3])
    c1, r1 = g.world_to_pixel(b[2], b[1])
    return (slice(max(int(r0), 0), max(int(math.ceil(r1)) + 1, 1)),
            slice(max(int(c0), 0), max(int(math.ceil(c1)) + 1, 1)))


def _block_reduce(a: np.ndarray, k: int, fn) -> np.ndarray:
    h, w = -(-a.shape[0] // k) * k, -(-a.shape[1] // k) * k
    p = np.full((h, w), np.nan, np.float32)
    p[:a.shape[0], :a.shape[1]] = a
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN blocks stay NaN
        return fn(p.reshape(h // k, k, w // k, k), axis=(1, 3))


# ------------------------------------------------------------------------------------ one-shot render

@dataclass(frozen=True)
class MapRequest:
    name: str = "map"
    region: tuple[float, float, float, float] | None = None  # world metres; None = the whole site
    res: float | None = None  # metres per pixel; None = the site ortho's
    tile_px: int = 1024


@dataclass(frozen=True)
class ObservationRequest:
    id: str = "obs_0000"
    x: float | None = None  # world metres; None = the site centre
    y: float | None = None
    altitude_agl: float = 100.0
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    camera: PinholeCamera = MARTIAN_CAMERA


def render(out: str | os.PathLike = "mars-mbl-out", site: str | os.PathLike | None = None,
           sun: dict | None = None, settings: RenderSettings | None = None,
           map_request: MapRequest | None = MapRequest(), observation: ObservationRequest | None = ObservationRequest(),
           bits: int = 8, show_progress: bool = True) -> list[Path]:
    """`mars-mbl render`: a map and/or one observation of a site under one sun. Everything is checked
    before anything is written. `sun` holds make_sun's keywords (el/az/az_convention or utc/date/lmst)."""
    settings = settings or RenderSettings()
    settings.check()
    if bits not in (8, 16):
        raise UserError(f"--bits {bits}: images are 8 or 16 bits")
    if map_request is None and observation is None:
        raise UserError("nothing to render: both the map and the observation are switched off")
    s = load_site(site)
    the_sun = make_sun(s, **(sun or {}))
    r = SiteRenderer(s, settings)
    grid = pose = None
    if map_request is not None:
        check_name(map_request.name, "map name")
        check_tile(map_request.tile_px)
        grid = r.map_grid(map_request.region, map_request.res)
    if observation is not None:
        check_name(observation.id, "observation id")
        o = observation
        pose = r.pose(o.x, o.y, o.altitude_agl, o.yaw, o.pitch, o.roll)
        r.check_observation(o.camera, pose)
    r.start()  # Blender up (and its device checked) before the progress bar shows
    written: list[Path] = []
    with progress_bar(show_progress) as bar:
        task = bar.add_task("rendering", total=(grid.width * grid.height if grid else 0)
                            + (observation.camera.width * observation.camera.height if observation else 0))
        if map_request is not None:
            result = r.render_map(the_sun, grid, map_request.tile_px, progress=lambda n: bar.advance(task, n))
            written += write_map(out, map_request.name, r, the_sun, result, bits)
        if observation is not None:
            result = r.render_observation(the_sun, observation.camera, pose)
            written += write_observation(out, observation.id, r, the_sun, observation.camera, pose, result, bits)
            bar.advance(task, observation.camera.width * observation.camera.height)
    return written
