"""Read LAS/LAZ clouds (OpenDroneMap, Metashape, PDAL exports) into a PointCloud with their CRS.

Needs laspy, and lazrs for .laz. The EPSG code comes from the GeoTIFF keys (ProjectedCSTypeGeoKey
3072, else GeographicTypeGeoKey 2048) or the WKT's last AUTHORITY["EPSG", ...] / ID["EPSG", ...].
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.plyio import GeoOrigin, PointCloud, make_points


def las_epsg(las: object) -> int | None:
    """EPSG code of a laspy LasData's CRS, or None when the file does not say."""
    for vlr in getattr(las, "vlrs", []) or getattr(las.header, "vlrs", []):  # type: ignore[attr-defined]
        keys = getattr(vlr, "geo_keys", None)
        if keys:
            found = {k.id: k.value_offset for k in keys if k.tiff_tag_location == 0}
            for key_id in (3072, 2048):
                if found.get(key_id) and 1024 <= found[key_id] < 32767:
                    return int(found[key_id])
    for vlr in getattr(las.header, "vlrs", []):  # type: ignore[attr-defined]
        wkt = getattr(vlr, "string", None)
        if isinstance(wkt, bytes):
            wkt = wkt.decode("ascii", errors="ignore")
        if isinstance(wkt, str):
            codes = re.findall(r'(?:AUTHORITY|ID)\["EPSG",\s*"?(\d+)"?\]', wkt)
            if codes:
                return int(codes[-1])
    return None


def read_las(
    path: str | os.PathLike[str], epsg: int | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray], int | None]:
    """(N, 3) float64 coordinates, colour arrays (uint8 red/green/blue when present) and the EPSG code."""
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
    return xyz, colours, epsg if epsg is not None else las_epsg(las)


def las_to_cloud(path: str | os.PathLike[str], epsg: int | None = None) -> PointCloud:
    """A LAS/LAZ cloud as local metres around a round offset, with GeoOrigin(epsg, offset); without a CRS,
    as the file has it and no origin."""
    xyz, colours, code = read_las(path, epsg)
    if len(xyz) == 0:
        raise InputError(f"{path}: the cloud has no points")
    if code is None:
        # No CRS to keep an offset in: the coordinates stay the file's (a model's own frame, say).
        return PointCloud(make_points(xyz, **colours), None, {})
    offset = np.round(xyz.mean(axis=0))
    geo = GeoOrigin(epsg=code, offset=tuple(float(v) for v in offset))
    return PointCloud(make_points(xyz - offset, **colours), geo, {})
