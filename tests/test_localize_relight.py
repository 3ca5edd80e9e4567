"""`localize --relight`: the search area re-shaded to the query's sun before matching, cached, recorded.

The map is the ortho of a small synthetic site with the acquisition sun baked in (EL 40, AZ 260); the
query is ray-cast onto the true surface (as in test_localize) and shaded by the same law under another
sun (EL 40, AZ 200: a moderate 60 deg azimuth change). Measured on this site: plain SIFT finds 0 PnP
inliers for the three query poses tried, relit SIFT 16-31 inliers and 0.3-0.7 m position error.
"""

from __future__ import annotations

import json
import math
import shutil
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import rasterio
from synthetic_query import render_query, rotation_error_deg
from typer.testing import CliRunner

from martian_cli.fileio import read_json, write_json
from martian_cli.frames import MARTIAN_CAMERA, rotation_from_ypr
from martian_cli.geotiff import Raster, read_grid
from martian_cli.relight_config import RelightConfig
from martian_cli.shading import shade
from martian_cli.site import sample_bilinear
from martian_cli.sun import sun_for
from martian_cli.synth import BAKE_SKY, synth_site
from mbl.cache import FeatureCache, key_hash, relit_key
from mbl.cli import app
from mbl.geometry import open_elevation
from mbl.localize import localize
from mbl.matchers import make_matcher
from mbl.search import PixelBox

runner = CliRunner()
MAP_SUN = (40.0, 260.0)
QUERY_SUN = (40.0, 200.0)


def render_lit_query(site, cam, R, C, sun) -> np.ndarray:
    """test_localize's ray-cast query under `sun`: truth albedo x the true surface's shading, normalised
    as the baked ortho is (flat lit ground keeps its albedo DN)."""
    surface = site.read("truth_surface")
    shading = shade(surface.data, surface.grid.res, *sun, sky=BAKE_SKY) / (math.sin(math.radians(sun[0])) + BAKE_SKY)
    lit = Raster(site.read("truth_albedo").data * shading, surface.grid)
    return render_query(SimpleNamespace(read=lambda name: lit if name == "truth_albedo" else site.read(name)),
                        cam, R, C)


@pytest.fixture(scope="module")
def lit(tmp_path_factory):
    """A 128 m site whose ortho carries the map sun's shading, and a query 40 m up under the query sun."""
    folder = tmp_path_factory.mktemp("relight")
    site = synth_site(folder / "site", seed=7, size_m=128.0, bake_sun=MAP_SUN)
    cam = MARTIAN_CAMERA
    gx, gy = read_grid(site.path("ortho")).center
    x, y = gx + 3.0, gy + 2.0
    C = np.array([x, y, float(sample_bilinear(site.read("truth_surface"), x, y)) + 40.0])
    R = rotation_from_ypr(20.0, 4.0, -3.0)
    image = render_lit_query(site, cam, R, C, QUERY_SUN)
    query, with_sun = folder / "q.png", folder / "q_sun.png"
    cv2.imwrite(str(query), image)
    cv2.imwrite(str(with_sun), image)
    write_json(folder / "q.json", {"camera": cam.to_dict()})
    # the renderer's query sidecar records the sun it was lit by
    write_json(folder / "q_sun.json", {"camera": cam.to_dict(), "sun": {"elevation_deg": QUERY_SUN[0],
                                                                        "azimuth_deg": QUERY_SUN[1]}})
    return SimpleNamespace(folder=folder, site=site, query=query, query_with_sun=with_sun, map=site.path("ortho"),
                           dtm=site.path("dtm"), R=R, C=C)


def position_error(result, lit) -> float:
    assert result["status"] == "ok", result.get("reason")
    return float(np.linalg.norm(np.array(result["center_world"]) - lit.C))


def test_relit_sift_localizes_at_least_as_well_and_records_both_suns(lit):
    plain = localize(lit.query, lit.map, dtm=lit.dtm, matcher="sift", yaw_prior_deg=20.0)
    relit = localize(lit.query, lit.map, dtm=lit.dtm, matcher="sift", yaw_prior_deg=20.0, relight=True,
                     query_sun=QUERY_SUN)
    assert position_error(relit, lit) < 2.0
    assert rotation_error_deg(relit["R_world_from_cam"], lit.R) < 1.0
    assert relit["num_inliers"] >= plain["num_inliers"]
    if plain["status"] == "ok":
        assert position_error(relit, lit) <= position_error(plain, lit) + 0.5
    assert plain["relight"] == {"enabled": False} and "relight" not in plain["runtime_s"]
    rl = relit["relight"]
    assert rl["enabled"] and rl["cache"] == "off"
    assert (rl["map_sun"]["elevation_deg"], rl["map_sun"]["azimuth_deg"]) == MAP_SUN
    assert "metadata" in rl["map_sun"]["source"]  # from the site's baked_sun
    assert (rl["query_sun"]["elevation_deg"], rl["query_sun"]["azimuth_deg"]) == QUERY_SUN
    assert rl["query_sun"]["source"] == "given"
    assert relit["runtime_s"]["relight"] > 0
    c0, r0, c1, r1 = rl["area_px"]  # the relit area holds the search area
    s0, t0, s1, t1 = relit["search_area_px"]
    assert c0 <= s0 and r0 <= t0 and c1 >= s1 and r1 >= t1
    assert relit["config"]["relight_config"] == json.loads(json.dumps(vars(RelightConfig())))


def test_cli_caches_the_relit_area_apart_from_plain_features(lit, tmp_path):
    out, cache = tmp_path / "pose.json", tmp_path / "cache"
    base = ["localize", str(lit.query), "--map", str(lit.map), "--dtm", str(lit.dtm), "--matcher", "sift",
            "--yaw-prior", "20", "--cache", str(cache), "--out", str(out)]
    args = [*base, "--relight", "--query-sun", f"{QUERY_SUN[0]},{QUERY_SUN[1]}"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    pose = json.loads(out.read_text())
    assert pose["relight"]["cache"] == "miss" and position_error(pose, lit) < 2.0
    assert "relit the search area" in first.output
    (tif,) = cache.glob("relit/*.tif")
    with rasterio.open(tif) as ds:  # the relit area is a georeferenced GeoTIFF on the map's grid
        g = read_grid(lit.map)
        c0, r0, c1, r1 = pose["relight"]["area_px"]
        assert (ds.width, ds.height) == (c1 - c0, r1 - r0)
        assert ds.transform.c == pytest.approx(g.x0 + c0 * g.res) and ds.transform.f == pytest.approx(g.y0 - r0 * g.res)
    second = runner.invoke(app, args)
    assert second.exit_code == 0, second.output
    again = json.loads(out.read_text())
    assert again["relight"]["cache"] == "hit" and again["center_world"] == pose["center_world"]

    plain = runner.invoke(app, base)
    assert plain.exit_code == 0, plain.output
    spaces = [json.loads(p.read_text()) for p in cache.glob("*/key.json")]
    assert len(spaces) == 2 and sorted("relit" in k for k in spaces) == [False, True]  # never mixed
    assert all(list((p.parent).glob("*.npz")) for p in cache.glob("*/key.json"))


def test_cli_az_convention_martian_reads_the_papers_azimuths(lit, tmp_path):
    out = tmp_path / "pose.json"
    args = ["localize", str(lit.query), "--map", str(lit.map), "--dtm", str(lit.dtm), "--matcher", "sift",
            "--yaw-prior", "20", "--relight", "--az-convention", "martian", "--out", str(out)]
    for option, (el, az) in (("--map-sun", MAP_SUN), ("--query-sun", QUERY_SUN)):
        args += [option, f"{el},{(90.0 - az) % 360.0}"]  # the paper's azimuth: counterclockwise from east
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    pose = json.loads(out.read_text())
    rl = pose["relight"]  # recorded as compass, whatever the options' convention
    assert (rl["map_sun"]["elevation_deg"], rl["map_sun"]["azimuth_deg"]) == MAP_SUN
    assert (rl["query_sun"]["elevation_deg"], rl["query_sun"]["azimuth_deg"]) == QUERY_SUN
    assert position_error(pose, lit) < 2.0


def test_query_sun_from_the_query_render_json(lit):
    r = localize(lit.query_with_sun, lit.map, dtm=lit.dtm, matcher="sift", yaw_prior_deg=20.0, relight=True)
    qs = r["relight"]["query_sun"]
    assert (qs["elevation_deg"], qs["azimuth_deg"]) == QUERY_SUN
    assert qs["source"].startswith("query render json") and "q_sun.json" in qs["source"]
    assert position_error(r, lit) < 2.0


def test_query_sun_from_mars24_at_the_map_centre(lit, tmp_path):
    out = tmp_path / "pose.json"
    res = runner.invoke(app, ["localize", str(lit.query), "--map", str(lit.map), "--dtm", str(lit.dtm),
                              "--matcher", "sift", "--relight", "--date", "2031-05-10", "--lmst", "15:00",
                              "--out", str(out)])
    assert res.exit_code == 0, res.output
    qs = json.loads(out.read_text())["relight"]["query_sun"]
    lat, lon = (float(v) for v in read_grid(lit.map).crs.to_latlon(*read_grid(lit.map).center))
    want = sun_for(lat, lon, date="2031-05-10", lmst="15:00")
    assert qs["source"] == "mars24" and qs["lmst"] == "15:00:00"
    assert (qs["lat_deg"], qs["lon_east_deg"]) == pytest.approx((lat, lon))
    assert qs["elevation_deg"] == pytest.approx(want.elevation_deg) and qs["azimuth_deg"] == pytest.approx(want.azimuth_deg)


def test_cache_keys_separate_suns_areas_settings_and_relit_features(lit, tmp_path):
    g = read_grid(lit.map)
    elevation = open_elevation(lit.map, g, g.bounds, lit.dtm)
    cfg = vars(RelightConfig())
    key = relit_key(lit.map, elevation, MAP_SUN, QUERY_SUN, PixelBox(0, 0, 64, 64), cfg)
    others = [relit_key(lit.map, elevation, MAP_SUN, (40.0, 201.0), PixelBox(0, 0, 64, 64), cfg),
              relit_key(lit.map, elevation, MAP_SUN, QUERY_SUN, PixelBox(0, 0, 64, 65), cfg),
              relit_key(lit.map, elevation, MAP_SUN, QUERY_SUN, PixelBox(0, 0, 64, 64), {**cfg, "sky": 0.1})]
    assert len({key_hash(k) for k in [key, *others]}) == 4
    cache = FeatureCache(tmp_path / "c")
    sift = make_matcher("sift")
    assert cache.namespace(lit.map, sift, 640, relit=key_hash(key)) != cache.namespace(lit.map, sift, 640)
    image = np.arange(64 * 64, dtype=np.uint8).reshape(64, 64)
    assert cache.get_relit(key) is None
    cache.put_relit(key, image, g.window(0, 0, 64, 64))
    fresh = FeatureCache(tmp_path / "c")  # another process: from disk
    assert np.array_equal(fresh.get_relit(key), image) and fresh.get_relit(others[0]) is None


# ------------------------------------------------------------------------------------ bad input


def _bad(lit, tiny_site, tmp):
    """name -> (CLI arguments after `localize`, text the one-line error must contain)."""
    q, m, d = str(lit.query), str(lit.map), str(lit.dtm)
    rl = ["--matcher", "sift", "--relight"]
    noaz = tmp / "q_noaz.png"  # a query whose render JSON has a sun block without its azimuth
    shutil.copy(lit.query, noaz)
    write_json(tmp / "q_noaz.json", {**read_json(lit.query_with_sun.with_suffix(".json")), "sun": {"elevation_deg": 20.0}})
    return {
        "sun block without azimuth": ([str(noaz), "--map", m, "--dtm", d, *rl], "sun block lacks azimuth_deg"),
        "utc without a time": ([q, "--map", m, "--dtm", d, *rl, "--utc", "2031-05-10"], "give the time of day too"),
        # the shared tiny site's ortho is unshaded: nothing records a sun for it
        "no map sun": ([q, "--map", str(tiny_site.path("ortho")), "--dtm", str(tiny_site.path("dtm")), *rl,
                        "--query-sun", "40,200"], "give --map-sun EL,AZ"),
        "map sun elevation": ([q, "--map", m, "--dtm", d, *rl, "--map-sun", "95,10", "--query-sun", "40,200"],
                              "outside (0, 90]"),
        "query sun elevation": ([q, "--map", m, "--dtm", d, *rl, "--query-sun", "-5,200"], "outside (0, 90]"),
        "no query sun": ([q, "--map", m, "--dtm", d, *rl], "needs the flight's sun"),
        "sun and time": ([q, "--map", m, "--dtm", d, *rl, "--query-sun", "40,200", "--utc", "2031-05-10T12:00:00Z"],
                         "not both"),
        "sun at night": ([q, "--map", m, "--dtm", d, *rl, "--date", "2031-05-10", "--lmst", "02:00"],
                         "below the horizon"),
        "sun without relight": ([q, "--map", m, "--dtm", d, "--matcher", "sift", "--query-sun", "40,200"],
                                "add --relight"),
        "unknown azimuth convention": ([q, "--map", m, "--dtm", d, *rl, "--query-sun", "40,200", "--az-convention",
                                        "east"], "unknown azimuth convention"),
    }


@pytest.mark.parametrize("case", ["sun block without azimuth", "utc without a time", "no map sun", "map sun elevation", "query sun elevation", "no query sun",
                                  "sun and time", "sun at night", "sun without relight",
                                  "unknown azimuth convention"])
def test_bad_relight_input_is_one_line_and_exit_2(lit, tiny_site, tmp_path, case):
    args, text = _bad(lit, tiny_site, tmp_path)[case]
    out, cache = tmp_path / "pose.json", tmp_path / "cache"
    res = runner.invoke(app, ["localize", *args, "--out", str(out), "--cache", str(cache)])
    assert res.exit_code == 2, res.output
    message = res.output.strip()
    assert "\n" not in message and "Traceback" not in message
    assert message.startswith("error:") and text in message, message
    assert not out.exists() and not (cache / "relit").exists()  # nothing half-written


def test_a_learned_matcher_on_relit_windows_takes_the_weights_trained_on_them(lit):
    """`--relight` with geoloftr runs the shipped checkpoint trained on relit windows, plain runs the plain
    one, and each result names its weights."""
    from mbl.localize import LocalizeConfig
    from mbl.matchers.loftr import shipped_checkpoint

    if shipped_checkpoint("geoloftr", relit=True) == shipped_checkpoint("geoloftr"):
        pytest.skip("no relit geoloftr weights ship")
    cfg = LocalizeConfig(search_size_m=40.0)  # one window: this is about which weights run
    # the shipped plain Geo-LoFTR shades the DTM by the query's sun (since session 14), so it needs one too
    plain = localize(lit.query, lit.map, dtm=lit.dtm, matcher="geoloftr", yaw_prior_deg=20.0, config=cfg,
                     prior=tuple(lit.C[:2]), query_sun=QUERY_SUN if make_matcher("geoloftr").needs_sun else None)
    relit = localize(lit.query, lit.map, dtm=lit.dtm, matcher="geoloftr", yaw_prior_deg=20.0, config=cfg,
                     prior=tuple(lit.C[:2]), relight=True, query_sun=QUERY_SUN)
    assert plain["weights"].endswith("geoloftr_aliked.pt") and relit["weights"].endswith("geoloftr_aliked_relit.pt")


def test_sunlit_geoloftr_weights_need_the_query_sun_and_key_the_cache_by_it(lit, tmp_path):
    """Weights whose depth branch shades the DTM by the query's sun (config aliked-sunlit) are refused
    when no sun is known (one line, exit 2, nothing written); given one, they run on it, relit or not,
    the result records it, and it names their cached window features."""
    from geoloftr.checkpoints import save_checkpoint
    from geoloftr.config import get_config
    from geoloftr.model import build_model

    weights = tmp_path / "sunlit.pt"
    save_checkpoint(weights, build_model("geoloftr", get_config("aliked-sunlit")).eval(), "aliked-sunlit",
                    {"map_input": "plain"})
    out, cache = tmp_path / "pose.json", tmp_path / "cache"
    args = ["localize", str(lit.query), "--map", str(lit.map), "--dtm", str(lit.dtm), "--matcher", "geoloftr",
            "--weights", str(weights), "--out", str(out), "--cache", str(cache)]
    res = runner.invoke(app, args)
    message = res.output.strip()
    assert res.exit_code == 2 and "\n" not in message and "Traceback" not in message, res.output
    assert "shade the DTM by the flight's sun" in message and "--query-sun EL,AZ" in message, message
    assert not out.exists() and not cache.exists()
    from mbl.localize import LocalizeConfig

    cfg = LocalizeConfig(search_size_m=40.0)  # one window: this is about the sun reaching the model
    suns = (QUERY_SUN, (QUERY_SUN[0], (QUERY_SUN[1] + 180.0) % 360.0))
    for sun, relight in zip(suns, (False, True), strict=True):
        result = localize(lit.query, lit.map, dtm=lit.dtm, matcher="geoloftr", weights=weights, config=cfg,
                          yaw_prior_deg=20.0, prior=tuple(lit.C[:2]), relight=relight, query_sun=sun, cache=cache)
        used = result["matcher_sun"]
        assert (used["elevation_deg"], used["azimuth_deg"]) == pytest.approx(sun) and used["source"] == "given"
        assert result["relight"]["enabled"] is relight
    # from the query's render JSON, as the renderer writes it
    result = localize(lit.query_with_sun, lit.map, dtm=lit.dtm, matcher="geoloftr", weights=weights, config=cfg,
                      yaw_prior_deg=20.0, prior=tuple(lit.C[:2]))
    assert result["matcher_sun"]["source"].startswith("query render json")
    identities = {read_json(k)["matcher"] for k in cache.rglob("key.json")}
    assert {i.rsplit(":sun", 1)[1] for i in identities} == {f"{el:g},{az:g}" for el, az in suns}

