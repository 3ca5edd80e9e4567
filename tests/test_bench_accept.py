"""`mars-mbl bench accept`: acceptance calibrated from bench rows, and rows re-judged by a calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from martian_cli.errors import UserError
from mbl.acceptance import FEATURES
from mbl.bench.accept import (
    calibrate,
    calibration_rows,
    check_installable,
    fit_logistic,
    lowest_threshold,
    wrong_rate_bound,
)
from mbl.bench.rows import judged, read_rows
from mbl.cli import app


def _rows(n=400, seed=0):
    """Poses of two matchers: right ones (< 5 m) have more inliers, spread wider, a weaker runner-up;
    the two kinds overlap, as on a badly lit map."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        right = rng.random() < 0.6
        inl = int(rng.lognormal(np.log(60 if right else 15), 0.5)) + 8
        rows.append({"experiment": "sun-az", "condition": "az0", "query": i, "matcher": ("sift", "disk-lg")[i % 2],
                     "status": "ok", "num_inliers": inl, "ev_inlier_ratio": float(rng.uniform(0.2, 0.6) if right else rng.uniform(0.05, 0.3)),
                     "ev_hull_share": float(rng.uniform(0.1, 0.6) if right else rng.uniform(0.0, 0.2)),
                     "ev_reprojection_rms_px": float(rng.uniform(0.4, 1.0)), "ev_windows_with_inliers": int(rng.integers(1, 4)),
                     "ev_runner_up_inliers": int(rng.integers(0, 20)), "ev_tilt_deg": 1.0,
                     "ev_altitude_above_ground_m": 100.0, "ev_confidence": None,
                     "position_sigma_m": float(rng.uniform(0.05, 0.4) if right else rng.uniform(0.1, 1.2)),
                     "pose_error_m": float(rng.uniform(0.1, 2.0) if right else rng.uniform(6, 300)),
                     "pose_error_xy_m": 0.0, "pose_error_z_m": 0.0, "pose_rotation_error_deg": 0.0,
                     "error_m": None, "reason": None})
    return rows


def test_logistic_fit_separates_and_thresholds_meet_their_targets():
    X = np.random.default_rng(0).normal(size=(500, 2))
    y = (X[:, 0] + 0.3 * X[:, 1] > 0).astype(float)
    coef, _ = fit_logistic(X, y)
    assert coef[0] > 3 * abs(coef[1]) > 0
    conf, wrong = np.array([0.1, 0.4, 0.6, 0.7, 0.9, 0.95]), np.array([True, True, True, False, False, False])
    assert lowest_threshold(conf, wrong, 0.01, 0.2) == 0.7
    assert lowest_threshold(conf, wrong, 0.01, 0.8) == 0.8  # the floor wins
    res = calibrate(_rows())
    cal = res["calibration"]
    assert cal["features"] == list(FEATURES) and cal["rows"] == 400
    for m, pt in res["points"].items():
        levels = pt["levels"]
        assert levels["default"]["wrong_ok"] <= 0.01 and levels["permissive"]["wrong_ok"] <= 0.05
        assert levels["strict"]["threshold"] >= levels["default"]["threshold"] >= levels["permissive"]["threshold"]
        assert levels["permissive"]["right_kept"] >= levels["default"]["right_kept"] > 0.3, (m, levels)


CONFIG = {"experiment": "sun-az", "protocol": {"site_seed": 100}, "matchers": {"sift": "sift", "disk-lg": "disk"}}


def _folder(tmp_path, rows, name="b", config=CONFIG):
    (tmp_path / name / "rows").mkdir(parents=True)
    (tmp_path / name / "rows" / "0-of-1.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (tmp_path / name / "config.json").write_text(json.dumps(config))
    return tmp_path / name


def _separable(n=800):
    """_rows whose wrong poses all fail plausibility (inliers inside 2% of the query): none is ever ok."""
    return [{**r, "ev_hull_share": 0.0} if r["pose_error_m"] > 5 else r for r in _rows(n)]


def test_cli_writes_the_calibration_and_install_replaces_localizes(tmp_path, monkeypatch):
    folder = _folder(tmp_path, _separable())
    installed = tmp_path / "acceptance.json"
    monkeypatch.setattr("mbl.bench.accept.CALIBRATION_FILE", installed)
    res = CliRunner().invoke(app, ["bench", "accept", str(folder), "--out", str(tmp_path / "acc"), "--install"])
    assert res.exit_code == 0, res.output
    cal = json.loads((tmp_path / "acc" / "accept.json").read_text())
    assert json.loads(installed.read_text()) == cal
    md = (tmp_path / "acc" / "accept.md").read_text()
    assert "| SIFT |" in md and "| bound | target shown |" in md
    assert "default 467 ok, 0 wrong, bound 0.6% (target shown: yes)" in md
    assert (tmp_path / "acc" / "accept.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_refuses_folders_without_rows(tmp_path):
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(app, ["bench", "accept", str(tmp_path / "empty"), "--out", str(tmp_path / "acc")])
    assert res.exit_code == 2 and "not a bench accuracy folder" in res.output and "Traceback" not in res.output
    old = _folder(tmp_path, [{k: v for k, v in r.items() if not k.startswith("pose_")} for r in _rows(5)])
    res = CliRunner().invoke(app, ["bench", "accept", str(old), "--out", str(tmp_path / "acc")])
    assert res.exit_code == 2 and "older rows lack pose_error_m" in res.output
    assert not (tmp_path / "acc").exists()


def test_rows_are_judged_by_the_installed_calibration(tmp_path, monkeypatch):
    cal = {"features": list(FEATURES), "model": {"coef": [4.0] + [0] * (len(FEATURES) - 1), "intercept": -4.0 * np.log(30)},
           "levels": {lv: {"*": 0.5} for lv in ("strict", "default", "permissive")}}
    monkeypatch.setattr("mbl.acceptance.calibration", lambda *a: cal)
    strong, weak = _rows(2)
    strong.update(num_inliers=100, ev_hull_share=0.4, pose_error_m=0.4)
    weak.update(num_inliers=20, status="ok", error_m=0.7)  # ok when it was localized; below 30 inliers now
    folder = _folder(tmp_path, [strong, weak])
    got = {r["query"]: r for r in read_rows(folder)}
    assert got[0]["status"] == "ok" and got[0]["error_m"] == 0.4
    assert got[1]["status"] == "failed" and got[1]["error_m"] is None and "low confidence" in got[1]["reason"]
    older = {k: v for k, v in weak.items() if not k.startswith("pose_")}
    assert judged(older) == older  # rows from before the pose columns stay as they were


def test_a_refined_dtm_variant_is_judged_and_calibrated_as_localize_names_it(monkeypatch):
    """localize cannot tell a refined DTM from a product one: NAME+sfs+relight[+tilt] rows take (and fit)
    the thresholds of NAME+relight[+tilt]."""
    cal = {"features": list(FEATURES), "model": {"coef": [4.0] + [0] * (len(FEATURES) - 1), "intercept": -4.0 * np.log(30)},
           "levels": {lv: {"*": 0.5, "sift+relight": 0.999} for lv in ("strict", "default", "permissive")}}
    monkeypatch.setattr("mbl.acceptance.calibration", lambda *a: cal)
    row = {**_rows(1)[0], "num_inliers": 100, "ev_hull_share": 0.4, "pose_error_m": 0.4}
    assert judged({**row, "matcher": "sift+sfs+relight+tilt"})["status"] == "ok"  # sift+relight+tilt: the pool's
    assert judged({**row, "matcher": "sift+sfs+relight"})["status"] == "failed"  # sift+relight's 0.999
    rows = _rows()
    for r in rows[::4]:  # a quarter of them, all sift's
        r["matcher"] = "disk-lg+sfs+relight"
    assert set(calibrate(rows)["points"]) == {"sift", "disk-lg", "disk-lg+relight"}


def test_accuracy_tables_show_the_share_of_ok_poses_that_are_wrong():
    from mbl.bench.report import condition_metrics

    rows = [{"status": "ok", "error_m": e} for e in (0.3, 0.8, 12.0, 40.0)] + [{"status": "failed", "error_m": None}]
    k = condition_metrics(rows)
    assert k["at1"] == pytest.approx(0.4) and k["wrong_ok"] == pytest.approx(0.5) and k["failed"] == pytest.approx(0.2)
    assert np.isnan(condition_metrics([{"status": "failed", "error_m": None}])["wrong_ok"])


def test_the_wrong_rate_bound_needs_some_300_ok_poses_to_show_one_percent():
    from mbl.bench.accept import wrong_rate_bound

    assert wrong_rate_bound(0, 300) < 0.01 < wrong_rate_bound(0, 250)  # none wrong: about 3/n
    assert wrong_rate_bound(3, 300) > 0.01  # 1% seen is not 1% shown
    assert wrong_rate_bound(2, 2) == 1.0


def test_check_judges_new_rows_by_the_installed_calibration_and_names_rows_it_was_fitted_on(tmp_path, monkeypatch):
    """--check fits nothing: rows are re-judged by the installed calibration, a wrong pose it accepts counts,
    and a folder the calibration lists among its sources is reported as in sample."""
    rows = _rows()
    cal = calibrate(rows)["calibration"]
    folder = _folder(tmp_path, rows)
    cal["sources"] = [str(folder)]
    monkeypatch.setattr("mbl.acceptance.calibration", lambda *a: cal)
    fresh = _rows(400, seed=1)
    fooled = {**fresh[0], "query": 1000, "num_inliers": 500, "ev_inlier_ratio": 0.6, "ev_hull_share": 0.6,
              "ev_runner_up_inliers": 0, "position_sigma_m": 0.05, "pose_error_m": 40.0}  # a confident wrong pose
    (tmp_path / "new").mkdir()
    new = _folder(tmp_path / "new", fresh + [fooled], config={**CONFIG, "protocol": {"site_seed": 101}})  # another site
    res = CliRunner().invoke(app, ["bench", "accept", str(new), str(folder), "--check", "--out", str(tmp_path / "chk")])
    assert res.exit_code == 0, res.output
    got = json.loads((tmp_path / "chk" / "accept-check.json").read_text())
    assert got["in_sample"] == [str(folder)]
    pooled = got["matchers"]["all"]
    assert pooled["rows"] == 801 and pooled["wrong"] >= 1 and pooled["bound"] > pooled["wrong_ok"] > 0
    assert sum(m["ok"] for k, m in got["matchers"].items() if k != "all") == pooled["ok"]
    assert "In sample" in (tmp_path / "chk" / "accept-check.md").read_text()
    assert not (tmp_path / "acc").exists()


def test_check_refuses_options_that_do_nothing(tmp_path):
    folder = _folder(tmp_path, _rows(5))
    for extra, says in ((["--check", "--install"], "fits no calibration"), (["--level", "strict"], "--check only"),
                        (["--check", "--level", "lax"], "choose one of")):
        res = CliRunner().invoke(app, ["bench", "accept", str(folder), "--out", str(tmp_path / "c"), *extra])
        assert res.exit_code == 2 and says in res.output and "Traceback" not in res.output, res.output
        assert not (tmp_path / "c").exists()


def test_a_row_in_several_folders_counts_once(tmp_path):
    """Found by probing: a folder given twice, or a merged folder with its shards, counted its poses twice (a
    third of the bound --check reported). A merged copy holds its rows as judged at the merge, and the same
    row run twice differs in its runtime: still the same row."""
    rows = _rows()
    folder = _folder(tmp_path, rows)
    merged = _folder(tmp_path, [{**judged(r), "runtime_s": 9.0} for r in rows], "merged")
    assert len(calibration_rows([folder, folder, merged])) == 400
    res = CliRunner().invoke(app, ["bench", "accept", str(folder), str(folder), str(merged), "--out", str(tmp_path / "acc")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "acc" / "accept.json").read_text())["rows"] == 400
    res = CliRunner().invoke(app, ["bench", "accept", str(folder), str(merged), "--check", "--out", str(tmp_path / "chk")])
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "chk" / "accept-check.json").read_text())["matchers"]["all"]["rows"] == 400


def test_rows_of_other_experiments_or_weights_are_not_duplicates(tmp_path):
    """sun-az and sun-el both have query 0 of sift, as have two runs with other weights: all of them count."""
    rows = _rows()
    folder = _folder(tmp_path, rows)
    other_exp = _folder(tmp_path, rows, "el", {**CONFIG, "experiment": "sun-el"})
    other_weights = _folder(tmp_path, rows, "w", {**CONFIG, "matchers": {"sift": "sift", "disk-lg": "disk-v2"}})
    assert len(calibration_rows([folder, other_exp])) == 800
    assert len(calibration_rows([folder, other_weights])) == 600  # the sift rows are the same ones


def test_rows_that_differ_between_folders_are_refused(tmp_path):
    rows = _rows()
    folder = _folder(tmp_path, rows)
    other = _folder(tmp_path, [{**r, "pose_error_m": 99.0} if r["query"] < 40 else r for r in rows], "other")
    with pytest.raises(UserError, match=f"^40 rows differ between {folder} and {other} for the same configuration"):
        calibration_rows([folder, other])
    for extra in ([], ["--check"]):
        res = CliRunner().invoke(app, ["bench", "accept", str(folder), str(other), *extra, "--out", str(tmp_path / "acc")])
        assert res.exit_code == 2 and "40 rows differ" in res.output and "Traceback" not in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "acc").exists()


def test_install_is_refused_from_a_sample_that_cannot_show_one_percent(tmp_path, monkeypatch):
    """Found by probing: thresholds fitted on 47 poses (1 wrong) would have replaced localize's calibration."""
    installed = tmp_path / "acceptance.json"
    monkeypatch.setattr("mbl.bench.accept.CALIBRATION_FILE", installed)
    folder = _folder(tmp_path, _rows(47, seed=3))
    res = CliRunner().invoke(app, ["bench", "accept", str(folder), "--out", str(tmp_path / "acc"), "--install"])
    assert res.exit_code == 2 and "--install refused" in res.output and "about 300" in res.output, res.output
    assert "ok poses at the default level" in res.output and len(res.output.strip().splitlines()) == 1
    assert not installed.exists() and not (tmp_path / "acc").exists()
    res = CliRunner().invoke(app, ["bench", "accept", str(folder), "--out", str(tmp_path / "acc")])
    assert res.exit_code == 0, res.output
    assert "| no |" in (tmp_path / "acc" / "accept.md").read_text()


def test_a_sample_the_size_of_the_installed_calibrations_would_still_install():
    """mbl/acceptance.json was fitted on 1308 poses, 1173 of them ok at the default level with 3 wrong
    (docs/results/accept/accept.md): its 95% bound, 0.66%, shows 1%; with 0-2 wrong even more so."""
    def pooled(ok, wrong):
        return {"pooled": {"default": {"ok": ok, "ok_wrong": wrong, "bound": wrong_rate_bound(wrong, ok)}}}

    for wrong in range(4):
        check_installable(pooled(1173, wrong))
    check_installable(pooled(300, 0))
    for ok, wrong in ((250, 0), (1173, 8)):
        with pytest.raises(UserError, match=f"has {ok} ok poses at the default level \\({wrong} wrong\\)"):
            check_installable(pooled(ok, wrong))


def test_bench_help_names_every_subcommand():
    """Found by probing: the group's description left out sun-val and accept."""
    res = CliRunner().invoke(app, ["bench", "--help"], terminal_width=400)
    assert res.exit_code == 0
    intro = res.output.split("Options")[0]
    for name in ("accuracy", "speed", "val", "sun-val", "render", "accept", "merge"):
        assert f"(`{name}`)" in intro, name
