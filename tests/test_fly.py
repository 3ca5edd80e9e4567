"""`mars-mbl fly`: a short real flight (Cycles renders, SIFT fixes) on a small site, its outputs, resume,
the gate against an injected wrong fix, the VIO model and the filter, and bad input."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import shutil

import numpy as np
import pytest
import tifffile
from test_site_cli import assert_one_line_error
from typer.testing import CliRunner

from martian_cli.blender import RenderSettings
from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import PinholeCamera
from martian_cli.geotiff import read_grid
from martian_cli.synth import synth_site
from mbl.cli import app
from mbl.fly import FilterConfig, FlyConfig, PositionFilter, VioConfig, fly
from mbl.fly import flight as flight_module
from mbl.fly.outputs import CSV_COLUMNS
from mbl.fly.vio import integrate

runner = CliRunner()
SUN = (40.0, 135.0)  # map and flight under one sun: SIFT's case (sun changes are docs/fly.md's run)
BOUND_M = 4.0  # the fused error stays under this; VIO alone ends beyond it


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    return synth_site(tmp_path_factory.mktemp("fly_site"), seed=7, size_m=256.0)


def _plan(site, folder) -> str:
    """A straight diagonal across the site at 25 m (footprint 62 x 47 m), 180 m long."""
    g = read_grid(site.path("dtm"))
    cx, cy = g.center
    h = 180.0 / (2 * math.sqrt(2))
    path = folder / "plan.json"
    write_json(path, {"waypoints": [{"x": cx - h, "y": cy - h, "altitude_m": 25.0},
                                    {"x": cx + h, "y": cy + h, "altitude_m": 25.0}]})
    return str(path)


CONFIG = FlyConfig(fix_every_m=30.0, sun=SUN, map_sun=SUN, relight=False, matcher="sift", seed=5,
                   camera=PinholeCamera.from_lens(160, 120, 32.0, 80.0), render=RenderSettings(samples=4),
                   vio=VioConfig(drift=0.1), whole_map_fixes=1)


@pytest.fixture(scope="module")
def flight(site, tmp_path_factory):
    folder = tmp_path_factory.mktemp("flight")
    plan = _plan(site, folder)
    out = folder / "out"
    summary = fly(out, site=site.folder, plan=plan, config=CONFIG, progress=False)
    return out, plan, summary


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_fused_error_stays_bounded_while_vio_alone_drifts_past_it(flight):
    out, _, s = flight
    assert s["distance_m"] == pytest.approx(180.0, abs=0.01)
    assert s["fixes"] == 6 and s["fixes_accepted"] >= 5 and s["wrong_fixes_accepted"] == 0
    assert s["fused_max_error_m"] < BOUND_M < s["vio_final_error_m"]
    assert s["vio_final_error_m"] == pytest.approx(0.1 * 180.0, rel=0.25)  # --vio-drift of the distance
    assert 0 < s["mean_search_area_m2"] < 0.2 * s["map_area_m2"]  # the prior's box, not the whole map
    w = s["whole_map"][0]
    assert w["whole_map_windows"] > 1 and w["whole_map_s"] > 0 and w["with_prior_s"] > 0
    for key in ("distance_m", "vio_final_error_m", "fused_final_error_m", "fused_p95_error_m", "fixes_accepted",
                "fixes_rejected", "wrong_fixes_accepted", "mean_fix_runtime_s"):
        assert json.loads((out / "summary.json").read_text())[key] == s[key]
    for name in ("summary.md", "error_vs_distance.png", "tracks.png"):
        assert (out / name).stat().st_size > 0


@pytest.mark.slow
def test_csv_and_geojson_read_back_with_their_columns_and_the_maps_crs(flight):
    import rasterio
    from rasterio.warp import transform

    out, _, s = flight
    rows = _csv(out / "trajectory.csv")
    assert list(rows[0]) == CSV_COLUMNS
    assert float(rows[-1]["distance_m"]) == pytest.approx(180.0)
    fixes = [r for r in rows if r["fix"]]
    assert len(fixes) == 6 and {r["fix_status"] for r in fixes} <= {"accepted", "rejected"}
    assert all(float(r["search_area_m2"]) > 0 and float(r["localize_s"]) > 0 for r in fixes)
    doc = json.loads((out / "tracks.geojson").read_text())
    tracks = {f["properties"]["track"]: f for f in doc["features"] if f["geometry"]["type"] == "LineString"}
    assert set(tracks) == {"true", "vio", "fused"}
    assert sum(f["geometry"]["type"] == "Point" for f in doc["features"]) == s["fixes"] - sum(
        1 for f in s["rejected"] if f["fix_error_m"] is None)
    with rasterio.open(out / "map" / "maps" / "map.tif") as ds:  # GDAL reads both CRSs as one
        x, y = tracks["true"]["geometry"]["coordinates"][0]
        xs, ys = transform(ds.crs, doc["crs"]["properties"]["name"], [x], [y])
    assert xs[0] == pytest.approx(x, abs=1e-3) and ys[0] == pytest.approx(y, abs=1e-3)
    assert float(rows[0]["true_x"]) == pytest.approx(x, abs=1e-3)


@pytest.mark.slow
def test_a_rerun_resumes_and_gives_the_same_trajectory(site, flight, tmp_path):
    out, plan, s = flight
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "fixes" / "fix_002.json").unlink()  # as if interrupted there
    again = fly(copy, site=site.folder, plan=plan, config=CONFIG, progress=False)
    timeless = lambda rows: [{k: v for k, v in r.items() if k != "localize_s"} for r in rows]  # noqa: E731
    assert timeless(_csv(copy / "trajectory.csv")) == timeless(_csv(out / "trajectory.csv"))  # fix 2 localized anew
    assert again["fused_final_error_m"] == s["fused_final_error_m"]


@pytest.mark.slow
def test_an_imu_attitude_reaches_each_fixs_pnp(site, flight, tmp_path):
    """With --imu-tilt-sigma each fix is localized with the true pitch and roll plus the IMU's error (drawn
    per fix, the same on a rerun), and the flight stays as well bounded."""
    _, plan, _ = flight
    cfg = dataclasses.replace(CONFIG, imu_tilt_sigma_deg=0.2, whole_map_fixes=0)
    s = fly(tmp_path / "imu", site=site.folder, plan=plan, config=cfg, progress=False)
    fixes = sorted((tmp_path / "imu" / "fixes").glob("fix_*.json"))
    assert fixes
    for path in fixes:
        r = json.loads(path.read_text())
        assert r["tilt_prior_deg"] is not None and r["config"]["tilt_prior_sigma_deg"] == 0.2
        assert max(abs(v) for v in r["tilt_prior_deg"]) < 5.0  # attitude perturbations of 1 deg plus 0.2
    assert s["fixes_accepted"] >= 3 and s["wrong_fixes_accepted"] == 0 and s["fused_final_error_m"] < BOUND_M


def _refly_fix_2(site, flight, tmp_path, monkeypatch, change):
    """The flight resumed from fix 2, whose localize result `change` edits when it is ok; returns the
    summary and fix 2's trajectory row."""
    out, plan, _ = flight
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "fixes" / "fix_002.json").unlink()
    real = flight_module.localize

    def edited(query, *args, **kwargs):
        r = real(query, *args, **kwargs)
        if str(query).endswith("fix_002.png") and r["status"] == "ok":
            change(r)
        return r

    monkeypatch.setattr(flight_module, "localize", edited)
    summary = fly(copy, site=site.folder, plan=plan, config=CONFIG, progress=False)
    return summary, next(r for r in _csv(copy / "trajectory.csv") if r["fix"] == "fix_002")


@pytest.mark.slow
def test_the_gate_rejects_an_injected_wrong_fix(site, flight, tmp_path, monkeypatch):
    """Fix 2 comes back 30 m off (as a match on a repetitive patch would): localize says ok, the gate
    says no, and the fused track does not follow it."""
    def shift_30_m(r):
        r["center_world"][0] += 30.0

    bad, fix2 = _refly_fix_2(site, flight, tmp_path, monkeypatch, shift_30_m)
    assert fix2["fix_status"] == "rejected" and fix2["fix_reason"].startswith("gate")
    assert float(fix2["fix_error_m"]) > 25.0 and float(fix2["mahalanobis_d2"]) > CONFIG.filter.gate_chi2
    assert bad["wrong_fixes_accepted"] == 0 and bad["wrong_fixes_rejected"] >= 1
    assert bad["rejected_reasons"].get("gate", 0) >= 1
    assert float(fix2["fused_error_m"]) < 0.1 * 60.0 + 1.0  # VIO's drift since fix 1, not the 30 m


@pytest.mark.slow
def test_a_pose_localize_refused_counts_as_a_wrong_fix_rejected(site, flight, tmp_path, monkeypatch):
    """Found by probing: a refused candidate carried no error, so refusing a wrong pose was not counted."""
    def refuse_30_m_off(r):
        c = r.pop("center_world")
        r.update(status="failed", reason="low confidence (injected)", candidate_center_world=[c[0] + 30.0, *c[1:]])

    s, fix2 = _refly_fix_2(site, flight, tmp_path, monkeypatch, refuse_30_m_off)
    assert fix2["fix_status"] == "rejected" and float(fix2["fix_error_m"]) > 25.0
    assert s["wrong_fixes_rejected"] >= 1 and s["wrong_fixes_accepted"] == 0


# ------------------------------------------------------------------------------------- models


def test_a_route_short_of_its_length_by_round_off_keeps_its_last_fix():
    """Found by probing: a generated 150 m route summed to 149.99999999999 m and lost its fix at 150 m."""
    from mbl.fly.plan import Waypoint, sample_trajectory

    wps = [Waypoint(0.0, 0.0, 50.0), Waypoint(150.0 - 3e-14, 0.0, 50.0)]
    traj, fix = sample_trajectory(wps, 5.0, 50.0, 5.0, 0.5, np.random.default_rng(0), lambda x, y: np.zeros_like(x))
    np.testing.assert_allclose(traj.distance_m[fix], [50.0, 100.0, 150.0])


def test_vio_drifts_its_fraction_of_a_straight_flight():
    d = np.arange(0.0, 1001.0, 5.0)
    xy = np.stack([d * 0.6, d * 0.8], 1)
    exact = VioConfig(drift=0.03, walk_share=0.0, noise_m_per_sqrt_m=0.0)
    for seed in range(5):  # scale and heading bias alone: drift x distance (to first order), whatever the seed
        track = integrate(xy, d, exact, np.random.default_rng(seed))
        assert np.hypot(*(track.xy[-1] - xy[-1])) == pytest.approx(30.0, rel=0.01)
    finals = [np.hypot(*(integrate(xy, d, VioConfig(drift=0.03), np.random.default_rng(s)).xy[-1] - xy[-1]))
              for s in range(200)]
    assert 0.8 * 30.0 < float(np.sqrt(np.mean(np.square(finals)))) < 1.25 * 30.0  # about drift x distance
    again = integrate(xy, d, VioConfig(drift=0.03), np.random.default_rng(1))
    assert np.array_equal(again.xy, integrate(xy, d, VioConfig(drift=0.03), np.random.default_rng(1)).xy)


def test_filter_gates_on_mahalanobis_distance_and_shrinks_on_a_fix():
    vio = VioConfig(drift=0.02)
    f = PositionFilter([0.0, 0.0], FilterConfig(), vio)
    for _ in range(20):
        f.predict([5.0, 0.0], 5.0)
    P = f.P.copy()
    # along track the scale bias (2 % of 100 m), across it the heading bias, each on the 0.5 m start
    assert np.sqrt(P[0, 0]) == pytest.approx(math.sqrt(0.25 + 2.0 ** 2 + 0.02 ** 2 * 100), rel=1e-6)
    assert np.sqrt(P[1, 1]) > 2.0
    R = f.fix_covariance(np.diag([0.01, 0.01, 0.04]))
    assert R[0, 0] == pytest.approx(0.01 + 0.25)
    assert f.innovation([130.0, 0.0], R).d2 > FilterConfig().gate_chi2  # 30 m off a 2 m prediction
    inn = f.innovation([101.0, 0.5], R)
    assert inn.d2 < FilterConfig().gate_chi2
    f.update([101.0, 0.5], R)
    assert np.trace(f.P) < np.trace(P) and 100.0 < f.x[0] < 101.0


def test_filter_learns_the_vio_bias_so_the_error_between_fixes_shrinks():
    """Straight 1 km at 2 % drift, a fix every 100 m (0.3 m noise): by the last legs the prediction
    before a fix is typically under half VIO's own 2 m per leg, and the heading bias known to a fifth."""
    vio = VioConfig(drift=0.02)
    d = np.arange(0.0, 1000.0 + 1e-9, 5.0)
    xy = np.stack([d, np.zeros_like(d)], 1)
    worst_late, biases = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        track = integrate(xy, d, vio, rng)
        f = PositionFilter(xy[0], FilterConfig(), vio)
        R = f.fix_covariance(np.zeros((3, 3)))
        for k in range(1, len(d)):
            f.predict(track.increments[k - 1], 5.0)
            if k % 20 == 0:
                if k >= 140:
                    worst_late.append(float(np.hypot(*(f.x - xy[k]))))
                z = xy[k] + rng.normal(0.0, 0.3, 2)
                assert f.innovation(z, R).d2 < FilterConfig().gate_chi2
                f.update(z, R)
        biases.append(abs(f.heading_bias_rad - math.radians(track.heading_error_deg[-1])))
    assert max(worst_late) < 2.0 and float(np.median(worst_late)) < 0.9
    assert float(np.median(biases)) < 0.004  # rad, of up to 0.02


# ---------------------------------------------------------------------------------- bad input


def _text_file(path):
    path.write_text("hello")
    return path


def _bad(site, tmp):
    g = read_grid(site.path("dtm"))
    cx, cy = g.center
    write_json(tmp / "outside.json", {"waypoints": [[cx, cy, 25.0], [cx + 5000.0, cy, 25.0]]})
    tifffile.imwrite(tmp / "plain.tif", np.zeros((64, 64), np.uint8))
    common = ["--site", str(site.folder), "--size", "160x120", "--sun", "40,135"]
    return {
        "plan outside": (["--plan", str(tmp / "outside.json")], "outside the map"),
        "altitude low": (["--altitude", "5"], "10-500 m"),
        "altitude high": (["--altitude", "600"], "10-500 m"),
        "fix interval 0": (["--fix-every", "0"], "must be positive"),
        "fix interval < 0": (["--fix-every", "-10"], "must be positive"),
        "drift < 0": (["--vio-drift", "-0.01"], "0 or more"),
        "query too small": (["--size", "64x48"], "at least 64 px on each side"),
        "length inf": (["--length", "inf"], "finite positive"),
        "length huge": (["--length", "1e9"], "at most 100 km"),  # its plan ran for minutes without a word
        "whole-map fixes < 0": (["--whole-map-fixes", "-1"], "--whole-map-fixes -1: a count"),
        "map lmst malformed": (["--map-lmst", "99:00"], "--map-lmst LMST '99:00'"),
        "weights for sift": (["--matcher", "sift", "--weights", str(tmp / "plain.tif")], "--weights is for --matcher"),
        "weights missing": (["--matcher", "loftr", "--weights", str(tmp / "none.pt")], "no such file"),
        # found by probing: refused at the first fix, after its render was written
        "weights not a checkpoint": (["--matcher", "loftr", "--weights", str(_text_file(tmp / "text.pt"))],
                                     "not a checkpoint torch can load safely"),
        "map without georeferencing": (["--map", str(tmp / "plain.tif")], "no georeferencing"),
        "map of another site": (["--map", str(_site_map(site, tmp, {"site": "synth-seed99-256m"}))],
                                "is of site 'synth-seed99-256m'"),
    }, common


def _site_map(site, tmp, sidecar: dict | None):
    """A map on the site's grid (blank), with `sidecar` as its .json (None: no .json)."""
    from martian_cli.geotiff import write_geotiff

    g = read_grid(site.path("dtm"))
    path = write_geotiff(tmp / "maps" / "map.tif", np.full(g.shape, 100, np.uint8), g)
    if sidecar is not None:
        write_json(path.with_suffix(".json"), sidecar)
    return path


def test_map_sun_gives_a_given_maps_sun_when_its_metadata_has_none(site, tmp_path):
    """Found by probing: the error said to give --map-sun, which fly then ignored with --map."""
    common = ["--site", str(site.folder), "--size", "160x120", "--sun", "40,135", "--map", str(_site_map(site, tmp_path, None))]
    assert_one_line_error(runner.invoke(app, ["fly", *common, "--out", str(tmp_path / "a")]), "--map-sun EL,AZ")
    g = read_grid(site.path("dtm"))
    write_json(tmp_path / "outside.json", {"waypoints": [[g.center[0], g.center[1], 25.0], [g.center[0] + 5000.0, g.center[1], 25.0]]})
    # past the map's sun, to the next check
    args = [*common, "--map-sun", "30,90", "--plan", str(tmp_path / "outside.json"), "--out", str(tmp_path / "b")]
    assert_one_line_error(runner.invoke(app, ["fly", *args]), "outside the map")


def test_suns_in_the_martian_convention_reach_the_flight_as_compass(site, tmp_path, monkeypatch):
    import mbl.fly

    seen = {}

    def record(out, **kwargs):
        seen.update(kwargs["config"].__dict__)
        raise UserError("recorded")

    monkeypatch.setattr(mbl.fly, "fly", record)
    args = ["fly", "--site", str(site.folder), "--sun", "40,0", "--map-sun", "30,90", "--out", str(tmp_path / "o")]
    assert_one_line_error(runner.invoke(app, [*args, "--az-convention", "martian"]), "recorded")
    assert seen["sun"] == (40.0, 90.0) and seen["map_sun"] == (30.0, 0.0)  # east, north: compass 90, 0
    assert_one_line_error(runner.invoke(app, [*args, "--az-convention", "polar"]), "unknown azimuth convention")
    (tmp_path / "w.pt").write_bytes(b"weights")  # a checkpoint of the user's reaches the fixes' localize
    assert_one_line_error(runner.invoke(app, [*args, "--matcher", "geoloftr", "--weights", str(tmp_path / "w.pt")]),
                          "recorded")
    assert seen["weights"] == str(tmp_path / "w.pt") and seen["matcher"] == "geoloftr"


@pytest.mark.parametrize("case", ["plan outside", "altitude low", "altitude high", "fix interval 0",
                                  "fix interval < 0", "drift < 0", "query too small", "length inf", "length huge",
                                  "whole-map fixes < 0", "map lmst malformed", "weights for sift", "weights missing",
                                  "weights not a checkpoint",
                                  "map without georeferencing",
                                  "map of another site"])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(site, tmp_path, case):
    cases, common = _bad(site, tmp_path)
    args, text = cases[case]
    out = tmp_path / "out"
    assert_one_line_error(runner.invoke(app, ["fly", *common, *args, "--out", str(out)]), text)
    assert not out.exists()


@pytest.mark.parametrize("args, text", [(["--lmst", "9h"], "--lmst LMST '9h': expected HH:MM"),
                                        (["--date", "2031-13-01"], "expected an Earth date")])
def test_a_malformed_flight_time_is_named_before_the_site_is_read(tmp_path, args, text):
    """Found by probing: the site's checks came first and hid these behind another message."""
    out = tmp_path / "out"
    assert_one_line_error(runner.invoke(app, ["fly", "--site", str(tmp_path / "no-site"), *args, "--out", str(out)]),
                          text)
    assert not out.exists()


@pytest.mark.slow
def test_an_out_folder_holding_another_flight_is_refused_untouched(site, flight, tmp_path):
    out, plan, _ = flight
    before = sorted((p.relative_to(out), p.stat().st_mtime_ns) for p in out.rglob("*"))
    result = runner.invoke(app, ["fly", "--site", str(site.folder), "--plan", plan, "--out", str(out), "--size",
                                 "160x120", "--sun", "40,135", "--fix-every", "30", "--seed", "6"])
    assert_one_line_error(result, "holds another flight")
    assert sorted((p.relative_to(out), p.stat().st_mtime_ns) for p in out.rglob("*")) == before
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    args = ["fly", "--site", str(site.folder), "--out", str(other), "--altitude", "25", "--length", "60", "--size",
            "160x120", "--sun", "40,135"]
    assert_one_line_error(runner.invoke(app, args), "holds no flight")
    assert [p.name for p in other.iterdir()] == ["notes.txt"]


def test_a_site_or_map_changed_in_place_is_another_flight(site, tmp_path):
    """Found by probing: a map rendered again at the same path resumed every fix of the old one."""
    from martian_cli.geotiff import read_geotiff, write_geotiff
    from martian_cli.site import load_site

    folder = shutil.copytree(site.folder, tmp_path / "site")
    map_path = write_geotiff(tmp_path / "maps" / "map.tif", np.zeros((8, 8), np.uint8), read_grid(site.path("dtm")).window(0, 0, 8, 8))
    before = flight_module._identity(load_site(folder), map_path, [], CONFIG)
    out = tmp_path / "out"
    flight_module._claim(out, before)
    flight_module._claim(out, flight_module._identity(load_site(folder), map_path, [], CONFIG))  # same: resumes
    write_geotiff(map_path, np.full((8, 8), 9, np.uint8), read_grid(map_path))
    with pytest.raises(UserError, match="differs: files, map.tif changed"):
        flight_module._claim(out, flight_module._identity(load_site(folder), map_path, [], CONFIG))
    site_only = flight_module._identity(load_site(folder), None, [], CONFIG)
    dtm = read_geotiff(load_site(folder).path("dtm"))
    write_geotiff(load_site(folder).path("dtm"), dtm.data + 1.0, dtm.grid)  # synthesised again in place
    changed = flight_module._identity(load_site(folder), None, [], CONFIG)
    assert changed["site"] == site_only["site"] and changed["files"] != site_only["files"]


def test_help_gives_every_option_its_unit():
    text = " ".join(runner.invoke(app, ["fly", "--help"]).output.replace("│", " ").split())  # unwrapped
    for unit in ("metres", "fraction", "degrees", "LMST", "pixels", "standard deviations", "metres per second"):
        assert unit in text


# ------------------------------------------------------------------------------- fly by night


def test_a_flight_taking_off_at_night_is_refused_in_lmst(tiny_site, tmp_path, no_blender):
    """Found by probing: `--date D --lmst 18:20` was told to "pick a UTC in the martian day"."""
    res = runner.invoke(app, ["fly", "--site", str(tiny_site.folder), "--date", "2031-05-10", "--lmst", "18:20",
                              "--altitude", "10", "--length", "40", "--size", "160x120", "--out", str(tmp_path / "f")])
    assert_one_line_error(res, "the sun is below the horizon then")
    assert "LMST in the martian day" in res.output and "UTC" not in res.output
    assert not (tmp_path / "f").exists()


def test_a_sun_that_sets_during_the_flight_is_refused(tiny_site):
    from mbl.fly.flight import FlyConfig, _fix_suns

    cfg = FlyConfig(date="2031-05-10", lmst="16:00")
    assert len(_fix_suns(tiny_site, np.array([10.0, 60.0]), cfg)) == 2
    with pytest.raises(UserError, match=r"the sun sets during the flight .* 14400 s after take-off.*earlier --lmst"):
        _fix_suns(tiny_site, np.array([10.0, 4 * 3600.0]), cfg)
