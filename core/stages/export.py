"""Exports for the tools people already use: LAS/LAZ (PDAL, QGIS, CloudCompare) and GeoJSON (web maps).

LAS 1.4, point format 7 (RGB), coordinates in the output CRS and its units (`--crs`: any projected CRS
geo/crs.py reads; EPSG:2236 writes US survey feet), its WKT1 in the header. The default output CRS is
the one debris.csv's easting and northing are in, which measure chose the same way: the projected CRS
the cloud came in, else the WGS84 UTM zone of its origin. Classification: ASPRS 2 ground, 1 other
background, debris classes at the table's `asprs_code` (user-definable codes 64 and up by default).
Extra bytes: instance, confidence, volume and ke_cat1..ke_cat5 where the cloud has them.
GeoJSON (RFC 7946): one polygon per debris object (the convex hull of its points in plan) in WGS84
lon/lat whatever the output CRS, with debris.csv's columns (class, volume, mass, energy per category,
flight speed, latitude and longitude, easting and northing in the output CRS) as properties.

Here too, for measure and risk: where local metres land, in WGS84 and in the output CRS, for both forms
of origin (a projected CRS with an offset, or a lat/lon/alt east-north-up origin; io/plyio.py).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..geo.georef import LocalFrame
from ..io.atomic import atomic_write
from ..io.debris_table import read_table_for
from ..io.plyio import GeoOrigin, PointCloud, read_ply
from ..io.tables import ClassTable
from ..pipeline.workdir import WorkDir

ASPRS_UNCLASSIFIED = 1
ASPRS_GROUND = 2
if TYPE_CHECKING:
    import pyproj

EXTRA_FIELDS = ("instance", "confidence", "volume", "ke_cat1", "ke_cat2", "ke_cat3", "ke_cat4", "ke_cat5", "n_views")


# --- Where local metres land: WGS84 and the output CRS --------------------------------------------

OUTPUT_CRS_FORMS = "an EPSG code (EPSG:32617, EPSG:6346, EPSG:2236, EPSG:6346+5703), WKT or a PROJ string"


def parse_output_crs(text: str, where: str = "--crs") -> pyproj.CRS:
    """The CRS a user named for the outputs, or a one-line InputError: anything geo/crs.py reads, with a
    projected horizontal part (LAS coordinates, rasters and eastings need linear units; degrees would
    step by 110 m at the LAS scale)."""
    from ..geo import crs as C

    pcrs = C.parse_crs(text, where)
    if not C.is_projected(pcrs):
        raise InputError(f"{where}: {pcrs.name} is geographic (degrees); outputs need a projected CRS: "
                         f"{OUTPUT_CRS_FORMS}")  # fmt: skip
    return pcrs


def _projected_origin(geo: GeoOrigin) -> bool:
    return geo.offset is not None and geo.crs_text is not None


def is_georeferenced(geo: GeoOrigin | None) -> bool:
    """Whether an origin places the cloud on Earth: a projected CRS with an offset, or a lat/lon origin."""
    return geo is not None and (_projected_origin(geo) or (geo.lat is not None and geo.lon is not None))


def default_output_crs(geo: GeoOrigin | None, where: str) -> pyproj.CRS:
    """The CRS outputs use when the user names none: the cloud's own projected CRS where its origin is one
    (as it came in: a UTM zone, State Plane in feet), else the WGS84 UTM zone of its lat/lon origin."""
    from ..geo import crs as C

    if geo is None:
        raise InputError(f"{where}: no geographic origin: the cloud cannot be placed on a map")
    if _projected_origin(geo):
        return geo.pyproj_crs()
    frame = _frame(geo, where)
    return C.utm_crs(frame.lon, frame.lat)


def output_crs(geo: GeoOrigin | None, crs: pyproj.CRS | str | None, where: str) -> pyproj.CRS:
    """The CRS named (a pyproj CRS, or text parse_output_crs reads), else the default one of `geo`."""
    if crs is None:
        return default_output_crs(geo, where)
    return parse_output_crs(crs) if isinstance(crs, str) else crs


def crs_name(crs: pyproj.CRS) -> str:
    """How the outputs name a CRS: "EPSG:32617", "EPSG:6346+5703", else its WKT2 on one line (the text
    GeoOrigin keeps; geo/crs.parse_crs reads it back)."""
    return str(GeoOrigin.of_crs(crs, (0.0, 0.0, 0.0)).crs_text)


def _frame(geo: GeoOrigin, where: str) -> LocalFrame:
    try:
        return LocalFrame.from_geo_origin(geo)
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None


def local_to_lonlat(geo: GeoOrigin | None, xyz: np.ndarray, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) local metres to WGS84 longitude, latitude (degrees) and height (m), for either form of origin
    (a projected CRS with an offset, or a lat/lon/alt east-north-up origin)."""
    from ..geo import crs as C

    if geo is None:
        raise InputError(f"{where}: no geographic origin: the cloud cannot be placed on a map")
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if _projected_origin(geo):
        p = geo.to_crs(xyz)
        return C.to_lonlat(geo.pyproj_crs(), p[:, 0], p[:, 1], p[:, 2])
    lat, lon, h = _frame(geo, where).geodetic_from_enu(xyz)
    return lon, lat, h


def to_lon_lat(geo: GeoOrigin | None, xy: np.ndarray, where: str) -> np.ndarray:
    """(N, 2) local metres in plan to WGS84 (lon, lat) degrees."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    lon, lat, _ = local_to_lonlat(geo, np.column_stack([xy, np.zeros(len(xy))]), where)
    return np.column_stack([lon, lat])


def to_output_crs(geo: GeoOrigin | None, xyz: np.ndarray, crs: pyproj.CRS, where: str) -> np.ndarray:
    """(N, 3) local metres to x, y, height in `crs`, in its own units (US survey feet for EPSG:2236).

    The horizontal position goes through PROJ (geo/crs.py); heights are the origin's (ellipsoidal for a
    lat/lon origin, as given for a projected one), in the CRS's vertical unit. A cloud in the same CRS
    (horizontally) is only offset and scaled; otherwise, past FAST_MIN_POINTS, a cubic fitted to the exact
    transform does it where it agrees with it (see _by_polynomial).
    """
    from ..geo import crs as C

    if geo is None:
        raise InputError(f"{where}: no geographic origin: the cloud cannot be placed on a map")
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if _projected_origin(geo):
        src = geo.pyproj_crs()

        def exact(points: np.ndarray) -> np.ndarray:
            p = geo.to_crs(points)
            return np.column_stack(C.transform(src, crs, p[:, 0], p[:, 1], p[:, 2]))

        if C.horizontal_crs(src) == C.horizontal_crs(crs):
            return exact(xyz)  # an offset and a unit: nothing to fit
    else:
        frame = _frame(geo, where)

        def exact(points: np.ndarray) -> np.ndarray:
            lat, lon, h = frame.geodetic_from_enu(points)
            return np.column_stack(C.from_lonlat(crs, lon, lat, h))

    if len(xyz) >= FAST_MIN_POINTS:
        fast = _by_polynomial(xyz, exact, FAST_TOLERANCE_M / C.linear_unit(crs)[1])
        if fast is not None:
            return fast
    return exact(xyz)


FAST_MIN_POINTS = 200_000
FAST_TOLERANCE_M = 1e-4  # a tenth of the LAS coordinate step


def _by_polynomial(xyz: np.ndarray, exact: Callable[[np.ndarray], np.ndarray], tolerance: float) -> np.ndarray | None:
    """A smooth transform of millions of points (local metres to a projected CRS) through a cubic fitted to
    the exact transform, or None.

    Over a site a few hundred metres wide the transform is smooth to far below a millimetre at third
    order (the next terms scale with (size / earth radius)^3), so a cubic fitted on a grid over the
    cloud's box reproduces it; it is used only where it agrees with the exact transform within
    `tolerance` (in the output's units) on the grid's cell centres and on sampled points of the cloud. On
    a 13 M point cloud it took 4.9 s against 12.4 s for the exact series.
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
    if not np.isfinite(reference).all():
        return None
    base = reference.mean(axis=0)  # fitted relative to it: projected values are large, their changes small
    coef, *_ = np.linalg.lstsq(monomials(grid).T, reference - base, rcond=None)
    mids = np.stack(np.meshgrid(*[a[:-1] + 0.125 for a in axes], indexing="ij"), -1).reshape(-1, 3) * half + centre
    sample = xyz[np.random.default_rng(0).choice(len(xyz), 2000, replace=False)]
    check = np.vstack([mids, sample])
    if not np.abs((coef.T @ monomials(check)).T + base - exact(check)).max() <= tolerance:
        return None
    out = np.empty_like(xyz, dtype=np.float64)
    for start in range(0, len(xyz), 1_000_000):  # a (20, N) design matrix at once would be 2 GB
        part = xyz[start : start + 1_000_000]
        out[start : start + len(part)] = (coef.T @ monomials(part)).T + base
    return out


def las_wkt(crs: pyproj.CRS) -> str:
    """The CRS as LAS 1.4 wants it in its WKT record: OGC WKT1 (GDAL's form, what PDAL, LAStools and QGIS
    read; a compound CRS as COMPD_CS), WKT2 only for a CRS that WKT1 cannot state."""
    try:
        wkt = crs.to_wkt("WKT1_GDAL")
    except Exception:  # noqa: BLE001 (pyproj's CRSError: not expressible in WKT1)
        wkt = None
    return wkt or crs.to_wkt("WKT2_2019")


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


def write_las(path: str | os.PathLike[str], cloud: PointCloud, classes: ClassTable, where: str = "cloud",
              crs: pyproj.CRS | str | None = None) -> dict:  # fmt: skip
    """LAS or LAZ (by the file's suffix) of a labelled, measured or risk cloud, in `crs` (default: see
    default_output_crs) and its units, its WKT in the header. Returns a summary."""
    import laspy

    from ..geo import crs as C

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".las", ".laz"):
        raise InputError(f"{path}: an export must end in .las or .laz")
    if not cloud.has("class"):
        raise InputError(f"{where}: vertex property 'class' is missing")
    pcrs = output_crs(cloud.geo, crs, where)
    xyz = cloud.xyz
    placed = to_output_crs(cloud.geo, xyz, pcrs, where)
    if not np.isfinite(placed).all():
        raise InputError(f"{where}: some points cannot be converted to {pcrs.name} (is the site inside its area?)")
    cls = np.asarray(cloud.points["class"]).astype(np.int64)
    codes = np.full(256, ASPRS_UNCLASSIFIED, dtype=np.uint8)
    for c in classes.debris:
        codes[c.id] = c.asprs_code
    classification = codes[cls]
    classification[ground_flags(xyz, cls)] = ASPRS_GROUND

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.offsets = np.floor(placed.min(axis=0))
    header.scales = np.array([0.001, 0.001, 0.001])  # in the CRS's units: a millimetre, or a thousandth of a foot
    extras = [name for name in EXTRA_FIELDS if cloud.has(name)]
    header.add_extra_dims([laspy.ExtraBytesParams(name=name, type=np.asarray(cloud.points[name]).dtype)
                           for name in extras])  # fmt: skip
    header.global_encoding.wkt = True
    header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(las_wkt(pcrs)))
    las = laspy.LasData(header)
    las.x, las.y, las.z = placed[:, 0], placed[:, 1], placed[:, 2]
    if all(cloud.has(c) for c in ("red", "green", "blue")):
        for c in ("red", "green", "blue"):
            las[c] = np.asarray(cloud.points[c]).astype(np.uint16) * 257  # 8 to 16 bits, 255 -> 65535
    las.classification = classification
    for name in extras:
        las[name] = np.asarray(cloud.points[name])
    with atomic_write(path, "wb") as handle:
        las.write(handle, do_compress=suffix == ".laz")
    unit, _ = C.linear_unit(pcrs)
    return {
        "points": len(cloud),
        "crs": crs_name(pcrs),
        "crs_title": pcrs.name,
        "epsg": C.epsg_code(pcrs),
        "unit": unit,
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
            elif isinstance(value, str) and key not in ("class", "labelled_as", "unclassified_reason", "crs"):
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
    crs: str  # how debris.csv names it: "EPSG:32617", "EPSG:6346+5703", WKT2
    crs_title: str  # its name: "WGS 84 / UTM zone 17N"
    unit: str  # of the LAS coordinates: "metre", "US survey foot"
    geojson: Path
    objects: int


def export_workdir(workdir: str | os.PathLike[str], classes: ClassTable, las: str | os.PathLike[str] | None = None,
                   geojson: str | os.PathLike[str] | None = None,
                   crs: pyproj.CRS | str | None = None) -> Exported:  # fmt: skip
    """The LAS/LAZ and GeoJSON of a work dir after measure (and risk): of risk.ply where there is one, else of
    measured.ply, with the table checked to belong to it before anything is written. The LAS is in `crs`
    (a pyproj CRS or text parse_output_crs reads), by default the one debris.csv's easting and northing
    are in (the cloud's default where the table names none); the GeoJSON is WGS84 whatever it is."""
    pcrs = parse_output_crs(crs) if isinstance(crs, str) else crs  # a bad --crs before anything is read
    work = WorkDir(workdir)
    source = work.risk if work.risk.is_file() else work.measured
    if not source.is_file():
        raise InputError(f"{work.root}: no {WorkDir.RISK} or {WorkDir.MEASURED} (run `debris-twin measure` first)")
    cloud = read_ply(source)
    rows = read_table_for(work.debris_table, cloud.meta, source)  # before anything is written
    if pcrs is None:
        pcrs = table_crs(rows, cloud.geo, str(work.debris_table))
    las_path = Path(las) if las is not None else work.site_cloud
    geojson_path = Path(geojson) if geojson is not None else work.objects_geojson
    summary = write_las(las_path, cloud, classes, str(source), pcrs)
    n = write_geojson(geojson_path, rows, cloud, str(source))
    return Exported(las_path, summary["points"], summary["crs"], summary["crs_title"], summary["unit"],
                    geojson_path, n)  # fmt: skip


def table_crs(rows: list[dict], geo: GeoOrigin | None, where: str) -> pyproj.CRS:
    """The CRS debris.csv's easting and northing are in (its `crs` column), else the cloud's default."""
    names = {row.get("crs") for row in rows} - {None, ""}
    if len(names) > 1:
        raise InputError(f"{where}: its rows name {len(names)} CRSs in column crs; one table has one")
    if names:
        return parse_output_crs(str(names.pop()), f"{where}: column crs")
    return default_output_crs(geo, where)
