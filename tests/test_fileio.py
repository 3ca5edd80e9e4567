"""`martian_cli.fileio`: atomic writes that never leave a half file, and never replace what an output
path points at (a symlink is written through, a device or FIFO written into); outputs that would
overwrite a site's or a render's files are refused."""

from __future__ import annotations

import json
import os
import stat
import threading

import pytest

from martian_cli.errors import UserError
from martian_cli.fileio import atomic_path, check_outputs, write_json


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "pose.json"
    write_json(out, {"v": 1})
    with pytest.raises(RuntimeError), atomic_path(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert json.loads(out.read_text()) == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.json"]


def test_a_symlink_is_written_through_and_kept(tmp_path):
    (tmp_path / "runs").mkdir()
    target = tmp_path / "runs" / "pose-001.json"
    target.write_text("{}")
    link = tmp_path / "latest.json"
    link.symlink_to(target)
    write_json(link, {"status": "ok"})
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert json.loads(target.read_text()) == {"status": "ok"}


def test_a_link_to_a_device_leaves_both_the_link_and_the_device(tmp_path):
    link = tmp_path / "sink.json"
    link.symlink_to(os.devnull)
    write_json(link, {"status": "ok"})
    assert link.is_symlink() and stat.S_ISCHR(os.stat(os.devnull).st_mode)


def test_a_fifo_is_written_into(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    write_json(fifo, {"status": "ok"})
    reader.join(timeout=10)
    assert json.loads(got[0]) == {"status": "ok"} and stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe"]


# ------------------------------------------------------------- outputs on a site's or a render's files

SITE_LISTING = {"files": {"dtm": {"path": "dtm.tif", "role": "product"}, "ortho": {"path": "ortho.tif", "role": "product"},
                          "truth_surface": {"path": "truth/surface.tif", "role": "truth"},
                          "truth_albedo": {"path": "truth/albedo.tif", "role": "truth"}}}


def tiny_site(folder, listing=SITE_LISTING):
    """A site folder as `site synth` lays it out, each raster a few bytes (the check reads none of them)."""
    (folder / "truth").mkdir(parents=True)
    for name in ("dtm.tif", "ortho.tif", "truth/surface.tif", "truth/albedo.tif"):
        (folder / name).write_bytes(b"raster")
    (folder / "site.json").write_text(listing if isinstance(listing, str) else json.dumps(listing))
    return folder


def tiny_render(folder):
    """A render folder: a map and a query, each with the files named from it, as `render` writes them."""
    (folder / "maps").mkdir(parents=True)
    (folder / "queries").mkdir()
    for name in ("map.tif", "map_depth.tif", "map_truth_depth.tif", "obs_000000.png", "obs_000000_depth.npz"):
        (folder / ("maps" if name.startswith("map") else "queries") / name).write_bytes(b"data")
    (folder / "maps" / "map.json").write_text(json.dumps({"name": "map", "kind": "map"}))
    (folder / "queries" / "obs_000000.json").write_text(json.dumps({"id": "obs_000000", "kind": "observation"}))
    return folder


def refused(path, option="--out"):
    with pytest.raises(UserError) as err:
        check_outputs({option: path}, [])
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{option} {path}: is ") and "would overwrite it" in message
    return message


@pytest.mark.parametrize("name, what", [("truth/surface.tif", "the true surface"), ("truth/albedo.tif", "the true albedo"),
                                        ("ortho.tif", "the ortho"), ("dtm.tif", "the DTM")])
def test_an_output_on_a_file_its_site_json_lists_is_refused_whoever_s_input_it_is(tmp_path, name, what):
    """Found by probing: `relight ... --out site/truth/surface.tif` replaced the true surface every render
    uses, with no input of the command in that site."""
    site = tiny_site(tmp_path / "site")
    assert f"is {what} of the site in {site}/ (site.json)" in refused(site / name)


def test_the_site_json_itself_and_a_file_listed_under_another_name_are_refused(tmp_path):
    site = tiny_site(tmp_path / "site", {"files": {"ortho": {"path": "hirise/ESP_1_RED.tif", "role": "product"}}})
    (site / "hirise").mkdir()
    (site / "hirise" / "ESP_1_RED.tif").write_bytes(b"raster")
    assert "the ortho of the site" in refused(site / "hirise" / "ESP_1_RED.tif")
    assert "the description of the site" in refused(site / "site.json")


def test_a_site_json_that_does_not_read_still_guards_the_standard_names(tmp_path):
    """A damaged site.json still marks a site folder: its files under the standard names stay refused."""
    site = tiny_site(tmp_path / "site", "{ not json")
    assert "the true surface of the site" in refused(site / "truth" / "surface.tif")
    (site / "site.json").write_text(json.dumps({"files": ["dtm.tif"]}))  # reads, but not as a site's listing
    assert "the DTM of the site" in refused(site / "dtm.tif")


def test_a_link_to_a_site_file_and_a_site_file_that_is_a_link_are_refused(tmp_path):
    site = tiny_site(tmp_path / "site")
    (tmp_path / "surface-link.tif").symlink_to(site / "truth" / "surface.tif")
    assert "the true surface of the site" in refused(tmp_path / "surface-link.tif")
    (tmp_path / "elsewhere.tif").write_bytes(b"raster")
    (site / "ortho.tif").unlink()
    (site / "ortho.tif").symlink_to(tmp_path / "elsewhere.tif")
    assert "the ortho of the site" in refused(site / "ortho.tif")


@pytest.mark.parametrize("name, what", [
    ("maps/map.tif", "the map image maps/map.tif"), ("maps/map_depth.tif", "the depth of maps/map.tif"),
    ("maps/map_truth_depth.tif", "the truth depth of maps/map.tif"), ("maps/map.json", "the sidecar of maps/map.tif"),
    ("queries/obs_000000.png", "the query image queries/obs_000000.png"),
    ("queries/obs_000000_depth.npz", "the depth of queries/obs_000000.png"),
    ("queries/obs_000000.json", "the sidecar of queries/obs_000000.png")])
def test_an_output_on_a_render_s_map_or_query_is_refused(tmp_path, name, what):
    """Found by probing: `relight --confidence r/queries/obs_0000.png` replaced a query with a float TIFF."""
    render = tiny_render(tmp_path / "r1")
    assert f"is {what} of the render in {render}/" in refused(render / name, "--confidence")


def test_new_files_and_ones_no_site_or_render_made_may_be_written_and_rewritten(tmp_path):
    site, render = tiny_site(tmp_path / "site"), tiny_render(tmp_path / "r1")
    (site / "relit.tif").write_bytes(b"an earlier run's")  # rerunning a command onto its own output
    (render / "maps" / "other.tif").write_bytes(b"an earlier relight's")
    (render / "maps" / "refined.tif").write_bytes(b"an earlier sfs's")
    (render / "maps" / "refined.json").write_text(json.dumps({"kind": "sfs"}))
    (render / "queries" / "obs_000000_pose.json").write_text(json.dumps({"position": [0, 0, 0]}))
    outputs = {"a": site / "relit.tif", "b": site / "new.tif", "c": site / "truth" / "new.tif",
               "d": render / "maps" / "other.tif", "e": render / "maps" / "refined.tif",
               "f": render / "maps" / "refined.json", "g": render / "queries" / "obs_000000_pose.json",
               "h": render / "maps" / "new_depth.tif"}
    check_outputs(outputs, [])
