"""`mars-mbl fly`: a simulated flight over a site, VIO drifting, map-based fixes in the loop.

    summary = fly("fly/", site="site/", map_path="maps/m.tif", config=FlyConfig(length_m=2000))

The true trajectory follows the plan (`plan.py`); VIO integrates it with errors (`vio.py`); every
`fix_every_m` the nadir observation at the true pose is rendered (martian_cli.render, the truth surface)
and localized against the map with the filter's prior: its position, the search box of `prior_sigmas`
standard deviations of its covariance, and VIO's heading as the yaw prior. A fix localize accepts is
gated on its Mahalanobis distance and fused (`filter.py`). The out folder keeps `flight.json` (what flight
it holds), the map it rendered, every observation (`queries/`) and every localize result (`fixes/`):
a rerun with the same options reuses them and gives the same trajectory.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from martian_cli.blender import RenderSettings
from martian_cli.errors import UserError
from martian_cli.fileio import check_file, check_writable, file_is_whole, read_json, write_json
from martian_cli.frames import MARTIAN_CAMERA, Grid, PinholeCamera
from martian_cli.geotiff import read_grid
from martian_cli.layout import SITE_FILES, SITE_JSON, MapFiles, map_files, query_files
from martian_cli.map_sun import map_site
from martian_cli.progress import progress_bar
from martian_cli.render import MapRequest, SiteRenderer, check_elevation, make_sun
from martian_cli.render_files import write_map, write_observation
from martian_cli.site import Site, load_site, sample_bilinear
from martian_cli.sun import Sun, daytime_sun, format_hms, parse_date, parse_lmst, sun_for
from mbl.cache import content_stamp
from mbl.gravity_pnp import imu_tilt_reading
from mbl.localize import LocalizeConfig, localize, resolve_map_sun
from mbl.matchers import LEARNED, MATCHERS, MOVED_SUN_MATCHER, make_matcher

from .filter import FilterConfig, PositionFilter
from .outputs import write_outputs
from .plan import (
    Trajectory,
    Waypoint,
    check_altitude,
    generate_plan,
    read_plan,
    sample_trajectory,
)
from .vio import VioConfig, integrate

MAP_NAME = "map"
FLIGHT_JSON = "flight.json"
# The longest traverse one run plans: Ingenuity flew 17 km in all its 72 flights (NASA/JPL, 2024); a
# longer --length is a typo, and its plan alone would take minutes without a word
MAX_LENGTH_M = 100_000.0


@dataclass(frozen=True)
class FlyConfig:
    length_m: float = 2000.0  # the generated traverse (without a plan)
    altitude_m: float = 100.0  # above ground (generated traverse)
    speed_m_s: float = 5.0  # ground speed: Ingenuity's flight 9 flew 625 m at 5 m/s (JPL, July 2021)
    step_m: float = 5.0  # trajectory samples (VIO increments, filter steps, CSV rows)
    fix_every_m: float = 100.0
    date: str = "2031-05-10"  # Earth date (UTC) of the flight ...
    lmst: str = "09:00"  # ... and its local mean solar time at take-off: the sun moves with the flight
    sun: tuple[float, float] | None = None  # or a fixed flight sun (elevation, compass azimuth), degrees
    map_lmst: str = "15:00"  # the map fly renders when none is given: imaged this LMST on the same date,
    map_sun: tuple[float, float] | None = None  # or under this sun; with a given map, that map's sun
    matcher: str = MOVED_SUN_MATCHER  # the map's sun is another time of day's: localize's advice then
    weights: str | None = None  # a loftr/geoloftr checkpoint for the fixes (None: the shipped one)
    relight: bool = True  # localize's advice when the flight's sun is known (it always is here)
    prior_sigmas: float = 3.0  # half-side of the search box in standard deviations of the prediction
    seed: int = 0
    camera: PinholeCamera = MARTIAN_CAMERA
    render: RenderSettings = RenderSettings()
    vio: VioConfig = VioConfig()
    filter: FilterConfig = FilterConfig()
    attitude_sigma_deg: float = 1.0  # pitch, roll and yaw perturbations (ours)
    # the IMU's attitude error (1 sigma per axis, degrees): with a value, each fix's PnP is given the true
    # pitch and roll plus that noise (localize --tilt-prior); None: PnP without the attitude (the paper's)
    imu_tilt_sigma_deg: float | None = None
    whole_map_fixes: int = 1  # localize the first N fixes on the whole map too, to compare the time
    wrong_fix_m: float = 5.0  # a fix this far from the truth is wrong (the measure)

    def check(self) -> None:
        check_altitude(self.altitude_m)
        for name, v in (("--length", self.length_m), ("--speed", self.speed_m_s), ("step", self.step_m),
                        ("--prior-sigma", self.prior_sigmas)):
            if not (math.isfinite(v) and v > 0):
                raise UserError(f"{name} {v}: must be a finite positive number")
        if self.length_m > MAX_LENGTH_M:
            raise UserError(f"--length {self.length_m:g} m: at most {MAX_LENGTH_M / 1000:g} km (Ingenuity flew 17 km "
                            "in all its flights); fly a long campaign as several flights")
        if not (math.isfinite(self.fix_every_m) and self.fix_every_m > 0):
            raise UserError(f"--fix-every {self.fix_every_m} m: the fix interval must be positive metres")
        if self.matcher not in MATCHERS:
            raise UserError(f"unknown matcher {self.matcher!r}; use one of: {', '.join(MATCHERS)}")
        if self.weights is not None:
            if self.matcher not in LEARNED:
                raise UserError(f"--weights is for --matcher loftr or geoloftr, not {self.matcher}")
            try:
                check_file(self.weights, "a checkpoint")
                # loaded now, not at the first fix: a file that is no checkpoint of this matcher writes nothing
                make_matcher(self.matcher, str(self.weights), relit=self.relight)
            except UserError as exc:
                raise UserError(f"--weights {exc}") from None
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: a non-negative integer")
        if self.imu_tilt_sigma_deg is not None and not (math.isfinite(self.imu_tilt_sigma_deg)
                                                         and self.imu_tilt_sigma_deg > 0):
            raise UserError(f"--imu-tilt-sigma {self.imu_tilt_sigma_deg}: a positive number of degrees")
        if self.whole_map_fixes < 0:
            raise UserError(f"--whole-map-fixes {self.whole_map_fixes}: a count, 0 or more")
        smallest = LocalizeConfig().min_query_px  # what every fix's localize would refuse, refused before flying
        if min(self.camera.width, self.camera.height) < smallest:
            raise UserError(f"--size {self.camera.width}x{self.camera.height}: localize needs at least {smallest} px "
                            "on each side of a query")
        self.vio.check()
        self.render.check()
        for sun in (self.sun, self.map_sun):
            if sun is not None:
                check_elevation(sun[0])
        # the times' form, before anything reads the site (their Mars24 suns are checked where computed)
        parse_date(self.date)
        for option, text in (("--lmst", self.lmst), ("--map-lmst", self.map_lmst)):
            try:
                parse_lmst(text)
            except UserError as exc:
                raise UserError(f"{option} {exc}") from None


def fly(out: str | os.PathLike, site: str | os.PathLike | None = None, map_path: str | os.PathLike | None = None,
        plan: str | os.PathLike | None = None, config: FlyConfig | None = None, progress: bool = True) -> dict:
    """Fly, fix, fuse; write the outputs into `out`; return the summary. Everything is checked before
    anything is written; bad input raises UserError."""
    cfg = config or FlyConfig()
    cfg.check()
    out = check_writable(out, "--out", folder=True)
    s = load_site(site)
    renderer = SiteRenderer(s, cfg.render)
    given_map = map_path is not None
    map_path = Path(map_path) if given_map else map_files(out / "map", MAP_NAME).image
    grid = _map_grid(s, renderer, map_path if given_map else None)
    if cfg.relight and given_map:
        resolve_map_sun(map_path, cfg.map_sun)  # fails now, not at the first fix, when the map records no sun
    streams = [np.random.default_rng(q) for q in np.random.SeedSequence(cfg.seed).spawn(3)]
    wps = read_plan(plan) if plan is not None else None
    wps = _check_plan(wps, s, renderer, grid, cfg, streams[0])
    traj, fix_idx = sample_trajectory(wps, cfg.step_m, cfg.fix_every_m, cfg.speed_m_s, cfg.attitude_sigma_deg,
                                      streams[1], lambda x, y: sample_bilinear(renderer.surface, x, y))
    _check_footprints(renderer, traj, fix_idx, cfg.camera)
    suns = _fix_suns(s, traj.t_s[fix_idx], cfg)
    map_sun = None if given_map else _map_sun(s, cfg)
    _claim(out, _identity(s, map_path if given_map else None, wps, cfg))

    if not given_map and not _map_whole(map_path):
        _render_map(renderer, grid, map_sun, out / "map", progress)
    vio = integrate(traj.xy, traj.distance_m, cfg.vio, streams[2])
    rows, fixes = _fly_loop(out, renderer, map_path, grid, traj, vio, fix_idx, suns, cfg, s, progress)
    whole = _whole_map(out, map_path, grid, fixes, cfg, s)
    return write_outputs(out, rows, fixes, whole, traj, vio, map_path, grid, cfg, s)


# ---------------------------------------------------------------------------------------- checks


def _map_grid(s: Site, renderer: SiteRenderer, map_path: Path | None) -> Grid:
    if map_path is None:
        return renderer.map_grid()
    grid = read_grid(map_path)  # a map without georeferencing fails here
    site_crs = read_grid(s.path("dtm")).crs
    if not grid.crs.same_as(site_crs):
        raise UserError(f"--map {map_path}: its CRS {grid.crs.to_dict()} is not the site's {site_crs.to_dict()}")
    shows = map_site(map_path)
    if shows and shows != s.name:  # same CRS, other ground: every fix would fail
        raise UserError(f"--map {map_path} is of site {shows!r} (its metadata), not --site "
                        f"{s.name!r}; give that site or a map of this one")
    return grid


def _inside(bounds, x, y) -> np.ndarray:
    return (bounds[0] <= x) & (x <= bounds[2]) & (bounds[1] <= y) & (y <= bounds[3])


def _check_plan(wps: list[Waypoint] | None, s: Site, renderer: SiteRenderer, grid: Grid, cfg: FlyConfig,
                rng: np.random.Generator) -> list[Waypoint]:
    """The given plan, checked (on the map, on the site's terrain), or a generated traverse."""
    mb, sb = grid.bounds, renderer.bounds
    both = (max(mb[0], sb[0]), max(mb[1], sb[1]), min(mb[2], sb[2]), min(mb[3], sb[3]))

    def has_terrain(x, y):
        return _inside(both, x, y) & np.isfinite(sample_bilinear(renderer.surface, x, y))

    if wps is None:
        cam = cfg.camera
        reach = 1.2 * cfg.altitude_m * math.hypot(cam.width / (2 * cam.fx), cam.height / (2 * cam.fy)) + 10.0
        inner = (both[0] + reach, both[1] + reach, both[2] - reach, both[3] - reach)
        return generate_plan(inner, cfg.length_m, cfg.altitude_m, rng, has_terrain)
    for i, w in enumerate(wps):
        if not _inside(mb, w.x, w.y):
            raise UserError(f"--plan waypoint {i} ({w.x:.1f}, {w.y:.1f}) lies outside the map (x {mb[0]:.1f}..{mb[2]:.1f}, "
                            f"y {mb[1]:.1f}..{mb[3]:.1f} m, the map's CRS)")
    for i, (a, b) in enumerate(zip(wps, wps[1:], strict=False)):
        u = np.linspace(0.0, 1.0, max(2, int(math.hypot(b.x - a.x, b.y - a.y) // cfg.step_m) + 1))
        x, y = a.x + u * (b.x - a.x), a.y + u * (b.y - a.y)
        bad = ~has_terrain(x, y)
        if bad.any():
            j = int(np.argmax(bad))
            raise UserError(f"--plan leg {i}-{i + 1} leaves the site's terrain at ({x[j]:.1f}, {y[j]:.1f}) m")
    return wps


def _check_footprints(renderer: SiteRenderer, traj: Trajectory, fix_idx, cam: PinholeCamera) -> None:
    for k in fix_idx:
        pose = _pose(renderer, traj, k)
        if not renderer.footprint_inside(cam, pose):
            raise UserError(f"the fix at {traj.distance_m[k]:.0f} m flown ({traj.xy[k, 0]:.1f}, {traj.xy[k, 1]:.1f}) would "
                            f"see beyond the site at {traj.altitude_m[k]:.0f} m; lower the altitude or keep the plan "
                            "further inside")


def _pose(renderer: SiteRenderer, traj: Trajectory, k: int):
    return renderer.pose(traj.xy[k, 0], traj.xy[k, 1], traj.altitude_m[k], traj.yaw_deg[k], traj.pitch_deg[k],
                         traj.roll_deg[k])


def _fix_suns(s: Site, t_s: np.ndarray, cfg: FlyConfig) -> list[Sun]:
    """The flight's sun at each fix: fixed, or Mars24 at take-off plus the flight time; a sun that is
    down at take-off or at a fix is refused in terms of the --lmst the flight was given."""
    if cfg.sun is not None:
        return [make_sun(s, el=cfg.sun[0], az=cfg.sun[1])] * len(t_s)
    lat, lon = s.center_latlon
    daytime_sun(lat, lon, date=cfg.date, lmst=cfg.lmst)  # refuses a night take-off, naming the LMST
    takeoff = sun_for(lat, lon, date=cfg.date, lmst=cfg.lmst).utc
    fixes = [sun_for(lat, lon, utc=takeoff + dt.timedelta(seconds=float(t))) for t in t_s]
    for t, pos in zip(t_s, fixes, strict=True):
        if pos.elevation_deg <= 0.0:
            raise UserError(f"the sun sets during the flight (elevation {pos.elevation_deg:.1f} deg at the fix {t:.0f} s "
                            f"after take-off, LMST {format_hms(pos.lmst_hours)}); take off earlier: pick an earlier --lmst")
    return [pos.to_sun() for pos in fixes]


def _map_sun(s: Site, cfg: FlyConfig) -> Sun:
    if cfg.map_sun is not None:
        return make_sun(s, el=cfg.map_sun[0], az=cfg.map_sun[1])
    return make_sun(s, date=cfg.date, lmst=cfg.map_lmst)


def _identity(s: Site, map_path: Path | None, wps: list[Waypoint], cfg: FlyConfig) -> dict:
    """What makes a flight this flight: a rerun with the same identity resumes. The whole-map comparison
    changes no estimate, so a rerun may ask for more or fewer of them."""
    config = {k: v for k, v in asdict(cfg).items() if k != "whole_map_fixes"}
    # files by content, not path: a map rendered again or a site synthesised again in place is another flight
    files = [s.folder / SITE_JSON] + [s.path(layer) for layer in SITE_FILES if s.has(layer)]
    if map_path is not None:
        given = MapFiles(map_path)
        files += [p for p in (given.image, given.depth, given.sidecar) if p.is_file()]
    if cfg.weights is not None:  # other weights of the same name are another flight
        files.append(Path(cfg.weights))
    d = {"kind": "mars-mbl fly", "site": str(s.folder.resolve()),
         "map": str(map_path.resolve()) if map_path is not None else f"rendered: map/maps/{MAP_NAME}.tif",
         "files": {str(p.resolve()): content_stamp(p)["digest"] for p in files if p.is_file()},
         "waypoints": [w.to_dict() for w in wps], "config": config}
    return json.loads(json.dumps(d))  # as it reads back


def _claim(out: Path, identity: dict) -> None:
    """Take `out` for this flight, or resume it; refuse a folder holding another flight or other files."""
    marker = out / FLIGHT_JSON
    if marker.is_file():
        try:
            held = read_json(marker)
        except ValueError:
            held = None
        if held != identity:
            diff = sorted(k for k in set(identity) | set(held or {}) if (held or {}).get(k) != identity.get(k))
            if "config" in diff and isinstance(held, dict):
                mine, theirs = identity["config"], held.get("config") or {}
                diff += [f"config.{k}" for k in sorted(set(mine) | set(theirs)) if mine.get(k) != theirs.get(k)]
            if "files" in diff and isinstance(held, dict):  # which file changed since (or is new)
                mine, theirs = identity["files"], held.get("files") or {}
                diff += [f"{Path(k).name} changed" for k in sorted(set(mine) | set(theirs)) if mine.get(k) != theirs.get(k)]
            raise UserError(f"--out {out} holds another flight (its {FLIGHT_JSON} differs: {', '.join(diff)}); give "
                            "another --out, or delete the folder to fly again")
        return
    if out.exists() and any(out.iterdir()):
        raise UserError(f"--out {out} is not empty and holds no flight ({FLIGHT_JSON}); give a new or empty folder")
    write_json(marker, identity)


def _map_whole(map_path: Path) -> bool:
    f = MapFiles(map_path)
    return all(file_is_whole(p) for p in (f.image, f.depth, f.truth_depth, f.sidecar))


def _render_map(renderer: SiteRenderer, grid: Grid, sun: Sun, folder: Path, progress: bool) -> None:
    renderer.start()
    with progress_bar(progress) as bar:
        task = bar.add_task("rendering the map", total=grid.width * grid.height)
        result = renderer.render_map(sun, grid, MapRequest().tile_px, progress=lambda n: bar.advance(task, n))
    write_map(folder, MAP_NAME, renderer, sun, result)


# ------------------------------------------------------------------------------------------ flight


def _localize_config(cfg: FlyConfig, altitude_m: float) -> LocalizeConfig:
    """Map windows as wide as the query's ground footprint (at 100 m: 250 m, about localize's default
    256 m): a search box smaller than a window gets one window, centred on it."""
    width_m = altitude_m * cfg.camera.width / cfg.camera.fx
    tilt = {} if cfg.imu_tilt_sigma_deg is None else {"tilt_prior_sigma_deg": cfg.imu_tilt_sigma_deg}
    return LocalizeConfig(window_width_m=width_m, **tilt)


def _fly_loop(out: Path, renderer: SiteRenderer, map_path: Path, grid: Grid, traj: Trajectory, vio, fix_idx,
              suns: list[Sun], cfg: FlyConfig, s: Site, progress: bool) -> tuple[list[dict], list[dict]]:
    filt = PositionFilter(traj.xy[0], cfg.filter, cfg.vio)
    at_fix = {int(k): i for i, k in enumerate(fix_idx)}
    rows, fixes = [], []
    with progress_bar(progress, "status") as bar:
        task = bar.add_task("fixes", total=len(fix_idx), status="")
        for k in range(len(traj.t_s)):
            if k:
                filt.predict(vio.increments[k - 1], traj.distance_m[k] - traj.distance_m[k - 1])
            fix = None
            if k in at_fix:
                fix = _fix(out, renderer, map_path, grid, traj, vio, k, at_fix[k], suns[at_fix[k]], filt, cfg, s)
                fixes.append(fix)
                bar.update(task, advance=1, status=f"{fix['id']} {fix['status']}")
            true = traj.xy[k]
            rows.append({"k": k, "fused_xy": filt.x.copy(), "fused_sigma_m": float(np.sqrt(np.trace(filt.P) / 2)),
                         "vio_error_m": float(np.hypot(*(vio.xy[k] - true))),
                         "fused_error_m": float(np.hypot(*(filt.x - true))), "fix": fix})
    return rows, fixes


def _fix(out: Path, renderer: SiteRenderer, map_path: Path, grid: Grid, traj: Trajectory, vio, k: int, i: int,
         sun: Sun, filt: PositionFilter, cfg: FlyConfig, s: Site) -> dict:
    """Render the observation at the true pose (or reuse it), localize it with the prior, gate, fuse."""
    fid = f"fix_{i:03d}"
    qf = query_files(out, fid)
    query = qf.image
    pose = _pose(renderer, traj, k)
    fix = {"id": fid, "k": k, "distance_m": float(traj.distance_m[k]), "true_xy": traj.xy[k].tolist(),
           "sun": [sun.elevation_deg, sun.azimuth_deg]}
    if not all(file_is_whole(p) for p in (qf.image, qf.sidecar, qf.depth)):
        renderer.start()
        result = renderer.render_observation(sun, cfg.camera, pose)
        write_observation(out, fid, renderer, sun, cfg.camera, pose, result)

    prior = [float(v) for v in filt.x]
    sigma = (np.sqrt(np.diag(filt.P)) * cfg.prior_sigmas / 3.0).tolist()  # localize searches 3 sigma
    # VIO's heading, with its error, less the bias the filter has learnt
    yaw = float((traj.yaw_deg[k] + vio.heading_error_deg[k] - np.degrees(filt.heading_bias_rad)) % 360.0)
    fix.update(prior_xy=prior, prior_sigma_m=sigma, yaw_prior_deg=yaw)
    tilt = None
    if cfg.imu_tilt_sigma_deg is not None:  # the IMU's pitch and roll: the truth plus its error, per fix
        tilt = list(imu_tilt_reading(traj.pitch_deg[k], traj.roll_deg[k], cfg.imu_tilt_sigma_deg, [cfg.seed, i, 17]))
        fix.update(tilt_prior_deg=tilt)
    if not _inside(grid.bounds, *prior):
        return {**fix, "status": "rejected", "reason": "localize: the estimate lies outside the map"}
    r = _localize_cached(out / "fixes" / f"{fid}.json", query, map_path, grid, cfg, s, sun,
                         dict(prior=tuple(prior), prior_sigma=tuple(sigma), yaw_prior_deg=yaw, tilt_prior_deg=tilt),
                         traj.altitude_m[k])
    c0, r0, c1, r1 = r["search_area_px"]
    fix.update(inliers=int(r.get("num_inliers", 0)), localize_s=float(r["runtime_s"]["total"]),
               search_area_m2=float((c1 - c0) * (r1 - r0) * grid.res ** 2), evidence=r.get("evidence"))
    if r["status"] != "ok":
        if r.get("candidate_center_world") is not None:  # a pose localize refused: was refusing it right?
            fix.update(fix_error_m=float(np.hypot(*(np.asarray(r["candidate_center_world"][:2]) - traj.xy[k]))))
        return {**fix, "status": "rejected", "reason": f"localize: {r['reason']}"}
    z = np.asarray(r["center_world"][:2], float)
    fix.update(fix_xy=z.tolist(), fix_error_m=float(np.hypot(*(z - traj.xy[k]))))
    if r.get("position_covariance_m2") is None:
        return {**fix, "status": "rejected", "reason": "localize: no position covariance (degenerate PnP)"}
    R = filt.fix_covariance(r["position_covariance_m2"])
    inn = filt.innovation(z, R)
    fix.update(fix_sigma_m=np.sqrt(np.diag(R)).tolist(), mahalanobis_d2=inn.d2)
    if inn.d2 > cfg.filter.gate_chi2:
        return {**fix, "status": "rejected", "reason": f"gate: d2 {inn.d2:.1f} > {cfg.filter.gate_chi2:g}"}
    filt.update(z, R)
    return {**fix, "status": "accepted", "reason": ""}


def _localize_cached(path: Path, query: Path, map_path: Path, grid: Grid, cfg: FlyConfig, s: Site, sun: Sun,
                     prior: dict, altitude_m: float) -> dict:
    """localize's result for this query and prior: read back from `path` when a run wrote it, else run."""
    if file_is_whole(path):
        r = read_json(path)
        want = {"prior": list(prior["prior"]) if prior.get("prior") else None,
                "prior_sigma": list(prior["prior_sigma"]) if prior.get("prior_sigma") else None,
                "yaw_prior_deg": prior["yaw_prior_deg"], "tilt_prior_deg": prior["tilt_prior_deg"]}
        if all(r.get(key) == v for key, v in want.items()):
            return r
    depth = MapFiles(map_path).depth
    return localize(query, map_path, dtm=None if depth.exists() else s.path("dtm"), matcher=cfg.matcher,
                    weights=cfg.weights, config=_localize_config(cfg, altitude_m), out=path, relight=cfg.relight,
                    map_sun=cfg.map_sun if cfg.relight else None,  # a given map's, or the one fly rendered under
                    query_sun=(sun.elevation_deg, sun.azimuth_deg) if cfg.relight else None, **prior)


def _whole_map(out: Path, map_path: Path, grid: Grid, fixes: list[dict], cfg: FlyConfig, s: Site) -> list[dict]:
    """The first fixes localized again over the whole map (no position prior), for the time it takes."""
    rows = []
    for fix in fixes[:cfg.whole_map_fixes]:
        qf = query_files(out, fix["id"])
        query = qf.image
        meta = read_json(qf.sidecar)
        sun = meta["sun"]
        r = _localize_cached(out / "fixes" / f"{fix['id']}_whole_map.json", query, map_path, grid, cfg, s,
                             Sun(sun["elevation_deg"], sun["azimuth_deg"]),
                             dict(prior=None, prior_sigma=None, yaw_prior_deg=fix["yaw_prior_deg"],
                                  tilt_prior_deg=fix.get("tilt_prior_deg")),
                             meta["altitude_agl"])
        err = None
        if r["status"] == "ok":
            err = float(np.hypot(*(np.asarray(r["center_world"][:2]) - fix["true_xy"])))
        rows.append({"id": fix["id"], "whole_map_s": float(r["runtime_s"]["total"]),
                     "with_prior_s": fix.get("localize_s"), "whole_map_windows": r["windows"]["total"],
                     "whole_map_status": r["status"], "whole_map_error_m": err,
                     "with_prior_error_m": fix.get("fix_error_m")})
    return rows
