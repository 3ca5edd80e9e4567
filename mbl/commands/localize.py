"""`mars-mbl localize`: register one query image to a georeferenced map and print/write the pose."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Optional

import typer

from martian_cli.errors import UserError
from martian_cli.fileio import check_writable

from .common import az_convention_help, console, parse_floats, parse_sun, user_errors


def register(app: typer.Typer) -> None:
    from mbl.localize.config import CONFIGS
    from mbl.matchers import MATCHERS, MOVED_SUN_MATCHER, default_matcher

    default = default_matcher()
    default_note = (f"{default}: the cheapest matcher that is right at the map's own sun; once the sun has moved "
                    f"use {MOVED_SUN_MATCHER} with --relight, which leads the moved-sun benchmarks at several "
                    "times the time (docs/results.md)")

    @app.command("localize")
    @user_errors(interrupted="interrupted; nothing was written (a --cache keeps the map features made so far)")
    def localize_cmd(
        query: Path = typer.Argument(..., help="Query image: PNG, TIFF or JPEG, 8 or 16 bits (a 10- or 12-bit camera in a 16-bit file is read as such); colour is averaged to grey."),
        map_path: Path = typer.Option(..., "--map", help="Georeferenced grayscale map GeoTIFF (e.g. maps/NAME.tif)."),
        dtm: Optional[Path] = typer.Option(None, "--dtm", help="Elevation GeoTIFF in metres, same CRS, any "
                                           "resolution; default: the map's NAME_depth.tif with z_top from NAME.json."),
        camera: Optional[Path] = typer.Option(None, "--camera", help="Camera JSON (pinhole intrinsics in pixels, or a "
                                              "render sidecar with a camera block); default: QUERY.json."),
        prior: Optional[str] = typer.Option(None, "--prior", help="Position prior X,Y[,Z] in metres of the map's "
                                            "CRS (Z is recorded only); default: search the whole map."),
        search_size: Optional[float] = typer.Option(None, "--search-size", help="Side of the square search area "
                                                    "around the prior, metres (default 1000, or --config's)."),
        prior_sigma: Optional[str] = typer.Option(None, "--prior-sigma", help="Prior standard deviations SX,SY in "
                                                  "metres: search their 3-sigma box instead of --search-size."),
        yaw_prior: Optional[float] = typer.Option(None, "--yaw-prior", help="Query heading prior, degrees clockwise "
                                                  "from north of the image top: the query is turned north-up "
                                                  "before matching. Every matcher but sift needs it (within "
                                                  "about 10 deg) unless the query is already north-up."),
        tilt_prior: Optional[str] = typer.Option(None, "--tilt-prior", help="Camera attitude PITCH,ROLL in degrees "
                                                 "from the vehicle's IMU (pitch: optical axis tilted from nadir "
                                                 "towards the image top; roll about the axis; 0,0 is nadir, as a "
                                                 "query JSON's pitch_deg/roll_deg): PnP then knows the gravity "
                                                 "direction, which finds poses among far more wrong matches."),
        tilt_sigma: Optional[float] = typer.Option(None, "--tilt-sigma", help="Accuracy (1 sigma) of --tilt-prior "
                                                   "in degrees (default 0.5, or --config's)."),
        dtm_sigma: Optional[float] = typer.Option(None, "--dtm-sigma", help="The DTM's vertical error, metres (1 "
                                                  "sigma, at the footprint's scale), carried into the position "
                                                  "covariance, and so into the acceptance's cap on a 6-DoF pose's "
                                                  "uncertainty (with --tilt-prior it is reported, not capped): give "
                                                  "it for a DTM worse than a clean HiRISE product (default 0: not "
                                                  "modelled, as the acceptance was calibrated)."),
        accept: Optional[str] = typer.Option(None, "--accept", help="How sure a pose must be to be marked ok: "
                                             "strict, default or permissive (at most 0.1% / 1% / 5% of ok poses "
                                             "more than 5 m off on the benchmark; docs/results.md); default: "
                                             "default, or --config's."),
        config: Optional[str] = typer.Option(None, "--config", help="Pipeline settings: a named configuration ("
                                             f"{', '.join(CONFIGS)}) or a TOML file of LocalizeConfig's fields "
                                             "(the `config` block of a pose JSON); the flags above override it."),
        matcher: str = typer.Option(default, "--matcher", help=f"One of {', '.join(MATCHERS)}; default "
                                    f"{default_note}."),
        weights: Optional[Path] = typer.Option(None, "--weights", help="Checkpoint file for loftr/geoloftr "
                                               "(default: the shipped one; with --relight the one trained on relit maps)."),
        out_path: Optional[Path] = typer.Option(None, "--out", help="Write the pose JSON here (default: print "
                                                "it on stdout)."),
        viz: Optional[Path] = typer.Option(None, "--viz", help="Write a PNG of the matches (inliers green) and "
                                           "the query footprint, when there are matches."),
        cache: Optional[Path] = typer.Option(None, "--cache", help="Folder for map-window features (and relit "
                                             "search areas), reused by later runs on the same map and matcher."),
        relight: bool = typer.Option(False, "--relight", help="Re-shade the search area (plus a margin) from the "
                                     "elevation to the flight's sun before matching (docs/relight.md); any matcher."),
        map_sun: Optional[str] = typer.Option(None, "--map-sun", help="With --relight: the map's sun EL,AZ in degrees "
                                              "(elevation above the horizon, azimuth clockwise from north); default: "
                                              "the map's metadata (NAME.json, site.json baked_sun, a HiRISE .LBL)."),
        query_sun: Optional[str] = typer.Option(None, "--query-sun", help="With --relight, or for Geo-LoFTR weights "
                                                "that shade the DTM by it: the flight's sun EL,AZ in degrees "
                                                "(elevation, azimuth clockwise from north); default: from --utc or "
                                                "--date/--lmst, else the sun block of QUERY.json."),
        az_convention: str = typer.Option("compass", "--az-convention",
                                          help=az_convention_help("the AZ of --map-sun and --query-sun is")),
        utc: Optional[str] = typer.Option(None, "--utc", help="With --relight (or such weights): flight "
                                          "time, UTC ISO 8601 (e.g. 2031-05-10T12:00:00Z); Mars24 sun at the map's "
                                          "centre."),
        date: Optional[str] = typer.Option(None, "--date", help="With --relight (or such weights): "
                                           "flight's Earth date YYYY-MM-DD (UTC); use with --lmst."),
        lmst: Optional[str] = typer.Option(None, "--lmst", help="With --relight (or such weights): "
                                           "flight's local mean solar time HH:MM[:SS] (Mars hours) at the map's "
                                           "centre; use with --date."),
    ):
        """Localize a query image on a map: pose (centre, rotation, lat/lon) in the map's CRS, in JSON.

        Exit 0 with status "ok" or "failed" (with its reason); exit 2 on bad input.
        """
        from mbl.localize import LocalizeConfig, load_config, localize

        if tilt_sigma is not None and tilt_prior is None:
            raise UserError("--tilt-sigma is the accuracy of --tilt-prior: give the attitude too (--tilt-prior PITCH,ROLL)")
        if prior is None and search_size is not None:  # (--prior-sigma alone: mbl.search.search_area refuses it)
            raise UserError("--search-size sizes the search area around --prior: give --prior X,Y too (without a "
                            "prior the whole map is searched)")
        if search_size is not None and prior_sigma is not None:
            raise UserError("give the search area either as --search-size or as --prior-sigma (its 3-sigma box), "
                            "not both")
        cfg = LocalizeConfig() if config is None else load_config(config)
        if cache is not None:
            check_writable(cache, "--cache", folder=True)
        if dtm_sigma is not None and not (math.isfinite(dtm_sigma) and dtm_sigma >= 0):
            raise UserError(f"--dtm-sigma {dtm_sigma}: the DTM's vertical error must be a number of metres >= 0")
        flags = {"search_size_m": search_size, "accept": accept, "tilt_prior_sigma_deg": tilt_sigma,
                 "dtm_sigma_m": dtm_sigma}
        cfg = replace(cfg, **{k: v for k, v in flags.items() if v is not None})
        when = {k: v for k, v in (("utc", utc), ("date", date), ("lmst", lmst)) if v is not None}
        sun = parse_sun(query_sun, "--query-sun", az_convention)
        if sun is not None and when:
            raise UserError("give the flight's sun either as --query-sun EL,AZ or as a time (--utc, or --date with "
                            "--lmst), not both")
        result = localize(
            query, map_path, dtm=dtm, camera=camera, prior=parse_floats(prior, (2, 3), "--prior"),
            prior_sigma=parse_floats(prior_sigma, 2, "--prior-sigma"), yaw_prior_deg=yaw_prior,
            tilt_prior_deg=parse_floats(tilt_prior, 2, "--tilt-prior"),
            matcher=matcher, weights=weights, cache=cache, config=cfg,
            out=out_path, viz=viz, progress=True, relight=relight, map_sun=parse_sun(map_sun, "--map-sun", az_convention),
            query_sun=sun if sun is not None else when or None)
        if out_path is None:
            typer.echo(json.dumps(result, indent=2))
        rl = result["relight"]
        if rl["enabled"] and "relight" in result["runtime_s"]:
            ms, qs = rl["map_sun"], rl["query_sun"]
            console.print(f"relit the search area from sun EL {ms['elevation_deg']:.1f} AZ {ms['azimuth_deg']:.1f} to "
                          f"EL {qs['elevation_deg']:.1f} AZ {qs['azimuth_deg']:.1f} deg ({qs['source']}) in "
                          f"{result['runtime_s']['relight']:.1f} s (cache: {rl['cache']})", highlight=False,
                          soft_wrap=True)
        if result["status"] == "ok":
            x, y, z = result["center_world"]
            console.print(f"ok: centre ({x:.2f}, {y:.2f}, {z:.2f}) m, lat {result['lat']:.6f} lon "
                          f"{result['lon']:.6f}; {result['num_inliers']}/{result['num_matches']} inliers"
                          f"{second_look_note(result)}, {result['runtime_s']['total']:.1f} s", highlight=False,
                          soft_wrap=True)
        else:
            console.print(f"failed: {result['reason']}", highlight=False, soft_wrap=True, markup=False)
            for hint in (heading_hint(result), None if relight else moved_sun_hint(query, map_path, result)):
                if hint:
                    console.print(hint, highlight=False, soft_wrap=True, markup=False)


def second_look_note(result: dict) -> str:
    """', refined by the second look from N inliers' when the map seen from the pose gave the pose."""
    look = result.get("second_look")
    return f", refined by the second look from {look['num_inliers']}" if look and look["used"] else ""


def heading_hint(result: dict) -> str | None:
    """For a failed match (windows were matched) by a matcher that needs the query upright, given no
    heading: say so."""
    from mbl.matchers import ROTATION_INVARIANT

    if (result.get("yaw_prior_deg") is not None or result["matcher"] in ROTATION_INVARIANT
            or not result.get("windows", {}).get("matched")):
        return None
    return (f"hint: {result['matcher']} expects the query within about 10 deg of north-up; give the vehicle's "
            "heading with --yaw-prior DEG (or use --matcher sift, which finds any heading)")


MOVED_SUN_DEG = 15.0  # a sun this far from the map's changes the shadows enough to fail a plain match


def moved_sun_hint(query: Path, map_path: Path, result: dict) -> str | None:
    """For a pose that failed without --relight while the flight's sun is far from the map's (the map's
    from its metadata, the flight's as the run had it, else from the query's): what the suns were and
    what to try."""
    from mbl.localize.inputs import sun_change
    from mbl.matchers import MOVED_SUN_MATCHER, RELIT_TRAINED

    used = result.get("matcher_sun")
    change = sun_change(map_path, query, None if used is None else (used["elevation_deg"], used["azimuth_deg"]))
    if change is None or change[2] < MOVED_SUN_DEG:
        return None
    (me, ma), (qe, qa), angle = change
    # the learned matchers ship weights trained on relit windows: --relight is the change for them
    matcher = "" if result["matcher"] in RELIT_TRAINED else f" --matcher {MOVED_SUN_MATCHER}"
    tilt = "" if result.get("tilt_prior_deg") is not None else "; with the vehicle's attitude, add --tilt-prior PITCH,ROLL"
    return (f"hint: the map's sun (EL {me:.0f}, AZ {ma:.0f}) and the flight's (EL {qe:.0f}, AZ {qa:.0f}) are {angle:.0f} "
            f"deg apart: try --relight{matcher}{tilt} (docs/relight.md)")
