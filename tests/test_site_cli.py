"""`mars-mbl site import|synth`: what a user sees, exit codes, and that bad input writes nothing."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile
from test_hirise import write_dtm_img, write_ortho
from typer.testing import CliRunner

from martian_cli.hirise import read_hirise_dtm
from martian_cli.site import load_site
from mbl.cli import app

runner = CliRunner()


@pytest.fixture
def products(tmp_path):
    raw = np.linspace(-1000.0, 1000.0, 60 * 50, dtype=np.float32).reshape(60, 50)
    dtm = write_dtm_img(tmp_path / "DTEEC_CLI.IMG", raw)
    ortho = write_ortho(tmp_path / "ESP_CLI_ORTHO.JP2", np.full((240, 200), 77, np.uint8))
    return dtm, ortho


def centre(dtm_path) -> str:
    g = read_hirise_dtm(dtm_path).grid
    lat, lon = g.crs.to_latlon(*g.center)
    return f"{float(lat)},{float(lon)}"


def assert_one_line_error(result, text: str):
    assert result.exit_code == 2, result.output
    message = result.output.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith("error:") and text in message


def test_import_writes_a_site_and_says_what(tmp_path, products):
    dtm, ortho = products
    out = tmp_path / "site"
    result = runner.invoke(app, ["site", "import", "--dtm", str(dtm), "--ortho", str(ortho),
                                 "--center", centre(dtm), "--size", "20", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "wrote site" in result.output and "dtm.tif" in result.output and "ortho.tif" in result.output
    site = load_site(out)
    assert site.dtm().grid.width == 20 and site.ortho().grid.width == 80


def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, products):
    dtm, ortho = products
    raw = np.zeros((60, 50), np.float32)
    plain = tmp_path / "plain.tif"
    tifffile.imwrite(plain, np.zeros((8, 8), np.float32))
    cases = [
        (["--dtm", str(tmp_path / "missing.IMG")], "no such file"),
        (["--dtm", str(write_dtm_img(tmp_path / "t.IMG", raw, truncate=8))], "truncated"),
        (["--dtm", str(write_dtm_img(tmp_path / "i.IMG", raw, sample_type="MSB_INTEGER"))], "SAMPLE_TYPE MSB_INTEGER"),
        (["--dtm", str(write_dtm_img(tmp_path / "p.IMG", raw, projection=False))], "no IMAGE_MAP_PROJECTION"),
        (["--dtm", str(write_dtm_img(tmp_path / "n.IMG", np.full((60, 50), -1e4, np.float32)))], "no valid elevation"),
        (["--dtm", str(plain)], "no georeferencing"),
        (["--center", "0,0", "--size", "20"], "lies outside the products"),
        (["--center", "18.4", "--size", "20"], "--center '18.4': expected 2 comma-separated numbers"),
    ]
    for extra, text in cases:
        args = ["site", "import", "--dtm", str(dtm), "--ortho", str(ortho), "--out", str(tmp_path / "site"), *extra]
        assert_one_line_error(runner.invoke(app, args), text)
        assert not (tmp_path / "site").exists()


def test_refuses_a_non_empty_folder_that_is_not_a_site(tmp_path, products):
    dtm, ortho = products
    out = tmp_path / "mine"
    out.mkdir()
    (out / "results.csv").write_text("1,2\n")
    for args in (["site", "import", "--dtm", str(dtm), "--ortho", str(ortho), "--out", str(out)],
                 ["site", "synth", "--out", str(out)]):
        assert_one_line_error(runner.invoke(app, args), "not empty and not a site")
    assert [p.name for p in out.iterdir()] == ["results.csv"]


def test_synth_options(tmp_path):
    assert_one_line_error(runner.invoke(app, ["site", "synth", "--bake-sun", "40", "--out", str(tmp_path / "s")]),
                          "--bake-sun '40'")
    pytest.importorskip("martian_cli.synth")
    out = tmp_path / "s"
    result = runner.invoke(app, ["site", "synth", "--seed", "1", "--size", "64", "--bake-sun", "35,135",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "wrote site" in result.output and "truth" in result.output
    assert load_site(out).dtm().grid.width == 64


def test_help_states_units():
    imp = runner.invoke(app, ["site", "import", "--help"]).output
    assert "metres" in imp and "degrees" in imp
    syn = runner.invoke(app, ["site", "synth", "--help"]).output
    assert "metres" in syn and "clockwise" in syn and "north" in syn


def test_rewrites_only_the_same_site(tmp_path, products):
    """Found by probing: `site synth` / `site import` silently replaced another site in --out (another
    seed, or an imported crop whose products may be gone)."""
    pytest.importorskip("martian_cli.synth")
    dtm, ortho = products
    out = tmp_path / "s"
    synth = ["site", "synth", "--seed", "7", "--size", "32", "--out", str(out)]
    assert runner.invoke(app, synth).exit_code == 0
    assert runner.invoke(app, synth).exit_code == 0  # rerunning the same command rewrites its site
    before = (out / "site.json").read_text()
    assert_one_line_error(runner.invoke(app, [*synth[:3], "9", *synth[4:]]),
                          "holds another site, 'synth-seed7-32m' (synthetic, seed 7, 32 m), not the one this command "
                          "makes (synthetic, seed 9, 32 m); choose another --out, or remove the folder to replace it")
    assert_one_line_error(runner.invoke(app, [*synth, "--bake-sun", "30,90"]),
                          "(synthetic, seed 7, 32 m; its parameters.bake_sun differs)")
    assert_one_line_error(runner.invoke(app, ["site", "import", "--dtm", str(dtm), "--ortho", str(ortho),
                                              "--size", "20", "--out", str(out)]),
                          "not the one this command makes (imported from DTEEC_CLI.IMG + ESP_CLI_ORTHO.JP2)")
    assert (out / "site.json").read_text() == before
