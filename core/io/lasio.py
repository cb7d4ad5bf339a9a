"""Read LAS/LAZ clouds (OpenDroneMap, Metashape, PDAL exports) into a PointCloud with their CRS.

Needs laspy, and lazrs for .laz; the CRS is read through pyproj (geo/crs.py). It comes from the WKT VLR
(LAS 1.4; a compound CRS such as NAD83(2011) / UTM 17N + NAVD88 height keeps both parts), else from
the GeoTIFF keys: ProjectedCSTypeGeoKey 3072, else GeographicTypeGeoKey 2048, with
VerticalCSTypeGeoKey 4096 as the vertical part where it names an EPSG code. VerticalUnitsGeoKey alone
(without a vertical CRS) is not read: heights are then in the horizontal CRS's unit, as in geo/crs.py.

Coordinates in feet (State Plane in US survey feet, say) are read into metres: a cloud's local
coordinates are always metres, so that its volumes do not depend on the file's unit.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.plyio import GeoOrigin, PointCloud, make_points

if TYPE_CHECKING:
    import pyproj

_PROJECTED_KEY, _GEOGRAPHIC_KEY, _VERTICAL_KEY = 3072, 2048, 4096


def _vlrs(las: object) -> list:
    header = getattr(las, "header", None)
    out = list(getattr(las, "vlrs", None) or getattr(header, "vlrs", None) or [])
    out += list(getattr(las, "evlrs", None) or getattr(header, "evlrs", None) or [])
    return out


def _wkt_crs(las: object, where: str) -> pyproj.CRS | None:
    from ..geo.crs import parse_crs

    for vlr in _vlrs(las):
        wkt = getattr(vlr, "string", None)
        if isinstance(wkt, bytes):
            wkt = wkt.decode("utf-8", errors="ignore")
        if not (isinstance(wkt, str) and wkt.strip("\0 \n")):
            continue
        try:
            return parse_crs(wkt.strip("\0 \n"), f"{where}: WKT VLR")
        except InputError:
            if _is_local_frame(wkt.strip("\0 \n")):
                return None  # LOCAL_CS / an engineering CRS: a frame of its own, no place on Earth
            raise
    return None


def _is_local_frame(wkt: str) -> bool:
    import pyproj

    try:
        return pyproj.CRS.from_wkt(wkt).type_name.startswith("Engineering")
    except pyproj.exceptions.CRSError:
        return False


def _geokey_crs(las: object, where: str) -> pyproj.CRS | None:
    from ..geo.crs import parse_crs

    for vlr in _vlrs(las):
        keys = getattr(vlr, "geo_keys", None)
        if not keys:
            continue
        found = {k.id: k.value_offset for k in keys if k.tiff_tag_location == 0}
        codes = [found.get(key_id) for key_id in (_PROJECTED_KEY, _GEOGRAPHIC_KEY)]
        horizontal = next((int(c) for c in codes if c is not None and 1024 <= c <= 32766), None)
        if horizontal is None:
            continue  # user-defined (32767) or none: not a CRS this file names by code
        vertical = found.get(_VERTICAL_KEY)
        if vertical is not None and 1024 <= vertical <= 32766:
            return parse_crs(f"EPSG:{horizontal}+{int(vertical)}", f"{where}: GeoTIFF keys")
        return parse_crs(f"EPSG:{horizontal}", f"{where}: GeoTIFF keys")
    return None


def las_crs(las: object, where: str = "LAS") -> pyproj.CRS | None:
    """The CRS of a laspy LasData (horizontal + vertical where the file names both), None when the file
    does not say. WKT first: it is what LAS 1.4 requires and it holds more than the GeoTIFF keys."""
    return _wkt_crs(las, where) or _geokey_crs(las, where)


def las_epsg(las: object) -> int | None:
    """EPSG code of the horizontal part of a laspy LasData's CRS (6346, not NAVD88's 5703, of a compound
    CRS), or None when the file names no CRS or one without a code."""
    from ..geo.crs import epsg_code, horizontal_crs

    crs = las_crs(las)
    return None if crs is None else epsg_code(horizontal_crs(crs))


def _read(path: str | os.PathLike[str]) -> tuple[object, np.ndarray, dict[str, np.ndarray]]:
    try:
        import laspy
    except ImportError:
        raise InputError(f"{path}: reading LAS/LAZ needs the laspy package (and lazrs for .laz)") from None
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        las = laspy.read(str(path))
    except Exception as exc:  # laspy raises its own errors and plain ones for broken or compressed files
        raise InputError(f"{path}: unreadable LAS/LAZ ({type(exc).__name__}: {exc})") from None
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    colours: dict[str, np.ndarray] = {}
    names = set(las.point_format.dimension_names)
    if {"red", "green", "blue"} <= names:
        rgb = [np.asarray(las[c]) for c in ("red", "green", "blue")]
        # LAS stores 16-bit colour, but many writers put 8-bit values in it.
        shift = 8 if max(int(c.max()) if len(c) else 0 for c in rgb) > 255 else 0
        colours = {c: (a >> shift).astype(np.uint8) for c, a in zip(("red", "green", "blue"), rgb, strict=True)}
    return las, xyz, colours


def read_las(
    path: str | os.PathLike[str], epsg: int | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray], int | None]:
    """(N, 3) float64 coordinates as in the file (its units), colour arrays (uint8 red/green/blue when
    present) and the EPSG code of the CRS's horizontal part (`epsg` when given). `read_las_crs` gives the
    whole CRS."""
    las, xyz, colours = _read(path)
    return xyz, colours, epsg if epsg is not None else las_epsg(las)


def read_las_crs(
    path: str | os.PathLike[str], crs: pyproj.CRS | str | int | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray], pyproj.CRS | None]:
    """(N, 3) float64 coordinates as in the file (its units), colours, and the file's CRS, or `crs` (a
    pyproj CRS, anything geo/crs.parse_crs reads, an EPSG code) in its place when given."""
    las, xyz, colours = _read(path)
    if crs is None:
        return xyz, colours, las_crs(las, str(path))
    from ..geo.crs import parse_crs

    if isinstance(crs, (str, int)):
        crs = parse_crs(f"EPSG:{crs}" if isinstance(crs, int) else crs, f"{path}: the CRS given for it")
    return xyz, colours, crs


def las_to_cloud(
    path: str | os.PathLike[str], epsg: int | None = None, crs: pyproj.CRS | str | None = None
) -> PointCloud:
    """A LAS/LAZ cloud in local metres, with the origin that places it.

    Projected CRS: around a round offset (in the file's units), GeoOrigin.of_crs(crs, offset), the
    local coordinates scaled to metres by the CRS's horizontal and vertical units. Geographic CRS
    (longitude, latitude): east-north-up metres around a WGS84 origin. No CRS: as the file has it
    (a model's own frame, say) and no origin. `epsg` or `crs` overrides the file's CRS.
    """
    from ..geo import crs as C

    xyz, colours, found = read_las_crs(path, crs if crs is not None else epsg)
    if len(xyz) == 0:
        raise InputError(f"{path}: the cloud has no points")
    if found is None:
        # No CRS to keep an offset in: the coordinates stay the file's (a model's own frame, say).
        return PointCloud(make_points(xyz, **colours), None, {})
    if not C.is_projected(found):
        from ..geo.georef import LocalFrame

        lon, lat, h = C.to_lonlat(found, xyz[:, 0], xyz[:, 1], xyz[:, 2])
        if not (np.isfinite(lon).all() and np.isfinite(lat).all()):
            raise InputError(f"{path}: some points cannot be converted from {found.name} to WGS84 (is the CRS right?)")
        frame = LocalFrame.around(lat, lon, h)
        return PointCloud(make_points(frame.enu_from_geodetic(lat, lon, h), **colours), frame.geo_origin, {})
    offset = np.round(xyz.mean(axis=0))
    geo = GeoOrigin.of_crs(found, tuple(float(v) for v in offset))
    return PointCloud(make_points(geo.from_crs(xyz), **colours), geo, {})
