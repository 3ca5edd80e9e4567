"""Map-based localization of one query image: windows over the search area, matching, RANSAC-PnP.

    result = localize("q.png", "maps/m.tif", dtm="site/dtm.tif", prior=(x, y), matcher="sift")

`localize` runs the stages in order, each a module of this package:
    inputs   the query, its camera, the map, the outputs, a --dtm against the map's own depth and the
             suns, checked before any work
    query    the query turned north-up by its yaw prior, resized and encoded once
    windows  each map window read (from the map or its relit area), skipped when its elevation is invalid
             or it is mostly shadow, encoded (or taken from the feature cache), matched, back-projected
    pose     the most confident matches of all windows through RANSAC-PnP, its evidence and the verdict
    view     the second look: the map seen from that pose, matched again, the pose solved again
    picture  the matches drawn (`viz`)
with its settings in `config` (LocalizeConfig, by name or from a TOML file). The result is a JSON-ready
dict; failing to localize is a result (`status` "failed" with a `reason`), bad input raises `UserError`.

With `relight=True` the search area (plus a margin) is first re-shaded from the elevation to the query's
sun (martian_cli.relight, docs/relight.md) and the windows are cut from it, for any matcher: the map's
sun from its metadata or `map_sun`, the query's from `query_sun` (angles, or a time through Mars24)
or the query's own render JSON. Geo-LoFTR weights whose depth branch shades the DTM by the query's sun
(`aliked-sunlit`) take the query's sun the same way, relit or not (`matcher_sun` in the result).
"""

from __future__ import annotations

import math
import os
import resource
import time
from dataclasses import asdict, replace

import numpy as np

from martian_cli.errors import UserError
from martian_cli.fileio import write_json
from martian_cli.frames import gravity_in_camera

from ..acceptance import ACCEPT_LEVELS, variant_name
from ..cache import FeatureCache
from ..geometry import open_elevation
from ..matchers import Matcher, default_matcher, make_matcher
from ..search import layout_windows, search_area, window_shape, windows_box
from .config import CONFIGS, LocalizeConfig, load_config
from .inputs import (
    check_dtm_of_map,
    matcher_sun,
    read_inputs,
    relight_suns,
    resolve_map_sun,  # mbl.fly.flight imports it from here
)
from .picture import draw_matches
from .pose import pose_fields, solve_pose, verdict
from .query import prepare, query_problem
from .view import better, disagreement, refined_fields, second_look
from .windows import map_intensity, map_reader, match_windows, no_match_reason, open_cache, relit_area, window_counts

__all__ = ["CONFIGS", "LocalizeConfig", "load_config", "localize", "resolve_map_sun"]


def localize(query, map_path: str | os.PathLike, *, dtm: str | os.PathLike | None = None, camera=None,
             prior: tuple[float, ...] | None = None, prior_sigma: tuple[float, float] | None = None,
             yaw_prior_deg: float | None = None, matcher: str | Matcher | None = None,
             weights: str | os.PathLike | None = None, cache: str | os.PathLike | FeatureCache | None = None,
             config: LocalizeConfig | None = None, out: str | os.PathLike | None = None,
             viz: str | os.PathLike | None = None, progress: bool = False, relight: bool = False,
             map_sun: tuple[float, float] | None = None, query_sun=None,
             tilt_prior_deg: tuple[float, float] | None = None) -> dict:
    """Localize one query image against a georeferenced map; returns the pose result (see module doc).

    query: image path or array (then `camera` is required); map_path: grayscale GeoTIFF; dtm: elevation
    GeoTIFF (else the map's `_depth.tif` + `z_top` of its json; refused where both exist and their shapes
    disagree, `inputs.check_dtm_of_map`); camera: PinholeCamera, dict or JSON path
    (default QUERY.json); prior: (x, y[, z]) map-CRS metres; prior_sigma: (sx, sy) metres, search the
    3-sigma box; yaw_prior_deg: query heading (compass), the query is turned north-up before matching;
    matcher: registry name or a Matcher (default: `default_matcher()`); weights: checkpoint for
    loftr/geoloftr; cache: folder or FeatureCache for map-window features (and relit areas); out: write
    the result JSON; viz: write a picture of the inlier matches; relight: re-shade the search area to the
    query's sun first (`config.relight_config`); map_sun: (EL, AZ) degrees, default from the map's
    metadata; query_sun: see `inputs.resolve_query_sun` (the relight's, and the one Geo-LoFTR weights of
    `aliked-sunlit` shade the DTM by, relit or not); tilt_prior_deg: (pitch, roll) of the camera in
    degrees as `martian_cli.frames.rotation_from_ypr` defines them, from the vehicle's IMU, good to
    `config.tilt_prior_sigma_deg`: PnP then knows the gravity direction (`mbl.gravity_pnp`).
    """
    cfg = config or LocalizeConfig()
    if cfg.accept not in ACCEPT_LEVELS:
        raise UserError(f"--accept {cfg.accept!r}: choose one of {', '.join(ACCEPT_LEVELS)}")
    t_start = time.perf_counter()
    times: dict[str, float] = {}

    # -- inputs, the search area and its windows, the suns: all checked before any work
    inputs = read_inputs(query, map_path, camera, dtm, prior, yaw_prior_deg, out, viz, cfg, tilt_prior_deg)
    cam, grid = inputs.camera, inputs.grid
    area = search_area(grid, None if prior is None else prior[:2], cfg.search_size_m, prior_sigma)
    windows = layout_windows(grid, area, window_shape(cam.width, cam.height, cfg.window_px(grid.res)), cfg.window_overlap)
    m = _matcher(matcher, weights, relight)
    suns = relight_suns(relight, map_sun, query_sun, inputs, cfg.relight_config, m.needs_sun)
    flight_sun = matcher_sun(m.needs_sun, suns, query_sun, inputs, m.weights)
    if flight_sun is not None:  # a Geo-LoFTR that shades the DTM by the query's sun
        m.set_query_sun(flight_sun[0])
    # a relit area reaches past the windows: cast shadows and the relight's filters come in from outside
    box = windows_box(grid, windows, 0 if suns is None else int(math.ceil(cfg.relight_margin_m / grid.res)))
    elevation = open_elevation(inputs.map_path, grid, box.grid(grid).bounds, dtm)
    check_dtm_of_map(inputs.map_path, grid, box, elevation, dtm)
    cfg = cfg.for_matcher(m)
    wc = open_cache(cache, inputs.map_path, m, elevation, cfg, suns, box)
    times["load"] = time.perf_counter() - t_start

    record = {  # what the result is computed from; the answer goes in front of it (`_finish`)
        "query": None if inputs.query_path is None else str(inputs.query_path),
        "map": str(inputs.map_path),
        "elevation": elevation.source,
        "camera": cam.to_dict(),
        "prior": None if prior is None else [float(v) for v in prior],
        "prior_sigma": None if prior_sigma is None else [float(v) for v in prior_sigma],
        "yaw_prior_deg": None if yaw_prior_deg is None else float(yaw_prior_deg),
        "tilt_prior_deg": None if tilt_prior_deg is None else [float(v) for v in tilt_prior_deg],
        "matcher": m.name,
        "weights": m.weights,
        "crs": grid.crs.to_dict(),
        "search_area_px": area.to_list(),
        "relight": {"enabled": False} if suns is None else {"enabled": True, **suns.to_dict(), "area_px": box.to_list()},
        "matcher_sun": None if flight_sun is None else {"elevation_deg": flight_sun[0][0],
                                                        "azimuth_deg": flight_sun[0][1], **flight_sun[1]},
        "config": asdict(cfg),
    }

    # -- query side, once
    t = time.perf_counter()
    reason = query_problem(inputs.image, cfg)
    if reason:
        return _finish(record, times, t_start, out, reason, num_matches=0, num_inliers=0,
                       windows=window_counts(len(windows)))
    prepared = prepare(inputs.image, yaw_prior_deg, m, cfg)
    times["query"] = time.perf_counter() - t

    # -- relight the search area once, for every window (or take it from the cache)
    relit = None
    if suns is not None:
        t = time.perf_counter()
        relit, hit = relit_area(inputs.map_path, grid, box, elevation, suns, cfg, wc)
        record["relight"]["cache"] = "off" if wc.store is None else "hit" if hit else "miss"
        times["relight"] = time.perf_counter() - t

    intensity = map_intensity(inputs.map_path)  # one scale for every window and the second look's view
    read_map = map_reader(inputs.map_path, relit, box, intensity)

    # -- map windows: read, skip, encode (or take from the cache), match
    found, counts = match_windows(m, read_map, grid, windows, elevation, cfg, prepared, cam, wc, times, progress)

    # -- global confidence threshold, then PnP, its evidence and the acceptance test
    t = time.perf_counter()
    if not any(len(f.matches) for f in found):
        return _finish(record, times, t_start, out, no_match_reason(counts, cfg), num_matches=0, num_inliers=0,
                       windows=counts)
    sol = solve_pose(found, cam, cfg, None if tilt_prior_deg is None else gravity_in_camera(*tilt_prior_deg))
    times["pnp"] = time.perf_counter() - t
    fields = pose_fields(sol, counts, cam, cfg, grid, elevation)
    if viz is not None and fields["windows_used"]:
        draw_matches(viz, inputs.image, cam, sol, grid, elevation)
    # -- the second look: the map seen from that pose, matched again; it refines the pose, and refuses
    # one it finds no pose to agree with; otherwise the verdict is the first pass's (the acceptance is
    # calibrated on its evidence)
    contradicted = None
    if cfg.view_radius_px > 0 and sol.pnp.ok:
        t = time.perf_counter()
        look = second_look(sol.pnp, float(np.median(sol.pts[sol.inliers][:, 2])), m, inputs.map_path, relit, box,
                           grid, elevation, intensity, prepared, cam, cfg, sol.gravity_cam)
        times["second_look"] = time.perf_counter() - t
        fields["second_look"] = {**look.to_dict(sol.pnp.center_world), "used": better(sol.pnp, look, cfg.view_min_inliers)}
        contradicted = disagreement(look, cfg.view_min_inliers)
        if fields["second_look"]["used"]:
            sol = replace(sol, pnp=look.pnp)
            fields.update(refined_fields(look, cam, cfg, sol.gravity_cam))
    prior_box = None if prior is None else area.grid(grid).bounds
    label = variant_name(m.name, relight, tilt_prior_deg is not None)
    reason, pose = verdict(sol, fields.get("evidence"), label, cfg, prior_box, grid, contradicted)
    return _finish(record, times, t_start, out, reason, **pose, **fields)


def _matcher(matcher: str | Matcher | None, weights, relight: bool) -> Matcher:
    if isinstance(matcher, Matcher):
        if weights is not None:
            raise UserError("pass weights when naming the matcher, not with a Matcher instance")
        m = matcher
    else:
        m = make_matcher(matcher or default_matcher(), None if weights is None else str(weights), relit=relight)
    if m.uses_depth and m.depth_input != "product":
        raise UserError(f"{m.weights}: trained with the true surface as its depth (train --depth-input "
                        f"{m.depth_input}, an oracle experiment); a flight has only the DTM: score it with "
                        "`mars-mbl bench sun-val`, localize with weights trained on the product DTM")
    return m


def _finish(record: dict, times: dict, t_start: float, out, reason: str | None = None, **fields) -> dict:
    """The result: the answer first (status, reason, pose, matches), then what it was computed from;
    written to `out` when given."""
    times["total"] = time.perf_counter() - t_start
    head = {"status": "failed" if reason is not None else "ok"}
    if reason is not None:
        head["reason"] = reason
    final = {**head, **fields, **record, "runtime_s": {k: round(v, 4) for k, v in times.items()},
             "process_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}
    if out is not None:
        write_json(out, final)
    return final
