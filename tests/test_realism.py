"""What real flights add: the camera model on queries and the aged map, seeded, and off by default."""

from __future__ import annotations

import numpy as np
import pytest

from martian_cli.dataset import dataset_config
from martian_cli.errors import UserError
from martian_cli.frames import Grid
from martian_cli.realism import CameraModel, MapAging, Realism, realism_from_dict


def _radiance(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    return (20.0 + 10.0 * rng.random((h, w))).astype(np.float32)


def test_camera_is_deterministic_for_a_seed_and_records_what_it_drew():
    rad = _radiance()
    a, meta = CameraModel().image(rad, 8, np.random.default_rng(3))
    b, _ = CameraModel().image(rad, 8, np.random.default_rng(3))
    c, _ = CameraModel().image(rad, 8, np.random.default_rng(4))
    assert a.dtype == np.uint8 and np.array_equal(a, b) and not np.array_equal(a, c)
    assert set(meta["drawn"]) == {"defocus_sigma_px", "motion_blur_px", "motion_angle_deg", "vignetting",
                                  "exposure_error_stops"}


def test_camera_noise_follows_photons_and_the_adc_and_corners_are_darker():
    flat = np.full((200, 200), 10.0, np.float32)
    cam = CameraModel(defocus_sigma_px=(0, 0), motion_blur_px=(0, 0), vignetting=(0.3, 0.3),
                      exposure_error_stops=(0, 0))
    img, _ = cam.image(flat, 16, np.random.default_rng(0))
    dn = img.astype(np.float64) / 65535 * 1023  # the sensor's 10-bit levels
    assert np.abs(dn - np.round(dn)).max() < 0.05  # quantised by the ADC, not by the container
    centre, corner = dn[90:110, 90:110], dn[:10, :10]
    assert corner.mean() < 0.8 * centre.mean()
    # shot noise: variance in electrons about the mean in electrons at the centre
    e = centre / 1023 * cam.full_well_e
    assert 0.6 < e.var() / e.mean() < 1.6


def test_aged_map_carries_the_same_tracks_under_every_sun():
    grid = Grid(0.0, 400.0, 0.5, 800, 800)
    aging = MapAging(tracks_per_km2=60.0)
    tracks = aging.tracks(grid, grid.bounds, seed=1)
    assert 0.0 < (tracks > 0.01).mean() < 0.5 and tracks.max() <= aging.track_contrast[1] + 1e-6
    assert np.array_equal(tracks, aging.tracks(grid, grid.bounds, seed=1))
    coarse = aging.tracks(Grid(0.0, 400.0, 1.0, 400, 400), grid.bounds, seed=1)
    # one epoch: a coarser map of the site shows the same lanes
    assert np.corrcoef(tracks[::2, ::2].ravel(), coarse.ravel())[0, 1] > 0.8


def test_realism_is_off_by_default_and_the_toml_section_is_checked(tmp_path):
    assert dataset_config().realism == Realism()
    cfg = tmp_path / "d.toml"
    cfg.write_text("[realism]\ncamera = true\nmap_aging = { snr = 50.0 }\n")
    r = dataset_config(cfg).realism
    assert r.camera == CameraModel() and r.map_aging.snr == 50.0
    with pytest.raises(UserError, match="unknown key"):
        realism_from_dict({"lens": True})
    with pytest.raises(UserError, match="vignetting"):
        realism_from_dict({"camera": {"vignetting": [0.5, 0.2]}})


def test_training_config_checks_its_suns(tmp_path):
    with pytest.raises(UserError, match="azimuth 400"):
        dataset_config(map_sun_az_deg=(0.0, 400.0))
    with pytest.raises(UserError, match="outside 0..90"):
        dataset_config(obs_sun_el_deg=(2.0, 95.0))
    with pytest.raises(UserError, match="sun_el_power"):
        dataset_config(obs_sun_el_power=0.0)
