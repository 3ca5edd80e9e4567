"""`mars-mbl sun`: the Mars24 sun position at a site, for a UTC instant or an Earth date plus LMST."""

from __future__ import annotations

import json
import math

import typer

from martian_cli.errors import UserError
from martian_cli.frames import AzConvention
from martian_cli.sun import format_hms, solar_irradiance_w_m2, sun_for

from .common import out, user_errors

POLE_DEG = 90.0 - 1e-9  # latitudes this close to a pole have no azimuth


def register(app: typer.Typer) -> None:
    @app.command("sun")
    @user_errors
    def sun_cmd(
        lat: float = typer.Option(..., help="Site latitude, planetocentric degrees north (-90..90)."),
        lon: float = typer.Option(..., help="Site longitude, degrees east (-360..360: 0..360 east, or negative "
                                             "for west)."),
        date: str = typer.Option(None, help="Earth date YYYY-MM-DD (UTC); use with --lmst."),
        lmst: str = typer.Option(None, help="Local mean solar time at the site, HH:MM[:SS] Mars hours; use with --date."),
        utc: str = typer.Option(None, help="UTC instant, ISO 8601 (e.g. 2031-05-10T12:00:00Z), instead of --date/--lmst."),
        az_convention: AzConvention = typer.Option(
            AzConvention.compass, case_sensitive=False,
            help="Azimuth output, degrees: 'compass' = clockwise from north (used everywhere in mars-mbl); "
                 "'martian' = the paper's renderer, counterclockwise from east (martian = 90 - compass, mod 360)."),
        as_json: bool = typer.Option(False, "--json", help="Print one JSON object (angles in degrees, times in hours)."),
    ):
        """Sun elevation and azimuth at a Mars site (Mars24), with LMST, LTST, Ls and the UTC instant.

        Azimuth is compass degrees, clockwise from north; --az-convention martian prints the paper's renderer
        convention instead, counterclockwise from east (martian = 90 - compass). For --date/--lmst the UTC
        instant is the first one at or after 00:00 UTC of that date with that LMST.
        """
        for option, value in (("--lat", lat), ("--lon", lon)):
            if not math.isfinite(value):
                raise UserError(f"{option} {value}: must be a finite number of degrees")
        if abs(lon) > 360.0:
            raise UserError(f"--lon {lon:g}: must lie in -360..360 degrees (east positive)")
        sun = sun_for(lat, lon, utc=utc, date=date, lmst=lmst)
        when = sun.utc
        # at a pole every direction is the same one (south from the north pole): no azimuth
        az = None if abs(lat) >= POLE_DEG else az_convention.from_compass(sun.azimuth_deg)
        az_words = "clockwise from north" if az_convention is AzConvention.compass else "counterclockwise from east"
        if as_json:
            typer.echo(json.dumps({
                "utc": when.isoformat().replace("+00:00", "Z"), "lat_deg": lat, "lon_east_deg": lon,
                "elevation_deg": sun.elevation_deg, "azimuth_deg": az, "az_convention": az_convention.value,
                "lmst_hours": sun.lmst_hours, "ltst_hours": sun.ltst_hours, "ls_deg": sun.ls_deg,
                "heliocentric_distance_au": sun.heliocentric_distance_au,
                "irradiance_w_m2": solar_irradiance_w_m2(when),
            }, indent=2))
            return
        out.print(f"UTC        {when.isoformat(timespec='seconds').replace('+00:00', 'Z')}", highlight=False)
        out.print(f"LMST       {format_hms(sun.lmst_hours)}   LTST {format_hms(sun.ltst_hours)}", highlight=False)
        out.print(f"Ls         {sun.ls_deg:.2f} deg   sun distance {sun.heliocentric_distance_au:.4f} AU", highlight=False)
        out.print(f"elevation  {sun.elevation_deg:.2f} deg", highlight=False)
        out.print("azimuth    undefined at a pole" if az is None else
                  f"azimuth    {az:.2f} deg ({az_convention.value}: {az_words})", highlight=False)
