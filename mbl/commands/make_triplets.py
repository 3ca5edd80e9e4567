"""`mars-mbl make-triplets`: training triplets (query, map window, window depth) with ground truth."""

from __future__ import annotations

from pathlib import Path

import typer

from geoloftr.triplets import SIZE_RANGE, make_triplets
from martian_cli.errors import UserError
from martian_cli.layout import SITE_JSON

from .common import out, parse_floats, parse_size, user_errors


def _check_out(out_dir: Path) -> None:
    """Refuse an --out that another command made (the library refuses render datasets and any other
    folder too, but cannot name these)."""
    from mbl.fly.flight import FLIGHT_JSON

    if (out_dir / FLIGHT_JSON).is_file():
        raise UserError(f"--out {out_dir} is a flight folder (mars-mbl fly); give a new folder for the triplets")
    if (out_dir / SITE_JSON).is_file():
        raise UserError(f"--out {out_dir} is a site folder ({SITE_JSON}); give a new folder for the triplets")


def register(app: typer.Typer) -> None:
    @app.command("make-triplets")
    @user_errors
    def make_triplets_cmd(
        renders: list[Path] = typer.Option(None, help="Renders folder (maps/, queries/) from `mars-mbl render "
                                                      "dataset`; repeat it for several sites (queries pair with "
                                                      "maps of their own folder)."),
        out_path: Path = typer.Option(..., "--out", help="Triplets folder to write; with --inspect, the PNG file."),
        inspect: Path = typer.Option(None, help="Triplets folder: draw one triplet (query | window | depth with "
                                                "ground-truth correspondences) to --out instead of making any."),
        index: int = typer.Option(0, help="With --inspect: which triplet (0-based, manifest order)."),
        min_overlap: float = typer.Option(0.25, help="Fraction in (0, 1] of each window's ground area that the "
                                                     "query footprint must cover."),
        windows_per_query: int = typer.Option(2, help="Windows per query and map (count)."),
        size: str = typer.Option("640x480", help="Triplet image size WIDTHxHEIGHT in pixels: multiples of 8 from "
                                                 f"{SIZE_RANGE[0]} to {SIZE_RANGE[1]} per side."),
        sun_offsets: str = typer.Option(None, help="Keep (query, map) pairs whose sun offset (map minus query) lies "
                                                   "in ELMIN:ELMAX,AZMIN:AZMAX degrees; AZ bounds the absolute "
                                                   "azimuth difference, 0-180. Default: all pairs."),
        altitude_range: str = typer.Option("64,200", help="MIN,MAX metres: window ground resolutions span the "
                                                          "query's over this altitude range."),
        seed: int = typer.Option(0, help="Random seed for window placement and scale."),
        shard: str = typer.Option(None, help="K/N (0-based) to make every N-th part, or 'auto' (SLURM array, "
                                             "Kubernetes indexed Job)."),
        val_fraction: float = typer.Option(0.02, help="Fraction in [0, 1) of queries (by id) held out for validation."),
        per_file: int = typer.Option(256, help="Triplets per NPZ part file (count)."),
        maps_per_query: int = typer.Option(None, help="Pair each query with this many maps (count), spread evenly "
                                                      "over the illumination changes (|dAZ| in 45 deg bins x map "
                                                      "elevation). Default: every map the sun filter leaves."),
        relight: bool = typer.Option(False, "--relight", help="Make I_B the map window relit from the map's sun "
                                     "to the query's with the map's product DTM (what `localize --relight` "
                                     "feeds the matcher), not the map as rendered."),
        dtm: list[Path] = typer.Option(None, "--dtm", help="Elevation GeoTIFF (m, in the maps' CRS, covering them; e.g. "
                                                           "refined by `mars-mbl sfs`) that gives every map of a "
                                                           "--renders folder its depth I_C, instead of the render's "
                                                           "product depth; once per --renders folder, in order."),
    ):
        """Make training triplets from rendered maps and queries, or draw one with --inspect."""
        from geoloftr.triplet_dataset import inspect_triplet  # torch loads only when used

        if inspect is not None and renders:
            raise UserError("give either --renders (make triplets) or --inspect (draw one), not both")
        if inspect is not None:
            info = inspect_triplet(inspect, index, out_path)
            out.print(f"wrote {info['out']}: triplet {index} ({info['query']} on {info['map']}, overlap "
                      f"{info['overlap']:.2f}), {info['matches_drawn']} ground-truth matches drawn", highlight=False)
            return
        if not renders:
            raise UserError("give --renders DATASET/ to make triplets, or --inspect TRIPLETS/ to draw one")
        _check_out(out_path)
        width, height = parse_size(size, "--size")  # make_triplets checks the multiples of 8 and the range
        alt = parse_floats(altitude_range, 2, "--altitude-range")
        info = make_triplets(renders, out_path, size=(width, height), windows_per_query=windows_per_query,
                             min_overlap=min_overlap, sun_offsets=sun_offsets, altitude_range=alt, seed=seed,
                             shard=shard, val_fraction=val_fraction, per_file=per_file, relight=relight,
                             maps_per_query=maps_per_query, dtm=dtm or None)
        out.print(f"wrote {info['written']} triplets in {info['parts']} parts to {info['out']} (shard "
                  f"{info['shard']}, {info['pairs']} query-map pairs); the folder now holds "
                  f"{info['total_triplets']} triplets", highlight=False)
        why = (f"{info['not_found']} windows had no placement inside the map with the overlap and depth coverage "
               "asked for: queries near the map edge, --min-overlap too high, or --altitude-range (the ground scale "
               "windows are cut at) not covering the queries' altitudes")
        if info["total_triplets"] == 0 and info["shard"] == "0/1":  # (a shard's siblings may still add some)
            raise UserError(f"{info['out']} holds no triplets: {why}")
        if info["not_found"]:
            out.print(why, highlight=False, soft_wrap=True)
