"""`mars-mbl bench accuracy | speed | render | merge`: the paper's experiments, matcher and render
runtime, tables and plots."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from martian_cli.errors import UserError
from martian_cli.fileio import check_writable

from .common import console, out, parse_floats, parse_size, user_errors


def _csv(text: str | None) -> list[str] | None:
    return None if text is None else [v.strip() for v in text.split(",") if v.strip()]


def _pairs(items: list[str], option: str = "--weights", form: str = "MATCHER=CHECKPOINT",
           example: str = "geoloftr=ckpt.pt") -> dict[str, str]:
    pairs = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise UserError(f"{option} {item!r}: expected {form}, e.g. {example}")
        if name.strip() in pairs:  # the second would silently replace the first
            raise UserError(f"{option} {name.strip()!r} is given twice; give each a label of its own")
        pairs[name.strip()] = path.strip()
    return pairs


def _check_threads(threads: int | None) -> None:
    if threads is not None and threads < 1:
        raise UserError(f"--threads {threads}: need at least 1 (a count of CPU threads), or leave it out for "
                        "PyTorch's default")


def register(app: typer.Typer) -> None:
    from mbl.bench.experiments import EXPERIMENTS, PROTOCOLS
    from mbl.matchers import MATCHERS

    bench = typer.Typer(help="Benchmarks: the paper's accuracy experiments (`accuracy`), matcher runtime "
                        "(`speed`), checkpoints on held-out triplets (`val`), matchers under a moved sun on "
                        "triplets (`sun-val`), render speed (`render`), pose acceptance calibrated from accuracy "
                        "rows (`accept`), merging shards (`merge`).", no_args_is_help=True)
    app.add_typer(bench, name="bench")

    @bench.command("accuracy")
    @user_errors
    def accuracy_cmd(
        experiment: str = typer.Option(..., "--experiment", help=f"One of {', '.join(EXPERIMENTS)}. Azimuths in "
                                       "the definitions are the paper's (counterclockwise from east)."),
        matchers: Optional[str] = typer.Option(None, "--matchers", help=f"Comma-separated, from {', '.join(MATCHERS)}, "
                                               "each also as NAME+relight (the map relit to the query's sun first, "
                                               "e.g. sift+relight) or NAME+sfs+relight (relit from the DTM refined "
                                               "from the map by `mars-mbl sfs`), and any of these with +tilt last (PnP "
                                               "given the camera's attitude, truth plus 0.2 deg of IMU noise: "
                                               "`localize --tilt-prior`); default: every plain one that can run here "
                                               "(loftr/geoloftr need weights)."),
        weights: List[str] = typer.Option([], "--weights", help="MATCHER=CHECKPOINT for loftr/geoloftr (repeat the "
                                          "option for both; it serves NAME+relight too); default: the shipped "
                                          "checkpoint."),
        queries: Optional[int] = typer.Option(None, "--queries", help="Queries per condition (a count); default: "
                                              + ", ".join(f"{k} {p.queries}" for k, p in PROTOCOLS.items()) + "."),
        protocol: str = typer.Option("small", "--protocol", help="small: 576 m site, 4 queries, 40-50 min per "
                                     "experiment with every default matcher on 2 CPU cores; paper: 2048 m site, the paper's 500 queries per "
                                     "condition, each with a whole 1 km^2 search area, for a bigger machine (shard it)."),
        conditions: Optional[str] = typer.Option(None, "--conditions", help="Comma-separated condition keys (e.g. "
                                                 "el2,el40 or az0,az180); default: all."),
        site_seed: Optional[int] = typer.Option(None, "--site-seed", help="Seed of the synthetic benchmark site "
                                                "(100 or more: lower seeds are for training and the default site); "
                                                "default: 100. Another site is another --out."),
        shard: Optional[str] = typer.Option(None, "--shard", help="K/N (0-based) or auto (SLURM/Kubernetes index): "
                                            "run the K-th of N blocks; then `mars-mbl bench merge`."),
        render_only: bool = typer.Option(False, "--render-only", help="Only render this shard's share of the maps "
                                         "and queries (run it for every shard first to render nothing twice)."),
        threads: Optional[int] = typer.Option(None, "--threads", help="PyTorch CPU threads (a count); default: "
                                              "PyTorch's."),
        out_dir: Path = typer.Option(Path("results"), "--out", help="Results folder: OUT/EXPERIMENT/ (errors.csv, "
                                     "summary.md, PNGs), renders cached in OUT/renders/."),
    ):
        """Run (or resume) one experiment: render what it needs, localize every query with every matcher."""
        _check_threads(threads)
        check_writable(out_dir, "--out", folder=True)
        from mbl.bench.accuracy import run_accuracy

        res = run_accuracy(experiment, out_dir, matchers=_csv(matchers), weights=_pairs(weights), queries=queries,
                           protocol=protocol, conditions=_csv(conditions), shard=shard, render_only=render_only,
                           protocol_overrides={"site_seed": site_seed}, threads=threads)
        if render_only:
            console.print(f"rendered {res['rendered']} items into {res['folder']}", highlight=False)
        elif res["report"] is None:
            console.print(f"{res['rows']} new rows in {res['folder']}/rows; when every shard is done run "
                          f"`mars-mbl bench merge {res['folder']}`", highlight=False)
        else:
            rep = res["report"]
            out.print(Path(rep["summary"]).read_text(), highlight=False, markup=False)
            console.print(f"wrote {rep['summary']}, {rep['errors']} ({rep['rows']} of {rep['expected_rows']} rows) "
                          f"and {len(rep['plots'])} plots", highlight=False)

    @bench.command("speed")
    @user_errors
    def speed_cmd(
        configs: str = typer.Option("full", "--configs", help="Comma-separated model configs (full: the paper's "
                                    "sizes; compact: the CPU ResNet; aliked and aliked-tuned: the shipped plain and "
                                    "relit weights' pretrained ALIKED branch; aliked-relief, aliked-sunlit: pretrained depth branches; tiny: tests)."),
        size: str = typer.Option("640x480", "--size", help="Query and resized window size WIDTHxHEIGHT, pixels."),
        repeats: int = typer.Option(5, "--repeats", help="Timed runs per measurement (a count); the median is "
                                    "reported."),
        warmup: int = typer.Option(1, "--warmup", help="Untimed runs first (a count)."),
        grid_repeats: int = typer.Option(1, "--grid-repeats", help="Timed runs of the whole window grid (a count; "
                                         "0 skips it)."),
        naive_grid: bool = typer.Option(True, "--naive-grid/--no-naive-grid", help="Also time one naive forward "
                                        "call per window over the grid (the slowest part on a CPU)."),
        search_size: float = typer.Option(1000.0, "--search-size", help="Side of the square search area whose "
                                          "windows make the grid, metres."),
        device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
        weights: List[str] = typer.Option([], "--weights", help="loftr=CKPT and/or geoloftr=CKPT: time trained "
                                          "checkpoints instead of random weights."),
        threads: Optional[int] = typer.Option(None, "--threads", help="PyTorch CPU threads (a count)."),
        out_dir: Path = typer.Option(Path("results/speed"), "--out", help="Folder for speed.json and speed.md."),
    ):
        """Time LoFTR and Geo-LoFTR per window and per query (naive vs cached map side), with peak memory."""
        _check_threads(threads)
        check_writable(out_dir, "--out", folder=True)
        from mbl.bench.speed import SpeedConfig, run_speed

        cfg = SpeedConfig(configs=tuple(_csv(configs) or ()), size=parse_size(size, "--size", 8), repeats=repeats,
                          warmup=warmup, grid_repeats=grid_repeats, naive_grid=naive_grid, device=device,
                          search_size_m=search_size, weights=_pairs(weights))
        run_speed(out_dir, cfg, threads=threads)
        out.print((out_dir / "speed.md").read_text(), highlight=False, markup=False)
        console.print(f"wrote {out_dir / 'speed.json'} and {out_dir / 'speed.md'}", highlight=False)

    @bench.command("val")
    @user_errors
    def val_cmd(
        weights: List[str] = typer.Option(..., "--weights", help="NAME=CHECKPOINT, repeated: our checkpoints "
                                          "(loftr or geoloftr) to score."),
        triplets: List[str] = typer.Option(..., "--triplets", help="NAME=FOLDER, repeated: triplet folders from "
                                           "`make-triplets` (their held-out split is scored)."),
        val_max: int = typer.Option(200, "--val-max", help="Held-out triplets per folder at most (a count), "
                                    "spread as `train` picks them."),
        threads: Optional[int] = typer.Option(None, "--threads", help="PyTorch CPU threads (a count)."),
        out_dir: Path = typer.Option(Path("results/val"), "--out", help="Folder for val.json and val.md."),
    ):
        """Score checkpoints on the held-out triplets of triplet folders: match precision at 1 and 3 px, as
        `train` validates."""
        _check_threads(threads)
        from mbl.bench.val import run_val

        if val_max < 1:
            raise UserError(f"--val-max {val_max}: need at least 1")
        check_writable(out_dir, "--out", folder=True)
        run_val(_pairs(weights, "--weights", "NAME=CHECKPOINT", "relit=runs/geo/best.pt"),
                _pairs(triplets, "--triplets", "NAME=FOLDER", "plain=triplets/"), out_dir, val_max=val_max,
                threads=threads)
        out.print((out_dir / "val.md").read_text(), highlight=False, markup=False)
        console.print(f"wrote {out_dir / 'val.json'} and {out_dir / 'val.md'}", highlight=False)

    @bench.command("sun-val")
    @user_errors
    def sun_val_cmd(
        triplets: Path = typer.Option(..., "--triplets", help="Triplets of a benchmark site (seed 100+) from "
                                      "`make-triplets` (configs/bench_val_dataset.toml renders); all are scored."),
        relit: Optional[Path] = typer.Option(None, "--relit", help="The same triplets made with --relight: every "
                                             "matcher also runs as NAME+relight on them."),
        matcher: List[str] = typer.Option([], "--matcher", help="A registry matcher (geoloftr, loftr, sift, disk-lg, "
                                          "aliked-lg), repeated; shipped weights for loftr/geoloftr."),
        checkpoint: List[str] = typer.Option([], "--checkpoint", help="LABEL=KIND:CKPT, repeated: a loftr/geoloftr "
                                             "checkpoint scored as LABEL (e.g. geo-new=geoloftr:runs/geo/best.pt); a Geo-LoFTR trained with "
                                             "--depth-input truth is fed the windows' true-surface depth."),
        max_pairs: Optional[int] = typer.Option(None, "--max-pairs", help="Score at most this many triplets "
                                                "(a count), spread over the folder. Default: all."),
        threads: Optional[int] = typer.Option(None, "--threads", help="PyTorch CPU threads (a count, >= 1)."),
        out_dir: Path = typer.Option(Path("results/sun-val"), "--out", help="Folder for sun_val.json/.md/.png."),
    ):
        """Match precision at 1 and 3 px of every matcher on the same held-out triplets, binned by the sun
        change between query and map (|dAZ| in 45 deg bins, map elevation): a cheap ranking under a moved sun."""
        from mbl.bench.sunval import run_sun_val
        from mbl.matchers import LEARNED, MATCHERS

        if threads is not None:
            if threads < 1:
                raise UserError(f"--threads {threads}: need at least 1")
            import torch

            torch.set_num_threads(threads)
        if max_pairs is not None and max_pairs < 1:
            raise UserError(f"--max-pairs {max_pairs}: need at least 1")
        check_writable(out_dir, "--out", folder=True)
        named: dict[str, tuple[str, str | None]] = {}
        for name in matcher:
            if name not in MATCHERS:
                raise UserError(f"--matcher {name!r}: unknown; choose from {', '.join(MATCHERS)}")
            named[name] = (name, None)
        for label, spec in _pairs(checkpoint, "--checkpoint", "LABEL=KIND:CKPT", "geo=geoloftr:best.pt").items():
            kind, _, path = spec.partition(":")
            if kind not in LEARNED or not path:
                raise UserError(f"--checkpoint {label}={spec}: expected LABEL=KIND:CKPT with KIND loftr or geoloftr")
            named[label] = (kind, path)
        run_sun_val(triplets, out_dir, named, relit=relit, max_pairs=max_pairs)
        out.print((out_dir / "sun_val.md").read_text(), highlight=False, markup=False)
        console.print(f"wrote {out_dir}/sun_val.json, sun_val.md and sun_val.png", highlight=False)

    @bench.command("render")
    @user_errors
    def render_cmd(
        site: Optional[Path] = typer.Option(None, "--site", help="Site folder; default: the built-in site."),
        samples: int = typer.Option(16, "--samples", help="Cycles samples per pixel (a count)."),
        device: str = typer.Option("auto", "--device", help="auto, cpu or gpu."),
        frames: int = typer.Option(3, "--frames", help="Observations timed after one warm-up (a count)."),
        map_px: int = typer.Option(1024, "--map-px", help="Side of the timed central map region, pixels (at most "
                                   "the site's ortho)."),
        size: str = typer.Option("640x480", "--size", help="Observation size WIDTHxHEIGHT, pixels (the MARTIAN "
                                 "lens: 32 mm on an 80 mm sensor)."),
        altitude: str = typer.Option("64,120", "--altitude", help="Observation altitudes LOW,HIGH above ground, "
                                     "metres."),
        out_dir: Path = typer.Option(Path("results/render"), "--out", help="Folder for render_speed.json."),
    ):
        """Time MARTIAN renders here: observations per minute and map megapixels per minute, with CPU time
        and load average."""
        from mbl.bench.render_speed import run_render_speed, summary_lines

        check_writable(out_dir, "--out", folder=True)
        res = run_render_speed(out_dir, site=site, samples=samples, device=device, frames=frames, map_px=map_px,
                               size=parse_size(size, "--size"), altitude_m=parse_floats(altitude, 2, "--altitude"))
        for line in summary_lines(res):
            out.print(line, highlight=False, soft_wrap=True)
        console.print(f"wrote {out_dir / 'render_speed.json'}", highlight=False)

    @bench.command("accept")
    @user_errors
    def accept_cmd(
        folders: List[Path] = typer.Argument(..., help="bench accuracy results folders (OUT/EXPERIMENT) whose rows "
                                             "carry poses and evidence; benchmark sites under changed suns."),
        out_dir: Path = typer.Option(Path("results/accept"), "--out", help="Folder for accept.json/.md/.png."),
        install: bool = typer.Option(False, "--install", help="Also replace the calibration localize uses "
                                     "(mbl/acceptance.json) with this one."),
        check: bool = typer.Option(False, "--check", help="Fit nothing: judge the rows by the installed calibration "
                                   "and write accept-check.json/.md: per matcher the share of ok poses more than "
                                   "5 m off and its 95% upper bound (out of sample where the calibration was not "
                                   "fitted on these folders)."),
        level: str = typer.Option("default", "--level", help="With --check: the acceptance level to judge at "
                                  "(strict, default, permissive: at most 0.1% / 1% / 5% of ok poses wrong)."),
    ):
        """Calibrate pose acceptance: a confidence model of the evidence, and per matcher the threshold at
        which at most 0.1% / 1% / 5% (strict / default / permissive) of the poses marked ok are > 5 m off.
        With --check, test the installed calibration on new rows instead."""
        from mbl.acceptance import ACCEPT_LEVELS
        from mbl.bench.accept import check_accept, run_accept

        for f in folders:
            if f.resolve() == out_dir.resolve():
                raise UserError(f"--out {out_dir} is one of the rows folders; choose another folder")
        if check and install:
            raise UserError("--check fits no calibration to --install; drop one of them")
        if level not in ACCEPT_LEVELS:
            raise UserError(f"--level {level!r}: choose one of {', '.join(ACCEPT_LEVELS)}")
        if not check and level != "default":
            raise UserError("--level applies to --check only (a calibration fits every level); add --check or drop --level")
        check_writable(out_dir, "--out", folder=True)
        if check:
            res = check_accept(folders, out_dir, level)
            out.print(res["report"], highlight=False, markup=False)
            console.print(f"wrote {out_dir}/accept-check.json and accept-check.md", highlight=False)
            return
        run_accept(folders, out_dir, install=install)
        out.print((out_dir / "accept.md").read_text(), highlight=False, markup=False)
        console.print(f"wrote {out_dir}/accept.json, accept.md and accept.png" +
                      (" and installed the calibration" if install else ""), highlight=False)

    @bench.command("merge")
    @user_errors
    def merge_cmd(
        folders: List[Path] = typer.Argument(..., help="Results folders of one experiment (OUT/EXPERIMENT), e.g. "
                                             "the shards' copies."),
        into: Optional[Path] = typer.Option(None, "--into", help="Folder to merge into; default: the first."),
    ):
        """Merge shards' rows of one experiment and configuration, then write errors.csv, summary.md, plots."""
        from mbl.bench.merge import merge_results

        if into is not None:
            check_writable(into, "--into", folder=True)
        rep = merge_results(folders, into)
        console.print(f"wrote {rep['summary']}, {rep['errors']} ({rep['rows']} of {rep['expected_rows']} rows) and "
                      f"{len(rep['plots'])} plots", highlight=False)
