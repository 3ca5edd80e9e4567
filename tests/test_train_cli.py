"""`mars-mbl train` refusing what it cannot do, each with a one-line message and before any work: bad
options and options that would act on nothing, an --out naming a file, bad triplets and run folders,
checkpoints for another model or config, an unreadable --init, a damaged last.pt, bad --depth-input, and the notices of
issue 14 (resume refusals, ctrl-c)."""

from __future__ import annotations

import dataclasses

import pytest
from train_scene import tiny_run
from typer.testing import CliRunner

from geoloftr.checkpoints import save_checkpoint
from geoloftr.config import get_config
from geoloftr.model import build_model
from geoloftr.recipe import TrainConfig
from geoloftr.train import train
from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from mbl.cli import app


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
def test_bad_options(train_triplets, tmp_path, extra, message):
    res = _cli(["--triplets", str(train_triplets), "--out", str(tmp_path / "r"), *extra])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


def test_options_that_act_on_nothing_do_not_strand_a_run_that_has_them():
    """A run started before they were refused resumes with its saved settings."""
    TrainConfig(triplets="t", out="o", model="loftr", gate_lr=0.01).check(new_run=False)
    TrainConfig(triplets="t", out="o", config="aliked-tuned", backbone_lr_scale=0.3, gate_lr=0.01).check()


def test_out_naming_a_file_is_refused_before_any_work(train_triplets, tmp_path):
    (tmp_path / "afile").write_text("x\n")
    res = _cli(["--triplets", str(train_triplets), "--out", str(tmp_path / "afile"), "--config", "tiny"])
    assert res.exit_code == 2 and "--out" in res.output and "is a file; give a folder" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and (tmp_path / "afile").read_text() == "x\n"


def test_bad_folders(train_triplets, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    res = _cli(["--triplets", str(empty), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "no manifest.json" in res.output and not (tmp_path / "r").exists()
    write_json(empty / "manifest.json", {"meta": {}, "count": 0, "items": {}})  # a writer run that made none
    res = _cli(["--triplets", str(empty), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "triplets" in res.output and len(res.output.strip().splitlines()) == 1
    (tmp_path / "busy").mkdir()
    save_checkpoint(tmp_path / "busy/last.pt", build_model("loftr", get_config("tiny")), "tiny")
    res = _cli(["--triplets", str(train_triplets), "--out", str(tmp_path / "busy")])
    assert res.exit_code == 2 and "--resume" in res.output


@pytest.mark.parametrize("kind, config, message", [
    ("geoloftr", "tiny", "keys the LoFTR lacks"),  # a Geo-LoFTR checkpoint for --model loftr
    ("loftr", "compact", "shapes differ"),  # a compact checkpoint for the tiny config
])
def test_wrong_checkpoint(train_triplets, tmp_path, kind, config, message):
    path = tmp_path / "other.pt"
    save_checkpoint(path, build_model(kind, get_config(config)), config)
    res = _cli(["--model", "loftr", "--config", "tiny", "--triplets", str(train_triplets), "--out", str(tmp_path / "r"),
                "--init", str(path)])
    assert res.exit_code == 2 and message in res.output and len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "r/last.pt").exists()


def test_unreadable_init(train_triplets, tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="not a checkpoint torch can load"):
        train(tiny_run(train_triplets, tmp_path / "r", init=str(tmp_path / "junk.pt")))
    (tmp_path / "text.pt").write_text("hello\n")  # found by probing: a KeyError traceback
    res = _cli(["--triplets", str(train_triplets), "--out", str(tmp_path / "r"), "--config", "tiny", "--init",
                str(tmp_path / "text.pt")])
    assert res.exit_code == 2 and f"{tmp_path / 'text.pt'} is not a checkpoint" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


@pytest.mark.parametrize("damage", ["cut", "junk"])
def test_resume_from_a_damaged_last_checkpoint_says_what_to_do(train_triplets, tmp_path, damage):
    """Found by probing: a last.pt cut short (OSError) or overwritten with junk (KeyError) gave tracebacks."""
    train(tiny_run(train_triplets, tmp_path / "run", steps=2, val_every=2, ckpt_every=2))
    last = tmp_path / "run/last.pt"
    data = last.read_bytes()
    last.write_bytes(data[:len(data) // 2] if damage == "cut" else bytes(range(256)) * 40)
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()}
    res = _cli(["--triplets", str(train_triplets), "--out", str(tmp_path / "run"), "--config", "tiny", "--resume"])
    assert res.exit_code == 2 and len(res.output.strip().splitlines()) == 1, res.output
    assert f"{last} is not a checkpoint" in res.output and f"--init {tmp_path / 'run/best.pt'}" in res.output
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()} == before


# ------------------------------------------------------------------------- notices (issue 14)


def test_resume_on_a_folder_without_a_run_is_refused(tmp_path):
    (tmp_path / "empty").mkdir()
    res = _cli(["--triplets", str(tmp_path), "--out", str(tmp_path / "empty"), "--resume"])
    assert res.exit_code == 2 and "no run to resume" in res.output and "--resume" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and list((tmp_path / "empty").iterdir()) == []


def test_resume_with_another_step_count_is_refused_not_ignored(train_triplets, tmp_path):
    """Found by probing: `--resume --steps 8` on a 6-step run said "finished at step 6" and dropped --steps."""
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "last.pt", build_model("loftr", get_config("tiny")), "tiny",
                    extra={"train": {"config": {"steps": 6}}})
    res = _cli(["--triplets", str(train_triplets), "--out", str(run), "--resume", "--steps", "8"])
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
def test_resume_with_other_settings_is_refused_not_ignored(train_triplets, tmp_path, monkeypatch, options, message):
    """Found by probing: `--resume --lr 0.5 --config aliked --batch 4` resumed the tiny run at its own rate."""
    run = tmp_path / "run"
    run.mkdir()
    saved = dataclasses.asdict(tiny_run(train_triplets, run, model="loftr"))
    save_checkpoint(run / "last.pt", build_model("loftr", get_config("tiny")), "tiny", extra={"train": {"config": saved}})
    res, handed = _resumed(monkeypatch, train_triplets, run, *options)
    assert res.exit_code == 2 and message.format(run=run) in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not handed
    # the same values as the run's (the same command plus --resume), or none, resume it; runtime options may change
    for same in (["--model", "loftr", "--config", "tiny", "--lr", "0.002", "--batch", "2", "--augment",
                  "--steps", "8", "--workers", "1", "--stop-at", "4"], []):
        res, handed = _resumed(monkeypatch, train_triplets, run, *same)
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


@pytest.mark.parametrize("extra, message", [
    (["--depth-input", "lidar"], "--depth-input 'lidar': choose one of product, truth"),
    (["--model", "loftr", "--depth-input", "truth"], "--depth-input needs --model geoloftr"),
])
def test_bad_depth_input(train_triplets, tmp_path, extra, message):
    res = _cli(["--triplets", str(train_triplets), "--out", str(tmp_path / "r"), "--config", "tiny", *extra])
    assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "r").exists()
