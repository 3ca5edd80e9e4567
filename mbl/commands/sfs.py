"""`mars-mbl sfs`: refine a product DTM from the map's own shading (martian_cli.sfs, docs/sfs.md)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import typer
from rich.markup import escape

from martian_cli.sfs import SfsConfig
from martian_cli.sfs_files import sfs_geotiff

from .common import az_convention_help, console, out, parse_sun, user_errors


def register(app: typer.Typer) -> None:
    @app.command("sfs")
    @user_errors
    def sfs_cmd(
        map_path: Path = typer.Argument(..., metavar="MAP.tif", help="Map GeoTIFF (grayscale): a site's ortho.tif or maps/<name>.tif."),
        dtm: Path = typer.Option(..., help="Product DTM GeoTIFF (float32 metres, NaN no-data) in the map's CRS, covering the map."),
        out_path: Path = typer.Option(..., "--out", help="Refined elevation to write (.tif, float32 m on the map's grid); "
                                                         "<out>_confidence.tif, <out>_albedo.tif and <out>.json go beside it."),
        maps: list[Path] = typer.Option(None, "--map", help="Another map of the same site on the same grid, under another "
                                                            "sun (photometric stereo); repeat for more."),
        map_sun: list[str] = typer.Option(None, help="A map's acquisition sun EL,AZ in degrees (elevation, azimuth clockwise "
                                                     "from north): once per map, MAP.tif first, then each --map. "
                                                     "Default: each map's metadata (<map>.json, site.json, .LBL)."),
        az_convention: str = typer.Option("compass", "--az-convention", help=az_convention_help("the AZ of --map-sun is")),
        shard: str = typer.Option(None, help="K/N: solve the K-th of N shares of the tiles (0-based), or 'auto' "
                                             "(SLURM / Kubernetes); the run that finds every tile done writes the outputs."),
        model: str = typer.Option(SfsConfig.model, help="Reflectance law: lambert or lommel_seeliger (unitless)."),
        sky: float = typer.Option(SfsConfig.sky, help="Sky light as a fraction of a sun facing the surface (unitless, between 0 and 1 exclusive)."),
        iterations: int = typer.Option(SfsConfig.iterations, help="L-BFGS iterations per resolution level (count)."),
        tile_px: int = typer.Option(SfsConfig.tile_px, help="Tile core size in map pixels, at least 64 (memory and time per tile scale with it)."),
    ):
        """Shape from shading: refine the DTM from the map's shading, for relighting under a moved sun.

        Writes the refined elevation (NaN without support), a confidence raster (0..1) and an albedo raster
        (the map's brightness with the shading taken out). Resumes per tile; docs/sfs.md.
        """
        suns = [parse_sun(s, "--map-sun", az_convention) for s in map_sun] if map_sun else None
        config = replace(SfsConfig(), model=model, sky=sky, iterations=iterations, tile_px=tile_px)
        summary = sfs_geotiff(map_path, dtm, out_path, maps=maps or (), map_suns=suns, config=config, shard=shard,
                              show_progress=True, warn=lambda m: console.print(f"[yellow]warning:[/] {escape(m)}",
                                                                               highlight=False))
        if summary.get("already_done"):
            out.print(f"sfs: {summary['outputs']['elevation']} is already made from these inputs and settings; "
                      "delete it to make it again", highlight=False)
            return
        w, h = summary["size_px"]
        cost = (f", {summary['seconds_per_km2'] / 60:.1f} min/km^2 ({summary['cpu_seconds_per_km2'] / 60:.1f} CPU "
                "min/km^2)" if "seconds_per_km2" in summary else "")
        head = (f"sfs: {w}x{h} px at {summary['res_m']:.3f} m/px from {len(summary['maps'])} map(s), "
                f"{summary['tiles_solved_now']} of {summary['tiles']} tiles solved now in {summary['solve_seconds']:.0f} s{cost}")
        out.print(head, highlight=False)
        if not summary["done"]:
            console.print(f"  {summary['tiles_missing']} tiles still to solve (other shards, or rerun); the outputs are "
                          "written when every tile is done", highlight=False)
            return
        o = summary["outputs"]
        out.print(f"  {o['elevation']}  (supported on {100 * summary['supported_fraction']:.0f}% of the map)\n"
                  f"  {o['confidence']}  (confidence > 0.5 on {100 * summary['confident_fraction']:.0f}%)\n"
                  f"  {o['albedo']}\n  {o['record']}", highlight=False)
