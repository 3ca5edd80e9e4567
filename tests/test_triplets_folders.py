"""make-triplets' folders: resume, interrupted and damaged runs, shards, and folders other commands made
(render datasets, flights, sites), on the analytic scene of `triplet_scene`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from triplet_scene import (
    ALT,
    BASE,
    MAPS,
    QUERIES,
    all_arrays,
    copy_without,
    run_cli,
)
from typer.testing import CliRunner

from geoloftr import triplets as tp
from geoloftr.triplet_dataset import TripletDataset
from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from mbl.cli import app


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
    fewer = copy_without(renders, tmp_path / "fewer", "queries/q002*")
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
