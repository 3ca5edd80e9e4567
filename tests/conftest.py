"""Shared fixtures: a tiny synthetic site (made once per test session), a query of it, an isolated cache,
`mars-mbl render` in-process, a guard that no render starts, the triplet tests' analytic renders
folder and its triplets, the training tests' triplets of a flat textured plane (`train_triplets`), and
the relight tests' site with a baked map sun (`relight_site`)."""

from __future__ import annotations

import pytest
import torch
from relight_scene import MAP_SUN
from synthetic_query import make_scene
from train_scene import SIZE, VAL_FRACTION, write_renders
from triplet_scene import BASE, run_cli, write_fake_renders
from typer.testing import CliRunner

from geoloftr.triplets import make_triplets
from martian_cli.synth import synth_site
from mbl.cli import app

# Small tensors on 2 cores: one thread avoids oversubscription (5-20x faster when other work runs).
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def tiny_site(tmp_path_factory):
    """A 128 m synthetic site (seed 7): 128x128 DTM at 1 m, 512x512 ortho and truth at 0.25 m.

    Shared by the whole session: read it, never write into it.
    """
    return synth_site(tmp_path_factory.mktemp("tiny_site"), seed=7, size_m=128.0)


@pytest.fixture(scope="module")
def scene(tiny_site, tmp_path_factory):
    """The tiny site and a synthetic query 40 m above it (`synthetic_query.make_scene`), per test module."""
    return make_scene(tiny_site, tmp_path_factory.mktemp("loc"))


@pytest.fixture
def default_site_env(tmp_path, monkeypatch):
    """Point MARS_MBL_CACHE at an empty temporary folder (the default site is made there on use)."""
    cache = tmp_path / "mars-mbl-cache"
    monkeypatch.setenv("MARS_MBL_CACHE", str(cache))
    return cache


@pytest.fixture
def render_cli():
    """`mars-mbl render ARGS...` in-process; returns typer's result."""
    runner = CliRunner()
    return lambda *args, **kw: runner.invoke(app, ["render", *map(str, args)], **kw)


@pytest.fixture
def no_blender(monkeypatch):
    """Rendering must not start: the checks come first."""
    from martian_cli import render as render_mod

    def started(self):
        raise AssertionError("the render started before the checks")

    monkeypatch.setattr(render_mod.SiteRenderer, "start", started)


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    """A renders folder of the analytic scene (`triplet_scene`), per test module."""
    return write_fake_renders(tmp_path_factory.mktemp("renders"))


@pytest.fixture(scope="module")
def made(renders, tmp_path_factory):
    """make-triplets of `renders` with the triplet tests' options (`triplet_scene.BASE`)."""
    out = tmp_path_factory.mktemp("trip") / "triplets"
    res = run_cli("--renders", renders, "--out", out, *BASE)
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="session")
def train_triplets(tmp_path_factory):
    """Triplets of the training tests' plane (`train_scene`), made once per session: read them, never write
    into them. Their renders folder lies beside them, `train_triplets.parent / "renders"`."""
    root = tmp_path_factory.mktemp("train")
    write_renders(root / "renders")
    make_triplets(root / "renders", root / "triplets", size=(SIZE, SIZE), windows_per_query=2, min_overlap=0.5,
                  altitude_range=(25.0, 35.0), val_fraction=VAL_FRACTION, progress=False)
    return root / "triplets"


@pytest.fixture(scope="session")
def relight_site(tmp_path_factory):
    """A 96 m synthetic site whose ortho carries the shading of `relight_scene.MAP_SUN`; its product DTM is noisy."""
    return synth_site(tmp_path_factory.mktemp("baked") / "site", seed=7, size_m=96.0, bake_sun=MAP_SUN)
