"""`mars-mbl render`: MARTIAN maps and observations of a site (Blender, headless); `render dataset`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from martian_cli.blender import RenderSettings
from martian_cli.dataset import DatasetConfig, dataset_config, render_dataset
from martian_cli.errors import UserError
from martian_cli.fileio import check_writable, read_json
from martian_cli.frames import PinholeCamera, camera_from_dict
from martian_cli.render import MapRequest, ObservationRequest, render

from .common import az_convention_help, out, parse_floats, parse_size, user_errors

ENGINE_HELP = "Renderer: cycles (path traced, default) or workbench (fast preview, not physically shaded)."
DEVICE_HELP = "Cycles device: auto (GPU if Cycles finds one, default), cpu or gpu."
_DS = DatasetConfig()  # render dataset's defaults, which its options' help states


def _degrees(values) -> str:
    return ",".join(f"{v:g}" for v in values)
AZ_CONV_HELP = az_convention_help("--az is")


def _camera(camera: str | None, size: str, focal: float, sensor: float) -> PinholeCamera:
    if camera is None:
        w, h = parse_size(size, "--size")
        if focal <= 0 or sensor <= 0:
            raise UserError("--focal and --sensor must be positive millimetres")
        return PinholeCamera.from_lens(w, h, focal, sensor)
    p = Path(camera)
    try:
        return camera_from_dict(json.loads(p.read_text()), str(p))
    except FileNotFoundError:
        raise UserError(f"--camera {camera}: no such file") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"--camera {camera}: not valid JSON ({exc})") from None


def _range(text: str | None, option: str) -> tuple[float, float] | None:
    v = parse_floats(text, (1, 2), option)
    return None if v is None else (v[0], v[-1])


def _list(text: str | None, option: str) -> tuple[float, ...] | None:
    """'30,60,90' or 'start:stop:step' (stop excluded), degrees."""
    if text is None:
        return None
    if ":" in text:
        try:
            a, b, step = (float(v) for v in text.split(":"))
        except ValueError:
            raise UserError(f"{option} {text!r}: expected START:STOP:STEP, e.g. 0:360:22.5") from None
        if not (math.isfinite(a) and math.isfinite(b) and 0 < step < math.inf and a < b):  # NaN fails too
            raise UserError(f"{option} {text!r}: need finite START < STOP and STEP > 0")
        n = int(round((b - a) / step))
        return tuple(a + i * step for i in range(n) if a + i * step < b - 1e-9)
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"{option} {text!r}: expected comma-separated degrees or START:STOP:STEP") from None


# the flags of the DatasetConfig fields whose checks name them (`DatasetConfig.check`)
DATASET_FLAGS = {"observations": "--n-obs", "altitude_m": "--alt", "yaw_deg": "--yaw", "pitch_deg": "--pitch",
                 "roll_deg": "--roll", "obs_sun_el_deg": "--obs-el", "obs_sun_az_deg": "--obs-az",
                 "map_sun_el_deg": "--map-el", "map_sun_az_deg": "--map-az", "bits": "--bits"}


def _check_dataset_out(out_dir: Path) -> None:
    """Refuse an --out that another command made: the render manifest would replace its manifest.json
    (a triplets folder) or mix renders into it (a flight)."""
    from geoloftr.triplets import FORMAT as TRIPLETS_FORMAT
    from mbl.fly.flight import FLIGHT_JSON

    if (out_dir / FLIGHT_JSON).is_file():
        raise UserError(f"--out {out_dir} is a flight folder (mars-mbl fly); give a new folder for the renders")
    try:
        triplets = read_json(out_dir / "manifest.json").get("meta", {}).get("format") == TRIPLETS_FORMAT
    except (OSError, ValueError, AttributeError):  # none, or damaged: a render dataset rebuilds its own
        triplets = False
    # parts/ is the triplets' own folder: it marks one whose manifest is damaged or not yet written
    if triplets or (out_dir / "parts").is_dir():
        raise UserError(f"--out {out_dir} is a triplets folder (make-triplets); give a new folder for the renders")


def register(app: typer.Typer) -> None:
    render_app = typer.Typer(help="Render MARTIAN maps and observations of a site with Blender (headless).",
                             no_args_is_help=False)

    @render_app.callback(invoke_without_command=True)
    @user_errors(interrupted="interrupted; no unfinished file was kept: rerun the same command to render again "
                             "(a single render starts over; `render dataset` resumes)")
    def render_cmd(
        ctx: typer.Context,
        el: float = typer.Option(None, "--el", help="Sun elevation above the horizon, degrees, (0, 90]."),
        az: float = typer.Option(None, "--az", help="Sun azimuth, degrees (see --az-convention)."),
        az_convention: str = typer.Option("compass", "--az-convention", help=AZ_CONV_HELP),
        utc: str = typer.Option(None, "--utc", help="Sun from this UTC instant (ISO 8601) at the site's lat/lon."),
        date: str = typer.Option(None, "--date", help="Sun on this Earth date (YYYY-MM-DD); needs --lmst."),
        lmst: str = typer.Option(None, "--lmst", help="Local mean solar time at the site, HH:MM[:SS] (with --date)."),
        site: Path = typer.Option(None, "--site", help="Site folder (site.json); default: the built-in synthetic site."),
        out_dir: Path = typer.Option(Path("mars-mbl-out"), "--out", help="Output folder (maps/ and queries/ inside)."),
        engine: str = typer.Option("cycles", "--engine", help=ENGINE_HELP),
        device: str = typer.Option("auto", "--device", help=DEVICE_HELP),
        samples: int = typer.Option(16, "--samples", help="Cycles samples per pixel."),
        denoise: bool = typer.Option(False, "--denoise/--no-denoise", help="OpenImageDenoise after sampling."),
        bits: int = typer.Option(8, "--bits", help="Image bit depth: 8 or 16 (linear, auto exposure)."),
        no_map: bool = typer.Option(False, "--no-map", help="Skip the map."),
        map_name: str = typer.Option("map", "--map-name", help="Map file stem: maps/<name>.tif etc."),
        region: str = typer.Option(None, "--region", help="Map region XMIN,YMIN,XMAX,YMAX in world metres (map CRS); default the whole site."),
        res: float = typer.Option(None, "--res", help="Map resolution, metres per pixel; default the site ortho's."),
        tile: int = typer.Option(1024, "--tile", help="Map tile size, pixels (smaller if the terrain mesh would not fit the memory budget)."),
        no_obs: bool = typer.Option(False, "--no-obs", help="Skip the observation."),
        obs_id: str = typer.Option("obs_0000", "--obs-id", help="Observation file stem: queries/<id>.png etc."),
        xy: str = typer.Option(None, "--xy", help="Camera position X,Y in world metres (map CRS); default the site centre."),
        alt: float = typer.Option(100.0, "--alt", help="Camera altitude above the ground below it, metres."),
        yaw: float = typer.Option(0.0, "--yaw", help="Heading of the image top, degrees clockwise from north."),
        pitch: float = typer.Option(0.0, "--pitch", help="Tilt of the optical axis from nadir towards the image top, degrees."),
        roll: float = typer.Option(0.0, "--roll", help="Rotation about the optical axis, degrees."),
        camera: str = typer.Option(None, "--camera", help="Camera JSON file: {width, height, fx, fy, cx, cy} in pixels, {width, height, focal_mm, sensor_mm}, or a query JSON."),
        size: str = typer.Option("640x480", "--size", help="Image size WIDTHxHEIGHT, pixels (without --camera)."),
        focal: float = typer.Option(32.0, "--focal", help="Lens focal length, mm (without --camera)."),
        sensor: float = typer.Option(80.0, "--sensor", help="Sensor width of the larger image side, mm (without --camera)."),
    ):
        """Render a map (orthographic, georeferenced, with depth) and one observation (perspective, with depth)
        of a site under one sun. With only --el/--az: the built-in site, its whole map and a nadir view at 100 m
        over its centre, into ./mars-mbl-out/."""
        if ctx.invoked_subcommand is not None:
            return
        settings = RenderSettings(engine=engine, device=device, samples=samples, denoise=denoise)
        map_req = None if no_map else MapRequest(map_name, parse_floats(region, 4, "--region"), res, tile)
        obs_req = None
        if not no_obs:
            x, y = parse_floats(xy, 2, "--xy") or (None, None)
            obs_req = ObservationRequest(obs_id, x, y, alt, yaw, pitch, roll, _camera(camera, size, focal, sensor))
        sun = {"el": el, "az": az, "az_convention": az_convention, "utc": utc, "date": date, "lmst": lmst}
        check_writable(out_dir, "--out", folder=True)
        written = render(out_dir, site, sun, settings, map_req, obs_req, bits)
        for p in written:
            out.print(str(p), highlight=False, soft_wrap=True)

    @render_app.command("dataset")
    @user_errors
    def dataset_cmd(
        config: Path = typer.Option(None, "--config", help="TOML config (its tables observations, maps, render; see docs/rendering.md)."),
        out_dir: Path = typer.Option(Path("mars-mbl-dataset"), "--out", help="Dataset folder (maps/, queries/, manifest.json)."),
        shard: str = typer.Option(None, "--shard", help="K/N (0-based) renders every N-th item from K; auto: from SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX."),
        site: str = typer.Option(None, "--site", help="Site folder; default the config's, else the built-in site."),
        seed: int = typer.Option(None, "--seed", help="Random seed of the observation sampling (default 0)."),
        n_obs: int = typer.Option(None, "--n-obs", help="Number of observations (default 100)."),
        alt: str = typer.Option(None, "--alt", help="Altitude above ground LO,HI, metres (default 64,200)."),
        yaw: str = typer.Option(None, "--yaw", help="Yaw range LO,HI, degrees clockwise from north (default 0,360)."),
        pitch: str = typer.Option(None, "--pitch", help="Pitch range LO,HI, degrees from nadir (default 0,0)."),
        roll: str = typer.Option(None, "--roll", help="Roll range LO,HI, degrees (default 0,0)."),
        obs_el: str = typer.Option(None, "--obs-el", help="Observation sun elevation, degrees: EL fixed or LO,HI per observation (default 40)."),
        obs_az: str = typer.Option(None, "--obs-az", help="Observation sun azimuth, degrees: AZ fixed or LO,HI per observation (default 180)."),
        map_el: str = typer.Option(None, "--map-el", help="Map sun elevations, degrees: a list 30,60,90 or START:STOP:STEP "
                                  f"(default {_degrees(_DS.map_sun_el_deg)}; every elevation x every azimuth is a "
                                  "whole-site map, elevation 90 once)."),
        map_az: str = typer.Option(None, "--map-az", help="Map sun azimuths, degrees: a list 0,90,180,270 or START:STOP:STEP, e.g. "
                                  f"0:360:22.5 (default {_degrees(_DS.map_sun_az_deg)})."),
        res: float = typer.Option(None, "--res", help="Map resolution, metres per pixel (default the site ortho's)."),
        region: str = typer.Option(None, "--region", help="Map region XMIN,YMIN,XMAX,YMAX, world metres (default the whole site)."),
        az_convention: str = typer.Option(None, "--az-convention", help=az_convention_help("--obs-az and --map-az are")),
        engine: str = typer.Option(None, "--engine", help=ENGINE_HELP),
        device: str = typer.Option(None, "--device", help=DEVICE_HELP),
        samples: int = typer.Option(None, "--samples", help="Cycles samples per pixel (default 16)."),
        denoise: bool = typer.Option(None, "--denoise/--no-denoise", help="OpenImageDenoise after sampling "
                                     f"(default {'on' if _DS.render.denoise else 'off'})."),
        bits: int = typer.Option(None, "--bits", help=f"Image bit depth, 8 or 16 (default {_DS.bits})."),
    ):
        """Render a dataset: N sampled observations and a grid of maps (sun elevations x azimuths),
        deterministic for a seed, sharded across processes, resumable (manifest.json)."""
        cfg = dataset_config(
            config, DATASET_FLAGS, site=site, seed=seed, observations=n_obs, altitude_m=_range(alt, "--alt"),
            yaw_deg=_range(yaw, "--yaw"), pitch_deg=_range(pitch, "--pitch"), roll_deg=_range(roll, "--roll"),
            obs_sun_el_deg=_range(obs_el, "--obs-el"), obs_sun_az_deg=_range(obs_az, "--obs-az"),
            map_sun_el_deg=_list(map_el, "--map-el"), map_sun_az_deg=_list(map_az, "--map-az"),
            map_res_m=res, map_region=parse_floats(region, 4, "--region"), az_convention=az_convention,
            engine=engine, device=device, samples=samples, denoise=denoise, bits=bits)
        _check_dataset_out(out_dir)
        check_writable(out_dir, "--out", folder=True)
        summary = render_dataset(out_dir, cfg, shard)
        out.print(f"shard {summary['shard'][0]}/{summary['shard'][1]}: rendered {summary['rendered']}, "
                  f"already done {summary['skipped']}; the folder has {summary['complete']} of "
                  f"{summary['total']} items ({out_dir}/manifest.json)", highlight=False, soft_wrap=True)

    app.add_typer(render_app, name="render")
