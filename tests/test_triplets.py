"""Triplet making: window sampling, the overlap criterion, the on-disk format, the dataset, the CLI.

On the analytic scene of `triplet_scene`; the folder contract (resume, damage, other commands' folders) is
in `test_triplets_folders`.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from test_warp import height, image_grid
from triplet_scene import (
    BASE,
    MAP_GRID,
    MAPS,
    QUERIES,
    QUERY_SUN,
    Z_TOP,
    all_arrays,
    copy_without,
    run_cli,
    write_fake_renders,
)

from geoloftr import triplets as tp
from geoloftr import warp
from geoloftr.supervision import coarse_matches
from geoloftr.triplet_dataset import TripletDataset
from geoloftr.triplet_geometry import overlap_fraction, sun_offset
from martian_cli.frames import Grid, MarsCRS
from martian_cli.geotiff import write_geotiff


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
    src = copy_without(renders, tmp_path, pattern) if pattern else renders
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
