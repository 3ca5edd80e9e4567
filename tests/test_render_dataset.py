"""Datasets of renders (`mars-mbl render dataset`): sharding, resume, configs, `--shard auto`."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from martian_cli.dataset import dataset_config, map_suns
from martian_cli.errors import UserError
from martian_cli.frames import Grid, MarsCRS
from martian_cli.render import make_sun

DATASET_TOML = """
seed = 3
[observations]
count = 3
altitude_m = [15, 30]
pitch_deg = [0, 8]
sun_el_deg = [20, 60]
sun_az_deg = [0, 360]
camera = {width = 64, height = 48, focal_mm = 32, sensor_mm = 80}
[maps]
sun_el_deg = [30, 90]
sun_az_deg = [0, 180]
res_m = 4.0
[render]
samples = 2
"""


@pytest.fixture
def dataset_cfg(tmp_path, tiny_site):
    p = tmp_path / "dataset.toml"
    p.write_text(f'site = "{tiny_site.folder}"\n' + DATASET_TOML)
    return p


def test_dataset_shards_are_disjoint_deterministic_and_resumable(render_cli, dataset_cfg, tmp_path):
    shared = tmp_path / "shared"
    for k in (0, 1):
        res = render_cli("dataset", "--config", dataset_cfg, "--out", shared, "--shard", f"{k}/2")
        assert res.exit_code == 0, res.output
    manifest = json.loads((shared / "manifest.json").read_text())
    assert manifest["count"] == 6  # 3 maps (30/0, 30/180, 90) + 3 observations
    shard_items = [set(json.loads(p.read_text())["items"]) for p in sorted((shared / "manifest.d").glob("*.json"))]
    assert len(shard_items) == 2 and not shard_items[0] & shard_items[1]
    for entry in manifest["items"].values():
        assert all((shared / f).is_file() for f in entry["files"])
    again = render_cli("dataset", "--config", dataset_cfg, "--out", shared, "--shard", "0/2")
    assert "rendered 0" in again.output
    # one process, same seed: the same poses, suns and pixels as the two shards together
    single = tmp_path / "single"
    assert render_cli("dataset", "--config", dataset_cfg, "--out", single).exit_code == 0
    for i in range(3):
        a, b = (json.loads((d / "queries" / f"obs_{i:06d}.json").read_text()) for d in (shared, single))
        assert a["center_world"] == b["center_world"] and a["sun"] == b["sun"]
        assert 15.0 <= a["altitude_agl"] <= 30.0 and 0.0 <= a["pitch_deg"] <= 8.0
        assert (shared / "queries" / f"obs_{i:06d}.png").read_bytes() == (single / "queries" / f"obs_{i:06d}.png").read_bytes()
    assert {p.name for p in (single / "maps").glob("*.json")} == {"map_el30_az0.json", "map_el30_az180.json", "map_el90_az0.json"}


def test_dataset_shard_auto_reads_the_slurm_array(render_cli, dataset_cfg, tmp_path):
    res = render_cli("dataset", "--config", dataset_cfg, "--out", tmp_path / "d", "--shard", "auto", "--n-obs", 1,
              "--map-el", "90", env={"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "2"})
    assert res.exit_code == 0, res.output
    assert "shard 1/2" in res.output
    assert list(json.loads((tmp_path / "d" / "manifest.json").read_text())["items"]) == ["queries/obs_000000"]


def test_dataset_config_checks(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[observations]\ncounts = 3\n")
    with pytest.raises(UserError, match="unknown key 'counts'"):
        dataset_config(bad)
    with pytest.raises(UserError, match="lo <= hi"):
        dataset_config(altitude_m=(100.0, 50.0))
    with pytest.raises(UserError, match="outside 0..90"):
        dataset_config(map_sun_el_deg=(30.0, 95.0))
    cfg = dataset_config(map_sun_el_deg=(30.0, 90.0), map_sun_az_deg=(0.0, 22.5, 45.0), az_convention="martian")
    names = [n for n, _ in map_suns(cfg)]
    assert names == ["map_el30_az90", "map_el30_az67.5", "map_el30_az45", "map_el90_az90"]


def test_a_sun_on_the_horizon_is_refused_for_dataset_maps_too():
    with pytest.raises(UserError, match="elevation must be > 0"):
        dataset_config(map_sun_el_deg=(0.0, 30.0))



SHARD_ENVS = ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_COUNT", "JOB_COMPLETION_INDEX",
              "JOB_COMPLETIONS", "MARS_MBL_SHARDS")


@pytest.mark.parametrize("env, expected", [
    ({"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "4"}, (3, 4)),
    ({"SLURM_ARRAY_TASK_ID": "12", "SLURM_ARRAY_TASK_MIN": "10", "SLURM_ARRAY_TASK_COUNT": "4"}, (2, 4)),
    ({"JOB_COMPLETION_INDEX": "2", "JOB_COMPLETIONS": "5"}, (2, 5)),
    ({"JOB_COMPLETION_INDEX": "2", "MARS_MBL_SHARDS": "3", "JOB_COMPLETIONS": "9"}, (2, 3)),
    ({"JOB_COMPLETION_INDEX": "0"}, (0, 1)),
    ({"JOB_COMPLETION_INDEX": "7"}, "MARS_MBL_SHARDS (the number of shards) is not set"),
    ({"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_COUNT": "2"}, "is 5 and SLURM_ARRAY_TASK_COUNT is 2"),
    ({"SLURM_ARRAY_TASK_ID": "x"}, "SLURM_ARRAY_TASK_ID='x' is not an integer"),
    ({"JOB_COMPLETION_INDEX": "1", "JOB_COMPLETIONS": "two"}, "JOB_COMPLETIONS='two' is not an integer"),
    ({"JOB_COMPLETION_INDEX": "-1", "JOB_COMPLETIONS": "2"}, "need 0 <= index < count"),
])
def test_shard_auto_is_range_checked(monkeypatch, env, expected):
    from martian_cli.fileio import parse_shard

    for name in SHARD_ENVS:
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    if isinstance(expected, tuple):
        assert parse_shard("auto") == expected
    else:
        with pytest.raises(UserError, match=expected.replace("(", r"\(").replace(")", r"\)")):
            parse_shard("auto")


def test_render_dataset_refuses_an_out_of_range_auto_shard(render_cli, dataset_cfg, tmp_path, monkeypatch, no_blender):
    for name in SHARD_ENVS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("JOB_COMPLETION_INDEX", "7")
    res = render_cli("dataset", "--config", dataset_cfg, "--out", tmp_path / "ds", "--shard", "auto")
    assert res.exit_code == 2 and "--shard auto" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "ds").exists()


def test_resume_checks_the_files_of_each_manifest_entry(tmp_path):
    from martian_cli.fileio import Manifest, file_is_whole
    from martian_cli.geotiff import write_geotiff

    q = tmp_path / "queries"
    q.mkdir()
    ok, buf = cv2.imencode(".png", np.full((40, 60), 90, np.uint8))
    for i in range(4):
        (q / f"obs_{i}.png").write_bytes(buf.tobytes())
        np.savez_compressed(q / f"obs_{i}_depth.npz", depth=np.random.default_rng(i).random((40, 60)))
        (q / f"obs_{i}.json").write_text("{}")
    write_geotiff(tmp_path / "m.tif", np.random.default_rng(0).random((1100, 1100)).astype(np.float32),
                  Grid(0.0, 0.0, 1.0, 1100, 1100, MarsCRS()))
    m = Manifest(tmp_path, "0/1")
    for i in range(4):
        m.add(f"queries/obs_{i}", {"files": [f"queries/obs_{i}.png", f"queries/obs_{i}_depth.npz",
                                             f"queries/obs_{i}.json"]})
    m.add("maps/m", {"files": ["m.tif"]})
    assert all(file_is_whole(p) for p in (*q.iterdir(), tmp_path / "m.tif"))
    png = (q / "obs_0.png").read_bytes()
    (q / "obs_0.png").write_bytes(png[:len(png) // 2])  # truncated image
    (q / "obs_1_depth.npz").unlink()  # deleted depth
    npz = (q / "obs_2_depth.npz").read_bytes()
    (q / "obs_2_depth.npz").write_bytes(npz[:len(npz) - 30])  # truncated depth
    tif = (tmp_path / "m.tif").read_bytes()
    (tmp_path / "m.tif").write_bytes(tif[:len(tif) // 2])
    again = Manifest(tmp_path, "0/1")  # the rerun
    assert set(again.merge()["items"]) == {"queries/obs_3"}
    assert not again.done("queries/obs_0") and again.done("queries/obs_3")
    assert set(json.loads((tmp_path / "manifest.json").read_text())["items"]) == {"queries/obs_3"}


def test_dataset_resume_redoes_a_truncated_png_and_a_deleted_depth(render_cli, dataset_cfg, tmp_path):
    out = tmp_path / "d"
    args = ("dataset", "--config", dataset_cfg, "--out", out, "--n-obs", 1, "--map-el", "90")
    assert render_cli(*args).exit_code == 0
    png = out / "queries" / "obs_000000.png"
    whole = png.read_bytes()
    png.write_bytes(whole[:len(whole) // 2])
    res = render_cli(*args)
    assert res.exit_code == 0 and "rendered 1," in res.output, res.output
    assert png.read_bytes() == whole
    (out / "queries" / "obs_000000_depth.npz").unlink()
    res = render_cli(*args)
    assert "rendered 1," in res.output and (out / "queries" / "obs_000000_depth.npz").is_file(), res.output
    assert "rendered 0," in render_cli(*args).output


# ------------------------------------------------------------------- bad input found by probing (issue 14)

@pytest.mark.parametrize("args, message", [
    (["--alt", "nan,100"], "--alt nan,100: must be finite numbers"),  # tracebacks (issue 8)
    (["--yaw", "0,inf"], "--yaw 0,inf: must be finite numbers"),
    (["--pitch", "0,nan"], "--pitch 0,nan: must be finite numbers"),
    (["--roll", "0,inf"], "--roll 0,inf: must be finite numbers"),
    (["--map-az", "nan"], "--map-az nan: must be finite numbers"),
    (["--map-az", "0:inf:10"], "need finite START < STOP"),
    (["--alt", "100,60"], "--alt 100,60: need lo <= hi"),  # named the field altitude_m (issue 17)
    (["--map-az", "0,360"], "--map-az 0,360: an azimuth is given twice"),  # two names of one sun (issue 15)
    (["--map-az", "90", "--map-el", "30,30"], "--map-el 30,30: an elevation is given twice"),
])
def test_dataset_flags_are_checked_by_their_names(render_cli, tiny_site, tmp_path, no_blender, args, message):
    res = render_cli("dataset", "--site", tiny_site.folder, "--n-obs", 1, "--map-el", "30", *args,
                     "--out", tmp_path / "ds")
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not (tmp_path / "ds").exists()


def test_dataset_azimuths_are_taken_modulo_360_as_render_takes_them():
    """Found by probing (issue 15): --map-az -90 and --obs-az -90 were refused, which `render --az` takes."""
    cfg = dataset_config(map_sun_el_deg=(30.0,), map_sun_az_deg=(-90.0, 360.0), obs_sun_az_deg=(-90.0, -90.0))
    assert [n for n, _ in map_suns(cfg)] == ["map_el30_az270", "map_el30_az0"]
    with pytest.raises(UserError, match="map_sun_az_deg 0,360: an azimuth is given twice"):
        dataset_config(map_sun_az_deg=(0.0, 360.0))
    for az in (400.0, -400.0):  # beyond a turn either way: refused by both commands alike
        with pytest.raises(UserError, match="outside -360..360"):
            dataset_config(obs_sun_az_deg=(0.0, az) if az > 0 else (az, 0.0))
        with pytest.raises(UserError, match="outside -360..360"):
            make_sun(None, 30.0, az)
    assert make_sun(None, 30.0, -90.0).azimuth_deg == 270.0 and make_sun(None, 30.0, 360.0).azimuth_deg == 0.0


def test_dataset_refuses_an_out_that_another_command_made(render_cli, tiny_site, tmp_path, no_blender):
    """Found by probing (issue 1): render dataset replaced a triplets folder's manifest.json (orphaning its
    parts) and rendered into a flight folder."""
    from geoloftr.triplets import FORMAT

    triplets, flight, interrupted = tmp_path / "tp", tmp_path / "fl", tmp_path / "tp_first"
    triplets.mkdir()
    (triplets / "manifest.json").write_text(json.dumps({"meta": {"format": FORMAT}, "count": 0, "items": {}}))
    flight.mkdir()
    (flight / "flight.json").write_text("{}")
    (interrupted / "parts").mkdir(parents=True)  # a first make-triplets run stopped before its manifest
    cases = {triplets: "is a triplets folder (make-triplets)", flight: "is a flight folder (mars-mbl fly)",
             interrupted: "is a triplets folder"}
    before = {p: sorted(p.rglob("*")) for p in cases}
    for folder, message in cases.items():
        res = render_cli("dataset", "--site", tiny_site.folder, "--n-obs", 1, "--map-el", "90", "--out", folder)
        assert res.exit_code == 2, res.output
        assert f"--out {folder} {message}" in res.output and len(res.output.strip().splitlines()) == 1, res.output
        assert sorted(folder.rglob("*")) == before[folder]
    assert json.loads((triplets / "manifest.json").read_text())["meta"] == {"format": FORMAT}
