"""`mars-mbl train` and geoloftr.train on tiny triplets made by the real writer from a synthetic renders folder.

The renders folder holds one map of a textured flat plane (orthographic, exact depth) and nadir-ish
perspective queries rendered from it by ray casting: no Blender, exact ground truth. make_triplets
turns it into a triplets folder exactly as for MARTIAN renders.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader
from typer.testing import CliRunner

from geoloftr.augment import augment, seed_for
from geoloftr.checkpoints import load_model, read_checkpoint, save_checkpoint
from geoloftr.config import get_config
from geoloftr.model import build_model, coarse_cell_pixels
from geoloftr.recipe import TrainConfig, drop_map_images, lr_factor, param_groups
from geoloftr.train import evaluate, train
from geoloftr.triplet_dataset import TripletDataset
from geoloftr.triplets import make_triplets, val_queries
from geoloftr.warp import warp_query_to_window
from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import Grid, PinholeCamera, rotation_from_ypr
from martian_cli.geotiff import write_geotiff
from mbl.cli import app

SIZE = 64  # triplet side, pixels
RES = 0.5  # map metres per pixel
Z_TOP, GROUND = 40.0, 10.0  # map camera height and the plane's elevation, metres
QUERIES = [f"q{k:03d}" for k in range(12)]
VAL_FRACTION = 0.1  # holds out q002, q004, q005


def _texture(rng, size: int) -> np.ndarray:
    tex = np.zeros((size, size), np.float32)
    for sigma in (1.0, 3.0, 8.0):
        tex += cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), sigma) * sigma
    return (tex - tex.min()) / (tex.max() - tex.min())


def write_renders(folder: Path, seed: int = 0) -> None:
    """A renders folder (maps/, queries/) of a flat textured plane, as `mars-mbl render dataset` lays it out."""
    rng = np.random.default_rng(seed)
    n = 192
    grid = Grid(x0=0.0, y0=n * RES, res=RES, width=n, height=n)
    tex = _texture(rng, n)
    (folder / "maps").mkdir(parents=True)
    write_geotiff(folder / "maps/m0.tif", (tex * 255).round().astype(np.uint8), grid)
    for suffix in ("_depth", "_truth_depth"):
        write_geotiff(folder / f"maps/m0{suffix}.tif", np.full((n, n), Z_TOP - GROUND, np.float32), grid)
    write_json(folder / "maps/m0.json", {"sun": {"elevation_deg": 60.0, "azimuth_deg": 90.0}, "z_top": Z_TOP})
    cam = PinholeCamera(SIZE, SIZE, 60.0, 60.0, SIZE / 2 - 0.5, SIZE / 2 - 0.5)
    (folder / "queries").mkdir()
    for qid in QUERIES:
        alt = rng.uniform(25, 35)
        R = rotation_from_ypr(rng.uniform(-40, 40), rng.uniform(0, 8))
        C = np.array([rng.uniform(40, 56), rng.uniform(40, 56), GROUND + alt])
        u, v = np.meshgrid(np.arange(SIZE), np.arange(SIZE))
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], -1)
        world = rays @ R.T
        depth = (GROUND - C[2]) / world[..., 2]  # ray parameter = depth along the optical axis
        pts = C + world * depth[..., None]
        col, row = grid.world_to_pixel(pts[..., 0], pts[..., 1])
        img = cv2.remap(tex, col.astype(np.float32), row.astype(np.float32), cv2.INTER_LINEAR)
        cv2.imwrite(str(folder / f"queries/{qid}.png"), (img * 255).round().astype(np.uint8))
        np.savez(folder / f"queries/{qid}_depth.npz", depth=depth.astype(np.float32))
        write_json(folder / f"queries/{qid}.json", {
            "camera": cam.to_dict(), "R_world_from_cam": R.tolist(), "center_world": C.tolist(),
            "sun": {"elevation_deg": 40.0, "azimuth_deg": 180.0}})



@pytest.fixture(scope="module")
def triplets(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train")
    write_renders(root / "renders")
    make_triplets(root / "renders", root / "triplets", size=(SIZE, SIZE), windows_per_query=2, min_overlap=0.5,
                  altitude_range=(25.0, 35.0), val_fraction=VAL_FRACTION, progress=False)
    return root / "triplets"


def tiny_run(triplets: Path, out: Path, **kw) -> TrainConfig:
    settings = dict(triplets=str(triplets), out=str(out), config="tiny", steps=8, batch=2, lr=2e-3, warmup=2,
                    val_every=4, ckpt_every=2, progress=False)
    return TrainConfig(**(settings | kw))


def losses_of(run: Path) -> dict[int, str]:
    with open(run / "metrics.csv", newline="") as f:
        return {int(r["step"]): r["loss"] for r in csv.DictReader(f)}


def test_split_holds_out_whole_queries(triplets):
    val = val_queries(QUERIES, VAL_FRACTION)
    assert 0 < len(val) < len(QUERIES)
    ds = TripletDataset(triplets, split="all")
    held = {e["query"] for e in ds.entries if e["split"] == "val"}
    assert held == val and {e["query"] for e in ds.entries if e["split"] == "train"}.isdisjoint(held)


def test_lr_schedule():
    cfg = TrainConfig(triplets="t", out="o", steps=1000, warmup=100)
    assert lr_factor(0, cfg) == pytest.approx(0.01) and lr_factor(99, cfg) == pytest.approx(1.0)
    assert lr_factor(550, cfg) == pytest.approx(0.5) and lr_factor(999, cfg) < 1e-4
    step = TrainConfig(triplets="t", out="o", steps=3000, warmup=100, decay="step")
    assert [lr_factor(s, step) for s in (500, 900, 1300, 2999)] == [1.0, 0.5, 0.25, 1 / 32]


def test_geo_lr_scale_speeds_up_the_depth_branch_and_mergers_only():
    residual = dataclasses.replace(get_config("tiny"), merger_residual=True)
    geo = build_model("geoloftr", residual, pretrained=False)
    cfg = TrainConfig(triplets="t", out="o", lr=1e-3, geo_lr_scale=10)
    groups = param_groups(geo, cfg)
    names = {id(p): n for n, p in geo.named_parameters()}
    rest, scaled, *gates = ([names[id(p)] for p in g["params"]] for g in groups)
    assert all(not n.startswith(("backbone_depth.", "geo_merger_")) for n in rest)
    assert any(n.startswith("backbone_depth.") for n in scaled) and groups[1]["lr"] == pytest.approx(1e-2)
    # the gates of the residual mergers would decay back towards closed under weight decay: they have none
    assert sorted(gates[0]) == ["geo_merger_coarse.gate", "geo_merger_fine.gate"] and groups[2]["weight_decay"] == 0.0
    assert sum(len(g["params"]) for g in groups) == len(list(geo.parameters()))
    # the default keeps one group, so runs checkpointed before the option resume as they were
    assert len(param_groups(geo, TrainConfig(triplets="t", out="o"))) == 1
    loftr = build_model("loftr", get_config("tiny"), pretrained=False)
    assert len(param_groups(loftr, cfg)) == 1
    # the gates alone at their own rate: the rest of Geo-LoFTR keeps --lr
    gated = param_groups(geo, TrainConfig(triplets="t", out="o", lr=1e-3, gate_lr=0.05))
    assert [g.get("lr") for g in gated] == [None, pytest.approx(1e-3), 0.05] and gated[2]["weight_decay"] == 0.0


def test_backbone_lr_scale_slows_the_pretrained_blocks_only():
    geo = build_model("geoloftr", get_config("aliked-tuned"), pretrained=False)
    cfg = TrainConfig(triplets="t", out="o", lr=1e-3, geo_lr_scale=10, backbone_lr_scale=0.3)
    groups = param_groups(geo, cfg)
    names = {id(p): n for n, p in geo.named_parameters()}
    blocks = [names[id(p)] for p in groups[-1]["params"]]
    assert groups[-1]["lr"] == pytest.approx(3e-4)
    assert blocks and all(n.startswith(("backbone.block1.", "backbone.block2.", "backbone.block3.")) for n in blocks)
    assert [g.get("lr") for g in groups[:2]] == [None, pytest.approx(1e-2)]  # the rest as without the option
    assert sum(len(g["params"]) for g in groups) == len(list(geo.parameters()))
    assert len(param_groups(geo, TrainConfig(triplets="t", out="o"))) == 1
    with pytest.raises(UserError, match="--backbone-lr-scale"):
        TrainConfig(triplets="t", out="o", config="aliked-tuned", backbone_lr_scale=0).check()


def test_map_image_dropout_blanks_whole_map_images_and_keeps_their_depth():
    torch.manual_seed(0)
    batch = {"image0": torch.rand(64, 1, 8, 8), "image1": torch.rand(64, 1, 8, 8) + 0.1,
             "depth1": torch.rand(64, 1, 8, 8)}
    torch.manual_seed(1)
    out = drop_map_images(batch, 0.5)
    blank = out["image1"].flatten(1).amax(1) == 0
    assert 16 < int(blank.sum()) < 48  # about half, each image wholly blank or untouched
    assert torch.equal(out["image1"][~blank], batch["image1"][~blank])
    assert out["depth1"] is batch["depth1"] and out["image0"] is batch["image0"]
    assert drop_map_images(batch, 0.0) is batch
    assert "depth_only1" not in out
    torch.manual_seed(1)
    flagged = drop_map_images(batch, 0.5, ungated=True)  # the same draws: the same windows, now flagged
    assert torch.equal(flagged["depth_only1"], blank) and torch.equal(flagged["image1"], out["image1"])


def test_ungated_dropout_gives_the_depth_branch_a_gradient_through_closed_gates():
    """With gates at 0 a depth-only window's loss reaches no depth-branch weight; ungated, it does, and the
    flagged windows' map features are the mergers' output alone."""
    from geoloftr.model import build_model

    torch.manual_seed(0)
    model = build_model("geoloftr", dataclasses.replace(get_config("tiny"), merger_residual=True)).train()
    img, dep = torch.rand(2, 1, 64, 64), torch.rand(2, 1, 64, 64)
    flags = torch.tensor([True, False])
    for depth_only, reaches in ((None, False), (flags, True)):
        model.zero_grad()
        f = model.encode_map(img, dep, depth_only=depth_only)
        (f["coarse"][0].square().mean() + f["fine"][0].square().mean()).backward()
        grad = sum(float(p.grad.abs().sum()) for p in model.backbone_depth.parameters() if p.grad is not None)
        assert (grad > 0) == reaches, (depth_only, grad)
    with torch.no_grad():
        gated, ungated = model.encode_map(img, dep), model.encode_map(img, dep, depth_only=flags)
    assert torch.equal(gated["coarse"][1], ungated["coarse"][1])  # the unflagged window keeps its gated features
    assert not torch.allclose(gated["coarse"][0], ungated["coarse"][0])


def test_augment_is_deterministic_and_bounded():
    img = torch.rand(1, 32, 32, generator=torch.Generator().manual_seed(0))
    a, b = augment(img, seed_for(0, 1, 2)), augment(img, seed_for(0, 1, 2))
    c = augment(img, seed_for(0, 1, 3))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == img.shape and a.min() >= 0 and a.max() <= 1
    assert torch.corrcoef(torch.stack([a.flatten(), img.flatten()]))[0, 1] > 0.8  # same picture, new exposure


def test_resume_is_bit_for_bit(triplets, tmp_path):
    """Stopped at step 3 (mid-epoch, between checkpoints 2 and 4) and resumed: identical to one run."""
    whole = train(tiny_run(triplets, tmp_path / "whole", batch=4))  # 4 steps per epoch: crosses one
    first = train(tiny_run(triplets, tmp_path / "split", batch=4, stop_at=3))
    assert first["stopped"] and first["step"] == 3
    state = read_checkpoint(tmp_path / "split/last.pt")["extra"]["train"]
    assert state["step"] == 3 and set(state["rng"][0]) >= {"torch", "numpy", "python"}
    rest = train(tiny_run(triplets, tmp_path / "split", batch=4, steps=999, lr=1.0, resume=True))  # saved settings win
    assert rest["step"] == whole["step"] == 8 and not rest["stopped"]
    assert losses_of(tmp_path / "split") == losses_of(tmp_path / "whole")
    a = read_checkpoint(tmp_path / "whole/last.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "split/last.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_workers_do_not_change_the_run(triplets, tmp_path):
    """Data order and augmentation depend on seeds only, not on which process loads a batch."""
    train(tiny_run(triplets, tmp_path / "w0", steps=3, val_every=3, ckpt_every=3))
    train(tiny_run(triplets, tmp_path / "w2", steps=3, val_every=3, ckpt_every=3, workers=2))
    assert losses_of(tmp_path / "w0") == losses_of(tmp_path / "w2")


def test_loss_goes_down(triplets, tmp_path):
    result = train(tiny_run(triplets, tmp_path / "run", steps=40, lr=5e-3, val_every=40, ckpt_every=40))
    loss = [float(v) for v in losses_of(tmp_path / "run").values()]
    assert np.mean(loss[-8:]) < 0.7 * np.mean(loss[:4])
    assert 0 <= result["val"]["val_precision_3px"] <= 1 and result["val"]["val_pairs"] > 0


def test_cli_writes_checkpoints_localize_loads(triplets, tmp_path):
    run = tmp_path / "runs/cli"
    res = CliRunner().invoke(app, ["train", "--model", "loftr", "--triplets", str(triplets), "--out", str(run),
                                   "--config", "tiny", "--steps", "4", "--batch", "2", "--val-every", "2",
                                   "--ckpt-every", "2", "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert "finished at step 4" in res.output
    assert load_model(run / "last.pt", "loftr").config.name == "tiny"
    assert load_model(run / "best.pt", "loftr").kind == "loftr"
    from geoloftr.checkpoints import read_checkpoint

    size = TripletDataset(triplets, "all").meta["size"]
    for name in ("best.pt", "last.pt"):  # the size the model trained at, and its map input, travel with it
        assert read_checkpoint(run / name)["extra"]["input_size"] == size
        assert read_checkpoint(run / name)["extra"]["map_input"] == "plain"  # triplets made without --relight
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["1", "2", "3", "4"]
    assert rows[1]["val_precision_3px"] != "" and rows[0]["val_precision_3px"] == ""


@pytest.mark.parametrize("layout, source, target", [
    ("lightning", "loftr", "geoloftr"),  # public LoFTR: all but the depth branch and mergers
    ("release", "geoloftr", "geoloftr"),  # public Geo-LoFTR release
    ("ours", "loftr", "loftr"),
])
def test_init_from_checkpoints(triplets, tmp_path, layout, source, target):
    torch.manual_seed(5)
    src = build_model(source, get_config("tiny"))
    sd = src.state_dict()
    path = tmp_path / "init.ckpt"
    if layout == "lightning":
        torch.save({"state_dict": {f"matcher.{k}": v for k, v in sd.items()}}, path)
    elif layout == "release":
        torch.save({"model": {"models": {"matcher": sd}}}, path)
    else:
        save_checkpoint(path, src, "tiny")
    train(tiny_run(triplets, tmp_path / "run", model=target, steps=1, lr=1e-12, init=str(path)))
    got = read_checkpoint(tmp_path / "run/last.pt")["state_dict"]
    for key in ("backbone.conv1.weight", "loftr_coarse.layers.0.q_proj.weight"):
        assert torch.allclose(got[key], sd[key])
    if source == "geoloftr":
        assert torch.allclose(got["backbone_depth.conv1.weight"], sd["backbone_depth.conv1.weight"])


def _cli(args: list[str]):
    return CliRunner().invoke(app, ["train", *args])


@pytest.mark.parametrize("extra, message", [
    (["--config", "huge"], "unknown model config 'huge'"),
    (["--steps", "0"], "--steps 0: must be a positive integer"),
    (["--batch", "-1"], "--batch -1: must be a positive integer"),
    (["--model", "superglue"], "--model 'superglue'"),
    (["--val-fraction", "1.5"], "--val-fraction 1.5"),
    (["--geo-lr-scale", "0"], "--geo-lr-scale 0.0: must be a positive number"),
    (["--gate-lr", "-1"], "--gate-lr -1.0: must be a positive number"),
    (["--map-image-dropout", "1"], "--map-image-dropout 1.0: must lie in [0, 1)"),
    (["--model", "loftr", "--map-image-dropout", "0.5"], "needs --model geoloftr"),
    (["--ungated-dropout"], "--ungated-dropout acts on the windows --map-image-dropout blanks"),
    # options that would act on nothing for the model or config (found by probing)
    (["--model", "loftr", "--config", "aliked-sunlit"], "which --model loftr lacks; use --config aliked-tuned"),
    (["--model", "loftr", "--geo-lr-scale", "10"], "--geo-lr-scale needs --model geoloftr"),
    (["--model", "loftr", "--config", "aliked", "--gate-lr", "0.01"], "--gate-lr needs --model geoloftr"),
    (["--config", "tiny", "--gate-lr", "0.01"], "--config tiny have no gates"),
    (["--config", "tiny", "--backbone-lr-scale", "0.1"], "--config tiny trains none: use one of aliked-tuned,"),
    (["--config", "aliked", "--backbone-lr-scale", "0.1"], "--config aliked trains none"),
])
def test_bad_options(triplets, tmp_path, extra, message):
    res = _cli(["--triplets", str(triplets), "--out", str(tmp_path / "r"), *extra])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


def test_options_that_act_on_nothing_do_not_strand_a_run_that_has_them():
    """A run started before they were refused resumes with its saved settings."""
    TrainConfig(triplets="t", out="o", model="loftr", gate_lr=0.01).check(new_run=False)
    TrainConfig(triplets="t", out="o", config="aliked-tuned", backbone_lr_scale=0.3, gate_lr=0.01).check()


def test_out_naming_a_file_is_refused_before_any_work(triplets, tmp_path):
    (tmp_path / "afile").write_text("x\n")
    res = _cli(["--triplets", str(triplets), "--out", str(tmp_path / "afile"), "--config", "tiny"])
    assert res.exit_code == 2 and "--out" in res.output and "is a file; give a folder" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and (tmp_path / "afile").read_text() == "x\n"


def test_bad_folders(triplets, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    res = _cli(["--triplets", str(empty), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "no manifest.json" in res.output and not (tmp_path / "r").exists()
    write_json(empty / "manifest.json", {"meta": {}, "count": 0, "items": {}})  # a writer run that made none
    res = _cli(["--triplets", str(empty), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "triplets" in res.output and len(res.output.strip().splitlines()) == 1
    (tmp_path / "busy").mkdir()
    save_checkpoint(tmp_path / "busy/last.pt", build_model("loftr", get_config("tiny")), "tiny")
    res = _cli(["--triplets", str(triplets), "--out", str(tmp_path / "busy")])
    assert res.exit_code == 2 and "--resume" in res.output


@pytest.mark.parametrize("kind, config, message", [
    ("geoloftr", "tiny", "keys the LoFTR lacks"),  # a Geo-LoFTR checkpoint for --model loftr
    ("loftr", "compact", "shapes differ"),  # a compact checkpoint for the tiny config
])
def test_wrong_checkpoint(triplets, tmp_path, kind, config, message):
    path = tmp_path / "other.pt"
    save_checkpoint(path, build_model(kind, get_config(config)), config)
    res = _cli(["--model", "loftr", "--config", "tiny", "--triplets", str(triplets), "--out", str(tmp_path / "r"),
                "--init", str(path)])
    assert res.exit_code == 2 and message in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "r/last.pt").exists()


def test_unreadable_init(triplets, tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="not a checkpoint torch can load"):
        train(tiny_run(triplets, tmp_path / "r", init=str(tmp_path / "junk.pt")))
    (tmp_path / "text.pt").write_text("hello\n")  # found by probing: a KeyError traceback
    res = _cli(["--triplets", str(triplets), "--out", str(tmp_path / "r"), "--config", "tiny", "--init",
                str(tmp_path / "text.pt")])
    assert res.exit_code == 2 and f"{tmp_path / 'text.pt'} is not a checkpoint" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


@pytest.mark.parametrize("damage", ["cut", "junk"])
def test_resume_from_a_damaged_last_checkpoint_says_what_to_do(triplets, tmp_path, damage):
    """Found by probing: a last.pt cut short (OSError) or overwritten with junk (KeyError) gave tracebacks."""
    train(tiny_run(triplets, tmp_path / "run", steps=2, val_every=2, ckpt_every=2))
    last = tmp_path / "run/last.pt"
    data = last.read_bytes()
    last.write_bytes(data[:len(data) // 2] if damage == "cut" else bytes(range(256)) * 40)
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()}
    res = _cli(["--triplets", str(triplets), "--out", str(tmp_path / "run"), "--config", "tiny", "--resume"])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert f"{last} is not a checkpoint" in res.output and f"--init {tmp_path / 'run/best.pt'}" in res.output
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()} == before


class _Oracle(torch.nn.Module):
    """Matches every coarse query cell to its true window position plus a fixed error (pixels)."""

    def __init__(self, error_px: float):
        super().__init__()
        self.error_px = error_px

    def forward(self, batch):
        pts = coarse_cell_pixels((SIZE // 8, SIZE // 8))
        uv, valid = warp_query_to_window(batch, pts)
        b_ids, i_ids = torch.where(valid)
        return {"b_ids": b_ids, "mkpts0": pts[i_ids], "mkpts1": uv[b_ids, i_ids] + self.error_px / 2**0.5}


@pytest.mark.parametrize("error_px, p1, p3", [(0.0, 1.0, 1.0), (2.0, 0.0, 1.0), (5.0, 0.0, 0.0)])
def test_validation_precision(triplets, error_px, p1, p3):
    """Precision at 1 / 3 px counts matches whose ground-truth warp lies within 1 / 3 px of the prediction."""
    val = TripletDataset(triplets, split="val")
    m = evaluate(_Oracle(error_px), DataLoader(val, batch_size=4), torch.device("cpu"))
    assert m["val_precision_1px"] == pytest.approx(p1) and m["val_precision_3px"] == pytest.approx(p3)
    assert m["val_pairs"] == len(val) and m["val_matches_per_pair"] > 10


def test_torchrun_two_cpu_processes(triplets, tmp_path):
    """DDP with gloo: two processes, each its share of the batches; rank 0 writes the run folder."""
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "mbl.cli",
           "train", "--triplets", str(triplets), "--out", str(run), "--config", "tiny", "--steps", "2",
           "--batch", "2", "--val-every", "2", "--ckpt-every", "2"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, cwd=Path(__file__).parents[1])
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("finished at step 2") == 1  # only rank 0 reports
    state = read_checkpoint(run / "last.pt")["extra"]["train"]
    assert state["step"] == 2 and len(state["rng"]) == 2
    assert list(losses_of(run)) == [1, 2]


def _logged_and_bench_val(triplets: Path, tmp_path: Path) -> tuple[dict, dict]:
    """The last validation `train` logged in tmp_path/run, and `bench val`'s row for its last checkpoint."""
    with open(tmp_path / "run/metrics.csv", newline="") as f:
        logged = [r for r in csv.DictReader(f) if r["val_precision_3px"]][-1]
    res = CliRunner().invoke(app, ["bench", "val", "--weights", f"run={tmp_path / 'run/last.pt'}", "--triplets",
                                   f"plain={triplets}", "--out", str(tmp_path / "val")])
    assert res.exit_code == 0, res.output
    return logged, json.loads((tmp_path / "val/val.json").read_text())["rows"][0]


def test_bench_val_scores_a_checkpoint_as_training_validated_it(triplets, tmp_path):
    """`bench val` on a run's last checkpoint gives the precision the run logged at that step."""
    train(tiny_run(triplets, tmp_path / "run", steps=4, val_every=4, ckpt_every=4))
    logged, row = _logged_and_bench_val(triplets, tmp_path)
    assert (row["checkpoint"], row["triplets"], row["relit_windows"]) == ("run", "plain", False)
    for key in ("val_precision_1px", "val_precision_3px", "val_matches_per_pair"):
        assert row[key] == pytest.approx(float(logged[key]), rel=1e-4, abs=1e-6), key
    assert "| run | plain | no |" in (tmp_path / "val/val.md").read_text()


def test_an_oracle_depth_run_trains_on_the_true_surface_and_localize_refuses_it(triplets, tmp_path):
    """`--depth-input truth`: Geo-LoFTR's I_C is the window's true-surface depth (normalised as the
    product's), the checkpoint says so, bench val feeds it that depth, and localize will not fly it."""
    from geoloftr.preprocess import normalize_depth
    from geoloftr.triplet_dataset import depth_input_of

    product = np.array([[2.0, 4.0], [np.nan, 1.0]], np.float16) / 4
    truth = np.array([[8.0, 6.0], [5.0, np.nan]], np.float32)  # metres below z_top
    np.testing.assert_array_equal(depth_input_of({"depth1": product, "truth_depth1": truth}, "truth"),
                                  [[1.0, 0.75], [0.625, 0.0]])
    np.testing.assert_array_equal(depth_input_of({"depth1": product, "truth_depth1": truth}, "product"),
                                  [[0.5, 1.0], [0.0, 0.25]])
    ds = TripletDataset(triplets, "all", depth_input="truth")
    bumpy = {**ds.arrays(0)}
    bumpy["truth_depth1"] = bumpy["truth_depth1"] + np.linspace(0, 3, bumpy["truth_depth1"].shape[1])
    ds.arrays = lambda i: bumpy  # the test site's product DTM is its true surface: make them differ
    np.testing.assert_allclose(ds[0]["depth1"][0].numpy(), normalize_depth(bumpy["truth_depth1"]))
    train(tiny_run(triplets, tmp_path / "run", steps=4, val_every=4, ckpt_every=4, depth_input="truth"))
    assert read_checkpoint(tmp_path / "run/last.pt")["extra"]["depth_input"] == "truth"
    logged, row = _logged_and_bench_val(triplets, tmp_path)
    assert row["val_precision_3px"] == pytest.approx(float(logged["val_precision_3px"]), rel=1e-4, abs=1e-6)
    renders = triplets.parent / "renders"
    query, map_path = sorted(renders.glob("queries/*.png"))[0], sorted(renders.glob("maps/*.tif"))[0]
    res = CliRunner().invoke(app, ["localize", str(query), "--map", str(map_path), "--matcher", "geoloftr",
                                   "--weights", str(tmp_path / "run/last.pt")])
    assert res.exit_code == 2 and "oracle experiment" in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("extra, message", [
    (["--depth-input", "lidar"], "--depth-input 'lidar': choose one of product, truth"),
    (["--model", "loftr", "--depth-input", "truth"], "--depth-input needs --model geoloftr"),
])
def test_bad_depth_input(triplets, tmp_path, extra, message):
    res = _cli(["--triplets", str(triplets), "--out", str(tmp_path / "r"), "--config", "tiny", *extra])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "r").exists()


def test_bench_val_bad_input(triplets, tmp_path):
    res = CliRunner().invoke(app, ["bench", "val", "--weights", "no-equals-sign", "--triplets", f"t={triplets}",
                                   "--out", str(tmp_path / "val")])
    assert res.exit_code == 2 and "expected NAME=CHECKPOINT" in res.output
    assert not (tmp_path / "val").exists()


# ------------------------------------------------------------------------- notices (issue 14)


def test_resume_on_a_folder_without_a_run_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    res = _cli(["--triplets", str(tmp_path), "--out", str(tmp_path / "empty"), "--resume"])
    assert res.exit_code == 2 and "no run to resume" in res.output and "--resume" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and list((tmp_path / "empty").iterdir()) == []


def test_resume_with_another_step_count_is_refused_not_ignored(triplets, tmp_path):
    """Found by probing: `--resume --steps 8` on a 6-step run said "finished at step 6" and dropped --steps."""
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "last.pt", build_model("loftr", get_config("tiny")), "tiny",
                    extra={"train": {"config": {"steps": 6}}})
    res = _cli(["--triplets", str(triplets), "--out", str(run), "--resume", "--steps", "8"])
    assert res.exit_code == 2 and "was set to --steps 6" in res.output and len(res.output.strip().splitlines()) == 1


def _resumed(monkeypatch, triplets, run, *options):
    """`train --resume` with `options` on the run in `run`: the CLI's result, and the config it handed train()."""
    import geoloftr.train as train_mod

    handed = []

    def fake_train(cfg):
        handed.append(cfg)
        return {"rank": 1}  # another process's: the CLI prints nothing

    monkeypatch.setattr(train_mod, "train", fake_train)
    return _cli(["--triplets", str(triplets), "--out", str(run), "--resume", *options]), handed


@pytest.mark.parametrize("options, message", [
    (["--lr", "0.5"], "--lr 0.5: the run in {run} was set to --lr 0.002"),
    (["--config", "aliked"], "--config aliked: the run in {run} was set to --config tiny"),
    (["--model", "geoloftr"], "--model geoloftr: the run in {run} was set to --model loftr"),
    (["--lr", "0.002", "--batch", "4", "--no-augment"], "--batch 4, --no-augment: the run in {run} was set to "
                                                         "--batch 2, --augment and resumes with its saved settings; "
                                                         "drop them"),
    (["--gate-lr", "0.01"], "--gate-lr 0.01: the run in {run} was set to no --gate-lr"),
])
def test_resume_with_other_settings_is_refused_not_ignored(triplets, tmp_path, monkeypatch, options, message):
    """Found by probing: `--resume --lr 0.5 --config aliked --batch 4` resumed the tiny run at its own rate."""
    run = tmp_path / "run"
    run.mkdir()
    saved = dataclasses.asdict(tiny_run(triplets, run, model="loftr"))
    save_checkpoint(run / "last.pt", build_model("loftr", get_config("tiny")), "tiny", extra={"train": {"config": saved}})
    res, handed = _resumed(monkeypatch, triplets, run, *options)
    assert res.exit_code == 2 and message.format(run=run) in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not handed
    # the same values as the run's (the same command plus --resume), or none, resume it; runtime options may change
    for same in (["--model", "loftr", "--config", "tiny", "--lr", "0.002", "--batch", "2", "--augment",
                  "--steps", "8", "--workers", "1", "--stop-at", "4"], []):
        res, handed = _resumed(monkeypatch, triplets, run, *same)
        assert res.exit_code == 0 and len(handed) == 1, res.output


@pytest.mark.parametrize("checkpointed", [True, False])
def test_ctrl_c_says_how_to_continue(tmp_path, monkeypatch, checkpointed):
    import geoloftr.train as train_mod

    run = tmp_path / "run"

    def interrupted(cfg):
        if checkpointed:
            run.mkdir()
            (run / "last.pt").write_bytes(b"x")
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "train", interrupted)
    res = _cli(["--triplets", str(tmp_path), "--out", str(run)])
    assert res.exit_code == 130, res.output
    if checkpointed:
        assert "plus --resume" in res.output, res.output
    else:
        assert "--resume" not in res.output and "start again" in res.output, res.output
