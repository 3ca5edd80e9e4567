"""Triplet making: window sampling, the overlap criterion, the on-disk format, the dataset, the CLI.

Most checks run on a renders folder written here from the analytic terrain of `test_warp` (exact
ray-cast query depth and image, orthographic maps of the same surface), so the ground truth is known
independently of the code under test.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from test_warp import ORIGIN, height, image_grid, raycast_depth
from typer.testing import CliRunner

from geoloftr import triplets as tp
from geoloftr import warp
from geoloftr.supervision import coarse_matches
from geoloftr.triplet_dataset import TripletDataset
from geoloftr.triplet_geometry import overlap_fraction, sun_offset
from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import Grid, MarsCRS, PinholeCamera, rotation_from_ypr
from martian_cli.geotiff import write_geotiff
from mbl.cli import app

Z_TOP = 20.0
MAP_GRID = Grid(ORIGIN[0] - 40.0, ORIGIN[1] + 40.0, 0.25, 640, 640)  # 160 m square around the ridge
CAMERA = PinholeCamera(160, 120, 80.0, 80.0, 79.5, 59.5)
SIZE = "160x120"
ALT = "30,45"
QUERIES = {  # id: (local x, local y, altitude, yaw, pitch)
    "q000": (40.0, -40.0, 40.0, 0.0, 0.0),
    "q001": (30.0, -50.0, 35.0, 40.0, 10.0),
    "q002": (55.0, -35.0, 44.0, -70.0, 5.0),
}
MAPS = {"m_el40_az180": (40.0, 180.0), "m_el60_az90": (60.0, 90.0)}
QUERY_SUN = (40.0, 180.0)

_rng = np.random.default_rng(7)
_WAVES = [(_rng.uniform(0.6, 4.0), _rng.uniform(0, np.pi), _rng.uniform(0, 2 * np.pi)) for _ in range(24)]


def albedo(x, y):
    """A smooth random texture on the ground (wavelengths 1.5-10 m), 0..1."""
    lx, ly = np.asarray(x) - ORIGIN[0], np.asarray(y) - ORIGIN[1]
    s = sum(np.sin(k * (np.cos(a) * lx + np.sin(a) * ly) + p) for k, a, p in _WAVES)
    return 0.5 + 0.45 * np.tanh(s / 3.0)


def write_fake_renders(folder):
    """A renders folder as the renderer writes it, with exact analytic content."""
    cols, rows = np.meshgrid(np.arange(MAP_GRID.width), np.arange(MAP_GRID.height))
    gx, gy = MAP_GRID.pixel_to_world(cols, rows)
    truth = (Z_TOP - height(gx, gy)).astype(np.float32)
    product = gaussian_filter(truth, 8.0).astype(np.float32)  # a smoothed DTM, with a hole
    product[500:520, 30:60] = np.nan
    image = np.round(albedo(gx, gy) * 255).astype(np.uint8)
    for name, (el, az) in MAPS.items():
        write_geotiff(folder / "maps" / f"{name}.tif", image, MAP_GRID)
        write_geotiff(folder / "maps" / f"{name}_depth.tif", product, MAP_GRID)
        write_geotiff(folder / "maps" / f"{name}_truth_depth.tif", truth, MAP_GRID)
        write_json(folder / "maps" / f"{name}.json", {"sun": {"elevation_deg": el, "azimuth_deg": az}, "z_top": Z_TOP,
                                                       "grid": MAP_GRID.to_dict()})
    uv = image_grid(CAMERA.width, CAMERA.height)
    for qid, (x, y, alt, yaw, pitch) in QUERIES.items():
        R = rotation_from_ypr(yaw, pitch, 0.0)
        C = np.array([ORIGIN[0] + x, ORIGIN[1] + y, alt])
        depth = raycast_depth(CAMERA, R, C, uv)
        pts = CAMERA.backproject(R, C, uv, depth)
        img = np.round(albedo(pts[:, 0], pts[:, 1]) * 255).astype(np.uint8).reshape(CAMERA.height, CAMERA.width)
        (folder / "queries").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(folder / "queries" / f"{qid}.png"), img)
        np.savez_compressed(folder / "queries" / f"{qid}_depth.npz",
                            depth=depth.reshape(CAMERA.height, CAMERA.width).astype(np.float32))
        write_json(folder / "queries" / f"{qid}.json", {
            "camera": CAMERA.to_dict(), "R_world_from_cam": R.tolist(), "center_world": C.tolist(),
            "sun": {"elevation_deg": QUERY_SUN[0], "azimuth_deg": QUERY_SUN[1]}, "altitude_agl": alt - float(height(C[0], C[1]))})
    write_json(folder / "manifest.json", {"meta": {}, "count": 0, "items": {}})
    return folder


def run_cli(*args):
    return CliRunner().invoke(app, ["make-triplets", *map(str, args)])


BASE = ("--size", SIZE, "--altitude-range", ALT, "--min-overlap", "0.3", "--windows-per-query", "3",
        "--per-file", "4", "--val-fraction", "0.34")


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    return write_fake_renders(tmp_path_factory.mktemp("renders"))


@pytest.fixture(scope="module")
def made(renders, tmp_path_factory):
    out = tmp_path_factory.mktemp("trip") / "triplets"
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0, res.output
    return out


def all_arrays(folder):
    ds = TripletDataset(folder, split="all")
    return ds, [ds.arrays(i) for i in range(len(ds))]


def test_every_pair_gets_its_windows_with_an_index(made):
    ds, arrays = all_arrays(made)
    assert len(ds) == len(QUERIES) * len(MAPS) * 3
    manifest = json.loads((made / "manifest.json").read_text())
    assert manifest["meta"]["size"] == [160, 120]
    for e in ds.entries:
        assert e["overlap"] >= 0.3 and e["query"] in QUERIES and e["map"] in MAPS
        col0, row0, w, h = e["window"]
        assert col0 >= 0 and row0 >= 0 and col0 + w <= MAP_GRID.width and row0 + h <= MAP_GRID.height
        assert abs(h / w - 120 / 160) < 0.01  # aspect kept
    offsets = {(e["map"], e["sun_offset"]["el"], e["sun_offset"]["az"]) for e in ds.entries}
    assert offsets == {("m_el40_az180", 0.0, 0.0), ("m_el60_az90", 20.0, -90.0)}
    scales = [e["res_m"][0] for e in ds.entries]
    assert max(scales) / min(scales) > 1.2  # varied scale ...
    assert len({tuple(e["window"][:2]) for e in ds.entries}) == len(ds)  # ... and position
    a = arrays[0]
    assert a["image0"].dtype == np.uint8 and a["image1"].shape == (120, 160)
    assert a["depth1"].dtype == np.float16 and np.nanmax(a["depth1"]) == 1.0


def measured_overlap(a) -> float:
    """Fraction of the window's pixels whose true ground point projects inside the query image."""
    h, w = a["truth_depth1"].shape
    uv1 = image_grid(w, h)
    res = a["res1"]
    pts = np.stack([(uv1[:, 0] + 0.5) * res[0], -(uv1[:, 1] + 0.5) * res[1],
                    -a["truth_depth1"].ravel().astype(np.float64)], 1)
    cam = (pts - a["center0"]) @ a["R_world_from_cam0"]
    u = a["K0"][0, 0] * cam[:, 0] / cam[:, 2] + a["K0"][0, 2]
    v = a["K0"][1, 1] * cam[:, 1] / cam[:, 2] + a["K0"][1, 2]
    h0, w0 = a["depth0"].shape
    return float(((cam[:, 2] > 0) & (u >= -0.5) & (u <= w0 - 0.5) & (v >= -0.5) & (v <= h0 - 0.5)).mean())


def round_trip_errors(a, rng, n=2000):
    """Query -> window -> query distances (px) where both warps are valid, and the share kept back."""
    h, w = a["depth0"].shape
    uv0 = np.stack([rng.uniform(0, w - 1, n), rng.uniform(0, h - 1, n)], 1)
    uv1, ok1 = warp.warp_query_to_window(a, uv0)
    back, ok2 = warp.warp_window_to_query(a, uv1)
    both = (ok1 & ok2).numpy()
    return np.linalg.norm(back.numpy() - uv0, axis=1)[both], both.sum() / max(1, ok1.numpy().sum())


def test_overlap_label_is_measured(made):
    """A window labelled with overlap f has f of its ground inside the query image (+- 0.02)."""
    ds, arrays = all_arrays(made)
    for e, a in zip(ds.entries, arrays, strict=True):
        assert abs(measured_overlap(a) - e["overlap"]) <= 0.02, e


def test_window_truth_is_the_surface_and_depth1_the_product(made):
    ds, arrays = all_arrays(made)
    for a in arrays[:4]:
        uv = image_grid(160, 120)[::37]
        x = a["origin1"][0] + (uv[:, 0] + 0.5) * a["res1"][0]
        y = a["origin1"][1] - (uv[:, 1] + 0.5) * a["res1"][1]
        truth = a["truth_depth1"][uv[:, 1].astype(int), uv[:, 0].astype(int)]
        np.testing.assert_allclose(truth, Z_TOP - height(x, y), atol=0.02)
        assert np.nanmax(np.abs(a["depth1"] * 1.0 - a["truth_depth1"] / np.nanmax(a["truth_depth1"]))) > 0.01


def test_round_trip_on_stored_triplets(made):
    ds, arrays = all_arrays(made)
    rng = np.random.default_rng(0)
    for a in arrays:
        err, kept = round_trip_errors(a, rng)
        assert kept > 0.9 and len(err) > 300
        assert np.percentile(err, 99.5) < 0.5


def test_gt_correspondences_look_alike(made):
    """Same illumination: patches at ground-truth correspondences correlate, random pairs do not."""
    ds, arrays = all_arrays(made)
    a = arrays[0]
    same, rand = patch_ncc(a, np.random.default_rng(3))
    assert np.median(same) > 0.8 and np.median(rand) < 0.3


def patch_ncc(a, rng, n=200, half=4):
    """NCC of query patches with the window sampled through the GT warp, and with shuffled positions."""
    h, w = a["image0"].shape
    uv0 = np.stack([rng.integers(half, w - half, 4 * n), rng.integers(half, h - half, 4 * n)], 1).astype(float)
    uv1, ok = warp.warp_query_to_window(a, uv0)
    uv0, uv1 = uv0[ok.numpy()][:n], uv1.numpy()[ok.numpy()][:n]
    dv, du = np.mgrid[-half:half + 1, -half:half + 1]
    offs = np.stack([du.ravel(), dv.ravel()], 1).astype(float)
    q_img, w_img = a["image0"].astype(np.float32), a["image1"].astype(np.float32)

    def sample(img, pts):
        return cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR)

    q_patch = sample(q_img, uv0[:, None, :] + offs[None])
    # the window patch at the warp of every query patch pixel, so scale and rotation do not matter
    w_pts, _ = warp.warp_query_to_window(a, (uv0[:, None, :] + offs[None]).reshape(-1, 2))
    w_patch = sample(w_img, w_pts.numpy().reshape(len(uv0), -1, 2))
    w_rand = w_patch[rng.permutation(len(uv0))]

    def ncc(p, q):
        p = p - p.mean(1, keepdims=True)
        q = q - q.mean(1, keepdims=True)
        return (p * q).sum(1) / np.sqrt((p * p).sum(1) * (q * q).sum(1) + 1e-9)

    return ncc(q_patch, w_patch), ncc(q_patch, w_rand)


def test_dataset_batches_feed_coarse_supervision(made):
    train, val = TripletDataset(made, "train"), TripletDataset(made, "val")
    assert len(train) + len(val) == len(QUERIES) * len(MAPS) * 3 and len(val) > 0
    assert not {e["query"] for e in train.entries} & {e["query"] for e in val.entries}
    batch = next(iter(torch.utils.data.DataLoader(train, batch_size=3)))
    assert batch["image0"].shape == (3, 1, 120, 160) and batch["image0"].dtype == torch.float32
    assert batch["depth1"].shape == (3, 1, 120, 160) and torch.isfinite(batch["depth1"]).all()
    assert 0 <= batch["image1"].min() and batch["image1"].max() <= 1
    b_ids, i_ids, j_ids = coarse_matches(batch)
    for b in range(3):
        assert (b_ids == b).sum() > 10


def test_deterministic_and_independent_of_sharding(renders, made, tmp_path):
    out = tmp_path / "sharded"
    for k in ("1/3", "0/3", "2/3"):
        res = run_cli("--renders", renders, "--out", out, *BASE, "--shard", k)
        assert res.exit_code == 0, res.output
    ref = json.loads((made / "manifest.json").read_text())
    got = json.loads((out / "manifest.json").read_text())
    assert got["items"] == ref["items"]
    _, a_ref = all_arrays(made)
    _, a_got = all_arrays(out)
    for x, y in zip(a_ref, a_got, strict=True):
        for n in tp.ARRAY_NAMES:
            np.testing.assert_array_equal(x[n], y[n])


def test_resume_skips_done_parts_and_refuses_other_settings(renders, tmp_path):
    out = tmp_path / "t"
    assert run_cli("--renders", renders, "--out", out, *BASE, "--shard", "0/2").exit_code == 0
    first = {p.name: p.stat().st_mtime_ns for p in (out / "parts").iterdir()}
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0 and "wrote 9 triplets" in res.output  # only the other half
    assert all((out / "parts" / n).stat().st_mtime_ns == t for n, t in first.items())
    assert len(TripletDataset(out, "all")) == 18
    res = run_cli("--renders", renders, "--out", out, *BASE, "--seed", "5")
    assert res.exit_code == 2 and "other settings (seed differ)" in res.output


def test_a_run_that_makes_no_triplet_is_exit_2_and_leaves_the_folder_reusable(renders, tmp_path):
    """Windows cut at a 300-400 m altitude's scale, nine tenths inside a 35-44 m query's footprint, fit
    nowhere: exit 2 naming the options to check; the right options then run in the same folder."""
    out = tmp_path / "t"
    wrong = [{ALT: "300,400", "0.3": "0.9"}.get(a, a) for a in BASE]
    res = run_cli("--renders", renders, "--out", out, *wrong)
    assert res.exit_code == 2 and "holds no triplets" in res.output
    assert "--altitude-range" in res.output and "--min-overlap" in res.output
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0 and len(TripletDataset(out, "all")) == 18


def test_a_renders_folder_given_as_triplets_is_one_line(renders):
    with pytest.raises(UserError, match="make triplets from it first: mars-mbl make-triplets --renders"):
        TripletDataset(renders, "all")


def test_sun_offset_filter_and_wrap(renders, tmp_path):
    assert sun_offset((40.0, 10.0), (30.0, 350.0)) == (-10.0, -20.0)
    assert sun_offset((40.0, 350.0), (40.0, 10.0)) == (0.0, 20.0)
    out = tmp_path / "t"
    res = run_cli("--renders", renders, "--out", out, *BASE, "--sun-offsets", "10:30,45:180")
    assert res.exit_code == 0, res.output
    assert {e["map"] for e in TripletDataset(out, "all").entries} == {"m_el60_az90"}
    res = run_cli("--renders", renders, "--out", tmp_path / "u", *BASE, "--sun-offsets", "0:10,200:300")
    assert res.exit_code == 2 and "within 0..180" in res.output  # found by probing: "widen it" before


def test_overlap_of_polygons():
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert overlap_fraction(square, (5, 5, 15, 15)) == pytest.approx(0.25)
    assert overlap_fraction(square, (2, 2, 4, 4)) == pytest.approx(1.0)
    assert overlap_fraction(square, (20, 20, 30, 30)) == 0.0
    tri = np.array([[0, 0], [10, 0], [0, 10]], float)
    assert overlap_fraction(tri, (0, 0, 10, 10)) == pytest.approx(0.5)


def test_inspect_draws_the_triplet(made, tmp_path):
    png = tmp_path / "t.png"
    res = run_cli("--inspect", made, "--index", 4, "--out", png)
    assert res.exit_code == 0, res.output
    img = cv2.imread(str(png))
    assert img.shape == (22 + 3 * 120, 3 * 3 * 160, 3)  # a header, then the panels drawn at 3x
    assert run_cli("--inspect", made, "--index", 99, "--out", tmp_path / "u.png").exit_code == 2


def _without(renders, tmp_path, pattern):
    import shutil

    copy = tmp_path / "renders"
    shutil.copytree(renders, copy)
    for p in copy.glob(pattern):
        p.unlink()
    return copy


@pytest.mark.parametrize("pattern,args,message", [
    ("maps/*", (), "no maps"),
    ("queries/*", (), "no queries"),
    ("queries/q001_depth.npz", (), "no depth"),
    ("", ("--size", "161x120"), "multiples of 8"),
    # found by probing (issue 7): 8x8 made triplets train cannot use, 100000x100000 a 40 GB allocation
    ("", ("--size", "56x120"), "--size 56x120: width and height must be multiples of 8 from 64 to 2048 pixels"),
    ("", ("--size", "2056x120"), "multiples of 8 from 64 to 2048 pixels"),
    ("", ("--windows-per-query", "0"), "--windows-per-query 0: must be at least 1"),  # (issue 17: only it named)
    ("", ("--per-file", "0"), "--per-file 0: must be at least 1"),
    ("", ("--min-overlap", "0"), "(0, 1]"),
    ("", ("--min-overlap", "1.5"), "(0, 1]"),
    ("", ("--sun-offsets", "50:60,0:10"), "no (query, map) pair"),
])
def test_bad_input_exits_2_and_writes_nothing(renders, tmp_path, pattern, args, message):
    src = _without(renders, tmp_path, pattern) if pattern else renders
    out = tmp_path / "out"
    res = run_cli("--renders", src, "--out", out, *BASE, *args)
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1
    assert not out.exists()


def test_several_sites_pair_only_within_a_site_and_spread_over_sun_changes(tmp_path):
    a = write_fake_renders(tmp_path / "siteA")
    b = write_fake_renders(tmp_path / "siteB")
    out = tmp_path / "both"
    res = run_cli("--renders", a, "--renders", b, "--out", out, *BASE, "--maps-per-query", "1")
    assert res.exit_code == 0, res.output
    entries = TripletDataset(out, "all").entries
    assert {e["query"].split("/")[0] for e in entries} == {"siteA", "siteB"}
    for e in entries:
        assert e["query"].split("/")[0] == e["map"].split("/")[0]
        assert e["query_sun"] == list(QUERY_SUN) and tuple(e["map_sun"]) in MAPS.values()
    # one map per query: 3 queries x 2 sites, 3 windows each
    assert len({(e["query"], e["map"]) for e in entries}) == 6
    assert run_cli("--renders", a, "--renders", a, "--out", tmp_path / "x", *BASE).exit_code == 2


def test_an_interrupted_first_run_resumes(renders, tmp_path):
    out = tmp_path / "t"
    (out / "parts").mkdir(parents=True)
    (out / "parts" / ".part-000000.npz.tmp").write_bytes(b"half")
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize("env", [{"JOB_COMPLETION_INDEX": "7"},
                                 {"SLURM_ARRAY_TASK_ID": "5", "SLURM_ARRAY_TASK_COUNT": "2"},
                                 {"SLURM_ARRAY_TASK_ID": "five"}])
def test_shard_auto_out_of_range_is_refused(tmp_path, monkeypatch, env):
    for name in ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_COUNT", "JOB_COMPLETION_INDEX",
                 "JOB_COMPLETIONS", "MARS_MBL_SHARDS"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    res = run_cli("--renders", tmp_path, "--out", tmp_path / "t", "--shard", "auto")
    assert res.exit_code == 2 and "--shard auto" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "t").exists()


def _damage_part(path, how):
    """A part file as a full disk, a partial copy or a bad disk leaves it."""
    import zipfile

    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "missing":
        path.unlink()
    elif how == "junk":
        path.write_bytes(b"not a zip at all")
    elif how == "lacks-arrays":  # a readable zip without one of the arrays the manifest lists
        with zipfile.ZipFile(path) as zf:
            members = {n: zf.read(n) for n in zf.namelist()}
        with zipfile.ZipFile(path, "w") as zf:
            for n, b in members.items():
                if n != "t001/image1.npy":
                    zf.writestr(n, b)
    elif how == "bit-flipped":  # the zip directory reads; a member's compressed bytes do not
        with zipfile.ZipFile(path) as zf:
            info = zf.getinfo("t000/image1.npy")
        start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
        flipped = bytearray(data)
        for k in range(start + 8, start + 8 + 64):
            flipped[k] ^= 0x5A
        path.write_bytes(bytes(flipped))


@pytest.mark.parametrize("how", ["truncated", "missing", "junk", "lacks-arrays"])
def test_resume_remakes_a_damaged_part_the_manifest_lists(renders, made, tmp_path, how):
    import shutil

    out = tmp_path / "t"
    shutil.copytree(made, out)
    _damage_part(out / "parts" / "part-000001.npz", how)
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0, res.output
    assert "part-000001.npz" in res.output and "made again" in res.output, res.output
    assert "in 1 parts" in res.output  # that part only
    (_, a), (_, b) = all_arrays(made), all_arrays(out)
    assert len(a) == len(b) == 18
    for x, y in zip(a, b, strict=True):
        for n in tp.ARRAY_NAMES:
            np.testing.assert_array_equal(x[n], y[n])


@pytest.mark.parametrize("how", ["truncated", "bit-flipped", "lacks-arrays"])
def test_reading_a_damaged_part_is_one_line_naming_it(made, tmp_path, how):
    import shutil

    out = tmp_path / "t"
    shutil.copytree(made, out)
    _damage_part(out / "parts" / "part-000000.npz", how)
    ds = TripletDataset(out, "all")
    slot = 1 if how == "lacks-arrays" else 0
    with pytest.raises(UserError, match="part-000000.npz") as err:
        ds[slot]
    assert "make-triplets" in str(err.value) and "\n" not in str(err.value)
    res = run_cli("--inspect", out, "--index", slot, "--out", tmp_path / "i.png")
    assert res.exit_code == 2 and "part-000000.npz" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "i.png").exists()


def test_dtm_option_gives_the_depth_input(renders, tmp_path):
    """`--dtm` (e.g. a DTM refined by `mars-mbl sfs`) replaces the render's product depth as I_C: given the
    true surface, depth1 is the truth's normalised depth; a DTM of another CRS, or short of the map, is refused."""
    cols, rows = np.meshgrid(np.arange(MAP_GRID.width), np.arange(MAP_GRID.height))
    gx, gy = MAP_GRID.pixel_to_world(cols, rows)
    write_geotiff(tmp_path / "sharp.tif", height(gx, gy).astype(np.float32), MAP_GRID)
    out = tmp_path / "triplets"
    res = run_cli("--renders", renders, "--out", out, "--dtm", tmp_path / "sharp.tif", *BASE)
    assert res.exit_code == 0, res.output
    _, arrays = all_arrays(out)
    for a in arrays[:4]:
        truth = a["truth_depth1"]
        np.testing.assert_allclose(a["depth1"].astype(np.float32), truth / np.nanmax(truth), atol=0.01)
    other = Grid(MAP_GRID.x0, MAP_GRID.y0, MAP_GRID.res, MAP_GRID.width, MAP_GRID.height, MarsCRS(lat_ts_deg=5.0))
    write_geotiff(tmp_path / "elsewhere.tif", height(gx, gy).astype(np.float32), other)
    res = run_cli("--renders", renders, "--out", tmp_path / "t2", "--dtm", tmp_path / "elsewhere.tif", *BASE)
    assert res.exit_code == 2 and "CRS" in res.output and not (tmp_path / "t2").exists()
    part = Grid(MAP_GRID.x0, MAP_GRID.y0, MAP_GRID.res, MAP_GRID.width // 2, MAP_GRID.height, MAP_GRID.crs)
    write_geotiff(tmp_path / "half.tif", height(gx, gy)[:, : MAP_GRID.width // 2].astype(np.float32), part)
    res = run_cli("--renders", renders, "--out", tmp_path / "t3", "--dtm", tmp_path / "half.tif", *BASE)
    assert res.exit_code == 2 and "does not cover map" in res.output and not (tmp_path / "t3").exists()


def test_a_val_fraction_above_zero_always_holds_a_query_out():
    """A few queries and a small fraction: hashing alone often holds out none (then `train` and `bench val`
    find no validation triplets); the query of lowest hash is held out instead. Many queries keep the
    hashed share, and 0 holds out nothing."""
    from geoloftr.triplets import val_queries

    few = ["obs_0000", "obs_0001", "obs_0002"]
    assert len(val_queries(few, 0.02)) == 1 and val_queries(few, 0.02) == val_queries(list(reversed(few)), 0.02)
    assert val_queries(few, 0.0) == set() and val_queries(["only"], 0.5) <= {"only"}
    many = [f"q{i:05d}" for i in range(2000)]
    assert 0.04 < len(val_queries(many, 0.05)) / len(many) < 0.06


def _tree(folder):
    """Every file under `folder` with its bytes: what a refused command must leave as it was."""
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_out_another_command_made_is_refused_and_left_as_it_was(renders, tmp_path):
    """Found by probing (issue 1): `--out` a render dataset (its own --renders) deleted its manifest.json and
    manifest.d/ as an empty triplets run's, then wrote triplets into it; a flight, a site or a file was a
    traceback or an unnamed refusal."""
    import shutil

    as_renders = tmp_path / "renders"
    shutil.copytree(renders, as_renders)
    dataset = tmp_path / "dataset"  # a render dataset's records, before any map is rendered
    render_manifest = {"meta": {"site": "s", "site_folder": "s", "config": {}, "shards": 1}, "count": 0, "items": {}}
    write_json(dataset / "manifest.json", render_manifest)
    write_json(dataset / "manifest.d" / "0-of-1.json", {"meta": render_manifest["meta"], "items": {}})
    flight, site, a_file = tmp_path / "flight", tmp_path / "site", tmp_path / "afile"
    write_json(flight / "flight.json", {})
    write_json(site / "site.json", {})
    a_file.write_text("x")
    cases = {as_renders: "is a render dataset (it has maps/)", dataset: "is a render dataset (its manifest.json",
             flight: "is a flight folder (mars-mbl fly)", site: "is a site folder (site.json)", a_file: "is a file"}
    for out, message in cases.items():
        before = _tree(out) if out.is_dir() else out.read_bytes()
        res = run_cli("--renders", renders if out != as_renders else as_renders, "--out", out, *BASE)
        assert res.exit_code == 2, res.output
        assert f"--out {out}" in res.output and message in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
        assert (_tree(out) if out.is_dir() else out.read_bytes()) == before


def _render_manifest(folder, observations, drop=()):
    """manifest.json as `render dataset` writes it for the fixture's renders: a config that plans
    `observations` queries and two maps, and the items rendered (all but `drop`)."""
    from martian_cli.dataset import DatasetConfig

    config = DatasetConfig(observations=observations, map_sun_el_deg=(40.0, 60.0), map_sun_az_deg=(180.0,))
    items = {f"maps/{m}": {"kind": "map", "files": [f"maps/{m}.tif", f"maps/{m}_depth.tif", f"maps/{m}.json"]}
             for m in MAPS}
    items |= {f"queries/{q}": {"kind": "observation", "files": [f"queries/{q}.png", f"queries/{q}.json"]}
              for q in QUERIES}
    items = {k: v for k, v in items.items() if k not in drop}
    write_json(folder / "manifest.json", {"meta": {"site": "s", "site_folder": "s", "config": config.to_dict(),
                                                   "shards": 2}, "count": len(items), "items": items})


@pytest.mark.parametrize("observations,drop,gone,message", [
    (4, (), None, "1 of the 6 maps and queries of this render dataset are missing (1 not rendered yet, 0 listed"),
    (3, ("queries/q002",), None, "1 of the 5 maps and queries of this render dataset are missing (1 not rendered"),
    (3, (), "maps/m_el60_az90.json", "are missing (0 not rendered yet, 1 listed but with files gone)"),
])
def test_a_partly_rendered_dataset_is_refused(renders, tmp_path, observations, drop, gone, message):
    """Found by probing (issue 2): triplets of a render dataset whose shards were still running held a part
    of its pairs, without a word."""
    import shutil

    src = tmp_path / "renders"
    shutil.copytree(renders, src)
    _render_manifest(src, observations, drop)
    if gone:
        (src / gone).unlink()
    res = run_cli("--renders", src, "--out", tmp_path / "t", *BASE)
    assert res.exit_code == 2 and message in res.output, res.output
    assert "rerunning `mars-mbl render dataset` with the same options" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "t").exists()


def test_a_rerun_on_other_renders_is_refused(renders, tmp_path):
    """Found by probing (issue 2): a rerun after more queries were rendered wrote 0 triplets and kept the
    folder at the pairs of the first run, without a word."""
    import shutil

    src = tmp_path / "renders"
    shutil.copytree(renders, src)
    _render_manifest(src, 3)
    fewer = _without(renders, tmp_path / "fewer", "queries/q002*")
    one_map = ("--sun-offsets", "10:30,45:180")  # the m_el60_az90 map only: quicker
    out = tmp_path / "t"
    assert run_cli("--renders", fewer, "--out", out, *BASE, *one_map).exit_code == 0
    before = _tree(out)
    res = run_cli("--renders", src, "--out", out, *BASE, *one_map)
    assert res.exit_code == 2, res.output
    assert "made from other renders (2 queries and 2 maps then, 3 and 2 now" in res.output
    assert "give a new --out" in res.output and len(res.output.strip().splitlines()) == 1
    assert _tree(out) == before
    # a folder made before the renders were recorded cannot be checked: refused too
    for manifest in (out / "manifest.json", *(out / "manifest.d").glob("*.json")):
        doc = json.loads(manifest.read_text())
        del doc["meta"]["made_from"]
        manifest.write_text(json.dumps(doc))
    res = run_cli("--renders", fewer, "--out", out, *BASE, *one_map)
    assert res.exit_code == 2 and "before make-triplets recorded the renders" in res.output, res.output


def _copy_made(made, tmp_path, edit):
    """A copy of `made` whose manifest.json text is edit(text)."""
    import shutil

    out = tmp_path / "t"
    shutil.copytree(made, out)
    (out / "manifest.json").write_text(edit((out / "manifest.json").read_text()))
    return out


def train_cli(triplets, out):
    return CliRunner().invoke(app, ["train", "--triplets", str(triplets), "--out", str(out), "--config", "tiny",
                                    "--steps", "1", "--batch", "1"])


def _unsun(how):
    def edit(text):
        doc = json.loads(text)
        for item in doc["items"].values():
            for t in item["triplets"]:
                if how == "absent":
                    del t["query_sun"]
                else:
                    t["map_sun"] = None
        return json.dumps(doc)
    return edit


@pytest.mark.parametrize("how", ["absent", "null"])
def test_triplets_without_suns_are_refused_up_front(made, tmp_path, how):
    """Found by probing (issue 4): triplets made before they recorded the suns crashed train (after its
    header and first files) and bench val at the first batch, whatever the config."""
    old = _copy_made(made, tmp_path, _unsun(how))
    for split in ("all", "train", "val"):
        with pytest.raises(UserError, match="made before triplets recorded them; make them again with this version"):
            TripletDataset(old, split)
    res = train_cli(old, tmp_path / "run")
    assert res.exit_code == 2 and "carry no suns" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "run").exists()


def test_a_damaged_manifest_is_one_line_and_make_triplets_rebuilds_it(renders, made, tmp_path):
    """Found by probing (issue 5): a manifest.json that is not valid JSON was a traceback in train, bench
    val, make-triplets and --inspect; make-triplets now rebuilds it from manifest.d/ as render dataset does."""
    out = _copy_made(made, tmp_path, lambda text: '{"meta": {')
    with pytest.raises(UserError, match="manifest.json: not valid JSON .*rerun `mars-mbl make-triplets` with the same"):
        TripletDataset(out, "all")
    for res in (train_cli(out, tmp_path / "run"), run_cli("--inspect", out, "--out", tmp_path / "i.png")):
        assert res.exit_code == 2 and "not valid JSON" in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists() and not (tmp_path / "i.png").exists()
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0 and "wrote 0 triplets" in res.output, res.output
    assert json.loads((out / "manifest.json").read_text())["items"] == json.loads(
        (made / "manifest.json").read_text())["items"]
    # nothing to rebuild it from: one line
    import shutil

    shutil.rmtree(out / "manifest.d")
    (out / "manifest.json").write_text("{")
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 2 and "no manifest.d/ to rebuild it from" in res.output, res.output


def test_inspect_to_a_path_under_a_file_is_refused_before_reading(made, tmp_path):
    """Found by probing (issue 6): `--inspect T --out afile/x.png` was a traceback after drawing."""
    (tmp_path / "afile").write_text("x")
    res = run_cli("--inspect", made, "--out", tmp_path / "afile" / "x.png")
    assert res.exit_code == 2 and "afile is a file, not a folder" in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1 and (tmp_path / "afile").read_text() == "x"
