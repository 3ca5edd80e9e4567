"""`mars-mbl train`: train Geo-LoFTR or LoFTR on a triplets folder (one process, or under torchrun)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import typer

from martian_cli.errors import UserError
from martian_cli.fileio import check_writable

from .common import console, out, user_errors


def _refuse_changed_settings(ctx: typer.Context, out_dir: Path, last: Path) -> None:
    """A resumed run keeps its saved settings: refuse a setting given on the command line with another
    value (saying so, not dropping the option); the same values, or options left out, are fine."""
    from geoloftr.recipe import RUNTIME_FIELDS, TrainConfig
    from geoloftr.train import read_run

    saved = read_run(last)["extra"]["train"]["config"]
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}  # what a run saved before a field
    changed = []
    for param in ctx.command.params:
        name, value = param.name, ctx.params[param.name]
        # by name: typer vendors its own click, whose ParameterSource is not click's
        given = ctx.get_parameter_source(name).name not in ("DEFAULT", "DEFAULT_MAP")
        if not given or name not in defaults or name in RUNTIME_FIELDS:
            continue
        was = saved.get(name, defaults[name])
        if (str(value) if isinstance(value, Path) else value) != was:
            changed.append((_shown(param, value), _shown(param, was)))
    if changed:
        raise UserError(f"{', '.join(now for now, _ in changed)}: the run in {out_dir} was set to "
                        f"{', '.join(was for _, was in changed)} and resumes with its saved settings; drop "
                        f"{'it' if len(changed) == 1 else 'them'}, or start a new --out with --init {last}")


def _shown(param, value) -> str:
    """An option as a command line gives it: --lr 0.0002, --no-augment, no --gate-lr (unset)."""
    if param.is_flag:
        opts = param.opts if value else param.secondary_opts
        return opts[0] if opts else f"no {param.opts[0]}"
    return f"no {param.opts[0]}" if value is None else f"{param.opts[0]} {value}"


def register(app: typer.Typer) -> None:
    @app.command("train")
    @user_errors
    def train_cmd(
        ctx: typer.Context,
        triplets: Path = typer.Option(..., "--triplets", help="Triplets folder made by `mars-mbl make-triplets`."),
        out_dir: Path = typer.Option(..., "--out", help="Run folder: last.pt, best.pt, metrics.csv (e.g. runs/NAME)."),
        model: str = typer.Option("geoloftr", "--model", help="geoloftr or loftr."),
        config: str = typer.Option("compact", "--config", help="Model config (geoloftr.config): aliked (pretrained ALIKED image branch, frozen; what ships), aliked-tuned (the same, its ALIKED blocks trained too), aliked-relief / aliked-sunlit (Geo-LoFTR: its depth branch ALIKED on the DTM shaded from three fixed lights / by the query's sun), compact (CPU ResNet), full (the paper's), tiny (tests)."),
        init: Path = typer.Option(None, "--init", help="Start from a checkpoint: public LoFTR (.ckpt), public Geo-LoFTR, or ours."),
        steps: int = typer.Option(None, "--steps", help="Optimizer steps in total (default 2000; with --resume, the run's own)."),
        batch: int = typer.Option(4, "--batch", help="Triplets per step (per process under torchrun)."),
        lr: float = typer.Option(2e-4, "--lr", help="Peak learning rate (per step, unitless)."),
        geo_lr_scale: float = typer.Option(1.0, "--geo-lr-scale", help="Multiply --lr by this for Geo-LoFTR's depth branch and mergers (e.g. 10 when they start from scratch beside an --init LoFTR)."),
        gate_lr: float = typer.Option(None, "--gate-lr", help="Peak learning rate of Geo-LoFTR's merger gates (scalars; default: the depth branch's rate). A closed gate opens by about this much per step."),
        backbone_lr_scale: float = typer.Option(1.0, "--backbone-lr-scale", help="Multiply --lr by this for ALIKED's pretrained blocks when --config trains them (aliked-tuned), e.g. 0.1."),
        map_image_dropout: float = typer.Option(0.0, "--map-image-dropout", help="Fraction (0-1) of training map windows Geo-LoFTR sees by depth alone (image blanked), so matching learns to go through depth."),
        ungated_dropout: bool = typer.Option(False, "--ungated-dropout", help="The windows --map-image-dropout blanks pass Geo-LoFTR's gated mergers ungated, so the depth branch gets a full gradient (a closed gate scales it by the gate's value)."),
        depth_input: str = typer.Option("product", "--depth-input", help="Geo-LoFTR's depth input I_C: product (the triplets' product DTM, what a flight has) or truth (the renderer's true surface: an oracle experiment measuring what a DTM that resolves every rock would buy; such weights are refused by localize)."),
        warmup: int = typer.Option(None, "--warmup", help="Linear warm-up in steps (default: min(1875, steps/20))."),
        decay: str = typer.Option("cosine", "--decay", help="After warm-up: cosine (to 0) or step (x0.5 at 8,12,16,20,24/30 of the run)."),
        val_every: int = typer.Option(250, "--val-every", help="Steps between validations."),
        ckpt_every: int = typer.Option(250, "--ckpt-every", help="Steps between checkpoints."),
        val_fraction: float = typer.Option(None, "--val-fraction", help="Hold out this fraction of queries, in (0, 1) (default: the split make-triplets wrote)."),
        val_max: int = typer.Option(200, "--val-max", help="Validate on at most this many held-out triplets."),
        augment: bool = typer.Option(True, "--augment/--no-augment", help="Photometric augmentation (brightness, contrast, gamma, noise)."),
        seed: int = typer.Option(0, "--seed", help="Seed of weights, data order and augmentation."),
        workers: int = typer.Option(0, "--workers", help="Data loader processes (0: load in the training process)."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out at its last checkpoint, with its saved settings (a setting given with another value is refused)."),
        stop_at: int = typer.Option(None, "--stop-at", help="Stop after this step, checkpointed (continue later with --resume)."),
    ):
        """Train on MARTIAN triplets; validation precision at 1/3 px every --val-every steps. Multi-process:
        torchrun --nproc_per_node=N -m mbl.cli train ..."""
        from geoloftr.recipe import TrainConfig
        from geoloftr.train import train

        check_writable(out_dir, "--out", folder=True)
        last = out_dir / "last.pt"
        if resume and not last.exists():
            raise UserError(f"--resume: {out_dir} holds no run to resume (no last.pt); drop --resume to start a "
                            "new run there")
        if resume:
            _refuse_changed_settings(ctx, out_dir, last)
        steps = 2000 if steps is None else steps
        cfg = TrainConfig(
            triplets=str(triplets), out=str(out_dir), model=model, config=config,
            init=None if init is None else str(init), steps=steps, batch=batch, lr=lr, geo_lr_scale=geo_lr_scale,
            map_image_dropout=map_image_dropout, ungated_dropout=ungated_dropout, depth_input=depth_input, gate_lr=gate_lr, backbone_lr_scale=backbone_lr_scale, warmup=warmup,
            decay=decay, val_every=val_every, ckpt_every=ckpt_every, val_fraction=val_fraction,
            val_max=val_max, augment=augment, seed=seed, workers=workers, resume=resume, stop_at=stop_at,
        )
        try:
            result = train(cfg)
        except KeyboardInterrupt:  # a rerun without --resume is refused once last.pt exists: say so
            if last.exists():
                console.print(f"interrupted; continue from the last checkpoint ({last}) with the same command "
                              "plus --resume", highlight=False, soft_wrap=True)
            else:
                console.print("interrupted before the first checkpoint; rerun the same command to start again",
                              highlight=False, soft_wrap=True)
            sys.exit(130)
        if result["rank"] != 0:  # under torchrun only rank 0 reports
            return
        state = "stopped" if result["stopped"] else "finished"
        p3 = result["best_precision_3px"]
        out.print(f"{state} at step {result['step']}: {result['last']}; best {result['best']} "
                  f"(val precision@3px {p3:.3f}); {result['s_per_step'] or 0:.2f} s/step")
