"""`mars-mbl train` and geoloftr.train on tiny triplets made by the real writer from a synthetic renders folder
(`train_scene`, the `train_triplets` fixture): the train/val split, resuming bit for bit, workers, the loss
going down, what checkpoints carry, --init, validation precision, torchrun, `bench val` and oracle depth."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader
from train_scene import QUERIES, SIZE, VAL_FRACTION, losses_of, tiny_run
from typer.testing import CliRunner

from geoloftr.checkpoints import load_model, read_checkpoint, save_checkpoint
from geoloftr.config import get_config
from geoloftr.model import build_model, coarse_cell_pixels
from geoloftr.train import evaluate, train
from geoloftr.triplet_dataset import TripletDataset
from geoloftr.triplets import val_queries
from geoloftr.warp import warp_query_to_window
from mbl.cli import app


def test_split_holds_out_whole_queries(train_triplets):
    val = val_queries(QUERIES, VAL_FRACTION)
    assert 0 < len(val) < len(QUERIES)
    ds = TripletDataset(train_triplets, split="all")
    held = {e["query"] for e in ds.entries if e["split"] == "val"}
    assert held == val and {e["query"] for e in ds.entries if e["split"] == "train"}.isdisjoint(held)


def test_resume_is_bit_for_bit(train_triplets, tmp_path):
    """Stopped at step 3 (mid-epoch, between checkpoints 2 and 4) and resumed: identical to one run."""
    whole = train(tiny_run(train_triplets, tmp_path / "whole", batch=4))  # 4 steps per epoch: crosses one
    first = train(tiny_run(train_triplets, tmp_path / "split", batch=4, stop_at=3))
    assert first["stopped"] and first["step"] == 3
    state = read_checkpoint(tmp_path / "split/last.pt")["extra"]["train"]
    assert state["step"] == 3 and set(state["rng"][0]) >= {"torch", "numpy", "python"}
    rest = train(tiny_run(train_triplets, tmp_path / "split", batch=4, steps=999, lr=1.0, resume=True))  # saved settings win
    assert rest["step"] == whole["step"] == 8 and not rest["stopped"]
    assert losses_of(tmp_path / "split") == losses_of(tmp_path / "whole")
    a = read_checkpoint(tmp_path / "whole/last.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "split/last.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_workers_do_not_change_the_run(train_triplets, tmp_path):
    """Data order and augmentation depend on seeds only, not on which process loads a batch."""
    train(tiny_run(train_triplets, tmp_path / "w0", steps=3, val_every=3, ckpt_every=3))
    train(tiny_run(train_triplets, tmp_path / "w2", steps=3, val_every=3, ckpt_every=3, workers=2))
    assert losses_of(tmp_path / "w0") == losses_of(tmp_path / "w2")


def test_loss_goes_down(train_triplets, tmp_path):
    result = train(tiny_run(train_triplets, tmp_path / "run", steps=40, lr=5e-3, val_every=40, ckpt_every=40))
    loss = [float(v) for v in losses_of(tmp_path / "run").values()]
    assert np.mean(loss[-8:]) < 0.7 * np.mean(loss[:4])
    assert 0 <= result["val"]["val_precision_3px"] <= 1 and result["val"]["val_pairs"] > 0


def test_cli_writes_checkpoints_localize_loads(train_triplets, tmp_path):
    run = tmp_path / "runs/cli"
    res = CliRunner().invoke(app, ["train", "--model", "loftr", "--triplets", str(train_triplets), "--out", str(run),
                                   "--config", "tiny", "--steps", "4", "--batch", "2", "--val-every", "2",
                                   "--ckpt-every", "2", "--seed", "3"])
    assert res.exit_code == 0, res.output
    assert "finished at step 4" in res.output
    assert load_model(run / "last.pt", "loftr").config.name == "tiny"
    assert load_model(run / "best.pt", "loftr").kind == "loftr"
    from geoloftr.checkpoints import read_checkpoint

    size = TripletDataset(train_triplets, "all").meta["size"]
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
def test_init_from_checkpoints(train_triplets, tmp_path, layout, source, target):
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
    train(tiny_run(train_triplets, tmp_path / "run", model=target, steps=1, lr=1e-12, init=str(path)))
    got = read_checkpoint(tmp_path / "run/last.pt")["state_dict"]
    for key in ("backbone.conv1.weight", "loftr_coarse.layers.0.q_proj.weight"):
        assert torch.allclose(got[key], sd[key])
    if source == "geoloftr":
        assert torch.allclose(got["backbone_depth.conv1.weight"], sd["backbone_depth.conv1.weight"])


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
def test_validation_precision(train_triplets, error_px, p1, p3):
    """Precision at 1 / 3 px counts matches whose ground-truth warp lies within 1 / 3 px of the prediction."""
    val = TripletDataset(train_triplets, split="val")
    m = evaluate(_Oracle(error_px), DataLoader(val, batch_size=4), torch.device("cpu"))
    assert m["val_precision_1px"] == pytest.approx(p1) and m["val_precision_3px"] == pytest.approx(p3)
    assert m["val_pairs"] == len(val) and m["val_matches_per_pair"] > 10


def test_torchrun_two_cpu_processes(train_triplets, tmp_path):
    """DDP with gloo: two processes, each its share of the batches; rank 0 writes the run folder."""
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "mbl.cli",
           "train", "--triplets", str(train_triplets), "--out", str(run), "--config", "tiny", "--steps", "2",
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


def test_bench_val_scores_a_checkpoint_as_training_validated_it(train_triplets, tmp_path):
    """`bench val` on a run's last checkpoint gives the precision the run logged at that step."""
    train(tiny_run(train_triplets, tmp_path / "run", steps=4, val_every=4, ckpt_every=4))
    logged, row = _logged_and_bench_val(train_triplets, tmp_path)
    assert (row["checkpoint"], row["triplets"], row["relit_windows"]) == ("run", "plain", False)
    for key in ("val_precision_1px", "val_precision_3px", "val_matches_per_pair"):
        assert row[key] == pytest.approx(float(logged[key]), rel=1e-4, abs=1e-6), key
    assert "| run | plain | no |" in (tmp_path / "val/val.md").read_text()


def test_an_oracle_depth_run_trains_on_the_true_surface_and_localize_refuses_it(train_triplets, tmp_path):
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
    ds = TripletDataset(train_triplets, "all", depth_input="truth")
    bumpy = {**ds.arrays(0)}
    bumpy["truth_depth1"] = bumpy["truth_depth1"] + np.linspace(0, 3, bumpy["truth_depth1"].shape[1])
    ds.arrays = lambda i: bumpy  # the test site's product DTM is its true surface: make them differ
    np.testing.assert_allclose(ds[0]["depth1"][0].numpy(), normalize_depth(bumpy["truth_depth1"]))
    train(tiny_run(train_triplets, tmp_path / "run", steps=4, val_every=4, ckpt_every=4, depth_input="truth"))
    assert read_checkpoint(tmp_path / "run/last.pt")["extra"]["depth_input"] == "truth"
    logged, row = _logged_and_bench_val(train_triplets, tmp_path)
    assert row["val_precision_3px"] == pytest.approx(float(logged["val_precision_3px"]), rel=1e-4, abs=1e-6)
    renders = train_triplets.parent / "renders"
    query, map_path = sorted(renders.glob("queries/*.png"))[0], sorted(renders.glob("maps/*.tif"))[0]
    res = CliRunner().invoke(app, ["localize", str(query), "--map", str(map_path), "--matcher", "geoloftr",
                                   "--weights", str(tmp_path / "run/last.pt")])
    assert res.exit_code == 2 and "oracle experiment" in res.output and "Traceback" not in res.output


def test_bench_val_bad_input(train_triplets, tmp_path):
    res = CliRunner().invoke(app, ["bench", "val", "--weights", "no-equals-sign", "--triplets", f"t={train_triplets}",
                                   "--out", str(tmp_path / "val")])
    assert res.exit_code == 2 and "expected NAME=CHECKPOINT" in res.output
    assert not (tmp_path / "val").exists()
