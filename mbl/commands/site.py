"""`mars-mbl site`: make a site folder, from real HiRISE/GeoTIFF products (`import`) or procedurally (`synth`)."""

from __future__ import annotations

from pathlib import Path

import typer

from martian_cli.site_folder import Site
from martian_cli.site_import import import_site

from .common import out, parse_floats, user_errors

site_app = typer.Typer(
    help="Make a site: a DTM (float32 m, NaN no-data, ~1 m/post) and an orthoimage (~0.25 m/px) on one "
         "Mars equirectangular grid pair, plus site.json.",
    no_args_is_help=True,
)


def _print_site(site: Site) -> None:
    out.print(f"wrote site [bold]{site.name}[/] to {site.folder}  (centre {site.center_latlon[0]:.5f} N, "
              f"{site.center_latlon[1]:.5f} E)", highlight=False)
    for layer, entry in site.meta["files"].items():
        g = entry["grid"]
        out.print(f"  {entry['path']:<20} {layer:<14} {entry['role']:<8} {g['width']}x{g['height']} px at "
                  f"{g['res']:.4f} m/px", highlight=False)
    out.print(f"  {'site.json':<20} metadata", highlight=False)


@site_app.command("import")
@user_errors
def import_cmd(
    dtm: Path = typer.Option(..., help="DTM: HiRISE DTEEC/DTEED .IMG (PDS3), or a GeoTIFF of elevation in metres."),
    ortho: Path = typer.Option(..., help="Orthoimage: HiRISE *_ORTHO.JP2 with its .LBL beside it, or a GeoTIFF."),
    out_dir: Path = typer.Option(..., "--out", help="Site folder to write: new, empty, or the site this same "
                                                    "command wrote (rewritten)."),
    center: str = typer.Option(None, help="Crop centre LAT,LON: planetocentric degrees north, degrees east."),
    size: float = typer.Option(None, help="Side of the square crop in metres (needs --center, or centres on the overlap)."),
    name: str = typer.Option(None, help="Site name (default: the --out folder's name)."),
):
    """Cut a site from real products, resampled onto one consistent DTM/ortho grid pair."""
    center_latlon = parse_floats(center, 2, "--center")
    _print_site(import_site(dtm, ortho, out_dir, center_latlon=center_latlon, size_m=size, name=name))


@site_app.command("synth")
@user_errors
def synth_cmd(
    out_dir: Path = typer.Option(..., "--out", help="Site folder to write: new, empty, or the site this same "
                                                    "command wrote (rewritten)."),
    seed: int = typer.Option(0, help="Random seed; the same seed gives the same site."),
    size: float = typer.Option(512.0, help="Side of the square site in metres (whole metres, 32..2048)."),
    bake_sun: str = typer.Option(None, help="Bake acquisition shading into the ortho: EL,AZ in degrees (elevation "
                                            "above the horizon, azimuth clockwise from north). Default: pure albedo."),
    craters: float = typer.Option(1.0, help="Crater density, a multiplier of the default site's (0-10)."),
    rocks: float = typer.Option(1.0, help="Rock density, a multiplier of the default site's (0-10)."),
    sand: float = typer.Option(1.0, help="Dune-field cover, a multiplier of the default site's (0-10)."),
    relief: float = typer.Option(1.0, help="Height of the swells and ridges, a multiplier of the default site's (0-10)."),
    stereo_failures: bool = typer.Option(False, help="Give the product DTM a stereo DTM's failures: interpolated "
                                                     "patches in shadow and featureless sand, and a few metre-high "
                                                     "blunders (off: smooth noise and holes only)."),
):
    """A procedural Mars-like site (fractal relief, craters, boulders, dunes, albedo units)."""
    sun = parse_floats(bake_sun, 2, "--bake-sun")
    from martian_cli.synth import SiteStyle, synth_site  # load the generator only for this command

    style = SiteStyle(craters=craters, rocks=rocks, sand=sand, relief=relief)
    style.check()
    _print_site(synth_site(out_dir, seed=seed, size_m=size, bake_sun=sun, style=style,
                           stereo_failures=stereo_failures))


def register(app: typer.Typer) -> None:
    app.add_typer(site_app, name="site")
