"""The sun: the `Sun` every command lights or matches under, and its position from the Mars24 algorithm
(Allison & McEwen 2000, current NASA GISS constants).

UTC -> TT -> days since J2000 -> orbit (mean anomaly, fictitious mean sun, perturbations) -> Ls,
equation of time, Mars Sol Date, Mars Coordinated Time -> local mean / true solar time, subsolar
point and heliocentric distance -> the sun's elevation and azimuth at a site.

Angles are degrees. Site latitude is planetocentric and longitude is east (the project's frames,
see DESIGN.md); azimuth is compass (clockwise from north): a user's azimuth in the paper's convention is
converted on the way in (`frames.AzConvention`). Times are hours in [0, 24).
"""

from __future__ import annotations

import datetime as dt
import math
import re
from bisect import bisect_right
from dataclasses import dataclass, field

from .errors import UserError
from .frames import compass_to_paper_az

UTC = dt.timezone.utc
J2000_UTC = dt.datetime(2000, 1, 1, 12, tzinfo=UTC)  # J2000.0 is 12:00 TT; TT-UTC is added separately
JD_J2000 = 2451545.0
SOL_EARTH_DAYS = 1.0274912517  # one mean solar day on Mars in Earth (TT) days
MARS_FLATTENING = 1.0 / 169.8  # IAU Mars ellipsoid, for planetographic latitude of the local vertical
MEAN_DISTANCE_AU = 1.5237
MEAN_IRRADIANCE_W_M2 = 590.0
SUN_ANGLE_DEG = 0.35  # angular diameter of the sun seen from Mars

# TAI-UTC in seconds from each date on (IERS Bulletin C). None announced after 2017, so later dates keep 37.
_LEAP_SECONDS = [
    (dt.date(1972, 1, 1), 10), (dt.date(1972, 7, 1), 11), (dt.date(1973, 1, 1), 12),
    (dt.date(1974, 1, 1), 13), (dt.date(1975, 1, 1), 14), (dt.date(1976, 1, 1), 15),
    (dt.date(1977, 1, 1), 16), (dt.date(1978, 1, 1), 17), (dt.date(1979, 1, 1), 18),
    (dt.date(1980, 1, 1), 19), (dt.date(1981, 7, 1), 20), (dt.date(1982, 7, 1), 21),
    (dt.date(1983, 7, 1), 22), (dt.date(1985, 7, 1), 23), (dt.date(1988, 1, 1), 24),
    (dt.date(1990, 1, 1), 25), (dt.date(1991, 1, 1), 26), (dt.date(1992, 7, 1), 27),
    (dt.date(1993, 7, 1), 28), (dt.date(1994, 7, 1), 29), (dt.date(1996, 1, 1), 30),
    (dt.date(1997, 7, 1), 31), (dt.date(1999, 1, 1), 32), (dt.date(2006, 1, 1), 33),
    (dt.date(2009, 1, 1), 34), (dt.date(2012, 7, 1), 35), (dt.date(2015, 7, 1), 36),
    (dt.date(2017, 1, 1), 37),
]
_LEAP_DATES = [d for d, _ in _LEAP_SECONDS]

# Planetary perturbations of Mars' orbit (Mars24 B-3): amplitude (deg), period (Julian years), phase (deg).
_PBS_TERMS = [
    (0.0071, 2.2353, 49.409), (0.0057, 2.7543, 168.173), (0.0039, 1.1177, 191.837),
    (0.0037, 15.7866, 21.736), (0.0021, 2.1354, 15.704), (0.0020, 2.4694, 95.528),
    (0.0018, 32.8493, 49.095),
]


@dataclass(frozen=True)
class MarsTime:
    """Every intermediate quantity of Mars24 for one instant (names follow the paper's steps)."""

    jd_tt: float
    delta_t_j2000_days: float
    mean_anomaly_deg: float
    alpha_fms_deg: float
    pbs_deg: float
    nu_minus_m_deg: float
    ls_deg: float
    eot_deg: float
    msd: float
    mtc_hours: float
    subsolar_lat_deg: float  # planetographic, as Mars24 gives it
    subsolar_lon_deg: float  # east
    heliocentric_distance_au: float


@dataclass(frozen=True)
class Sun:
    """A sun lighting a scene: elevation above the horizon and compass azimuth (degrees), irradiance, and
    the time it came from when it came from one. The numerical code (shading, relight, sfs) takes its
    `el_az` pair."""

    elevation_deg: float
    azimuth_deg: float  # compass: clockwise from north
    irradiance_w_m2: float = MEAN_IRRADIANCE_W_M2
    when: dict = field(default_factory=dict)  # utc / lmst / ls when the sun came from a time

    @property
    def el_az(self) -> tuple[float, float]:
        return self.elevation_deg, self.azimuth_deg

    def to_dict(self) -> dict:
        return {"elevation_deg": self.elevation_deg, "azimuth_deg": self.azimuth_deg,
                "azimuth_convention": "compass, clockwise from north",
                "azimuth_martian_deg": compass_to_paper_az(self.azimuth_deg),
                "irradiance_w_m2": self.irradiance_w_m2, "angular_diameter_deg": SUN_ANGLE_DEG, **self.when}


def check_sun(sun, what: str) -> tuple[float, float]:
    """(elevation, azimuth) in degrees, elevation strictly above the horizon, azimuth mod 360."""
    try:
        el, az = (float(v) for v in sun)
    except (TypeError, ValueError):
        raise UserError(f"{what} must be two numbers EL,AZ in degrees, got {sun!r}") from None
    if not (math.isfinite(el) and math.isfinite(az)):
        raise UserError(f"{what} ({el}, {az}) must be finite degrees")
    if not 0.0 < el <= 90.0:
        why = "the zenith is 90" if el > 90.0 else "the sun must be above the horizon"
        raise UserError(f"{what} elevation {el} deg is outside (0, 90]: {why}")
    return el, az % 360.0


@dataclass(frozen=True)
class SunPosition:
    """Where Mars24 puts the sun at a site and instant."""

    elevation_deg: float
    azimuth_deg: float  # compass: clockwise from north
    lmst_hours: float
    ltst_hours: float
    ls_deg: float
    heliocentric_distance_au: float
    utc: dt.datetime

    def to_sun(self) -> Sun:
        """This sun, with the irradiance of its date and the times it came from."""
        when = {"utc": self.utc.isoformat().replace("+00:00", "Z"), "lmst": format_hms(self.lmst_hours),
                "ltst": format_hms(self.ltst_hours), "ls_deg": self.ls_deg,
                "heliocentric_distance_au": self.heliocentric_distance_au}
        return Sun(self.elevation_deg, self.azimuth_deg, solar_irradiance_w_m2(self.utc), when)


def _as_utc(utc: dt.datetime) -> dt.datetime:
    """Aware datetimes are converted to UTC; naive ones are taken as UTC already."""
    return utc.replace(tzinfo=UTC) if utc.tzinfo is None else utc.astimezone(UTC)


def tt_minus_utc_s(utc: dt.datetime) -> float:
    """TT - UTC = 32.184 s + TAI-UTC from the leap-second table (1972 on)."""
    day = _as_utc(utc).date()
    i = bisect_right(_LEAP_DATES, day)
    if i == 0:
        raise UserError(f"UTC {day.isoformat()} is before 1972-01-01, where the leap-second table starts; give a later date")
    return 32.184 + _LEAP_SECONDS[i - 1][1]


def _sin(deg: float) -> float:
    return math.sin(math.radians(deg))


def _cos(deg: float) -> float:
    return math.cos(math.radians(deg))


def mars_time(utc: dt.datetime) -> MarsTime:
    """Mars24 steps A-D for one UTC instant."""
    utc = _as_utc(utc)
    # A: days since J2000 in TT, from the datetime difference (keeps full precision, unlike JD - 2451545).
    d = (utc - J2000_UTC).total_seconds() / 86400.0 + tt_minus_utc_s(utc) / 86400.0
    # B: orbit and Ls.
    m = 19.3871 + 0.52402073 * d
    alpha = 270.3871 + 0.524038496 * d
    pbs = sum(a * _cos(0.985626 * d / tau + phi) for a, tau, phi in _PBS_TERMS)
    nu_m = ((10.691 + 3.0e-7 * d) * _sin(m) + 0.623 * _sin(2 * m) + 0.050 * _sin(3 * m)
            + 0.005 * _sin(4 * m) + 0.0005 * _sin(5 * m) + pbs)
    ls = (alpha + nu_m) % 360.0
    # C: equation of time (degrees), sol date and coordinated time.
    eot = 2.861 * _sin(2 * ls) - 0.071 * _sin(4 * ls) + 0.002 * _sin(6 * ls) - nu_m
    msd = (d - 4.5) / SOL_EARTH_DAYS + 44796.0 - 0.0009626
    mtc = (24.0 * msd) % 24.0
    # D: subsolar point (Mars24 gives west longitude: MTC*15 + EOT + 180) and heliocentric distance.
    subsolar_lon_west = (mtc * 15.0 + eot + 180.0) % 360.0
    subsolar_lat = math.degrees(math.asin(0.42565 * _sin(ls))) + 0.25 * _sin(ls)
    r = 1.523679 * (1.00436 - 0.09309 * _cos(m) - 0.004336 * _cos(2 * m)
                    - 0.00031 * _cos(3 * m) - 0.00003 * _cos(4 * m))
    return MarsTime(
        jd_tt=JD_J2000 + d, delta_t_j2000_days=d, mean_anomaly_deg=m % 360.0, alpha_fms_deg=alpha % 360.0,
        pbs_deg=pbs, nu_minus_m_deg=nu_m, ls_deg=ls, eot_deg=eot, msd=msd, mtc_hours=mtc,
        subsolar_lat_deg=subsolar_lat, subsolar_lon_deg=(-subsolar_lon_west) % 360.0,
        heliocentric_distance_au=r,
    )


def _lmst(t: MarsTime, lon_east_deg: float) -> float:
    return (t.mtc_hours + lon_east_deg / 15.0) % 24.0


def _ltst(t: MarsTime, lon_east_deg: float) -> float:
    return (_lmst(t, lon_east_deg) + t.eot_deg / 15.0) % 24.0


def lmst_hours(utc: dt.datetime, lon_east_deg: float) -> float:
    """Local mean solar time (hours) at an east longitude."""
    return _lmst(mars_time(utc), lon_east_deg)


def ltst_hours(utc: dt.datetime, lon_east_deg: float) -> float:
    """Local true solar time (hours) at an east longitude: LMST plus the equation of time."""
    return _ltst(mars_time(utc), lon_east_deg)


def planetographic_lat(lat_centric_deg: float) -> float:
    """Planetocentric -> planetographic latitude on the IAU Mars ellipsoid (the local vertical's tilt)."""
    return math.degrees(math.atan(math.tan(math.radians(lat_centric_deg)) / (1.0 - MARS_FLATTENING) ** 2))


def sun_position(utc: dt.datetime, lat_deg: float, lon_east_deg: float) -> SunPosition:
    """Sun elevation above the local horizon and compass azimuth at a planetocentric lat / east lon.

    The local vertical is the ellipsoid normal (planetographic latitude), as Mars24's planetographic
    subsolar latitude expects; using the planetocentric latitude as is would tilt the horizon by up to
    0.34 deg (0.1 deg at Jezero, where this reproduces the paper's EL 39.9 / peak at 11:29 LMST).
    """
    if not -90.0 <= lat_deg <= 90.0:
        raise UserError(f"latitude {lat_deg} is outside -90..90 degrees")
    t = mars_time(utc)
    phi, dec = math.radians(planetographic_lat(lat_deg)), math.radians(t.subsolar_lat_deg)
    hour_angle = math.radians(lon_east_deg - t.subsolar_lon_deg)  # > 0: site east of the subsolar point
    # Sun direction in the site's east/north/up frame.
    east = -math.cos(dec) * math.sin(hour_angle)
    north = math.cos(phi) * math.sin(dec) - math.sin(phi) * math.cos(dec) * math.cos(hour_angle)
    up = math.sin(phi) * math.sin(dec) + math.cos(phi) * math.cos(dec) * math.cos(hour_angle)
    return SunPosition(
        elevation_deg=math.degrees(math.asin(max(-1.0, min(1.0, up)))),
        azimuth_deg=math.degrees(math.atan2(east, north)) % 360.0,
        lmst_hours=_lmst(t, lon_east_deg), ltst_hours=_ltst(t, lon_east_deg),
        ls_deg=t.ls_deg, heliocentric_distance_au=t.heliocentric_distance_au, utc=_as_utc(utc),
    )


def utc_from_lmst(date: dt.date, lmst_hours: float, lon_east_deg: float) -> dt.datetime:
    """The first UTC instant at or after 00:00 UTC of `date` when LMST at the longitude is `lmst_hours`.

    A sol (24 h 39.6 min) is longer than a UTC day, so each LMST occurs at most once per UTC day, and
    about 39 min of LMST do not occur at all on a given day; for those the instant found lies in the
    first 40 min of the next UTC day (the sol that started on `date`).
    """
    if not 0.0 <= lmst_hours < 24.0:
        raise UserError(f"LMST {lmst_hours} h is outside 0..24 hours")
    start = dt.datetime(date.year, date.month, date.day, tzinfo=UTC)
    seconds_per_mars_hour = SOL_EARTH_DAYS * 86400.0 / 24.0
    ahead = (lmst_hours - _lmst(mars_time(start), lon_east_deg)) % 24.0
    t = start + dt.timedelta(seconds=ahead * seconds_per_mars_hour)
    # One correction step absorbs a leap second inside the interval (LMST is otherwise linear in time).
    err = (lmst_hours - _lmst(mars_time(t), lon_east_deg) + 12.0) % 24.0 - 12.0
    return t + dt.timedelta(seconds=err * seconds_per_mars_hour)



def solar_irradiance_w_m2(utc: dt.datetime | None = None) -> float:
    """Top-of-atmosphere irradiance: 590 W/m^2 at the mean distance, scaled by inverse square on a date."""
    if utc is None:
        return MEAN_IRRADIANCE_W_M2
    r = mars_time(utc).heliocentric_distance_au
    return MEAN_IRRADIANCE_W_M2 * (MEAN_DISTANCE_AU / r) ** 2


_LEAP_RE = re.compile(r"^(\d{4}-\d{2}-\d{2}[T ]23:59:)60(\.0*)?(Z|[+-]00:00)?$")


def parse_utc(text: str) -> dt.datetime:
    """ISO 8601 UTC ('2031-05-10T12:00:00Z', an offset, or naive = UTC) -> aware UTC datetime."""
    leap = _LEAP_RE.match(text.strip())
    if leap:  # 23:59:60, which datetime cannot hold: one second after 23:59:59, if the table has it
        when = parse_utc(leap[1] + "59" + (leap[3] or "")) + dt.timedelta(seconds=1)
        if when.date() not in _LEAP_DATES:
            last = _LEAP_DATES[-1] - dt.timedelta(days=1)
            raise UserError(f"UTC {text!r}: not a leap second (the last was {last.isoformat()}T23:59:60Z)")
        # the instant after 23:59:59 reads as 00:00:00 of the next day, whose TAI-UTC has the new second:
        # 1 s later in TT, which moves the sun by 0.004 deg
        return when
    try:
        when = dt.datetime.fromisoformat(text.strip())
    except ValueError:
        raise UserError(f"UTC {text!r}: expected ISO 8601 like 2031-05-10T12:00:00Z") from None
    if len(text.strip()) <= len("2031-05-10"):  # a bare date would silently mean midnight
        raise UserError(f"UTC {text!r}: give the time of day too, e.g. {text.strip()}T12:00:00Z")
    return _as_utc(when)


def parse_date(text: str) -> dt.date:
    try:
        return dt.date.fromisoformat(text.strip())
    except ValueError:
        raise UserError(f"date {text!r}: expected an Earth date YYYY-MM-DD, e.g. 2031-05-10") from None


_LMST_RE = re.compile(r"^(\d{1,2}):(\d{2})(?::(\d{2}(?:\.\d*)?))?$")


def parse_lmst(text: str) -> float:
    """'HH:MM[:SS]' -> hours in [0, 24)."""
    match = _LMST_RE.match(text.strip())
    if match is not None:
        h, m, s = int(match[1]), int(match[2]), float(match[3] or 0.0)
        if h < 24 and m < 60 and s < 60:
            return h + m / 60.0 + s / 3600.0
    raise UserError(f"LMST {text!r}: expected HH:MM or HH:MM:SS with HH < 24, e.g. 15:00")


def format_hms(hours: float) -> str:
    """Hours -> 'HH:MM:SS', rounded to the second."""
    total = round(hours * 3600.0) % 86400
    return f"{total // 3600:02d}:{total // 60 % 60:02d}:{total % 60:02d}"


def sun_for(site_lat: float, site_lon: float, utc: dt.datetime | str | None = None,
            date: dt.date | str | None = None, lmst: float | str | None = None) -> SunPosition:
    """Sun at a site for either a UTC instant or an Earth date plus LMST (strings are parsed)."""
    if (utc is None) == (date is None and lmst is None):
        raise UserError("give the sun's time either as a UTC instant or as an Earth date plus LMST, not both or neither")
    if utc is None:
        if date is None or lmst is None:
            raise UserError("an LMST needs an Earth date too (and a date needs an LMST), e.g. 2031-05-10 and 15:00")
        date = parse_date(date) if isinstance(date, str) else date
        lmst = parse_lmst(lmst) if isinstance(lmst, str) else lmst
        utc = utc_from_lmst(date, lmst, site_lon)
    elif isinstance(utc, str):
        utc = parse_utc(utc)
    return sun_position(utc, site_lat, site_lon)


def daytime_sun(site_lat: float, site_lon: float, utc: dt.datetime | str | None = None,
                date: dt.date | str | None = None, lmst: float | str | None = None, where: str = "") -> Sun:
    """`sun_for` as a `Sun`, refused when it is at or below the horizon (`where`: the place, for the message)."""
    pos = sun_for(site_lat, site_lon, utc=utc, date=date, lmst=lmst)
    if pos.elevation_deg <= 0.0:
        raise UserError(f"the sun is below the horizon then (elevation {pos.elevation_deg:.1f} deg at LMST "
                        f"{format_hms(pos.lmst_hours)}{where}); pick {'a UTC' if lmst is None else 'an LMST'} in the martian day")
    return pos.to_sun()
