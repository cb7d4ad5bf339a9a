"""Exports for the tools people already use: LAS/LAZ (PDAL, QGIS, CloudCompare) and GeoJSON (web maps).

LAS 1.4, point format 7 (RGB), coordinates in the WGS84 UTM zone of the site (or the projected CRS
the cloud came in), its WKT in the header. Classification: ASPRS 2 ground, 1 other background,
debris classes at the table's `asprs_code` (user-definable codes 64 and up by default). Extra
bytes: instance, confidence, volume and ke_cat1..ke_cat5 where the cloud has them.
GeoJSON: one polygon per debris object (the convex hull of its points in plan) in WGS84 lon/lat,
with class, volume, mass, energy per category and flight speed as properties.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.georef import LocalFrame, geodetic_from_utm, utm_from_geodetic, utm_zone_of_epsg
from ..io.atomic import atomic_write
from ..io.debris_table import read_table_for
from ..io.plyio import GeoOrigin, PointCloud, read_ply
from ..io.tables import ClassTable
from ..pipeline.workdir import WorkDir

ASPRS_UNCLASSIFIED = 1
ASPRS_GROUND = 2
EXTRA_FIELDS = ("instance", "confidence", "volume", "ke_cat1", "ke_cat2", "ke_cat3", "ke_cat4", "ke_cat5", "n_views")


def utm_wkt(zone: int, south: bool) -> str:
    """OGC WKT1 of WGS 84 / UTM zone N|S (EPSG 326zz / 327zz), as LAS 1.4 wants it."""
    epsg = (32700 if south else 32600) + zone
    return (
        f'PROJCS["WGS 84 / UTM zone {zone}{"S" if south else "N"}",GEOGCS["WGS 84",DATUM["WGS_1984",'
        'SPHEROID["WGS 84",6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],'
        'PRIMEM["Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,'
        'AUTHORITY["EPSG","9122"]],AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"],'
        f'PARAMETER["latitude_of_origin",0],PARAMETER["central_meridian",{6 * zone - 183}],'
        f'PARAMETER["scale_factor",0.9996],PARAMETER["false_easting",500000],'
        f'PARAMETER["false_northing",{10000000 if south else 0}],UNIT["metre",1,AUTHORITY["EPSG","9001"]],'
        f'AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG","{epsg}"]]'
    )


def to_utm(geo: GeoOrigin | None, xyz: np.ndarray, where: str) -> tuple[np.ndarray, int, bool]:
    """Local metres to (easting, northing, height) in a UTM zone: the cloud's own, or the origin's."""
    if geo is None:
        raise InputError(f"{where}: no geographic origin: the cloud cannot be placed on a map")
    if geo.epsg is not None and geo.offset is not None:
        utm = utm_zone_of_epsg(geo.epsg)
        if utm is None:
            raise InputError(f"{where}: EPSG {geo.epsg} is not a WGS84 UTM zone; only those are supported")
        return xyz + np.asarray(geo.offset, np.float64), utm[0], utm[1]
    frame = LocalFrame.from_geo_origin(geo)
    zone = int(math.floor((frame.lon + 180.0) / 6.0)) % 60 + 1
    south = frame.lat < 0

    def exact(points: np.ndarray) -> np.ndarray:
        lat, lon, h = frame.geodetic_from_enu(points)
        easting, northing = utm_from_geodetic(lat, lon, zone, south)
        return np.column_stack([easting, northing, h])

    if len(xyz) >= FAST_UTM_MIN_POINTS:
        fast = _utm_by_polynomial(xyz, exact)
        if fast is not None:
            return fast, zone, south
    return exact(xyz), zone, south


FAST_UTM_MIN_POINTS = 200_000
FAST_UTM_TOLERANCE_M = 1e-4  # a tenth of the LAS coordinate step


def _utm_by_polynomial(xyz: np.ndarray, exact: Callable[[np.ndarray], np.ndarray]) -> np.ndarray | None:
    """ENU to UTM for millions of points through a cubic fitted to the exact transform, or None.

    Over a site a few hundred metres wide the transform is smooth to far below a millimetre at third
    order (the next terms scale with (size / earth radius)^3), so a cubic fitted on a grid over the
    cloud's box reproduces it; it is used only where it agrees with the exact transform within
    FAST_UTM_TOLERANCE_M on the grid's cell centres and on sampled points of the cloud. On a 13 M
    point cloud it took 4.9 s against 12.4 s for the exact series.
    """
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        return None
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    if np.max(hi - lo) > 3000.0:
        return None
    centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 1.0)

    def monomials(points: np.ndarray) -> np.ndarray:
        q = (points - centre) / half
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        one = np.ones_like(x)
        # (20, N): rows are contiguous, so this stacks fast and multiplies as one BLAS product.
        return np.stack([one, x, y, z, x * x, y * y, z * z, x * y, x * z, y * z, x * x * x, y * y * y,
                                z * z * z, x * x * y, x * x * z, y * y * x, y * y * z, z * z * x, z * z * y,
                                x * y * z])  # fmt: skip

    axes = [np.linspace(-1.0, 1.0, 9)] * 3
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) * half + centre
    reference = exact(grid)
    base = reference.mean(axis=0)  # fitted relative to it: UTM values are large, their changes small
    coef, *_ = np.linalg.lstsq(monomials(grid).T, reference - base, rcond=None)
    mids = np.stack(np.meshgrid(*[a[:-1] + 0.125 for a in axes], indexing="ij"), -1).reshape(-1, 3) * half + centre
    sample = xyz[np.random.default_rng(0).choice(len(xyz), 2000, replace=False)]
    check = np.vstack([mids, sample])
    if np.abs((coef.T @ monomials(check)).T + base - exact(check)).max() > FAST_UTM_TOLERANCE_M:
        return None
    out = np.empty_like(xyz, dtype=np.float64)
    for start in range(0, len(xyz), 1_000_000):  # a (20, N) design matrix at once would be 2 GB
        part = xyz[start:start + 1_000_000]
        out[start:start + len(part)] = (coef.T @ monomials(part)).T + base
    return out


def to_lon_lat(geo: GeoOrigin | None, xy: np.ndarray, where: str) -> np.ndarray:
    """(N, 2) local metres in plan to WGS84 (lon, lat) degrees."""
    xyz = np.column_stack([xy, np.zeros(len(xy))])
    if geo is not None and geo.epsg is not None and geo.offset is not None:
        utm = utm_zone_of_epsg(geo.epsg)
        if utm is None:
            raise InputError(f"{where}: EPSG {geo.epsg} is not a WGS84 UTM zone; only those are supported")
        lat, lon = geodetic_from_utm(xy[:, 0] + geo.offset[0], xy[:, 1] + geo.offset[1], *utm)
        return np.column_stack([lon, lat])
    if geo is None:
        raise InputError(f"{where}: no geographic origin: the objects cannot be placed on a map")
    lat, lon, _ = LocalFrame.from_geo_origin(geo).geodetic_from_enu(xyz)
    return np.column_stack([lon, lat])


def ground_flags(xyz: np.ndarray, cls: np.ndarray, cell: float = 0.25, window_m: float = 4.0,
                 tolerance: float = 0.25) -> np.ndarray:  # fmt: skip
    """Background points on the bare ground, not on a container, vehicle or frame standing on it.

    The ground surface is a low value per cell, then a low value over a window wider than a
    container, on the site tilted level by its ground plane; points within `tolerance` of it are
    ground (the progressive morphological filter of Zhang et al. 2003, in one step). A stereo
    cloud has points tens of centimetres below the ground, and the plain minimum of the filter
    follows them down until hardly anything is ground: the cell takes its 10th percentile, cells
    far below their neighbours are dropped, and the window takes its 5th percentile.
    """
    from scipy import ndimage

    from ..geo.ground import fit_plane_ransac

    flags = np.zeros(len(xyz), dtype=bool)
    background = np.flatnonzero(cls == 0)
    if len(background) < 3:
        return flags
    pts = xyz[background] - xyz[background].mean(axis=0)
    plane = fit_plane_ransac(pts[:: max(1, len(pts) // 200000)], 0.3)
    q = (pts - plane.point) @ plane.rotation_to_horizontal().T
    ix = np.floor((q[:, 0] - q[:, 0].min()) / cell).astype(np.int64)
    iy = np.floor((q[:, 1] - q[:, 1].min()) / cell).astype(np.int64)
    shape = (iy.max() + 1, ix.max() + 1)
    flat = iy * shape[1] + ix
    # One sort on cell + height scaled into [0, 1): the order of a (cell, height) lexsort, several
    # times faster on a cloud of millions of points (ties are equal heights, so the values agree).
    z = q[:, 2]
    order = np.argsort(flat + (z - z.min()) / (np.ptp(z) * (1 + 1e-9) + 1e-12))
    starts = np.flatnonzero(np.r_[True, flat[order][1:] != flat[order][:-1]])
    counts = np.diff(np.r_[starts, len(order)])
    low = np.full(shape, np.inf)
    low.ravel()[flat[order][starts]] = q[order[starts + (counts - 1) // 10], 2]
    spikes = low < ndimage.median_filter(low, size=5, mode="nearest") - 2 * tolerance
    low[spikes] = np.inf
    size = max(3, int(round(window_m / cell)) | 1)
    surface = ndimage.percentile_filter(low, 5, size=size, mode="nearest")
    flags[background] = q[:, 2] - surface[iy, ix] <= tolerance
    return flags


def write_las(path: str | os.PathLike[str], cloud: PointCloud, classes: ClassTable, where: str = "cloud") -> dict:
    """LAS or LAZ (by the file's suffix) of a labelled, measured or risk cloud. Returns a summary."""
    import laspy

    path = Path(path)
    if not cloud.has("class"):
        raise InputError(f"{where}: vertex property 'class' is missing")
    xyz = cloud.xyz
    utm, zone, south = to_utm(cloud.geo, xyz, where)
    cls = np.asarray(cloud.points["class"]).astype(np.int64)
    codes = np.full(256, ASPRS_UNCLASSIFIED, dtype=np.uint8)
    for c in classes.debris:
        codes[c.id] = c.asprs_code
    classification = codes[cls]
    classification[ground_flags(xyz, cls)] = ASPRS_GROUND

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.floor(utm.min(axis=0))
    header.scales = np.array([0.001, 0.001, 0.001])
    extras = [name for name in EXTRA_FIELDS if cloud.has(name)]
    header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=np.asarray(cloud.points[name]).dtype)
                           for name in extras])  # fmt: skip
    header.global_encoding.wkt = True
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(utm_wkt(zone, south)))
    las = laspy.LasData(header)
    las.x, las.y, las.z = utm[:, 0], utm[:, 1], utm[:, 2]
    if all(cloud.has(c) for c in ("red", "green", "blue")):
        for c in ("red", "green", "blue"):
            las[c] = np.asarray(cloud.points[c]).astype(np.uint16) * 257  # 8 to 16 bits, 255 -> 65535
    las.classification = classification
    for name in extras:
        las[name] = np.asarray(cloud.points[name])
    suffix = path.suffix.lower()
    if suffix not in (".las", ".laz"):
        raise InputError(f"{path}: an export must end in .las or .laz")
    with atomic_write(path, "wb") as handle:
        las.write(handle, do_compress=suffix == ".laz")
    return {
        "points": len(cloud),
        "utm_zone": f"{zone}{'S' if south else 'N'}",
        "epsg": (32700 if south else 32600) + zone,
        "ground_points": int(np.count_nonzero(classification == ASPRS_GROUND)),
    }


def write_geojson(path: str | os.PathLike[str], rows: list[dict], cloud: PointCloud, where: str = "cloud") -> int:
    """One WGS84 polygon per object of debris.csv, from its points' convex hull in plan."""
    from scipy.spatial import ConvexHull, QhullError

    if not cloud.has("instance"):
        raise InputError(f"{where}: no 'instance' property (run `debris-twin measure` first)")
    instance = np.asarray(cloud.points["instance"])
    on_object = np.flatnonzero(instance > 0)  # a few per cent of a site's points
    instance, xy = instance[on_object], cloud.xyz[on_object, :2]
    # What measure knows beyond debris.csv and a GIS user needs to read a volume: how much of the
    # object's surroundings the cloud reaches (an object at the survey's edge may be larger).
    objects = cloud.meta.get("objects") or []
    unsurveyed = {o.get("id"): o["unsurveyed_share"] for o in objects if "unsurveyed_share" in o}
    features = []
    for row in rows:
        pts = xy[instance == row["id"]]
        if len(pts) < 3:
            continue
        try:
            ring = pts[ConvexHull(pts).vertices]
        except QhullError:
            continue
        lon_lat = to_lon_lat(cloud.geo, np.vstack([ring, ring[:1]]), where)
        properties = {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in row.items()}
        for key, value in list(properties.items()):
            if value == "":  # not computed (an unclassified object's mass and energies): null, not text
                properties[key] = None
            elif isinstance(value, str) and key not in ("class", "labelled_as", "unclassified_reason"):
                try:
                    properties[key] = float(value) if "." in value or "e" in value else int(value)
                except ValueError:
                    pass
        properties["local_x_m"], properties["local_y_m"] = properties.pop("x"), properties.pop("y")
        properties["local_z_m"] = properties.pop("z")
        if row["id"] in unsurveyed:
            properties["unsurveyed_share"] = round(float(unsurveyed[row["id"]]), 4)
        features.append({
            "type": "Feature",
            "geometry": {"type": "Polygon", "coordinates": [np.round(lon_lat, 9).tolist()]},
            "properties": properties,
        })  # fmt: skip
    origin = json.loads(cloud.geo.to_json()) if cloud.geo else None
    collection = {"type": "FeatureCollection", "features": features, "debris_twin": {"geographic_origin": origin}}
    with atomic_write(path, "w") as handle:
        json.dump(collection, handle, indent=1)
    return len(features)


@dataclass(frozen=True)
class Exported:
    """What `export_workdir` wrote."""

    las: Path
    points: int
    epsg: int
    geojson: Path
    objects: int


def export_workdir(workdir: str | os.PathLike[str], classes: ClassTable, las: str | os.PathLike[str] | None = None,
                   geojson: str | os.PathLike[str] | None = None) -> Exported:  # fmt: skip
    """The LAS/LAZ and GeoJSON of a work dir after measure (and risk): of risk.ply where there is one, else of
    measured.ply, with the table checked to belong to it before anything is written."""
    work = WorkDir(workdir)
    source = work.risk if work.risk.is_file() else work.measured
    if not source.is_file():
        raise InputError(f"{work.root}: no {WorkDir.RISK} or {WorkDir.MEASURED} (run `debris-twin measure` first)")
    cloud = read_ply(source)
    rows = read_table_for(work.debris_table, cloud.meta, source)  # before anything is written
    las_path = Path(las) if las is not None else work.site_cloud
    geojson_path = Path(geojson) if geojson is not None else work.objects_geojson
    summary = write_las(las_path, cloud, classes, str(source))
    n = write_geojson(geojson_path, rows, cloud, str(source))
    return Exported(las_path, summary["points"], summary["epsg"], geojson_path, n)
