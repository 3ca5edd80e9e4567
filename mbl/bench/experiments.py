"""The paper's experiments as data: which map suns meet which query suns, at what size.

The paper (arXiv 2502.09795, Sec. IV) gives its sun azimuths in its renderer's convention,
counterclockwise from east ("paper azimuth"). They are written below in that convention, as in the
paper, and converted to compass azimuths (clockwise from north, what the rest of the code uses) once,
in `_paper_sun`. Every table and plot shows both.

An experiment is a list of conditions; a condition pairs one query sun with one map sun. Queries of
one sun form a query set: the same poses (pose i depends only on the site seed and i) are rendered
under each query sun, so conditions differ only by illumination.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from martian_cli.blender import RenderSettings
from martian_cli.errors import UserError
from martian_cli.frames import MARTIAN_CAMERA, AzConvention, PinholeCamera
from martian_cli.sun import Sun, sun_for

AZ_LABEL = "AZ: paper convention, counterclockwise from east (compass = 90 - AZ)"
JEZERO_LAT, JEZERO_LON = 18.43, 77.44  # the paper's Mars24 panorama site (Fig. 8)
MARTIAN_DAY_DATE = "2031-05-10"
MARTIAN_DAY_MAP_LMST = "15:00"  # the paper's HiRISE-like reference map (175.1 AZ, 39.9 EL)
ALTITUDE_BINS_M = ((64.0, 110.0), (110.0, 155.0), (155.0, 200.0))  # the paper's Fig. 7 and 10 ranges
BENCH_SEEDS_FROM = 100  # synthetic sites 1-99 are for training, 0 is the default site


@dataclass(frozen=True)
class SunSpec:
    """A benchmark condition's sun: elevation and compass azimuth in degrees, a file-name key, and the LMST
    it came from; the renders light with its `to_sun()`."""

    elevation_deg: float
    azimuth_deg: float  # compass, clockwise from north
    key: str
    lmst: str | None = None

    @property
    def paper_azimuth_deg(self) -> float:
        """Counterclockwise from east, in (-180, 180] as the paper's Fig. 7 axis."""
        a = AzConvention.martian.from_compass(self.azimuth_deg)
        return a - 360.0 if a > 180.0 else a

    def to_sun(self) -> Sun:
        return Sun(self.elevation_deg, self.azimuth_deg, when={"lmst": self.lmst} if self.lmst else {})

    def label(self) -> str:
        when = f"LMST {self.lmst}, " if self.lmst else ""
        return (f"{when}EL {self.elevation_deg:.4g}, AZ {self.paper_azimuth_deg:.4g} "
                f"(compass {self.azimuth_deg:.4g})")

    def to_dict(self) -> dict:
        return {"elevation_deg": self.elevation_deg, "azimuth_deg": self.azimuth_deg,
                "azimuth_convention": "compass, clockwise from north",
                "paper_azimuth_deg": self.paper_azimuth_deg, "lmst": self.lmst, "key": self.key}


def _paper_sun(el: float, az_paper: float) -> SunSpec:
    az = AzConvention.martian.to_compass(az_paper)
    return SunSpec(float(el), az, f"el{el:g}_az{az:g}")


def lmst_sun(lmst: str) -> SunSpec:
    pos = sun_for(JEZERO_LAT, JEZERO_LON, date=MARTIAN_DAY_DATE, lmst=lmst)
    return SunSpec(round(pos.elevation_deg, 3), round(pos.azimuth_deg, 3), "lmst" + lmst.replace(":", "-"), lmst)


@dataclass(frozen=True)
class Condition:
    """Queries under `query_sun` localized on the map rendered under `map_sun`."""

    key: str  # short, unique in its experiment: el2, az45, lmst05-30
    query_sun: SunSpec
    map_sun: SunSpec
    x: float  # the plot axis: map EL, map paper AZ, or query LMST in hours
    paper: dict = field(default_factory=dict)  # matcher -> the paper's @1 m (text) where it reports one

    def label(self) -> str:
        return f"{self.key}: query {self.query_sun.label()}; map {self.map_sun.label()}"


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    conditions: tuple[Condition, ...]
    x_label: str  # for the plots
    x_marker: float | None = None  # dashed line: where the map sun equals the query sun
    parts: tuple[str, ...] = ()  # an analysis of other experiments' results (altitude)

    def condition(self, key: str) -> Condition:
        for c in self.conditions:
            if c.key == key:
                return c
        raise UserError(f"experiment {self.name} has no condition {key!r}; it has "
                        f"{', '.join(c.key for c in self.conditions)}")


# The paper's headline @1 m numbers (shared/facts/loftr_geoloftr.md), keyed by our matcher names:
# geoloftr = Geo-LoFTR, loftr = Fine-LoFTR (LoFTR fine-tuned on MARTIAN), sift = SIFT.
def _sun_el() -> Experiment:
    query = _paper_sun(40, 180)
    paper = {40: {"geoloftr": "87%", "loftr": "49%", "sift": "24%"},
             2: {"geoloftr": "17%", "loftr": "0%", "sift": "0%"}}
    conds = tuple(Condition(f"el{el:g}", query, _paper_sun(el, 180), float(el), paper.get(el, {}))
                  for el in (2, 5, 10, 40, 60, 90))
    return Experiment("sun-el", "Robustness to sun elevation (paper Fig. 4): queries at EL 40, AZ 180; "
                      "maps at AZ 180", conds, "map sun elevation EL [deg]", 40.0)


def _sun_az() -> Experiment:
    query = _paper_sun(10, 0)
    conds = []
    for az in (0, 45, 90, 135, 180, 225, 270, 315):
        offset = abs((az + 180) % 360 - 180)
        paper = {"geoloftr": "54-63%"}
        if offset > 90:
            paper["sift"] = "fails"
        m = _paper_sun(10, az)
        conds.append(Condition(f"az{az}", query, m, m.paper_azimuth_deg, paper))
    return Experiment("sun-az", "Robustness to sun azimuth (paper Fig. 5): queries at EL 10, AZ 0; maps at "
                      "EL 10", tuple(conds), f"map sun azimuth [deg; {AZ_LABEL}]", 0.0)


def _altitude() -> Experiment:
    el, az = _sun_el(), _sun_az()
    return Experiment("altitude", "Robustness to scale (paper Fig. 7): @1 m of sun-el and sun-az per "
                      "altitude bin", el.conditions + az.conditions, "map sun angle [deg]", None,
                      parts=("sun-el", "sun-az"))


MARTIAN_DAY_LMSTS = ("05:30", "08:00", "10:30", "13:00", "15:00", "17:00")


def _martian_day() -> Experiment:
    ref = lmst_sun(MARTIAN_DAY_MAP_LMST)
    conds = []
    for lmst in MARTIAN_DAY_LMSTS:
        h, m = (int(v) for v in lmst.split(":"))
        q = lmst_sun(lmst)
        conds.append(Condition(q.key, q, ref, h + m / 60.0))
    return Experiment("martian-day", f"Localization over a simulated Martian day (paper Fig. 10): Jezero "
                      f"({JEZERO_LAT} N, {JEZERO_LON} E), {MARTIAN_DAY_DATE}, map at LMST "
                      f"{MARTIAN_DAY_MAP_LMST}", tuple(conds), "query LMST [h]", 15.0)


_BUILDERS = {"sun-el": _sun_el, "sun-az": _sun_az, "altitude": _altitude, "martian-day": _martian_day}
EXPERIMENTS = tuple(_BUILDERS)


def get_experiment(name: str, conditions: list[str] | None = None) -> Experiment:
    """The named experiment, optionally restricted to some of its condition keys."""
    if name not in _BUILDERS:
        raise UserError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)}")
    exp = _BUILDERS[name]()
    if conditions:
        if exp.parts:
            raise UserError(f"{name} analyses {' and '.join(exp.parts)}: pick conditions there, not here")
        exp = dataclasses.replace(exp, conditions=tuple(exp.condition(k) for k in conditions))
    return exp


# -------------------------------------------------------------------------------------- protocols

@dataclass(frozen=True)
class Protocol:
    """How big a run is: site, queries per query set, what the renders look like, the search area."""

    name: str
    queries: int  # per query set (per condition)
    site_size_m: float
    site_seed: int = BENCH_SEEDS_FROM
    altitude_m: tuple[float, float] = (64.0, 200.0)
    camera: PinholeCamera = MARTIAN_CAMERA
    map_res_m: float = 0.25  # the HiRISE ortho's resolution
    search_size_m: float = 1000.0  # the paper's 1 km^2 search area around the true position
    pose_margin_m: float = 0.0  # query centres at least this far inside the site (a whole search area)
    # NAME+tilt variants: the error (1 sigma per axis, degrees) of the attitude an IMU gives PnP
    tilt_noise_deg: float = 0.2
    render: RenderSettings = RenderSettings()

    def check(self) -> None:
        if self.queries < 1:
            raise UserError(f"--queries {self.queries}: need at least 1 query per condition")
        if self.site_seed < BENCH_SEEDS_FROM:
            raise UserError(f"benchmark site seed {self.site_seed}: seeds below {BENCH_SEEDS_FROM} are for "
                            "training and the default site; use 100 or more")
        if not 0 <= self.pose_margin_m < 0.5 * self.site_size_m:
            raise UserError(f"pose margin {self.pose_margin_m} m: need 0 <= margin < half the site ({self.site_size_m} m)")
        if not (math.isfinite(self.tilt_noise_deg) and self.tilt_noise_deg > 0):
            raise UserError(f"tilt noise {self.tilt_noise_deg} deg: must be a positive number of degrees")
        lo, hi = self.altitude_m
        if not 0 < lo <= hi:
            raise UserError(f"altitude range {lo}-{hi} m: need 0 < low <= high")
        self.render.check()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["camera"] = self.camera.to_dict()
        return d


# small: one experiment with the 8 default matchers in 40-50 min on 2 CPU cores (docs/results.md). The site is 576 m so that
# the paper's top altitude (200 m: a 500 x 375 m footprint, more over lower ground) still fits; the
# search area is the whole 2304^2 px map, 12 windows. paper: the paper's 500 queries per condition (3000
# over the Martian day), each with a whole 1 km^2 search area (30 windows) inside a 2048 m site: for a
# GPU or many cores.
PROTOCOLS = {
    "small": Protocol("small", queries=4, site_size_m=576.0),
    "paper": Protocol("paper", queries=500, site_size_m=2048.0, pose_margin_m=500.0),
}


def get_protocol(name: str, queries: int | None = None, **overrides) -> Protocol:
    """A named protocol with --queries and other field overrides (results record every field)."""
    if name not in PROTOCOLS:
        raise UserError(f"unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}")
    p = PROTOCOLS[name]
    changes = {k: v for k, v in {"queries": queries, **overrides}.items() if v is not None}
    p = dataclasses.replace(p, **changes)
    p.check()
    return p


def altitude_bins(altitude_m: tuple[float, float]) -> tuple[tuple[float, float], ...]:
    """The paper's three altitude ranges, or thirds of a range outside them (small test runs)."""
    lo, hi = altitude_m
    if ALTITUDE_BINS_M[0][0] <= lo and hi <= ALTITUDE_BINS_M[-1][1]:
        return ALTITUDE_BINS_M
    edges = np.linspace(lo, hi, 4)
    return tuple((float(a), float(b)) for a, b in zip(edges[:-1], edges[1:], strict=True))


def in_bin(altitude: float, bin_m: tuple[float, float], bins) -> bool:
    """Half-open bins, the last one closed (200 m belongs to 155-200)."""
    lo, hi = bin_m
    return lo <= altitude < hi or (bin_m == bins[-1] and altitude == hi)
