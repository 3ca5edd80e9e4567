"""`mars-mbl fly`: a simulated helicopter flight, VIO drift, and map-based fixes in the loop."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from martian_cli.errors import UserError

from .common import az_convention_help, out, parse_size, parse_sun, user_errors
from .render import DEVICE_HELP, ENGINE_HELP


def register(app: typer.Typer) -> None:
    from mbl.matchers import MATCHERS, MOVED_SUN_MATCHER

    @app.command("fly")
    @user_errors
    def fly_cmd(
        site: Optional[Path] = typer.Option(None, "--site", help="Site folder (site.json); default: the built-in "
                                            "synthetic site."),
        map_path: Optional[Path] = typer.Option(None, "--map", help="Georeferenced map GeoTIFF in the site's CRS "
                                                "(e.g. maps/NAME.tif of `render`); default: render the site's whole "
                                                "map into OUT/map/ (imaged at --map-lmst or --map-sun)."),
        out_dir: Path = typer.Option(Path("fly"), "--out", help="Output folder: one flight, resumable."),
        plan: Optional[Path] = typer.Option(None, "--plan", help="Flight plan JSON: {\"waypoints\": [{\"x\", \"y\", "
                                            "\"altitude_m\"}, ...]}, x/y in metres of the map's CRS, altitude in "
                                            "metres above ground (10-500; 64-200 tested); default: a generated "
                                            "traverse of --length at --altitude."),
        length: float = typer.Option(2000.0, "--length", help="Length of the generated traverse, metres."),
        altitude: float = typer.Option(100.0, "--altitude", help="Altitude above ground of the generated traverse, "
                                       "metres (10-500 accepted; 64-200 is the tested range)."),
        speed: float = typer.Option(5.0, "--speed", help="Ground speed, metres per second."),
        date: Optional[str] = typer.Option(None, "--date", help="Earth date of the flight (UTC), YYYY-MM-DD; "
                                           "default 2031-05-10."),
        lmst: Optional[str] = typer.Option(None, "--lmst", help="Local mean solar time at take-off, HH:MM[:SS] (Mars "
                                           "hours) at the site's centre, default 09:00; the Mars24 sun moves with "
                                           "the flight time."),
        sun: Optional[str] = typer.Option(None, "--sun", help="A fixed flight sun EL,AZ in degrees (elevation above "
                                          "the horizon, azimuth clockwise from north) instead of --date/--lmst."),
        map_lmst: str = typer.Option("15:00", "--map-lmst", help="Without --map: the rendered map is imaged at this "
                                     "LMST (HH:MM[:SS]) on --date."),
        map_sun: Optional[str] = typer.Option(None, "--map-sun", help="The map's sun EL,AZ in degrees (elevation, "
                                              "azimuth clockwise from north): without --map the rendered map's, instead "
                                              "of --map-lmst; with --map the given map's, over its metadata (for --relight)."),
        az_convention: str = typer.Option("compass", "--az-convention",
                                          help=az_convention_help("the AZ of --sun and --map-sun is")),
        fix_every: float = typer.Option(100.0, "--fix-every", help="Distance flown between map-based fixes, metres."),
        matcher: str = typer.Option(MOVED_SUN_MATCHER, "--matcher", help=f"Matcher of the fixes: one of "
                                    f"{', '.join(MATCHERS)}; default {MOVED_SUN_MATCHER}, localize's choice once the "
                                    "sun has moved (sift is 4-5x faster and right at the map's own sun only)."),
        weights: Optional[Path] = typer.Option(None, "--weights", help="A loftr/geoloftr checkpoint for the fixes "
                                               "(default: the shipped one; with --relight the one trained on relit "
                                               "maps)."),
        relight: bool = typer.Option(True, "--relight/--no-relight", help="Re-shade each fix's search area from the "
                                     "map's sun to the flight's before matching (localize's advice when the flight's "
                                     "sun is known)."),
        vio_drift: float = typer.Option(0.02, "--vio-drift", help="VIO horizontal error per distance flown, a "
                                        "fraction (0.02 = 2 %: 2 m per 100 m), from scale and heading errors."),
        prior_sigma: float = typer.Option(3.0, "--prior-sigma", help="Half-side of each fix's search box, in "
                                          "standard deviations of the filter's predicted position (number)."),
        whole_map_fixes: int = typer.Option(1, "--whole-map-fixes", help="Localize the first N fixes over the whole "
                                            "map too (no position prior), to report the time beside the prior's."),
        imu_tilt_sigma: Optional[float] = typer.Option(None, "--imu-tilt-sigma", help="Give each fix's PnP the IMU's "
                                                       "attitude (true pitch and roll plus this error, degrees, 1 "
                                                       "sigma per axis; localize --tilt-prior); default: PnP "
                                                       "without it."),
        seed: int = typer.Option(0, "--seed", help="Random seed of the plan, VIO errors and attitude (integer)."),
        size: str = typer.Option("640x480", "--size", help="Observation size WIDTHxHEIGHT, pixels (the MARTIAN "
                                 "camera's field of view: 32 mm lens, 80 mm sensor)."),
        engine: str = typer.Option("cycles", "--engine", help=ENGINE_HELP),
        device: str = typer.Option("auto", "--device", help=DEVICE_HELP),
        samples: int = typer.Option(16, "--samples", help="Cycles samples per pixel (observations and map)."),
    ):
        """Fly a simulated helicopter over a site: VIO drifts, every --fix-every metres the nadir view is
        rendered and localized on the map with the filter's prior, and a gated Kalman update fuses it.
        Writes trajectory.csv, tracks.geojson, error_vs_distance.png, tracks.png, summary.md/json into --out;
        a rerun resumes. With no options: the built-in site, its map rendered at 15:00 LMST, a 2 km flight."""
        from dataclasses import replace

        from martian_cli.blender import RenderSettings
        from martian_cli.frames import PinholeCamera
        from mbl.fly import FlyConfig, VioConfig, fly

        w, h = parse_size(size, "--size")
        if sun is not None and (date is not None or lmst is not None):
            raise UserError("give the flight's sun either as --sun EL,AZ or as --date/--lmst, not both")
        base = FlyConfig()
        cfg = replace(base, length_m=length, altitude_m=altitude, speed_m_s=speed, fix_every_m=fix_every,
                      date=date or base.date, lmst=lmst or base.lmst, sun=parse_sun(sun, "--sun", az_convention),
                      map_lmst=map_lmst, map_sun=parse_sun(map_sun, "--map-sun", az_convention), matcher=matcher,
                      weights=None if weights is None else str(weights), relight=relight,
                      prior_sigmas=prior_sigma, seed=seed, camera=PinholeCamera.from_lens(w, h, 32.0, 80.0),
                      render=RenderSettings(engine=engine, device=device, samples=samples),
                      vio=replace(VioConfig(), drift=vio_drift), whole_map_fixes=whole_map_fixes,
                      imu_tilt_sigma_deg=imu_tilt_sigma)
        s = fly(out_dir, site=site, map_path=map_path, plan=plan, config=cfg)
        out.print(f"{s['distance_m']:.0f} m flown: VIO-only {s['vio_final_error_m']:.1f} m off at the end, fused "
                  f"{s['fused_final_error_m']:.2f} m (p95 {s['fused_p95_error_m']:.2f} m); fixes accepted "
                  f"{s['fixes_accepted']}, rejected {s['fixes_rejected']}, wrong accepted {s['wrong_fixes_accepted']}; "
                  f"{out_dir}/summary.md", highlight=False, soft_wrap=True)
