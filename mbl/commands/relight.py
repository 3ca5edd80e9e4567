"""`mars-mbl relight`: re-shade a map to the flight's sun from its DTM (martian_cli.relight)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer

from martian_cli.relight_config import NAIVE, RelightConfig
from martian_cli.relight_files import relight_geotiff

from .common import az_convention_help, console, out, parse_sun, user_errors


def register(app: typer.Typer) -> None:
    @app.command("relight")
    @user_errors
    def relight_cmd(
        map_path: Path = typer.Argument(..., metavar="MAP.tif", help="Map GeoTIFF (grayscale, e.g. a site's ortho.tif or maps/<name>.tif)."),
        dtm: Path = typer.Option(..., help="DTM GeoTIFF (float32 metres, NaN no-data) in the map's CRS, covering the map."),
        out_path: Path = typer.Option(..., "--out", help="Relit map to write (.tif; the map's grid, CRS and dtype)."),
        map_sun: str = typer.Option(None, help="The map's acquisition sun EL,AZ in degrees (elevation above the horizon, "
                                               "azimuth clockwise from north). Default: from the map's metadata "
                                               "(<map>.json, site.json baked_sun, or a HiRISE .LBL)."),
        query_sun: str = typer.Option(None, help="The flight's sun EL,AZ in degrees (elevation, azimuth clockwise from north)."),
        az_convention: str = typer.Option("compass", "--az-convention",
                                          help=az_convention_help("the AZ of --map-sun and --query-sun is")),
        utc: str = typer.Option(None, help="Flight time as a UTC instant, ISO 8601 (e.g. 2031-05-10T12:00:00Z), instead of --query-sun."),
        date: str = typer.Option(None, help="Flight's Earth date YYYY-MM-DD (UTC); use with --lmst."),
        lmst: str = typer.Option(None, help="Flight's local mean solar time HH:MM[:SS] (Mars hours); use with --date."),
        lat: float = typer.Option(None, help="Site latitude for --utc/--lmst, planetocentric degrees north (default: the map's centre)."),
        lon: float = typer.Option(None, help="Site longitude for --utc/--lmst, degrees east (default: the map's centre)."),
        confidence: Path = typer.Option(None, help="Confidence raster to write (float32 0..1, .tif). Default: <out>_confidence.tif."),
        model: str = typer.Option("lambert", help="Shading law: lambert or lommel_seeliger (unitless)."),
        sky: float = typer.Option(RelightConfig.sky, help="Sky light as a fraction of a sun facing the surface (unitless, 0..1)."),
        naive: bool = typer.Option(False, "--naive", help="The plain ratio map * shading(query sun) / shading(map sun), for comparison."),
    ):
        """Relight a map to the flight's sun from its DTM, with a confidence raster beside it.

        The robust method of docs/relight.md (shadows filled and cast, fine shading relit); --naive: the plain ratio.
        """
        config = replace(NAIVE if naive else RelightConfig(), model=model, sky=sky)
        with console.status("relighting"):
            summary = relight_geotiff(map_path, dtm, out_path, map_sun=parse_sun(map_sun, "--map-sun", az_convention),
                                      target_sun=parse_sun(query_sun, "--query-sun", az_convention), utc=utc, date=date,
                                      lmst=lmst, lat=lat, lon=lon, confidence_path=confidence, config=config)
        ms, ts = summary["map_sun"], summary["target_sun"]
        when = f" ({summary['when']['utc']}, LMST {summary['when']['lmst']})" if summary["when"] else ""
        out.print(f"relit {summary['size_px'][0]}x{summary['size_px'][1]} px at {summary['res_m']:.3f} m/px from sun "
                  f"EL {ms[0]:.1f} AZ {ms[1]:.1f} to EL {ts[0]:.1f} AZ {ts[1]:.1f} deg{when} in "
                  f"{summary['seconds']:.1f} s", highlight=False)
        out.print(f"  {summary['out']}\n  {summary['confidence']}  (confidence > 0.5 on "
                  f"{100 * summary['confident_fraction']:.0f}% of the map)", highlight=False)
