"""Training of LoFTR / Geo-LoFTR on MARTIAN triplets: `train(TrainConfig(...))`, the run that
geoloftr.recipe describes (settings, parameter groups, schedule, map-image dropout).

One step: a batch of triplets (photometrically augmented), ground truth from their geometry
(`geoloftr.supervision`), the LoFTR losses, AdamW with linear warm-up then cosine or step decay,
gradient clipping at 0.5, bf16/fp16 autocast on a GPU only. Every `val_every` steps the model matches
the held-out triplets (queries never seen in training); precision at 1 and 3 px is measured by
warping the predicted query keypoints through the true geometry.

Run folder (`out`): last.pt (model in the geoloftr.checkpoints format, plus the full training state
under extra['train'] for --resume), best.pt (best validation precision at 3 px), metrics.csv (one row
per step, validation columns filled where measured), train.json (the settings) and, when tensorboard
is installed, tb/.

Resuming is exact: the checkpoint keeps optimizer, scheduler, grad scaler, the RNG states of torch,
numpy and python (as tensors and lists, so torch.load(weights_only=True) reads them) and the position
in the data order. The data order is a function of (seed, epoch) and the augmentation of a triplet a
function of (seed, epoch, triplet index), so a resumed run sees the batches it would have seen; on the
CPU it reproduces an uninterrupted run bit for bit.

Under `torchrun` (WORLD_SIZE > 1) each process trains on its DistributedSampler share with DDP (NCCL on
GPUs, gloo on CPUs); `batch` is per process; rank 0 validates and writes checkpoints and logs.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import random
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from rich.console import Console
from torch.utils.data import DataLoader, DistributedSampler, Subset, default_collate

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, write_json
from martian_cli.progress import progress_bar

from .augment import augment, seed_for
from .checkpoints import (
    load_weights,
    map_input_of,
    read_checkpoint,
    save_checkpoint,
    state_dict_from_file,
)
from .config import get_config
from .losses import loftr_loss
from .model import build_model
from .recipe import RUNTIME_FIELDS, TrainConfig, drop_map_images, lr_factor, param_groups
from .supervision import supervise
from .triplet_dataset import TripletDataset
from .triplets import val_queries
from .warp import warp_query_to_window

console = Console(stderr=True)

CSV_FIELDS = ("step", "epoch", "lr", "loss", "loss_c", "loss_f", "n_fine", "s_per_step",
              "val_precision_1px", "val_precision_3px", "val_matches_per_pair", "val_pairs")


# ----------------------------------------------------------------------------------- processes

@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed() -> _Dist:
    """One process, or a torchrun process group (NCCL on GPUs, gloo on CPUs)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    if world == 1:
        return _Dist(0, 1, torch.device("cuda" if cuda else "cpu"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        torch.cuda.set_device(local)
    dist.init_process_group("nccl" if cuda else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size(), torch.device(f"cuda:{local}" if cuda else "cpu"))


# ---------------------------------------------------------------------------------------- data

def _datasets(cfg: TrainConfig) -> tuple[TripletDataset, list[int], list[int]]:
    """All triplets, and the train / validation indices: split by query, so no query is in both."""
    ds = TripletDataset(cfg.triplets, split="all", depth_input=cfg.depth_input)
    if cfg.val_fraction is None:
        is_val = [e["split"] == "val" for e in ds.entries]
    else:
        held_out = val_queries([e["query"] for e in ds.entries], cfg.val_fraction)
        is_val = [e["query"] in held_out for e in ds.entries]
    train_idx = [i for i, v in enumerate(is_val) if not v]
    val_idx = [i for i, v in enumerate(is_val) if v]
    how = "the folder's split" if cfg.val_fraction is None else f"--val-fraction {cfg.val_fraction}"
    if not val_idx:
        raise UserError(f"{cfg.triplets}: {how} leaves no validation triplets; pass a larger --val-fraction")
    if not train_idx:
        raise UserError(f"{cfg.triplets}: {how} leaves no training triplets; pass a smaller --val-fraction")
    return ds, train_idx, spread(val_idx, cfg.val_max)


def spread(indices: list[int], most: int) -> list[int]:
    """At most `most` of `indices`, evenly spread (the validation triplets a run scores)."""
    if len(indices) <= most:
        return indices
    return [indices[k] for k in np.linspace(0, len(indices) - 1, most).round().astype(int)]


class _Collate:
    """Stack triplets; augment each image with a seed of (run seed, epoch, triplet index, image)."""

    def __init__(self, seed: int, epoch: int, enabled: bool):
        self.seed, self.epoch, self.enabled = seed, epoch, enabled

    def __call__(self, items: list[dict]) -> dict:
        if self.enabled:
            items = [dict(it) for it in items]
            for it in items:
                idx = int(it["index"])
                it["image0"] = augment(it["image0"], seed_for(self.seed, self.epoch, idx, 0))
                it["image1"] = augment(it["image1"], seed_for(self.seed, self.epoch, idx, 1))
        return default_collate(items)


def _epoch_order(train_set, cfg: TrainConfig, d: _Dist, epoch: int) -> list[int]:
    """This process's triplets of one epoch, in order: a function of (seed, epoch) only."""
    sampler = DistributedSampler(train_set, num_replicas=d.world, rank=d.rank, shuffle=True, seed=cfg.seed,
                                 drop_last=True)
    sampler.set_epoch(epoch)
    order = list(sampler)
    return order[:len(order) // cfg.batch * cfg.batch]


def _loader(train_set, cfg: TrainConfig, epoch: int, order: list[int]) -> DataLoader:
    return DataLoader(
        train_set, batch_size=cfg.batch, sampler=order, num_workers=cfg.workers, drop_last=True,
        collate_fn=_Collate(cfg.seed, epoch, cfg.augment),
        # its own generator: making a loader must not draw from the global RNG a resumed run restores
        generator=torch.Generator().manual_seed(cfg.seed + epoch),
    )


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


# ------------------------------------------------------------------------------------- RNG state

def _rng_state(device: torch.device) -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": list(random.getstate()[1]),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict, device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    random.setstate((3, tuple(state["python"]), None))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


# ----------------------------------------------------------------------------------- validation

@torch.no_grad()
def evaluate(model, loader, device: torch.device, amp_ctx=nullcontext) -> dict:
    """Match precision at 1 and 3 px (over matches whose query keypoint has a ground-truth warp) and
    matches per pair, on the triplets of `loader`."""
    was_training = model.training
    model.eval()
    pairs = matches = with_gt = ok1 = ok3 = 0
    for batch in loader:
        batch = _to(batch, device)
        with amp_ctx():
            out = model(batch)
        for b in range(batch["image0"].shape[0]):
            sel = out["b_ids"] == b
            sample = {k: v[b] for k, v in batch.items() if torch.is_tensor(v)}
            uv, valid = warp_query_to_window(sample, out["mkpts0"][sel].float())
            err = (uv.to(device) - out["mkpts1"][sel].float()).norm(dim=-1)[valid.to(device)]
            pairs += 1
            matches += int(sel.sum())
            with_gt += len(err)
            ok1 += int((err < 1).sum())
            ok3 += int((err < 3).sum())
    model.train(was_training)
    return {"val_precision_1px": ok1 / max(with_gt, 1), "val_precision_3px": ok3 / max(with_gt, 1),
            "val_matches_per_pair": matches / max(pairs, 1), "val_pairs": pairs}


# ---------------------------------------------------------------------------------------- logging

class _Log:
    """metrics.csv (rewritten up to the resumed step, then appended) and optional TensorBoard."""

    def __init__(self, out: Path, start_step: int):
        self.path = out / "metrics.csv"
        rows = []
        if self.path.exists():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= start_step]
        with atomic_path(self.path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, CSV_FIELDS)
            w.writeheader()
            w.writerows(rows)
        self.file = open(self.path, "a", newline="")
        self.writer = csv.DictWriter(self.file, CSV_FIELDS)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tb"), purge_step=start_step + 1)
        except ImportError:  # tensorboard is optional
            self.tb = None

    def row(self, values: dict) -> None:
        self.writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in values.items()})
        self.file.flush()
        if self.tb is not None:
            for k, v in values.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(k, v, values["step"])

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


# ------------------------------------------------------------------------------------------ train

def _resume_settings(cfg: TrainConfig, last: Path) -> tuple[TrainConfig, dict | None]:
    """The settings to run with and the checkpoint to continue from (None: a fresh run)."""
    if not cfg.resume:
        if last.exists():
            raise UserError(f"{cfg.out} already holds a run (last.pt); pass --resume to continue it or choose a new --out")
        return cfg, None
    if not last.exists():
        return cfg, None
    ckpt = read_run(last)
    saved = ckpt["extra"]["train"]["config"]
    cfg = TrainConfig(**{**saved, **{k: getattr(cfg, k) for k in RUNTIME_FIELDS}})
    return cfg, ckpt


def read_run(last: Path) -> dict:
    """The checkpoint a --resume continues from (a run's last.pt), with its training state in
    extra['train']; one that cannot be read says how to go on without it."""
    try:
        ckpt = read_checkpoint(last)
    except UserError as exc:  # a power cut, a full disk or a copy cut short: only last.pt holds the state
        best = last.with_name("best.pt")
        instead = f"start a new --out with --init {best}" if best.exists() else "start the run again in a new --out"
        raise UserError(f"--resume: {exc}; the run cannot continue from it: {instead}") from None
    if not isinstance(ckpt.get("extra", {}).get("train"), dict):
        raise UserError(f"{last} has no training state to resume from; start a new --out")
    return ckpt


def train(cfg: TrainConfig) -> dict:
    """Train (or resume) a run; returns {'rank', 'step', 'stopped', 'last', 'best', 'best_precision_3px',
    'val' (last validation), 's_per_step' (median)}."""
    out = Path(cfg.out)
    cfg, ckpt = _resume_settings(cfg, out / "last.pt")
    cfg.check(new_run=ckpt is None)  # the settings it runs with: a resumed run's are its saved ones
    ds, train_idx, val_idx = _datasets(cfg)
    train_set, val_set = Subset(ds, train_idx), Subset(ds, val_idx)

    d = _setup_distributed()
    try:
        return _run(cfg, ckpt, out, d, train_set, val_set)
    finally:
        if d.world > 1:
            dist.destroy_process_group()


def _run(cfg: TrainConfig, ckpt: dict | None, out: Path, d: _Dist, train_set, val_set) -> dict:
    if len(train_set) < cfg.batch * d.world:
        raise UserError(f"{cfg.triplets}: {len(train_set)} training triplets cannot fill one step of "
                        f"{d.world} x --batch {cfg.batch}; make more triplets or lower --batch")
    _seed_all(cfg.seed)  # the same initial weights on every process
    model = build_model(cfg.model, get_config(cfg.config)).to(d.device)
    opt = torch.optim.AdamW(param_groups(model, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))
    amp = cfg.amp and d.device.type == "cuda"
    amp_dtype = torch.bfloat16 if amp and torch.cuda.is_bf16_supported() else torch.float16
    scaler = torch.amp.GradScaler("cuda", enabled=amp and amp_dtype == torch.float16)

    def amp_ctx():
        return torch.autocast("cuda", dtype=amp_dtype) if amp else nullcontext()

    step, best, metrics = 0, -1.0, {}
    if ckpt is not None:
        state = ckpt["extra"]["train"]
        if state["n_train"] != len(train_set) or state["n_val"] != len(val_set):
            raise UserError(f"{cfg.triplets} holds {len(train_set)}/{len(val_set)} train/val triplets, the run had "
                            f"{state['n_train']}/{state['n_val']}; resume with the same triplets folder")
        load_weights(model, ckpt["state_dict"], allow_loftr_init=False)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        scaler.load_state_dict(state["scaler"])
        step, best = int(state["step"]), float(state["best_precision_3px"])
        metrics = ckpt["extra"].get("metrics", {})
        rng = state["rng"]
        if len(rng) == d.world:
            _set_rng_state(rng[d.rank], d.device)
        else:  # another number of processes: a fresh, still deterministic, stream per process
            _seed_all(seed_for(cfg.seed, step, d.rank))
    else:
        if cfg.init is not None:
            left = load_weights(model, state_dict_from_file(cfg.init), allow_loftr_init=True)
            if d.main and left:
                console.print(f"init {cfg.init}: no depth branch or mergers; their {len(left)} tensors keep the "
                              "model's initialisation (pretrained blocks stay pretrained)")
        _seed_all(seed_for(cfg.seed, d.rank))  # each process its own stream for training randomness

    net = model
    if d.world > 1:
        # the fine stage may see no pair in a step: its parameters then get no gradient on that process
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[d.device.index] if d.device.type == "cuda" else None, find_unused_parameters=True)
    model.train()

    val_loader = DataLoader(val_set, batch_size=cfg.batch, num_workers=cfg.workers, collate_fn=default_collate)
    log = None
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "train.json", dataclasses.asdict(cfg))
        log = _Log(out, step)
        n_params = sum(p.numel() for p in model.parameters())
        console.print(f"{cfg.model} ({cfg.config}, {n_params / 1e6:.2f} M parameters) on {d.device} x {d.world}: "
                      f"{len(train_set)} train / {len(val_set)} val triplets, steps {step} -> {cfg.steps}")

    def model_extra(metrics: dict) -> dict:
        # the size it trained at: localize resizes to it (the scale the model knows)
        return {"metrics": metrics, "step": step, "input_size": list(train_set.dataset.meta.get("size", [])),
                "map_input": map_input_of(train_set.dataset.meta), "depth_input": cfg.depth_input}

    def save(path: Path, with_state: bool, metrics: dict) -> None:
        rng = [_rng_state(d.device)]
        if d.world > 1:
            rng = [None] * d.world
            dist.all_gather_object(rng, _rng_state(d.device))
        if not d.main:
            return
        extra = model_extra(metrics)
        if with_state:
            extra["train"] = {
                "config": dataclasses.asdict(cfg), "step": step, "best_precision_3px": best,
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "scaler": scaler.state_dict(),
                "rng": rng, "n_train": len(train_set), "n_val": len(val_set),
                "data": {"epoch": epoch, "batch_in_epoch": step - epoch * per_epoch, "batches_per_epoch": per_epoch},
            }
        save_checkpoint(path, model, cfg.config, extra)

    end = cfg.steps if cfg.stop_at is None else min(cfg.steps, cfg.stop_at)
    per_epoch = len(_epoch_order(train_set, cfg, d, 0)) // cfg.batch
    epoch = step // per_epoch
    batches = None
    times = []
    progress = progress_bar(cfg.progress and d.main, "loss", transient=False)
    with progress:
        task = progress.add_task("train", total=cfg.steps, completed=step, loss="-")
        while step < end:
            if batches is None:  # a new epoch, or the rest of the one a resumed run stopped in
                epoch = step // per_epoch
                order = _epoch_order(train_set, cfg, d, epoch)
                batches = iter(_loader(train_set, cfg, epoch, order[(step - epoch * per_epoch) * cfg.batch:]))
            t0 = time.perf_counter()  # a step's time includes loading its batch
            try:
                batch = next(batches)
            except StopIteration:
                batches = None
                continue
            batch = drop_map_images(_to(batch, d.device), cfg.map_image_dropout, cfg.ungated_dropout)
            gt = supervise(batch)
            with amp_ctx():
                result = net({**batch, **gt})
            losses = loftr_loss(result, gt)
            opt.zero_grad(set_to_none=True)
            scaler.scale(losses["loss"]).backward()
            scaler.unscale_(opt)
            norm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            if torch.isfinite(norm) or scaler.is_enabled():  # the scaler skips non-finite steps itself
                scaler.step(opt)
            elif d.main:
                console.print(f"step {step + 1}: non-finite gradients, update skipped")
            scaler.update()
            lr = opt.param_groups[0]["lr"]
            sched.step()
            step += 1
            logged = torch.stack([losses["loss"].detach().float(), losses["loss_c"].float(),
                                  losses["loss_f"].float(), losses["n_fine"].float()])
            if d.world > 1:
                dist.all_reduce(logged)
                logged /= d.world
            times.append(time.perf_counter() - t0)
            loss, loss_c, loss_f, n_fine = logged.tolist()
            progress.update(task, completed=step, loss=f"{loss:.4f}")
            row = {"step": step, "epoch": epoch, "lr": lr, "loss": loss, "loss_c": loss_c, "loss_f": loss_f,
                   "n_fine": round(n_fine, 1), "s_per_step": times[-1]}
            if step % cfg.val_every == 0 or step == cfg.steps:
                if d.main:
                    metrics = evaluate(model, val_loader, d.device, amp_ctx)
                    row.update(metrics)
                    if metrics["val_precision_3px"] > best:
                        best = metrics["val_precision_3px"]
                        save_checkpoint(out / "best.pt", model, cfg.config, model_extra(metrics))
                if d.world > 1:
                    dist.barrier()
            if log is not None:
                log.row(row)
            if step % cfg.ckpt_every == 0 or step == end:
                save(out / "last.pt", True, metrics)
    if log is not None:
        log.close()
    return {"rank": d.rank, "step": step, "stopped": step < cfg.steps, "last": str(out / "last.pt"),
            "best": str(out / "best.pt") if (out / "best.pt").exists() else None,
            "best_precision_3px": best, "val": metrics,
            "s_per_step": float(np.median(times)) if times else None}
