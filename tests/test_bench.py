"""`mbl.bench` and `mars-mbl bench`: a tiny real experiment (Blender renders, SIFT, RANSAC-PnP), its
tables and plots, resuming, sharding and merging, a relit variant, the render-speed benchmark, and bad
input across the bench commands (speed: test_bench_speed; sun-val and depth use: test_bench_sunval)."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import pytest
from typer.testing import CliRunner

from martian_cli.blender import RenderSettings
from martian_cli.errors import UserError
from martian_cli.frames import PinholeCamera
from mbl.bench.accuracy import _build_variants, imu_tilt, open_results, run_accuracy, split_variant, units_of
from mbl.bench.experiments import get_experiment, lmst_sun
from mbl.bench.merge import merge_results
from mbl.bench.rows import RowWriter, read_rows
from mbl.cli import app

runner = CliRunner()

# a 128 m site, 160x120 px queries 20-30 m up, 4 samples per pixel: seconds per render
TINY = dict(site_size_m=128.0, altitude_m=(20.0, 30.0), camera=PinholeCamera.from_lens(160, 120, 32.0, 80.0),
            render=RenderSettings(samples=4))


def tiny_run(out, **kw):
    args = dict(matchers=["sift"], queries=2, conditions=["el40", "el2"], protocol_overrides=TINY,
                show_progress=False)
    return run_accuracy("sun-el", out, **{**args, **kw})


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    return out, tiny_run(out)


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ----------------------------------------------------------------------------------------- experiments

def test_paper_azimuths_are_converted_once():
    el = get_experiment("sun-el")
    assert [c.key for c in el.conditions] == ["el2", "el5", "el10", "el40", "el60", "el90"]
    q = el.conditions[0].query_sun
    assert (q.elevation_deg, q.azimuth_deg, q.paper_azimuth_deg) == (40.0, 270.0, 180.0)  # paper AZ 180 = west
    az = get_experiment("sun-az")
    assert az.conditions[0].query_sun.azimuth_deg == 90.0  # paper AZ 0 = east
    assert [c.map_sun.azimuth_deg for c in az.conditions[:3]] == [90.0, 45.0, 0.0]
    # the paper's HiRISE-like map of the Martian day: 15:00 LMST is (175.1 AZ, 39.9 EL) in its convention
    ref = lmst_sun("15:00")
    assert ref.paper_azimuth_deg == pytest.approx(175.1, abs=0.3)
    assert ref.elevation_deg == pytest.approx(39.9, abs=0.3)
    day = get_experiment("martian-day")
    assert {c.map_sun for c in day.conditions} == {ref}
    assert [c.key for c in get_experiment("altitude").conditions] == [c.key for c in el.conditions + az.conditions]


def test_shards_split_the_units_exactly():
    exp = get_experiment("sun-az")
    parts = [units_of(exp, 5, (k, 3)) for k in range(3)]
    flat = [(c.key, i) for p in parts for c, i in p]
    assert len(flat) == len(set(flat)) == 8 * 5
    assert all(len({c.key for c, _ in p}) <= 4 for p in parts)  # contiguous: few maps per shard


# ----------------------------------------------------------------------------------------- tiny run

def test_tiny_run_writes_errors_summary_and_plots(results):
    out, res = results
    folder = out / "sun-el"
    rows = read_csv(folder / "errors.csv")
    assert len(rows) == 4 and res["report"]["expected_rows"] == 4
    assert {r["condition"] for r in rows} == {"el40", "el2"}
    for r in rows:
        assert r["matcher"] == "sift" and r["status"] in ("ok", "failed")
        assert float(r["map_sun_paper_az_deg"]) == 180.0 and float(r["map_sun_az_deg"]) == 270.0
        assert 20.0 <= float(r["altitude_m"]) <= 30.0
    # same illumination as the map: SIFT localizes these 0.25 m/px renders to well under a metre
    same = [r for r in rows if r["condition"] == "el40"]
    assert all(r["status"] == "ok" and float(r["error_m"]) < 1.0 for r in same)
    summary = (folder / "summary.md").read_text()
    assert "| el40 |" in summary and "paper @1 m" in summary and "counterclockwise from east" in summary
    assert "mars-mbl bench accuracy --experiment sun-el" in summary
    assert "--conditions el2,el40 " in summary  # the folder's two of six: a rerun of the line makes the same
    # the glance table counts the same rows: el40's two queries all within 1 m
    glance = next(line for line in summary.splitlines() if line.startswith("| el40 | EL 40"))
    assert "| 2/2 (" in glance
    for name in ("cdf.png", "at1m_vs_el.png"):
        img = cv2.imread(str(folder / name))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 300


def test_rerun_resumes_without_rendering_or_localizing_again(results):
    out, _ = results
    again = tiny_run(out)
    assert again["rows"] == 0 and again["rendered"] == 0
    assert len(read_rows(out / "sun-el")) == 4
    # a run of one condition into the folder still reports the other's rows, and expects them
    one = tiny_run(out, conditions=["el40"])
    assert one["report"]["rows"] == 4 and one["report"]["expected_rows"] == 4


def test_refuses_to_mix_another_configuration(results):
    out, _ = results
    before = (out / "sun-el" / "config.json").read_text()
    r = runner.invoke(app, ["bench", "accuracy", "--experiment", "sun-el", "--matchers", "sift", "--queries", "3",
                            "--out", str(out)])
    assert r.exit_code == 2
    assert "another configuration" in r.output and "refusing to mix" in r.output
    assert (out / "sun-el" / "config.json").read_text() == before


def test_torn_row_is_ignored_and_cut(tmp_path):
    w = RowWriter(tmp_path, "0-of-1")
    w.add({"condition": "el2", "query": 0, "matcher": "sift"})
    with open(w.path, "a") as fh:
        fh.write('{"condition": "el2", "que')  # an interrupted write
    assert len(read_rows(tmp_path)) == 1
    RowWriter(tmp_path, "0-of-1").add({"condition": "el2", "query": 1, "matcher": "sift"})
    assert [json.loads(x)["query"] for x in w.path.read_text().splitlines()] == [0, 1]


def test_merge_of_shard_copies_equals_the_whole(results, tmp_path):
    out, _ = results
    whole = read_csv(out / "sun-el" / "errors.csv")
    rows = read_rows(out / "sun-el")
    copies = []
    for k in range(2):  # two machines' copies, each holding its half of the rows
        f = tmp_path / f"shard{k}" / "sun-el"
        (f / "rows").mkdir(parents=True)
        shutil.copy(out / "sun-el" / "config.json", f / "config.json")
        (f / "rows" / f"{k}-of-2.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[k::2]))
        copies.append(f)
    rep = merge_results(copies, tmp_path / "merged" / "sun-el")
    assert rep["rows"] == 4 and rep["expected_rows"] == 4  # the two conditions run, not all six of sun-el
    assert sorted(map(str, read_csv(tmp_path / "merged" / "sun-el" / "errors.csv"))) == sorted(map(str, whole))
    # a copy from another configuration is refused
    cfg = json.loads((copies[1] / "config.json").read_text())
    cfg["protocol"]["queries"] = 99
    (copies[1] / "config.json").write_text(json.dumps(cfg))
    r = runner.invoke(app, ["bench", "merge", str(copies[0]), str(copies[1]), "--into", str(tmp_path / "m2")])
    assert r.exit_code == 2 and "another configuration" in r.output


# ------------------------------------------------------------------------------------- relit variant

@pytest.fixture(scope="module")
def relit(results, tmp_path_factory):
    """sift+relight on one condition, 2 queries, on a copy of the tiny run's renders (nothing to render)."""
    out = tmp_path_factory.mktemp("bench-relit")
    shutil.copytree(results[0] / "renders", out / "renders")
    return out, tiny_run(out, matchers=["sift+relight"], conditions=["el40"])


def test_variants_share_a_model_unless_relit_maps_take_other_weights():
    sift, sift_relit, geo, geo_relit, geo_sfs = _build_variants(
        ["sift", "sift+relight", "geoloftr", "geoloftr+relight", "geoloftr+sfs+relight"], {})
    assert sift.matcher is sift_relit.matcher and sift_relit.relight
    assert geo.matcher is not geo_relit.matcher and geo_relit.matcher is geo_sfs.matcher
    assert geo_relit.matcher.identity() != geo.matcher.identity()  # the weights for relit windows


def test_relit_variant_rows_report_and_cache(relit):
    out, res = relit
    assert res["rendered"] == 0 and res["rows"] == 2
    folder = out / "sun-el"
    rows = sorted(read_csv(folder / "errors.csv"), key=lambda r: int(r["query"]))
    assert [r["matcher"] for r in rows] == ["sift+relight"] * 2 and {r["condition"] for r in rows} == {"el40"}
    # relit to the map's own sun the map is unchanged: as good as plain SIFT (well under a metre)
    assert all(r["status"] == "ok" and float(r["error_m"]) < 1.0 for r in rows)
    # the whole map is every query's search area: relit once for the condition, reused by the second query
    assert [r["relight_cache"] for r in rows] == ["miss", "hit"]
    assert len(list((out / "renders").glob("*/cache/relit/*.tif"))) == 1
    summary = (folder / "summary.md").read_text()
    assert "| SIFT+relight |" in summary and "--matchers sift+relight" in summary and "NAME+relight" in summary
    assert cv2.imread(str(folder / "cdf.png")) is not None
    config = json.loads((folder / "config.json").read_text())
    assert config["matchers"]["sift+relight"].endswith("+relight")
    # the mixing check sees the variant: other weights under its name are refused
    base = {k: v for k, v in config.items() if k != "matchers"}
    with pytest.raises(UserError, match="sift\\+relight results made with other weights"):
        open_results(folder, base, {"sift+relight": "sift:other"})


def test_tilt_variant_runs_beside_its_twin_with_an_imu_attitude(results, tmp_path):
    """sift and sift+tilt on the same queries: the +tilt rows were solved with the attitude (truth plus
    the protocol's noise, the same on a rerun), the plain ones without."""
    out = tmp_path / "tilt"
    shutil.copytree(results[0] / "renders", out / "renders")
    res = tiny_run(out, matchers=["sift", "sift+tilt"], conditions=["el40"])
    assert res["rows"] == 4 and res["rendered"] == 0
    rows = read_csv(out / "sun-el" / "errors.csv")
    assert sorted(r["matcher"] for r in rows) == ["sift", "sift", "sift+tilt", "sift+tilt"]
    assert all(r["status"] == "ok" and float(r["error_m"]) < 1.0 for r in rows)
    config = json.loads((out / "sun-el" / "config.json").read_text())
    assert config["protocol"]["tilt_noise_deg"] == 0.2 and config["matchers"]["sift+tilt"].endswith("+tilt")
    assert split_variant("disk-lg+sfs+relight+tilt") == ("disk-lg", True)
    with pytest.raises(UserError, match="optionally \\+tilt"):
        split_variant("sift+tilt+relight")
    exp = get_experiment("sun-el")
    c = exp.conditions[0]
    assert imu_tilt({"pitch_deg": 1.0}, c, 3, 0.2) == imu_tilt({"pitch_deg": 1.0}, c, 3, 0.2) != imu_tilt({}, c, 4, 0.2)


def test_relit_variant_resumes(relit):
    out, _ = relit
    again = tiny_run(out, matchers=["sift+relight"], conditions=["el40"])
    assert again["rows"] == 0 and again["rendered"] == 0


# ------------------------------------------------------------------------------------------ bad input

@pytest.mark.parametrize("args, message", [
    (["--experiment", "sun-moon"], "unknown experiment"),
    (["--experiment", "sun-el", "--matchers", "orb"], "unknown matcher"),
    (["--experiment", "sun-el", "--matchers", "sift,sift+shade"], "unknown matcher variant 'sift+shade'"),
    (["--experiment", "sun-el", "--matchers", "orb+relight"], "unknown matcher 'orb'"),
    (["--experiment", "sun-el", "--weights", "geoloftr+relight=x.pt"], "without +relight"),
    (["--experiment", "sun-el", "--matchers", "sift", "--queries", "0"], "at least 1 query"),
    (["--experiment", "sun-el", "--weights", "geoloftr"], "MATCHER=CHECKPOINT"),
    (["--experiment", "sun-el", "--weights", "geoloftr=a.pt", "--weights", "geoloftr=b.pt"], "given twice"),
    (["--experiment", "sun-el", "--matchers", "sift", "--weights", "loftr=x.pt"], "loftr is not among --matchers sift"),
    (["--experiment", "sun-el", "--conditions", "el3"], "no condition 'el3'"),
    (["--experiment", "sun-el", "--protocol", "huge"], "unknown protocol"),
    (["--experiment", "sun-el", "--site-seed", "7"], "seeds below 100 are for training"),
])
def test_bad_accuracy_input_is_one_line_exit_2(tmp_path, args, message):
    r = runner.invoke(app, ["bench", "accuracy", *args, "--out", str(tmp_path)])
    assert r.exit_code == 2
    assert message in r.output and "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())  # nothing written


def test_merge_of_a_folder_that_is_not_results(tmp_path):
    r = runner.invoke(app, ["bench", "merge", str(tmp_path)])
    assert r.exit_code == 2 and "not a `mars-mbl bench accuracy` results folder" in r.output


# ---------------------------------------------------------------------------------------- render speed

def _keys(d, prefix=""):
    return {prefix + k for k in d} | {x for k, v in d.items() if isinstance(v, dict) for x in _keys(v, f"{prefix}{k}.")}


def test_render_speed_tiny(results, tmp_path):
    site = next((results[0] / "renders").glob("*/site"))
    r = runner.invoke(app, ["bench", "render", "--site", str(site), "--samples", "2", "--frames", "1", "--map-px",
                            "64", "--size", "160x120", "--altitude", "20,30", "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "observations 160x120 @ 2 spp" in r.output and "MP/min" in r.output
    got = json.loads((tmp_path / "render_speed.json").read_text())
    # the fields the former bench/render_speed.py wrote (its committed result)
    shipped = json.loads((Path(__file__).parents[1] / "docs" / "results" / "render_speed.json").read_text())
    assert _keys(got) == _keys(shipped)
    o, m = got["observations"], got["map"]
    assert o["size"] == [160, 120] and o["frames"] == 1 and 20.0 <= o["altitudes_m"][0] <= 30.0
    assert o["frames_per_minute"] > 0 and o["cpu_s_per_frame"] > 0
    assert m["size"] == [64, 64] and m["resolution_m"] == 0.25 and m["megapixels_per_minute"] > 0
    assert got["samples"] == 2 and got["engine"] == "cycles"


@pytest.mark.parametrize("args, message", [
    (["--frames", "0"], "at least 1 timed observation"),
    (["--size", "160"], "WIDTHxHEIGHT"),
    (["--altitude", "30,20"], "0 < low <= high"),
    (["--samples", "0"], "at least 1 sample"),
])
def test_bad_render_speed_input(tmp_path, args, message):
    r = runner.invoke(app, ["bench", "render", *args, "--out", str(tmp_path)])
    assert r.exit_code == 2 and message in r.output and "Traceback" not in r.output
    assert not any(tmp_path.iterdir())


def test_command_of_a_default_run_names_no_overrides():
    """A run at the protocol's own settings reproduces with the plain command (no 'library overrides')."""
    from mbl.bench.experiments import PROTOCOLS
    from mbl.bench.report import command_of

    config = {"protocol": json.loads(json.dumps(PROTOCOLS["small"].to_dict())), "matchers": ["sift"]}
    assert command_of(config, Path("results"), "sun-el") == ("mars-mbl bench accuracy --experiment sun-el --protocol "
                                                             "small --queries 4 --matchers sift --out results")
    config["protocol"]["site_seed"] = 101  # another benchmark site is an option of its own
    assert "--protocol small --site-seed 101 --queries 4" in command_of(config, Path("results"), "sun-el")
    config["protocol"]["altitude_m"] = [20.0, 30.0]
    assert command_of(config, Path("results"), "sun-el").endswith("(plus library overrides of altitude_m)")


def test_default_matchers_carry_the_relit_baselines():
    from mbl.bench.accuracy import default_matchers

    names = default_matchers({})
    assert {"sift", "disk-lg", "geoloftr"} <= set(names)  # the shipped weights make geoloftr available
    assert [n for n in names if n.endswith("+relight")] == ["sift+relight", "disk-lg+relight", "geoloftr+relight"]


@pytest.mark.parametrize("command", [["speed"], ["val", "--weights", "a=b.pt", "--triplets", "p=t"],
                                     ["accuracy", "--experiment", "sun-el"]])
@pytest.mark.parametrize("threads", ["0", "-1"])
def test_threads_below_one_is_refused_before_any_work(monkeypatch, tmp_path, command, threads):
    import mbl.bench.accuracy
    import mbl.bench.speed
    import mbl.bench.val

    def started(*a, **k):
        raise AssertionError("the work started before the check")

    for mod, name in ((mbl.bench.speed, "run_speed"), (mbl.bench.val, "run_val"),
                      (mbl.bench.accuracy, "run_accuracy")):
        monkeypatch.setattr(mod, name, started)
    res = runner.invoke(app, ["bench", *command, "--threads", threads, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    assert f"--threads {threads}: need at least 1" in res.output and len(res.output.strip().splitlines()) == 1


def test_a_summary_names_each_checkpoint_and_its_command_line_the_weights(results, tmp_path):
    """Found by probing: a run with `--weights geoloftr=<the relit shipped file>` wrote a summary that named
    no checkpoint, and a "Made by" line without --weights that its own folder then refused."""
    from mbl.bench.report import write_report
    from mbl.matchers.loftr import shipped_checkpoint

    chosen, relit = "runs/geo/best.pt", str(shipped_checkpoint("geoloftr", relit=True))
    folder = tmp_path / "sun-el"
    shutil.copytree(results[0] / "sun-el", folder)
    config = json.loads((folder / "config.json").read_text())
    extra = {"geoloftr": chosen, "geoloftr+relight": chosen, "loftr+relight": str(shipped_checkpoint("loftr", True))}
    writer = RowWriter(folder, "0-of-1")
    for row in read_rows(folder):
        for name, weights in extra.items():
            writer.add({**row, "matcher": name, "weights": weights})
    config["matchers"].update({name: f"{name}:id" for name in extra})
    (folder / "config.json").write_text(json.dumps(config))
    summary = Path(write_report(folder, [folder], get_experiment("sun-el"))["summary"]).read_text()
    made_by = next(line for line in summary.splitlines() if line.startswith("Made by:"))
    # one --weights serves a matcher's variants; the shipped defaults need none
    assert f"--weights geoloftr={chosen} --out" in made_by and made_by.count("--weights") == 1, made_by
    assert (f"- Checkpoints: geoloftr: {chosen} (--weights); geoloftr+relight: {chosen} (--weights); "
            "loftr+relight: shipped loftr_aliked_relit.pt.") in summary
    # the relit shipped file given for the plain matcher: named, and given on the line (its default is the plain one)
    for row in read_rows(folder):
        if row["matcher"].startswith("geoloftr"):
            writer.add({**row, "weights": relit})
    summary = Path(write_report(folder, [folder], get_experiment("sun-el"))["summary"]).read_text()
    assert f"--weights geoloftr={relit} --out" in summary and f"geoloftr: {relit} (--weights)" in summary
    assert "geoloftr+relight: shipped geoloftr_aliked_relit.pt" in summary and "sift:" not in summary


@pytest.mark.parametrize("command", [["val", "--weights", "a=b.pt", "--triplets", "p=t"],
                                     ["sun-val", "--triplets", "t", "--matcher", "sift"],
                                     ["accuracy", "--experiment", "sun-el", "--matchers", "sift"],
                                     ["speed"], ["render"], ["accept", "rows"]])
def test_out_naming_a_file_is_refused_before_any_work(monkeypatch, tmp_path, command):
    """Found by probing: tracebacks, bench val's after all its scoring."""
    import mbl.bench.accept
    import mbl.bench.accuracy
    import mbl.bench.render_speed
    import mbl.bench.speed
    import mbl.bench.sunval
    import mbl.bench.val

    def started(*a, **k):
        raise AssertionError("the work started before the check")

    for mod, name in ((mbl.bench.val, "run_val"), (mbl.bench.sunval, "run_sun_val"),
                      (mbl.bench.accuracy, "run_accuracy"), (mbl.bench.speed, "run_speed"),
                      (mbl.bench.render_speed, "run_render_speed"), (mbl.bench.accept, "run_accept")):
        monkeypatch.setattr(mod, name, started)
    (tmp_path / "afile").write_text("x\n")
    res = runner.invoke(app, ["bench", *command, "--out", str(tmp_path / "afile")])
    assert res.exit_code == 2, res.output
    assert f"--out {tmp_path / 'afile'}: is a file; give a folder" in res.output
    assert len(res.output.strip().splitlines()) == 1 and (tmp_path / "afile").read_text() == "x\n"
