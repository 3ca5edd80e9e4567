"""Mars24 sun geometry: the published worked examples, the paper's day at Jezero, the inverse, the CLI."""

from __future__ import annotations

import datetime as dt
import json
import math

import pytest
from typer.testing import CliRunner

from martian_cli import sun
from martian_cli.errors import UserError
from mbl.cli import app

# Mars24 worked examples (NASA GISS "Algorithm and worked examples"), values as printed.
EXAMPLES = {
    "A": dict(utc="2000-01-06T00:00:00Z", lon_east=0.0, delta_t_j2000_days="4.500743", mean_anomaly_deg="21.74558",
              alpha_fms_deg="272.74566", pbs_deg="0.001418", nu_minus_m_deg="4.44193", ls_deg="277.18758",
              eot_deg="-5.18775", msd="44795.99976", mtc="23:59:39", lmst="23:59:39", ltst="23:38:54"),
    "B": dict(utc="2004-01-03T13:46:31Z", lon_east=175.298, delta_t_j2000_days="1463.07471",
              mean_anomaly_deg="66.06858", alpha_fms_deg="317.09457", pbs_deg="0.01614", nu_minus_m_deg="10.22959",
              ls_deg="327.32416", eot_deg="-12.77553", msd="46215.54856", mtc="13:09:55", lmst="00:51:07"),
}
FIELDS = ["delta_t_j2000_days", "mean_anomaly_deg", "alpha_fms_deg", "pbs_deg", "nu_minus_m_deg", "ls_deg",
          "eot_deg", "msd"]

JEZERO = (18.43, 77.44)
PAPER_DATE = dt.date(2031, 5, 10)
# An independent Mars24 implementation (shared facts) with the site latitude used as given.
JEZERO_SUN = {"15:00": (39.83, 275.13), "06:00": (11.78, 77.29), "17:00": (11.79, 282.62)}


def hours(hms: str) -> float:
    h, m, s = (int(v) for v in hms.split(":"))
    return h + m / 60 + s / 3600


def wrap24(h: float) -> float:
    return (h + 12.0) % 24.0 - 12.0


@pytest.fixture(params=sorted(EXAMPLES))
def example(request):
    ex = EXAMPLES[request.param]
    return ex, sun.mars_time(sun.parse_utc(ex["utc"]))


def test_worked_example_intermediates(example):
    ex, t = example
    for field in FIELDS:
        printed = ex[field]
        unit = 10.0 ** -len(printed.split(".")[1])
        # One unit of the last printed digit: the published Ls of example A is alpha + (nu - M) rounded down.
        assert abs(getattr(t, field) - float(printed)) <= unit, (field, getattr(t, field), printed)


def test_worked_example_clocks(example):
    ex, t = example
    utc = sun.parse_utc(ex["utc"])
    assert abs(wrap24(t.mtc_hours - hours(ex["mtc"]))) < 1 / 3600
    assert sun.format_hms(t.mtc_hours) == ex["mtc"]
    assert sun.format_hms(sun.lmst_hours(utc, ex["lon_east"])) == ex["lmst"]
    if "ltst" in ex:
        assert sun.format_hms(sun.ltst_hours(utc, ex["lon_east"])) == ex["ltst"]


def test_worked_example_b_hours():
    utc = sun.parse_utc(EXAMPLES["B"]["utc"])
    t = sun.mars_time(utc)
    assert t.mtc_hours == pytest.approx(13.16537, abs=5e-6)
    assert t.eot_deg / 15 == pytest.approx(-0.8517, abs=5e-5)
    assert sun.lmst_hours(utc, 175.298) == pytest.approx(0.8519, abs=5e-5)
    assert sun.ltst_hours(utc, 175.298) == pytest.approx(0.0002, abs=5e-5)


def test_tt_minus_utc_table():
    assert sun.tt_minus_utc_s(dt.datetime(2003, 6, 1)) == 64.184
    assert sun.tt_minus_utc_s(dt.datetime(2016, 12, 31, 23, 59)) == 68.184
    assert sun.tt_minus_utc_s(dt.datetime(2031, 5, 10)) == 69.184
    with pytest.raises(UserError, match="1972"):
        sun.mars_time(dt.datetime(1969, 7, 20))


def test_naive_and_aware_utc_agree():
    aware = dt.datetime(2031, 5, 10, 18, 49, 59, tzinfo=dt.timezone(dt.timedelta(hours=2)))
    assert sun.mars_time(aware) == sun.mars_time(dt.datetime(2031, 5, 10, 16, 49, 59))


@pytest.mark.parametrize("lmst", sorted(JEZERO_SUN))
def test_paper_day_at_jezero(lmst):
    pos = sun.sun_for(*JEZERO, date=PAPER_DATE, lmst=lmst)
    el, az = JEZERO_SUN[lmst]
    # Within 0.25 deg: we tilt the horizon to the planetographic latitude (0.1 deg here), the reference does not.
    assert pos.elevation_deg == pytest.approx(el, abs=0.25)
    assert pos.azimuth_deg == pytest.approx(az, abs=0.25)
    assert pos.lmst_hours == pytest.approx(sun.parse_lmst(lmst), abs=1e-6)
    assert pos.utc.date() == PAPER_DATE


def test_paper_reference_map_sun():
    """The paper: 15:00 LMST, EL 39.9, AZ 175.1 in its renderer's convention (90 - compass)."""
    pos = sun.sun_for(*JEZERO, date="2031-05-10", lmst="15:00")
    assert pos.elevation_deg == pytest.approx(39.9, abs=0.2)
    assert (90.0 - pos.azimuth_deg) % 360 == pytest.approx(175.1, abs=0.2)
    assert 141 < pos.ls_deg < 142


def test_paper_day_peak():
    """Paper: sun highest (EL 86.7) at 11:29 LMST; the reference implementation gives 87.12."""
    grid = [11.0 + i / 120 for i in range(121)]  # 11:00-12:00 every 30 s of LMST
    el, lmst = max((sun.sun_for(*JEZERO, date=PAPER_DATE, lmst=h).elevation_deg, h) for h in grid)
    assert lmst == pytest.approx(11.49, abs=0.02)
    assert 86.6 < el < 87.2


@pytest.mark.parametrize("lon", [0.0, 77.44, 184.0, 359.9])
@pytest.mark.parametrize("lmst", [0.0, 5.5, 15.0, 23.99])
def test_utc_from_lmst_round_trip(lon, lmst):
    utc = sun.utc_from_lmst(PAPER_DATE, lmst, lon)
    assert abs(wrap24(sun.lmst_hours(utc, lon) - lmst)) < 0.01 / 3600
    start = dt.datetime(2031, 5, 10, tzinfo=dt.timezone.utc)
    # First occurrence at or after midnight: within one sol of it (on the date unless LMST falls in its gap).
    assert dt.timedelta(0) <= utc - start < dt.timedelta(days=sun.SOL_EARTH_DAYS)


def test_utc_from_lmst_across_a_leap_second():
    lmst = 12.0
    utc = sun.utc_from_lmst(dt.date(2016, 12, 31), lmst, 0.0)
    assert abs(wrap24(sun.lmst_hours(utc, 0.0) - lmst)) < 0.01 / 3600


def test_sun_overhead_at_subsolar_point_and_directions():
    utc = dt.datetime(2031, 5, 10, 12)
    t = sun.mars_time(utc)
    # The subsolar latitude is planetographic: convert to the planetocentric latitude sun_position takes.
    lat_c = math.degrees(math.atan(math.tan(math.radians(t.subsolar_lat_deg)) * (1 - sun.MARS_FLATTENING) ** 2))
    assert sun.planetographic_lat(lat_c) == pytest.approx(t.subsolar_lat_deg)
    assert sun.sun_position(utc, lat_c, t.subsolar_lon_deg).elevation_deg > 89.99
    morning = sun.sun_for(0.0, 0.0, date=PAPER_DATE, lmst="07:00")
    evening = sun.sun_for(0.0, 0.0, date=PAPER_DATE, lmst="17:00")
    assert 0 < morning.azimuth_deg < 180 < evening.azimuth_deg  # rises in the east, sets in the west


def test_irradiance():
    assert sun.solar_irradiance_w_m2() == 590.0
    for day in range(0, 700, 50):  # one Mars year
        utc = dt.datetime(2031, 1, 1) + dt.timedelta(days=day)
        r = sun.mars_time(utc).heliocentric_distance_au
        assert 1.38 < r < 1.67
        assert sun.solar_irradiance_w_m2(utc) == pytest.approx(590.0 * (1.5237 / r) ** 2)


@pytest.mark.parametrize("text", ["15", "15:60", "24:00", "3 pm", "15:00:61", ""])
def test_parse_lmst_rejects(text):
    with pytest.raises(UserError, match="HH:MM"):
        sun.parse_lmst(text)


def test_parsers_accept():
    assert sun.parse_lmst("15:30") == 15.5
    assert sun.parse_lmst("06:00:36") == pytest.approx(6.01)
    assert sun.parse_utc("2031-05-10T12:00:00Z") == dt.datetime(2031, 5, 10, 12, tzinfo=dt.timezone.utc)
    assert sun.parse_utc("2031-05-10 14:00+02:00") == dt.datetime(2031, 5, 10, 12, tzinfo=dt.timezone.utc)
    with pytest.raises(UserError, match="ISO 8601"):
        sun.parse_utc("May 10")
    with pytest.raises(UserError, match="give the time of day too"):  # not silently midnight
        sun.parse_utc("2031-05-10")


@pytest.mark.parametrize("kwargs", [{}, {"utc": "2031-05-10T12:00:00Z", "date": "2031-05-10", "lmst": "15:00"},
                                    {"date": "2031-05-10"}, {"lmst": "15:00"}])
def test_sun_for_needs_one_time(kwargs):
    with pytest.raises(UserError):
        sun.sun_for(*JEZERO, **kwargs)


@pytest.fixture
def cli():
    runner = CliRunner()
    return lambda *args: runner.invoke(app, ["sun", *args])


JEZERO_ARGS = ["--lat", "18.43", "--lon", "77.44"]


def test_cli_text(cli):
    res = cli("--date", "2031-05-10", "--lmst", "15:00", *JEZERO_ARGS)
    assert res.exit_code == 0, res.output
    assert "LMST       15:00:00" in res.output
    assert "elevation  39.85 deg" in res.output
    assert "azimuth    274.96 deg (compass" in res.output
    assert "UTC        2031-05-10T16:49:59Z" in res.output


def test_cli_json_and_martian_convention(cli):
    compass = json.loads(cli("--utc", "2031-05-10T16:50:00Z", *JEZERO_ARGS, "--json").output)
    martian = json.loads(cli("--utc", "2031-05-10T16:50:00Z", *JEZERO_ARGS, "--json",
                             "--az-convention", "martian").output)
    assert compass["utc"] == "2031-05-10T16:50:00Z"
    assert compass["elevation_deg"] == pytest.approx(39.85, abs=0.05)
    assert martian["azimuth_deg"] == pytest.approx((90 - compass["azimuth_deg"]) % 360)
    assert martian["az_convention"] == "martian"
    assert set(compass) >= {"lmst_hours", "ltst_hours", "ls_deg", "heliocentric_distance_au", "irradiance_w_m2"}


def test_cli_help_states_conventions(cli):
    res = cli("--help")
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert "counterclockwise" in text and "clockwise from north" in text


@pytest.mark.parametrize("args, message", [
    (["--date", "2031-05-10", "--lmst", "25:00"], "LMST"),
    (["--date", "10/05/2031", "--lmst", "15:00"], "YYYY-MM-DD"),
    (["--utc", "tomorrow"], "ISO 8601"),
    ([], "either"),
    (["--date", "2031-05-10"], "LMST"),
    (["--utc", "1960-01-01T00:00:00Z"], "1972"),
])
def test_cli_bad_input(cli, args, message):
    res = cli(*args, *JEZERO_ARGS)
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.output


@pytest.mark.parametrize("args, option", [(["--lat", "18.43", "--lon", "nan"], "--lon"),
                                          (["--lat", "18.43", "--lon", "inf"], "--lon"),
                                          (["--lat", "nan", "--lon", "77.44"], "--lat")])
@pytest.mark.parametrize("as_json", [False, True])
def test_cli_non_finite_lat_lon_is_one_line_and_prints_nothing_else(cli, args, option, as_json):
    res = cli(*args, "--utc", "2031-05-10T12:00:00Z", *(["--json"] if as_json else []))
    assert res.exit_code == 2, res.output
    assert res.output.strip().startswith("error:") and len(res.output.strip().splitlines()) == 1, res.output
    assert option in res.output and "finite" in res.output


def test_cli_longitude_beyond_a_turn_is_refused(cli):
    res = cli("--lat", "18.43", "--lon", "1e20", "--utc", "2031-05-10T12:00:00Z")
    assert res.exit_code == 2 and "-360..360" in res.output and len(res.output.strip().splitlines()) == 1


def test_cli_at_a_pole_the_azimuth_is_undefined(cli):
    res = cli("--lat", "90", "--lon", "10", "--utc", "2031-05-10T12:00:00Z", "--json")
    assert res.exit_code == 0 and json.loads(res.output)["azimuth_deg"] is None
    res = cli("--lat", "-90", "--lon", "10", "--utc", "2031-05-10T12:00:00Z")
    assert res.exit_code == 0 and "azimuth    undefined at a pole" in res.output


def test_a_real_leap_second_is_a_utc_and_a_made_up_one_is_refused():
    """23:59:60 exists on leap-second days (IERS): the instant after 23:59:59, within 1 s."""
    after = sun.parse_utc("2016-12-31T23:59:60Z")
    assert after == dt.datetime(2017, 1, 1, tzinfo=dt.timezone.utc)
    assert sun.parse_utc("2012-06-30T23:59:60") == dt.datetime(2012, 7, 1, tzinfo=dt.timezone.utc)
    with pytest.raises(UserError, match="not a leap second"):
        sun.parse_utc("2016-12-30T23:59:60Z")
