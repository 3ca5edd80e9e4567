"""`mars-mbl bench speed`: LoFTR and Geo-LoFTR runtime per window and per query, and peak memory.

Measured side by side in one process on whatever device it runs on:
- per window: the naive one-call forward (query and window through the whole model, what the paper
  timed on a Jetson), and its parts: query side, map side, joint stage;
- per query over the window grid of a 1 km^2 search area (1024 x 768 map windows at 0.25 m/px, 10%
  overlap, resized to the query size): naive (one forward call per window), cold (query side once,
  every window's map side and joint stage) and cached (query side once, map features precomputed,
  as when the map was encoded before flight);
- peak memory of each: the process's peak RSS on the CPU (reset before each measurement through
  /proc/self/clear_refs), peak allocated memory on a GPU.
Each figure is the median of `repeats` runs after `warmup` runs. Models have random weights unless
checkpoints are given: the cost of a forward pass depends on the architecture, and a little on how
many coarse matches reach the fine stage (reported beside the times).
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, write_json

PAPER_JETSON_MS = {"loftr": (543.0, 3.0), "geoloftr": (887.0, 27.0)}
PAPER_HARDWARE = "NVIDIA Jetson AGX Xavier, plain PyTorch, mean +- std of 100 forward passes (paper Sec. IV-E)"
KINDS = ("loftr", "geoloftr")


@dataclass(frozen=True)
class SpeedConfig:
    configs: tuple[str, ...] = ("full",)  # geoloftr.config names
    size: tuple[int, int] = (640, 480)  # query and resized window, pixels (the paper's 640 px long side)
    repeats: int = 5
    warmup: int = 1
    grid_repeats: int = 1  # the window grid takes the per-window time many times over
    naive_grid: bool = True  # also time N naive forward calls over the grid (the slowest part on a CPU)
    device: str = "auto"  # auto | cpu | cuda
    search_size_m: float = 1000.0
    map_res_m: float = 0.25
    window_width_px: int = 1024
    window_overlap: float = 0.10
    weights: dict = field(default_factory=dict)  # kind -> checkpoint (then `configs` comes from it)

    def check(self) -> None:
        from geoloftr.config import CONFIGS

        for c in self.configs:
            if c not in CONFIGS:
                raise UserError(f"unknown model config {c!r}; choose from {', '.join(CONFIGS)}")
        if self.repeats < 1 or self.warmup < 0 or self.grid_repeats < 0:
            raise UserError("--repeats must be at least 1, --warmup and --grid-repeats at least 0")
        w, h = self.size
        if w % 8 or h % 8 or w < 32 or h < 32:
            raise UserError(f"--size {w}x{h}: both sides must be multiples of 8 and at least 32 px")
        if self.device not in ("auto", "cpu", "cuda"):
            raise UserError(f"--device {self.device}: use auto, cpu or cuda")
        for kind in self.weights:
            if kind not in KINDS:
                raise UserError(f"--weights {kind}=...: speed times {' and '.join(KINDS)} only")


def grid_window_count(cfg: SpeedConfig) -> int:
    """Windows that tile a search area of `search_size_m` on a map of `map_res_m` (mbl.search's layout)."""
    from martian_cli.frames import Grid
    from mbl.search import PixelBox, layout_windows, window_shape

    n = int(round(cfg.search_size_m / cfg.map_res_m))
    grid = Grid(0.0, cfg.search_size_m, cfg.map_res_m, n, n)
    shape = window_shape(cfg.size[0], cfg.size[1], cfg.window_width_px)
    return len(layout_windows(grid, PixelBox(0, 0, n, n), shape, cfg.window_overlap))


# ------------------------------------------------------------------------------------------ measuring

class _Clock:
    """Wall time and peak memory of a block, synchronising the GPU around it."""

    def __init__(self, device):
        import torch

        self.torch, self.cuda = torch, device.type == "cuda"

    def _reset_peak(self) -> None:
        if self.cuda:
            self.torch.cuda.synchronize()
            self.torch.cuda.reset_peak_memory_stats()
        else:
            try:  # Linux: "5" resets the peak resident set size (VmHWM) of this process
                Path("/proc/self/clear_refs").write_text("5")
            except OSError:
                pass

    def _peak_bytes(self) -> int:
        if self.cuda:
            return int(self.torch.cuda.max_memory_allocated())
        try:
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
        except OSError:
            pass
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024

    def run(self, fn, repeats: int, warmup: int) -> dict:
        for _ in range(warmup):
            fn()
        times, peak, out = [], 0, None
        for _ in range(repeats):
            self._reset_peak()
            t = time.perf_counter()
            out = fn()
            if self.cuda:
                self.torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
            peak = max(peak, self._peak_bytes())
        return {"median_s": statistics.median(times), "std_s": statistics.pstdev(times) if len(times) > 1 else 0.0,
                "runs": len(times), "peak_memory_bytes": peak, "_out": out}


def _texture(rng, h: int, w: int, smooth: float):
    """Smooth random texture in 0..1: a stand-in for terrain (dense models cost the same on any image)."""
    from scipy import ndimage

    a = ndimage.gaussian_filter(rng.standard_normal((h, w)), smooth)
    a = (a - a.min()) / (np.ptp(a) + 1e-12)
    return a.astype(np.float32)


def _resolve_device(name: str):
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA GPU is visible here; use --device cpu or auto")
    return torch.device("cuda" if name == "cuda" or (name == "auto" and torch.cuda.is_available()) else "cpu")


def hardware_label(device) -> str:
    import torch

    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} (CUDA {torch.version.cuda}), PyTorch {torch.__version__}"
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, PyTorch {torch.__version__} CPU"


def _model(kind: str, config: str, weights: str | None, device):
    from geoloftr.config import get_config
    from geoloftr.model import build_model

    if weights is not None:
        from mbl.matchers.loftr import load_matcher_model

        model, _ = load_matcher_model(kind, Path(weights))
    else:
        import torch

        torch.manual_seed(0)
        model = build_model(kind, get_config(config))
    return model.to(device).eval()


def measure_model(kind: str, config: str, cfg: SpeedConfig, device, n_windows: int,
                  weights: str | None = None) -> dict:
    """All timings of one model: per window, per query over `n_windows`, peak memory."""
    import torch

    model = _model(kind, config, weights, device)
    clock = _Clock(device)
    w, h = cfg.size
    rng = np.random.default_rng(0)
    q = torch.from_numpy(_texture(rng, h, w, 2.0))[None, None].to(device)
    win = torch.from_numpy(_texture(rng, h, w, 2.0))[None, None].to(device)
    dep = torch.from_numpy(_texture(rng, h, w, 12.0))[None, None].to(device)
    dep = dep / dep.max()
    sun = torch.tensor([[30.0, 135.0]], device=device)  # for a depth branch lit by the query's sun
    batch = {"image0": q, "image1": win, "depth1": dep, "sun0": sun}
    r, wu = cfg.repeats, cfg.warmup
    with torch.inference_mode():
        forward = clock.run(lambda: model(batch), r, wu)
        query = clock.run(lambda: model.encode_query(q), r, wu)
        map_side = clock.run(lambda: model.encode_map(win, dep, sun=sun), r, wu)
        qf, mf = query["_out"], map_side["_out"]
        joint = clock.run(lambda: model.match(qf, mf), r, wu)
        matches = int(forward["_out"]["mkpts0"].shape[0])
        grid = {}
        if cfg.grid_repeats:
            gr = cfg.grid_repeats

            def cold():
                f = model.encode_query(q)
                for _ in range(n_windows):
                    model.match(f, model.encode_map(win, dep, sun=sun))

            def cached():
                f = model.encode_query(q)
                for m in held:
                    model.match(f, m)

            def naive():
                for _ in range(n_windows):
                    model(batch)

            grid["cold"] = clock.run(cold, gr, 0)
            held = [{k: v.clone() for k, v in mf.items()} for _ in range(n_windows)]  # a map encoded in advance
            grid["cached"] = clock.run(cached, gr, 0)
            grid["cached"]["map_features_bytes"] = sum(v.numel() * v.element_size() for m in held for v in m.values())
            del held
            if cfg.naive_grid:
                grid["naive"] = clock.run(naive, gr, 0)
    out = {"kind": kind, "config": model.config.name, "weights": weights or "random initialisation",
           "parameters": sum(p.numel() for p in model.parameters()), "matches_per_pair": matches,
           "per_window": {"forward": forward, "query_side": query, "map_side": map_side, "joint_stage": joint},
           "per_query_grid": grid}
    for part in (*out["per_window"].values(), *grid.values()):
        part.pop("_out", None)
    return out


def run_speed(out: str | os.PathLike = "results/speed", cfg: SpeedConfig | None = None,
              threads: int | None = None, show_progress: bool = True) -> dict:
    """Measure both models for each config; writes speed.json and speed.md into `out`."""
    import torch

    from martian_cli.progress import progress_bar

    cfg = cfg or SpeedConfig()
    cfg.check()
    if threads:
        torch.set_num_threads(int(threads))
    device = _resolve_device(cfg.device)
    n_windows = grid_window_count(cfg)
    jobs = [(kind, c) for c in (cfg.configs if not cfg.weights else ("(checkpoint)",)) for kind in KINDS
            if not cfg.weights or kind in cfg.weights]
    results = []
    with progress_bar(show_progress) as bar:
        task = bar.add_task("timing", total=len(jobs))
        for kind, c in jobs:
            bar.update(task, description=f"timing {kind} ({c})")
            results.append(measure_model(kind, c, cfg, device, n_windows, cfg.weights.get(kind)))
            bar.advance(task, 1)
    report = {"hardware": hardware_label(device), "device": device.type, "settings": asdict(cfg),
              "grid_windows": n_windows, "paper": {"hardware": PAPER_HARDWARE,
                                                   "forward_ms": {k: list(v) for k, v in PAPER_JETSON_MS.items()}},
              "models": results, "ratios": _ratios(results)}
    out = Path(out)
    write_json(out / "speed.json", report)
    with atomic_path(out / "speed.md") as tmp:
        tmp.write_text(speed_markdown(report))
    return report


def _ratios(results: list[dict]) -> dict:
    """Geo-LoFTR over LoFTR per config, and naive over cached per query, all from this run."""
    out = {}
    by = {(r["config"], r["kind"]): r for r in results}
    for (config, kind), r in by.items():
        g = r["per_query_grid"]
        if "naive" in g and "cached" in g:
            out[f"{kind} ({config}) per query, naive / cached map"] = g["naive"]["median_s"] / g["cached"]["median_s"]
        if kind == "geoloftr" and (config, "loftr") in by:
            lo = by[(config, "loftr")]["per_window"]["forward"]["median_s"]
            out[f"forward ({config}), Geo-LoFTR / LoFTR"] = r["per_window"]["forward"]["median_s"] / lo
    p = PAPER_JETSON_MS
    out["paper forward, Geo-LoFTR / LoFTR"] = p["geoloftr"][0] / p["loftr"][0]
    return out


def _ms(part: dict) -> str:
    return f"{1000 * part['median_s']:.0f} +- {1000 * part['std_s']:.0f}"


def _s(part: dict | None) -> str:
    return "-" if part is None else f"{part['median_s']:.2f}"


def _mib(b: int) -> str:
    return f"{b / 2 ** 20:.0f}"


def speed_markdown(report: dict) -> str:
    s = report["settings"]
    w, h = s["size"]
    n = report["grid_windows"]
    lines = [
        "# Geo-LoFTR / LoFTR runtime",
        "",
        f"Ours: **{report['hardware']}**. Paper: **{report['paper']['hardware']}**.",
        "",
        f"Pairs of {w}x{h} px (query and resized map window); median +- std of {s['repeats']} runs after "
        f"{s['warmup']} warm-up; per query over the {n} windows of a {s['search_size_m'] / 1000:g} km square "
        f"search area ({s['window_width_px']} px wide windows at {s['map_res_m']} m/px, {100 * s['window_overlap']:.0f}% "
        f"overlap), " + (f"median of {s['grid_repeats']} runs" if s["grid_repeats"] else "not timed (--grid-repeats 0)")
        + ". Peak memory: "
        + ("peak allocated GPU memory." if report["device"] == "cuda" else "the process's peak resident set (RSS).")
        + " Settings: speed.json.",
        "",
        "| model (config) | params [M] | forward per pair [ms] | paper, Jetson [ms] | query side [ms] | map side "
        "per window [ms] | joint stage per window [ms] | matches per pair | peak memory, forward [MiB] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in report["models"]:
        pw = r["per_window"]
        paper = PAPER_JETSON_MS[r["kind"]]
        lines.append(f"| {r['kind']} ({r['config']}) | {r['parameters'] / 1e6:.2f} | {_ms(pw['forward'])} | "
                     f"{paper[0]:.0f} +- {paper[1]:.0f} | {_ms(pw['query_side'])} | {_ms(pw['map_side'])} | "
                     f"{_ms(pw['joint_stage'])} | {r['matches_per_pair']} | {_mib(pw['forward']['peak_memory_bytes'])} |")
    if any(r["per_query_grid"] for r in report["models"]):
        lines += ["", f"Per query over {n} windows [s] (peak memory [MiB]):", "",
                  "| model (config) | naive: one forward per window | cold: query once, map side per window | "
                  "cached: map encoded in advance | cached map features [MiB] |",
                  "| --- | --- | --- | --- | --- |"]
        for r in report["models"]:
            g = r["per_query_grid"]
            if not g:
                continue
            cells = [f"{_s(g.get(k))} ({_mib(g[k]['peak_memory_bytes'])})" if k in g else "-"
                     for k in ("naive", "cold", "cached")]
            lines.append(f"| {r['kind']} ({r['config']}) | " + " | ".join(cells)
                         + f" | {_mib(g['cached']['map_features_bytes'])} |")
    if any(r["matches_per_pair"] == 0 for r in report["models"]):
        lines += ["", "A model with 0 matches per pair (random weights pass no coarse match over the confidence "
                  "threshold) skips the fine stage, a small part of the cost; time trained checkpoints with "
                  "`--weights loftr=CKPT --weights geoloftr=CKPT` for the full picture."]
    lines += ["", "Ratios (each measured in this run; the paper's from its table):", ""]
    lines += [f"- {k}: {v:.2f}" for k, v in report["ratios"].items() if not math.isnan(v)]
    return "\n".join(lines) + "\n"
