"""Coordinate reference systems through pyproj: parsing, units, horizontal parts, transforms.

The engine works in local east-north-up metres around a WGS84 origin (geo/georef.py); this module is
how it reads and writes everything else surveyors hand it: EPSG codes ("EPSG:6346", "6346"), WKT1 and
WKT2, PROJ strings, compound horizontal + vertical CRSs ("EPSG:6346+5703", NAD83(2011) / UTM 17N +
NAVD88 height), and CRSs in US survey feet (1200/3937 m) or international feet (0.3048 m).

Conventions, the same in every function here:
- axis order is always x = easting or longitude, y = northing or latitude (pyproj's always_xy), whatever
  order the CRS's definition states (EPSG:4326 is officially latitude first);
- coordinates are in the CRS's own units unless `units="m"` asks for metres (projected CRSs only:
  degrees stay degrees);
- the horizontal position goes through PROJ; a height goes through unchanged apart from its unit (the
  vertical CRS's unit when the CRS is compound, else the horizontal unit of a projected CRS, metres for
  a geographic one). Converting NAVD88 heights to ellipsoidal ones needs a geoid grid, which is not
  installed and is never downloaded: the engine uses heights as given, as geo/georef.py says, which
  moves a whole site up or down and changes no volume or distance;
- PROJ's network (downloading transformation grids) stays off, so results do not depend on what a
  machine could reach: where the best transformation needs a grid, PROJ's best one without grids is
  used and `operation()` says which, with its accuracy. NAD83(2011) -> WGS 84, for one, is EPSG's
  "NAD83(2011) to WGS 84 (1)", a null transformation stated good to 2 m.

pyproj is imported on first use, not on import of this module, so that importing the engine stays fast.
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from functools import lru_cache
from types import ModuleType
from typing import TYPE_CHECKING, Literal, overload

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:
    import pyproj

Units = Literal["crs", "m"]

US_SURVEY_FOOT_M = 1200.0 / 3937.0
INTERNATIONAL_FOOT_M = 0.3048
WGS84_GEOGRAPHIC = 4326  # EPSG: WGS 84 longitude/latitude (with always_xy); heights are ellipsoidal

_pyproj_ready = False


def _pyproj() -> ModuleType:
    """pyproj, with its network turned off the first time (never downloads grids, see the module's doc)."""
    global _pyproj_ready
    import pyproj
    import pyproj.network

    if not _pyproj_ready:
        pyproj.network.set_network_enabled(False)
        _pyproj_ready = True
    return pyproj


# --- Parsing --------------------------------------------------------------------------------------

_EPSG = re.compile(r"(?i)(?:epsg:)?(\d{4,6})(?:\s*\+\s*(?:epsg:)?(\d{4,6}))?")
_ODM_UTM = re.compile(r"(?i)wgs\s*84\s+utm\s+(\d{1,2})\s*([ns])")


def parse_crs(text: str, where: str) -> pyproj.CRS:
    """The CRS a user named, in any form they are likely to have it in, or a one-line InputError.

    Accepts "EPSG:6346", "6346", "EPSG:26917+5703" (horizontal + vertical), WKT1/WKT2 (also a compound
    one), PROJ strings ("+proj=utm +zone=17 +ellps=GRS80") and OpenDroneMap's "WGS84 UTM 17N". A CRS
    with no horizontal part (a vertical CRS alone, NAVD88 height) is refused too: every position the
    engine reads needs one. `where` names the file or option, for the message.
    """
    pyproj = _pyproj()
    s = " ".join(str(text).split())
    if not s:
        raise InputError(f"{where}: empty CRS: name one, e.g. EPSG:32617, EPSG:6346+5703, WKT or a PROJ string")
    m = _EPSG.fullmatch(s)
    m_odm = _ODM_UTM.fullmatch(s)
    if m:
        spec = f"EPSG:{m.group(1)}" + (f"+{m.group(2)}" if m.group(2) else "")
    elif m_odm and 1 <= int(m_odm.group(1)) <= 60:
        spec = f"EPSG:{(32700 if m_odm.group(2).lower() == 's' else 32600) + int(m_odm.group(1))}"
    else:
        spec = str(text).strip()
    try:
        crs = pyproj.CRS.from_user_input(spec)
    except pyproj.exceptions.CRSError as exc:
        reason = " ".join(str(exc).split())
        shown = s if len(s) <= 120 else s[:117] + "..."
        raise InputError(
            f"{where}: not a CRS pyproj can read: {shown!r} ({reason}); use an EPSG code (EPSG:6346, "
            "EPSG:6346+5703), WKT or a PROJ string"
        ) from None
    _horizontal_or_refuse(crs, where, s)
    return crs


def _horizontal_or_refuse(crs: pyproj.CRS, where: str, text: str) -> pyproj.CRS:
    h = _horizontal(crs)
    if h is None or not (h.is_projected or h.is_geographic):
        kind = "a vertical CRS only" if crs.is_vertical else f"a {crs.type_name} CRS"
        raise InputError(f"{where}: {text[:120]!r} is {kind}: positions need a projected or geographic CRS")
    return h


def _horizontal(crs: pyproj.CRS) -> pyproj.CRS | None:
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if not sub.is_vertical:
                return sub
        return None
    if crs.is_vertical:
        return None
    return crs


def horizontal_crs(crs: pyproj.CRS) -> pyproj.CRS:
    """The horizontal part: of NAD83(2011) / UTM 17N + NAVD88 height, NAD83(2011) / UTM 17N (EPSG:6346).

    Reading a compound CRS's code as the last EPSG number in its WKT gives the vertical datum (5703),
    which is no map projection; everything that places points in plan needs this part instead.
    """
    return _horizontal_or_refuse(crs, "CRS", crs.name)


def vertical_crs(crs: pyproj.CRS) -> pyproj.CRS | None:
    """The vertical part of a compound CRS (NAVD88 height, EPSG:5703), None when there is none."""
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if sub.is_vertical:
                return sub
    return crs if crs.is_vertical else None


def epsg_code(crs: pyproj.CRS) -> int | None:
    """The CRS's EPSG code when it has one exactly (no search among near matches), else None."""
    return crs.to_epsg(min_confidence=100)


def is_projected(crs: pyproj.CRS) -> bool:
    """Whether the horizontal part is a map projection (linear x, y), not longitude/latitude."""
    return bool(horizontal_crs(crs).is_projected)


def _axis_unit(axis: object) -> tuple[str, float]:
    return str(axis.unit_name), float(axis.unit_conversion_factor)  # type: ignore[attr-defined]


def linear_unit(crs: pyproj.CRS) -> tuple[str, float]:
    """(name, metres per unit) of the horizontal axes of a projected CRS: ("US survey foot", 1200/3937).

    A geographic CRS has no linear unit (its axes are degrees): InputError.
    """
    h = horizontal_crs(crs)
    if not h.is_projected:
        raise InputError(f"{h.name}: a geographic CRS has angular axes (degrees), no linear unit")
    name, factor = _axis_unit(h.axis_info[0])
    # PROJ states the US survey foot as 0.30480060960121924; the definition is exact.
    if math.isclose(factor, US_SURVEY_FOOT_M, rel_tol=1e-12):
        factor = US_SURVEY_FOOT_M
    return name, factor


def vertical_unit(crs: pyproj.CRS) -> tuple[str, float]:
    """(name, metres per unit) of heights in this CRS: the vertical CRS's unit where the CRS is compound,
    else the horizontal unit of a projected CRS (surveys in feet give heights in feet), else metres."""
    v = vertical_crs(crs)
    if v is not None:
        name, factor = _axis_unit(v.axis_info[0])
    elif horizontal_crs(crs).is_projected:
        return linear_unit(crs)
    else:
        h = horizontal_crs(crs)
        name, factor = _axis_unit(h.axis_info[2]) if len(h.axis_info) > 2 else ("metre", 1.0)
    if math.isclose(factor, US_SURVEY_FOOT_M, rel_tol=1e-12):
        factor = US_SURVEY_FOOT_M
    return name, factor


@dataclass(frozen=True)
class CrsSummary:
    """What a report or a log line says about a CRS."""

    name: str
    epsg: int | None  # of the whole CRS (a compound one's own code, when it has one)
    horizontal_epsg: int | None
    vertical_epsg: int | None
    projected: bool
    unit: str  # of the horizontal axes; "degree" for a geographic CRS
    metres_per_unit: float | None  # None for a geographic CRS
    vertical_unit: str
    metres_per_vertical_unit: float


def summary(crs: pyproj.CRS) -> CrsSummary:
    """Name, codes and units of a CRS, for reports and provenance."""
    h, v = horizontal_crs(crs), vertical_crs(crs)
    unit, factor = linear_unit(crs) if h.is_projected else (_axis_unit(h.axis_info[0])[0], None)
    vname, vfactor = vertical_unit(crs)
    return CrsSummary(crs.name, epsg_code(crs), epsg_code(h), epsg_code(v) if v is not None else None,
                      bool(h.is_projected), unit, factor, vname, vfactor)  # fmt: skip


# --- UTM, the default output CRS ------------------------------------------------------------------


def utm_zone(lon: float, lat: float) -> tuple[int, bool]:
    """(zone 1..60, south) of the WGS84 UTM zone holding a longitude/latitude (degrees).

    The plain 6-degree zones, without the Norway and Svalbard exceptions, as stages/export.py has
    always chosen them, so that outputs keep their CRS.
    """
    if not (math.isfinite(lon) and math.isfinite(lat)) or abs(lat) > 90:
        raise InputError(f"no UTM zone for longitude {lon!r}, latitude {lat!r}")
    return int(math.floor((lon + 180.0) / 6.0)) % 60 + 1, lat < 0


def utm_epsg(zone: int, south: bool) -> int:
    """EPSG code of WGS 84 / UTM zone (326zz north, 327zz south)."""
    if not 1 <= zone <= 60:
        raise InputError(f"UTM zone {zone} is not between 1 and 60")
    return (32700 if south else 32600) + zone


def utm_crs(lon: float, lat: float) -> pyproj.CRS:
    """WGS 84 / UTM zone of a longitude/latitude: the CRS outputs use when the user names none."""
    return _crs_of_epsg(utm_epsg(*utm_zone(lon, lat)))


def wgs84_utm_zone(crs: pyproj.CRS) -> tuple[int, bool] | None:
    """(zone, south) when the horizontal part is exactly WGS 84 / UTM (EPSG 326zz, 327zz), else None."""
    code = epsg_code(horizontal_crs(crs))
    if code is not None and (32601 <= code <= 32660 or 32701 <= code <= 32760):
        return code % 100, code > 32700
    return None


@lru_cache(maxsize=256)
def _crs_of_epsg(code: int) -> pyproj.CRS:
    return _pyproj().CRS.from_epsg(code)


# --- Transforms -----------------------------------------------------------------------------------


def _as_crs(crs: pyproj.CRS | str | int) -> pyproj.CRS:
    if isinstance(crs, int):
        return _crs_of_epsg(crs)
    if isinstance(crs, str):
        return parse_crs(crs, "CRS")
    return crs


@lru_cache(maxsize=64)
def _transformer(src: pyproj.CRS, dst: pyproj.CRS) -> pyproj.Transformer:
    pyproj = _pyproj()
    with warnings.catch_warnings():
        # "Best transformation is not available due to missing Grid": expected with the network off;
        # operation() reports what is used instead.
        warnings.filterwarnings("ignore", message="Best transformation is not available", category=UserWarning)
        return pyproj.Transformer.from_crs(src, dst, always_xy=True)


def _metres_per_unit(crs: pyproj.CRS) -> float:
    return linear_unit(crs)[1] if horizontal_crs(crs).is_projected else 1.0


def _horizontal_transform(
    src: pyproj.CRS, dst: pyproj.CRS, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    hs, hd = horizontal_crs(src), horizontal_crs(dst)
    x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
    if hs == hd:
        return x.copy(), y.copy()
    shape = x.shape
    if x.size == 1:
        # pyproj takes one value as a point and returns floats (and numpy warns about the conversion);
        # the caller's shape is kept here instead.
        xo, yo = _transformer(hs, hd).transform(float(x.item()), float(y.item()), errcheck=False)
    else:
        xo, yo = _transformer(hs, hd).transform(x.ravel(), y.ravel(), errcheck=False)
    xo, yo = np.asarray(xo, np.float64).reshape(shape), np.asarray(yo, np.float64).reshape(shape)
    # PROJ marks points it cannot transform with inf; NaN is what numpy code here tests for.
    bad = ~(np.isfinite(xo) & np.isfinite(yo))
    if bad.any():
        xo, yo = np.where(bad, np.nan, xo), np.where(bad, np.nan, yo)
    return xo, yo


@overload
def transform(src: pyproj.CRS | str | int, dst: pyproj.CRS | str | int, x: np.ndarray, y: np.ndarray,
              z: None = None, *, units: Units = "crs") -> tuple[np.ndarray, np.ndarray]: ...  # fmt: skip
@overload
def transform(src: pyproj.CRS | str | int, dst: pyproj.CRS | str | int, x: np.ndarray, y: np.ndarray,
              z: np.ndarray, *, units: Units = "crs") -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...  # fmt: skip
def transform(
    src: pyproj.CRS | str | int,
    dst: pyproj.CRS | str | int,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray | None = None,
    *,
    units: Units = "crs",
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates from one CRS to another, vectorised (any array shape; float64 out; NaN where PROJ fails).

    x, y: easting/northing or longitude/latitude (always that order). units="crs": each side's
    projected coordinates (and heights) in that CRS's own units, feet where it is in feet; units="m":
    in metres on both sides (geographic sides stay in degrees). z: heights, converted between the two
    CRSs' height units only (see the module's doc: no geoid), returned when given.
    """
    src, dst = _as_crs(src), _as_crs(dst)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if units == "m":
        x, y = x / _metres_per_unit(src), y / _metres_per_unit(src)
    elif units != "crs":
        raise ValueError(f"units must be 'crs' or 'm', not {units!r}")
    xo, yo = _horizontal_transform(src, dst, x, y)
    if units == "m":
        xo, yo = xo * _metres_per_unit(dst), yo * _metres_per_unit(dst)
    if z is None:
        return xo, yo
    z = np.asarray(z, np.float64)
    if units == "m":
        return xo, yo, z.copy()
    return xo, yo, z * (vertical_unit(src)[1] / vertical_unit(dst)[1])


@overload
def from_lonlat(crs: pyproj.CRS | str | int, lon: np.ndarray, lat: np.ndarray, h: None = None, *,
                units: Units = "crs") -> tuple[np.ndarray, np.ndarray]: ...  # fmt: skip
@overload
def from_lonlat(crs: pyproj.CRS | str | int, lon: np.ndarray, lat: np.ndarray, h: np.ndarray, *,
                units: Units = "crs") -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...  # fmt: skip
def from_lonlat(
    crs: pyproj.CRS | str | int,
    lon: np.ndarray,
    lat: np.ndarray,
    h: np.ndarray | None = None,
    *,
    units: Units = "crs",
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WGS84 longitude, latitude (degrees) and ellipsoidal height (m) to x, y (and height) in `crs`.

    What geo/georef.py's LocalFrame gives (WGS84 geodetic) to what a surveyor's software wants.
    """
    return transform(WGS84_GEOGRAPHIC, crs, lon, lat, h, units=units)  # type: ignore[call-overload]


@overload
def to_lonlat(crs: pyproj.CRS | str | int, x: np.ndarray, y: np.ndarray, z: None = None, *,
              units: Units = "crs") -> tuple[np.ndarray, np.ndarray]: ...  # fmt: skip
@overload
def to_lonlat(crs: pyproj.CRS | str | int, x: np.ndarray, y: np.ndarray, z: np.ndarray, *,
              units: Units = "crs") -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...  # fmt: skip
def to_lonlat(
    crs: pyproj.CRS | str | int,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray | None = None,
    *,
    units: Units = "crs",
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y (and heights) in `crs` to WGS84 longitude, latitude (degrees) (and height in metres).

    The way in for control points, geo.txt positions and clouds in a surveyor's CRS.
    """
    return transform(crs, WGS84_GEOGRAPHIC, x, y, z, units=units)  # type: ignore[call-overload]


@dataclass(frozen=True)
class Operation:
    """The coordinate operation PROJ uses between two CRSs' horizontal parts (for reports)."""

    description: str
    accuracy_m: float | None  # None where PROJ states none (a ballpark offset between unknown datums)
    best_available: bool  # False: a more accurate operation exists but needs a grid that is not installed


def operation(src: pyproj.CRS | str | int, dst: pyproj.CRS | str | int) -> Operation:
    """Which operation `transform` applies from src to dst, and how accurate EPSG says it is.

    Where several apply (by area of use), PROJ picks per point; this states the first candidate.
    """
    pyproj = _pyproj()
    hs, hd = horizontal_crs(_as_crs(src)), horizontal_crs(_as_crs(dst))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Best transformation is not available", category=UserWarning)
        group = pyproj.transformer.TransformerGroup(hs, hd, always_xy=True)
    if not group.transformers:
        raise InputError(f"no coordinate operation from {hs.name} to {hd.name}")
    first = group.transformers[0]
    accuracy = float(first.accuracy) if first.accuracy is not None and first.accuracy >= 0 else None
    return Operation(str(first.description), accuracy, bool(group.best_available))
