"""`mbl.localize.config` and `mars-mbl localize --config`: a TOML or a named config sets the pipeline and
flags override it, a pose JSON's `config` block reads back, the match selection follows the matcher unless
the config sets it, and a bad config is one line with exit 2."""

from __future__ import annotations

import json
import sys

import pytest
from test_localize import assert_localized
from typer.testing import CliRunner

from mbl.cli import app
from mbl.localize import LocalizeConfig
from mbl.matchers import Matcher

runner = CliRunner()


def test_config_file_sets_the_pipeline_and_flags_override_it(scene, tmp_path):
    conf = tmp_path / "loc.toml"
    conf.write_text('search_size_m = 60.0\nresize_long_side = 480\naccept = "permissive"\n\n'
                    "[plausibility]\naltitude_m = [5, 400]\n\n[relight_config]\nsky = 0.1\n")
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--matcher", "sift", "--prior", scene.prior, "--config", str(conf),
                              "--search-size", "80", "--out", str(out)])
    assert res.exit_code == 0, res.output
    pose = json.loads(out.read_text())
    cfg = pose["config"]  # the pose records what it was made with
    assert cfg["search_size_m"] == 80.0 and cfg["resize_long_side"] == 480 and cfg["accept"] == "permissive"
    assert cfg["plausibility"]["altitude_m"] == [5.0, 400.0] and cfg["relight_config"]["sky"] == 0.1
    assert cfg["window_width_m"] == LocalizeConfig().window_width_m  # keys left out keep the defaults
    assert cfg["min_matches"] == 100 and cfg["top_k_per_window"] == 500  # SIFT's own, the paper's
    c0, r0, c1, r1 = pose["search_area_px"]
    assert c1 - c0 == 320  # --search-size 80 m at 0.25 m/px, not the file's 60 m
    assert_localized(pose, scene)


def test_named_configs_and_a_pose_jsons_config_block_load():
    from mbl.localize import CONFIGS, load_config

    assert load_config("default") == LocalizeConfig()
    assert load_config("per-pair") == LocalizeConfig(per_pair=True)
    assert set(CONFIGS) >= {"default", "per-pair"}


def test_a_config_file_reads_back_the_config_a_pose_records(tmp_path):
    from dataclasses import asdict

    from mbl.localize import load_config

    cfg = LocalizeConfig(search_size_m=250.0, per_pair=True, accept="strict").for_matcher(Matcher())
    lines = [f"{k} = {json.dumps(v)}" for k, v in asdict(cfg).items() if not isinstance(v, dict)]
    for table in ("plausibility", "relight_config"):
        lines += [f"[{table}]", *(f"{k} = {json.dumps(v)}" for k, v in asdict(cfg)[table].items())]
    (tmp_path / "c.toml").write_text("\n".join(lines))
    assert load_config(tmp_path / "c.toml") == cfg


def test_match_selection_is_the_matchers_unless_the_config_sets_it():
    from mbl.matchers.loftr import LoftrMatcher

    assert LocalizeConfig().min_matches is None  # left to the matcher
    paper = LocalizeConfig().for_matcher(Matcher())
    assert (paper.top_k_per_window, paper.min_matches) == (500, 100)
    learned = LocalizeConfig().for_matcher(LoftrMatcher)
    assert (learned.top_k_per_window, learned.min_matches) == (2000, 1000)
    assert LocalizeConfig(min_matches=50).for_matcher(LoftrMatcher).min_matches == 50  # a user's value wins


@pytest.mark.parametrize("name, content, message", [
    ("unknown name", None, "no such named configuration; choose one of default, per-pair"),
    ("missing.toml", None, "no such config file"),
    ("broken.toml", "search_size_m = = 3", "not valid TOML"),
    ("unknown key.toml", "search_radius_m = 3.0", "unknown key 'search_radius_m'"),
    ("unknown nested key.toml", "[relight_config]\nskies = 0.1", "unknown key 'relight_config.skies'"),
    ("wrong type.toml", 'window_width_m = "wide"', "window_width_m = 'wide': expected a number"),
    ("no window.toml", "window_width_m = 0.0", "window_width_m = 0.0: must be a finite number of metres > 0"),
    ("table as value.toml", "plausibility = 3", "plausibility is a table"),
    ("no matches.toml", "min_matches = 0", "min_matches = 0: expected a whole number >= 1"),
    ("bad level.toml", 'accept = "loose"', "accept = 'loose': choose one of"),
    ("bad relight.toml", "[relight_config]\nsky = 2.0", "sky term 2.0 must be in (0, 1)"),
    ("unknown table key.toml", "[plausibility]\nfoo = 1", "unknown key 'plausibility.foo'; known in [plausibility]:"),
    ("shadow out of range.toml", "shadow_intensity = 300", "shadow_intensity = 300: must be 0..254"),
    ("share out of range.toml", "max_invalid_elevation = 1.5", "max_invalid_elevation = 1.5: must be 0..1"),
])
def test_a_bad_config_is_one_line_and_exit_2(scene, tmp_path, monkeypatch, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    monkeypatch.setattr(sys.modules["mbl.localize"], "make_matcher", lambda *a, **k: pytest.fail("the work started"))
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(scene.query), "--map", str(scene.map), "--dtm", str(scene.dtm),
                              "--config", name if content is None and not name.endswith(".toml") else str(path),
                              "--out", str(out)])
    assert res.exit_code == 2, res.output
    text = res.output.strip()
    assert "\n" not in text and "Traceback" not in text
    assert text.startswith("error:") and message in text, text
    assert not out.exists()
