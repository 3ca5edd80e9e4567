"""`mbl.bench.sunval`, `relief_signal` and `depth_use`: checkpoints scored on held-out triplets by sun
change, what frozen features find of the relief, and what Geo-LoFTR's mergers take from the depth."""

from __future__ import annotations

import json

import pytest

from martian_cli.errors import UserError


@pytest.fixture(scope="module")
def sun_triplets(tmp_path_factory):
    from test_triplets import BASE, run_cli, write_fake_renders

    root = tmp_path_factory.mktemp("sunval")
    renders = write_fake_renders(root / "renders")
    for name, extra in (("plain", ()), ("relit", ("--relight",))):
        res = run_cli("--renders", renders, "--out", root / name, *BASE, *extra)
        assert res.exit_code == 0, res.output
    return root


def test_sun_val_scores_every_matcher_on_the_same_windows_by_sun_change(sun_triplets, tmp_path):
    from mbl.bench.sunval import run_sun_val

    res = run_sun_val(sun_triplets / "plain", tmp_path, {"sift": ("sift", None)}, relit=sun_triplets / "relit",
                      progress=False)
    assert set(res["by_d_az"]) == {"sift", "sift+relight"}
    assert set(res["by_d_az"]["sift"]) == {"0", "90"}  # maps at the query's azimuth and 90 deg off it
    same = res["by_d_az"]["sift"]["0"]
    assert same["p3"] > 0.9 and same["right3"] > 10  # the same sun and exact renders: SIFT is right
    assert len({r["triplet"] for r in res["rows"]}) == res["pairs"]
    for f in ("sun_val.json", "sun_val.md", "sun_val.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert "P@3px by azimuth change" in (tmp_path / "sun_val.md").read_text()
    # a rerun into the same folder keeps what it scored with the same weights on the same triplets
    again = run_sun_val(sun_triplets / "plain", tmp_path, {"sift": ("sift", None)}, relit=sun_triplets / "relit",
                        progress=False)
    assert again["rows"] == res["rows"]


def test_sun_val_rerun_keeps_a_sun_lit_matchers_rows(sun_triplets, tmp_path, monkeypatch):
    """A Geo-LoFTR that shades the DTM by the query's sun names that sun in its identity once set: a rerun
    must still find its earlier rows, not score every pair again."""
    import mbl.bench.sunval as sunval
    from geoloftr.checkpoints import save_checkpoint
    from geoloftr.config import get_config
    from geoloftr.model import build_model

    weights = tmp_path / "sunlit.pt"
    save_checkpoint(weights, build_model("geoloftr", get_config("aliked-sunlit")).eval(), "aliked-sunlit",
                    {"map_input": "plain"})
    matchers = {"geo": ("geoloftr", str(weights))}
    first = sunval.run_sun_val(sun_triplets / "plain", tmp_path / "o", matchers, max_pairs=2, progress=False)

    def scored_again(*args, **kwargs):
        raise AssertionError("a pair was scored again")

    monkeypatch.setattr(sunval, "score_pair", scored_again)
    again = sunval.run_sun_val(sun_triplets / "plain", tmp_path / "o", matchers, max_pairs=2, progress=False)
    assert again["rows"] == first["rows"] and len(first["rows"]) == 2


def test_relief_signal_finds_the_query_in_its_own_map_window(sun_triplets):
    """`mbl.bench.relief_signal`: frozen features of the query find their cells in a map window rendered
    from the same ground far above chance; every input is scored in both map-sun bins."""
    from mbl.bench.relief_signal import relief_signal

    r = relief_signal(sun_triplets / "plain", split="all", max_pairs=8)
    assert set(r["hit_rate"]) == {"map window", "DTM lit by the query's sun", "DTM lit from the opposite azimuth",
                                  "DTM lit by three fixed lights"}
    assert r["hit_rate"]["map window"]["all"] > 3 * r["chance"]
    assert all(0.0 <= v <= 1.0 for bins in r["hit_rate"].values() for v in bins.values())


def test_sun_val_refuses_triplets_without_suns_and_unmatched_relit_folders(sun_triplets, tmp_path):
    import shutil

    from mbl.bench.sunval import run_sun_val

    old = tmp_path / "old"
    shutil.copytree(sun_triplets / "plain", old)
    m = json.loads((old / "manifest.json").read_text())
    for item in m["items"].values():
        for t in item["triplets"]:
            t.pop("query_sun"), t.pop("map_sun")
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(UserError, match="carry no suns"):
        run_sun_val(old, tmp_path / "o", {"sift": ("sift", None)}, progress=False)
    with pytest.raises(UserError, match="was not made with"):
        run_sun_val(sun_triplets / "plain", tmp_path / "o", {"sift": ("sift", None)}, relit=sun_triplets / "plain",
                    progress=False)


def test_depth_use_measures_what_the_mergers_take_from_the_depth(tmp_path):
    """`mbl.bench.depth_use`: a closed gate adds nothing and no depth gets through; an open one does; a
    LoFTR checkpoint (no depth input) is refused before any triplet is read."""
    import torch

    from geoloftr.checkpoints import save_checkpoint
    from geoloftr.config import get_config
    from geoloftr.model import build_model
    from mbl.bench.depth_use import depth_use, merger_shares, ungated

    torch.manual_seed(0)
    model = build_model("geoloftr", get_config("tiny", merger_residual=True)).eval()
    samples = [{"image1": torch.rand(1, 64, 64), "depth1": torch.rand(1, 64, 64)} for _ in range(3)]
    closed = merger_shares(model, samples)
    assert all(v["merger_share"] == 0 and v["other_depth_change"] == 0 for v in closed.values())
    with torch.no_grad():
        model.geo_merger_coarse.gate.fill_(1.0)
        model.geo_merger_fine.gate.fill_(1.0)
    opened = merger_shares(model, samples)
    assert all(v["merger_share"] > 0.01 and v["other_depth_change"] > 1e-3 for v in opened.values())
    # "depth alone" passes the merged features ungated, and gives the gates back afterwards
    gate = model.geo_merger_coarse.gate
    x, d = samples[0]["image1"][None], samples[0]["depth1"][None]
    with torch.no_grad(), ungated(model):
        alone = model.encode_map(x, d)["coarse"]
        assert not torch.allclose(alone, model.encode_map(x, d.roll(5, -1))["coarse"])
    assert model.geo_merger_coarse.gate is gate
    save_checkpoint(tmp_path / "loftr.pt", build_model("loftr", get_config("tiny")), "tiny")
    with pytest.raises(UserError, match="no depth input"):
        depth_use(tmp_path / "loftr.pt", tmp_path / "no-triplets")
