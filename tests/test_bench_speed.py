"""`mbl.bench.speed` and `mars-mbl bench speed`: LoFTR and Geo-LoFTR timed per window and per query grid
beside the paper's figures, a depth branch lit by the query's sun, and bad input."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from mbl.bench.speed import SpeedConfig, run_speed
from mbl.cli import app

runner = CliRunner()

def test_speed_measures_both_models_beside_the_paper(tmp_path):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rep = run_speed(tmp_path, SpeedConfig(configs=("tiny",), size=(64, 48), repeats=2, warmup=1,
                                              search_size_m=100.0), show_progress=False)
    finally:
        torch.set_num_threads(threads)
    assert [m["kind"] for m in rep["models"]] == ["loftr", "geoloftr"]
    assert rep["grid_windows"] == 2  # 400 px of map at 0.25 m/px: the 1024 px windows shrink to fit
    for m in rep["models"]:
        for part in m["per_window"].values():
            assert part["median_s"] > 0 and part["runs"] == 2 and part["peak_memory_bytes"] > 0
        assert set(m["per_query_grid"]) == {"naive", "cold", "cached"}
    assert rep["ratios"]["paper forward, Geo-LoFTR / LoFTR"] == pytest.approx(887 / 543)
    assert "forward (tiny), Geo-LoFTR / LoFTR" in rep["ratios"]
    md = (tmp_path / "speed.md").read_text()
    assert "543 +- 3" in md and "887 +- 27" in md and "Jetson AGX Xavier" in md and rep["hardware"] in md
    assert json.loads((tmp_path / "speed.json").read_text())["grid_windows"] == 2


def test_speed_times_a_depth_branch_lit_by_the_query_sun():
    """bench speed gives the models a query sun, so a Geo-LoFTR `aliked-sunlit` is timed, not refused."""
    import torch

    from mbl.bench.speed import measure_model

    m = measure_model("geoloftr", "aliked-sunlit", SpeedConfig(size=(64, 48), repeats=1, warmup=0,
                                                               search_size_m=100.0), torch.device("cpu"), n_windows=1)
    assert m["per_window"]["map_side"]["median_s"] > 0


def test_bad_speed_input(tmp_path):
    r = runner.invoke(app, ["bench", "speed", "--configs", "huge", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "unknown model config" in r.output
    r = runner.invoke(app, ["bench", "speed", "--size", "100x50", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "multiples of 8" in r.output
