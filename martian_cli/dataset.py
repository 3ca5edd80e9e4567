"""Datasets of MARTIAN renders (`mars-mbl render dataset`): N sampled observations and a grid of sun-lit
maps of one site, from a TOML config or flags, deterministic for a seed, sharded (`--shard K/N`) and
resumable through the folder's manifest. The frames themselves come from `martian_cli.render`.
"""

from __future__ import annotations

import os
import tomllib
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .blender import RenderSettings
from .errors import UserError
from .fileio import Manifest, parse_shard
from .frames import MARTIAN_CAMERA, AzConvention, PinholeCamera, camera_from_dict
from .layout import map_item, query_item
from .progress import progress_bar
from .realism import Realism, realism_from_dict
from .render import Pose, SiteRenderer, check_azimuth, check_elevation
from .render_files import write_map, write_observation
from .site import load_site
from .sun import Sun


@dataclass(frozen=True)
class DatasetConfig:
    """What `mars-mbl render dataset` makes. Observation ranges are [lo, hi] (uniform per observation;
    lo == hi is fixed); map suns are lists (every elevation x every azimuth; elevation 90 once)."""

    seed: int = 0
    site: str | None = None
    observations: int = 100
    altitude_m: tuple[float, float] = (64.0, 200.0)
    yaw_deg: tuple[float, float] = (0.0, 360.0)
    pitch_deg: tuple[float, float] = (0.0, 0.0)
    roll_deg: tuple[float, float] = (0.0, 0.0)
    obs_sun_el_deg: tuple[float, float] = (40.0, 40.0)
    obs_sun_az_deg: tuple[float, float] = (180.0, 180.0)
    obs_sun_el_power: float = 1.0  # el = lo + (hi - lo) * u^power: 1 uniform, > 1 weighted towards low suns
    camera: PinholeCamera = MARTIAN_CAMERA
    map_sun_el_deg: tuple[float, ...] = (30.0, 60.0, 90.0)
    map_sun_az_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    map_res_m: float | None = None
    map_region: tuple[float, float, float, float] | None = None
    tile_px: int = 1024
    az_convention: str = "compass"
    bits: int = 8
    render: RenderSettings = RenderSettings()
    realism: Realism = Realism()

    def check(self, names: dict[str, str] | None = None) -> None:
        """Refuse a config that cannot be rendered. `names`: what the user called a field (a flag such as
        --alt, or a TOML key), for the messages; a field not in it is named as itself."""
        def name(field: str) -> str:
            return (names or {}).get(field, field)

        def value(field: str) -> str:
            return ",".join(f"{v:g}" for v in getattr(self, field))

        self.render.check()
        self.realism.check()
        if not (0.1 <= self.obs_sun_el_power <= 10.0):
            raise UserError(f"{name('obs_sun_el_power')} {self.obs_sun_el_power}: need 0.1-10 (1 = uniform)")
        if self.observations < 0:
            raise UserError(f"{name('observations')} {self.observations}: need 0 or more")
        AzConvention.parse(self.az_convention)
        for field in (*_RANGES, *_LISTS):
            if not all(np.isfinite(getattr(self, field))):
                raise UserError(f"{name(field)} {value(field)}: must be finite numbers")
        for field in _RANGES:
            lo, hi = getattr(self, field)
            if lo > hi:
                raise UserError(f"{name(field)} {value(field)}: need lo <= hi")
        if self.altitude_m[0] <= 0:
            raise UserError(f"{name('altitude_m')} {value('altitude_m')}: altitudes above ground must be positive")
        for el in (*self.obs_sun_el_deg, *self.map_sun_el_deg):
            check_elevation(el)
        for az in (*self.obs_sun_az_deg, *self.map_sun_az_deg):
            check_azimuth(az)
        # azimuths are taken modulo 360 as `render --az` takes them, so 0 and 360 are one sun, whose map
        # would be rendered twice under one name
        compass = [AzConvention(self.az_convention).to_compass(az) for az in self.map_sun_az_deg]
        if len(set(compass)) < len(compass):
            raise UserError(f"{name('map_sun_az_deg')} {value('map_sun_az_deg')}: an azimuth is given twice (they are "
                            "taken modulo 360 deg, so 0 and 360 are one); give each once")
        if len(set(self.map_sun_el_deg)) < len(self.map_sun_el_deg):
            raise UserError(f"{name('map_sun_el_deg')} {value('map_sun_el_deg')}: an elevation is given twice; "
                            "give each once")
        if self.bits not in (8, 16):
            raise UserError(f"{name('bits')} {self.bits}: images are 8 or 16 bits")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["camera"] = self.camera.to_dict()
        d["realism"] = self.realism.to_dict()
        return d


_TOML_KEYS = {
    "": {"seed": "seed", "site": "site"},
    "observations": {"count": "observations", "altitude_m": "altitude_m", "yaw_deg": "yaw_deg",
                     "pitch_deg": "pitch_deg", "roll_deg": "roll_deg", "sun_el_deg": "obs_sun_el_deg",
                     "sun_az_deg": "obs_sun_az_deg", "sun_el_power": "obs_sun_el_power", "camera": "camera"},
    "maps": {"sun_el_deg": "map_sun_el_deg", "sun_az_deg": "map_sun_az_deg", "res_m": "map_res_m",
             "region": "map_region", "tile_px": "tile_px"},
    "render": {"engine": "engine", "device": "device", "samples": "samples", "denoise": "denoise",
               "sky_fraction": "sky_fraction", "bits": "bits", "az_convention": "az_convention"},
    "realism": {"camera": "camera", "map_aging": "map_aging"},
}
_RANGES = ("altitude_m", "yaw_deg", "pitch_deg", "roll_deg", "obs_sun_el_deg", "obs_sun_az_deg")
_LISTS = ("map_sun_el_deg", "map_sun_az_deg")


def dataset_config(path: str | os.PathLike | None = None, flags: dict[str, str] | None = None,
                   **overrides) -> DatasetConfig:
    """A TOML config (sections: top level, [observations], [maps], [render]) with keyword overrides
    (DatasetConfig field names, RenderSettings fields engine/device/samples/denoise/sky_fraction).
    `flags`: the command-line flag of each override field, which the messages name."""
    values: dict = {}
    names: dict[str, str] = {}  # field -> what the user called it (a TOML key or a flag)
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise UserError(f"{p}: no such config file")
        try:
            doc = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as exc:
            raise UserError(f"{p}: not valid TOML ({exc})") from None
        for section, table in [("", {k: v for k, v in doc.items() if not isinstance(v, dict)})] + \
                [(k, v) for k, v in doc.items() if isinstance(v, dict)]:
            if section not in _TOML_KEYS:
                raise UserError(f"{p}: unknown section [{section}]; use [observations], [maps], [render], [realism]")
            if section == "realism":
                values["realism"] = realism_from_dict(table)
                continue
            for key, value in table.items():
                if key not in _TOML_KEYS[section]:
                    raise UserError(f"{p}: unknown key {key!r} in [{section or 'top level'}]; "
                                    f"known: {', '.join(_TOML_KEYS[section])}")
                values[_TOML_KEYS[section][key]] = value
                names[_TOML_KEYS[section][key]] = f"[{section}] {key}" if section else key
    given = {k: v for k, v in overrides.items() if v is not None}
    values.update(given)
    names.update({k: (flags or {}).get(k, k) for k in given})
    render_keys = {"engine", "device", "samples", "denoise", "sky_fraction"}
    settings = RenderSettings(**{k: values.pop(k) for k in list(values) if k in render_keys})
    try:
        for k in _RANGES:
            if k in values:
                v = values[k]
                values[k] = (float(v), float(v)) if isinstance(v, (int, float)) else tuple(float(x) for x in v)
                if len(values[k]) != 2:
                    raise ValueError(f"{k} needs one number or [lo, hi]")
        for k in _LISTS:
            if k in values:
                v = values[k]
                values[k] = (float(v),) if isinstance(v, (int, float)) else tuple(float(x) for x in v)
        if values.get("map_region") is not None:
            values["map_region"] = tuple(float(x) for x in values["map_region"])
            if len(values["map_region"]) != 4:
                raise ValueError("map region needs [xmin, ymin, xmax, ymax]")
        if isinstance(values.get("camera"), dict):
            values["camera"] = camera_from_dict(values["camera"])
        cfg = DatasetConfig(**values, render=settings)
    except (TypeError, ValueError) as exc:
        raise UserError(f"dataset config: {exc}") from None
    cfg.check(names)
    return cfg


def map_suns(cfg: DatasetConfig) -> list[tuple[str, Sun]]:
    """(name, sun) of every map: each elevation x each azimuth, the zenith sun once."""
    out = []
    for el in cfg.map_sun_el_deg:
        for az in cfg.map_sun_az_deg[:1] if el == 90.0 else cfg.map_sun_az_deg:
            az_c = AzConvention(cfg.az_convention).to_compass(az)
            out.append((f"map_el{el:g}_az{az_c:g}", Sun(el, az_c)))
    return out


MAX_POSE_TRIES = 5000


def _seed(seed: int, name: str) -> list[int]:
    """The realism generator of one frame: the dataset seed and the frame's name (shards agree)."""
    return [seed, zlib.crc32(name.encode())]


def sample_observation(r: SiteRenderer, cfg: DatasetConfig, i: int) -> tuple[Pose, Sun]:
    """Observation i of the dataset: depends only on (seed, i), so shards agree without talking."""
    rng = np.random.default_rng([cfg.seed, i])
    lo, hi = cfg.obs_sun_el_deg
    el = lo + (hi - lo) * rng.random() ** cfg.obs_sun_el_power
    az = rng.uniform(*cfg.obs_sun_az_deg)
    sun = Sun(float(el), float(AzConvention(cfg.az_convention).to_compass(az)))
    cam = cfg.camera
    b = r.bounds
    for _ in range(MAX_POSE_TRIES):
        alt = rng.uniform(*cfg.altitude_m)
        yaw, pitch, roll = (rng.uniform(*cfg.yaw_deg), rng.uniform(*cfg.pitch_deg), rng.uniform(*cfg.roll_deg))
        # the footprint's inscribed half-width at nadir: centres closer than that to an edge never fit
        a = alt * min(cam.width, cam.height) / (2.0 * max(cam.fx, cam.fy))
        if 2 * a >= min(b[2] - b[0], b[3] - b[1]):
            continue
        x, y = rng.uniform(b[0] + a, b[2] - a), rng.uniform(b[1] + a, b[3] - a)
        try:
            pose = r.pose(x, y, alt, yaw, pitch, roll)
        except UserError:  # no terrain under (x, y)
            continue
        if r.footprint_inside(cam, pose):
            return pose, sun
    raise UserError(f"observation {i}: no pose with its footprint inside the site in {MAX_POSE_TRIES} tries; "
                    "lower altitude_m or pitch_deg in the config's [observations], or use a larger site")


def render_dataset(out: str | os.PathLike, cfg: DatasetConfig, shard: str | None = None,
                   show_progress: bool = True) -> dict:
    """Render this shard's share of the dataset's maps and observations into `out`, skipping what the
    manifest already lists (so a rerun resumes). Returns a summary."""
    k, n = parse_shard(shard)
    s = load_site(cfg.site)
    r = SiteRenderer(s, cfg.render)
    grid = r.map_grid(cfg.map_region, cfg.map_res_m)
    items = [(map_item(name), "map", sun) for name, sun in map_suns(cfg)]
    items += [(query_item(f"obs_{i:06d}"), "obs", i) for i in range(cfg.observations)]
    mine = items[k::n]
    out = Path(out)
    manifest = Manifest(out, f"{k}/{n}", meta={"site": s.name, "site_folder": str(s.folder),
                                                   "config": cfg.to_dict(), "shards": n})
    done = set(manifest.merge()["items"]) if (out / "manifest.d").exists() else set()
    todo = [it for it in mine if it[0] not in done]
    # poses first: a config no pose fits fails before anything renders
    poses = {i: sample_observation(r, cfg, i) for key, kind, i in todo if kind == "obs"}
    r.start()
    cam = cfg.camera
    weight = {"map": grid.width * grid.height, "obs": cam.width * cam.height}
    with progress_bar(show_progress) as bar:
        task = bar.add_task(f"shard {k}/{n}", total=sum(weight[kind] for _, kind, _ in todo) or 1)
        for key, kind, spec in todo:
            name = key.split("/", 1)[1]
            real = cfg.realism
            if kind == "map":
                result = r.render_map(spec, grid, cfg.tile_px)
                image = real.map_aging and real.map_aging.image(
                    result["radiance"], grid, r.bounds, cfg.bits, cfg.seed, np.random.default_rng(_seed(cfg.seed, name)))
                paths = write_map(out, name, r, spec, result, cfg.bits, image or None)
                entry = {"kind": "map", "sun": spec.to_dict()}
            else:
                pose, sun = poses[spec]
                result = r.render_observation(sun, cam, pose)
                image = real.camera and real.camera.image(
                    result["radiance"], cfg.bits, np.random.default_rng(_seed(cfg.seed, name)))
                paths = write_observation(out, name, r, sun, cam, pose, result, cfg.bits, image or None)
                entry = {"kind": "observation", "sun": sun.to_dict(), "altitude_agl": pose.altitude_agl}
            manifest.add(key, {**entry, "files": [str(p.relative_to(out)) for p in paths]})
            bar.advance(task, weight[kind])
    return {"shard": [k, n], "assigned": len(mine), "rendered": len(todo), "skipped": len(mine) - len(todo),
            "complete": manifest.merge()["count"], "total": len(items), "out": str(out)}
