"""Score a cloud against a reference: same CRS, nearest-neighbour distances, rigid ICP.

Used by the reconstruction tests and benchmark against OpenDroneMap's cloud, and by anyone who
wants to check a twin against a survey.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from ..errors import InputError
from ..geo.georef import LocalFrame, Similarity, umeyama
from ..io.plyio import GeoOrigin

if TYPE_CHECKING:
    import pyproj


def to_epsg(
    xyz: np.ndarray, geo: GeoOrigin, epsg: int | str | pyproj.CRS, units: Literal["crs", "m"] = "crs"
) -> np.ndarray:
    """Coordinates (x, y, height) in a CRS of a cloud with origin `geo`, through pyproj (geo/crs.py).

    `epsg`: an EPSG code, anything geo/crs.parse_crs reads ("EPSG:6346+5703", WKT, PROJ) or a pyproj
    CRS; any projected or geographic one (longitude, latitude in degrees). units="crs": in the CRS's
    own units (US survey feet for EPSG:2236); units="m": x, y of a projected CRS and heights in metres,
    what distances between two clouds need. Heights go through as given (no geoid), in the target's
    vertical unit.
    """
    from ..geo import crs as C

    if isinstance(epsg, (int, str)):
        target = C.parse_crs(f"EPSG:{epsg}" if isinstance(epsg, int) else epsg, "target CRS")
    else:
        target = epsg
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    if geo.lat is not None and geo.lon is not None:
        lat, lon, h = LocalFrame.from_geo_origin(geo).geodetic_from_enu(xyz)
        out = C.from_lonlat(target, lon, lat, h)
    elif geo.offset is not None and geo.crs_text is not None:
        g = geo.to_crs(xyz)
        out = C.transform(geo.pyproj_crs(), target, g[:, 0], g[:, 1], g[:, 2])
    else:
        raise InputError("the cloud has no usable geographic origin")
    out = np.column_stack(out)
    if units == "m":
        h_unit = C.linear_unit(target)[1] if C.is_projected(target) else 1.0
        out *= np.array([h_unit, h_unit, C.vertical_unit(target)[1]])
    elif units != "crs":
        raise ValueError(f"units must be 'crs' or 'm', not {units!r}")
    return out


@dataclass
class Comparison:
    mean_offset: np.ndarray  # reference minus cloud, nearest neighbours, before any alignment
    median_before: float
    median_after: float  # after rigid ICP
    p90_after: float
    icp: Similarity
    icp_rotation_deg: float
    coverage: float  # share of reference points (in the cloud's footprint) with a cloud point within `cover_radius`


def rigid_icp(src: np.ndarray, tree: object, ref: np.ndarray, iterations: int = 30, trim: float = 0.9,
              sample: int = 100_000, seed: int = 0) -> Similarity:  # fmt: skip
    """Rigid transform taking `src` onto the reference (point-to-point ICP, worst (1 - trim) of pairs left out)."""
    rng = np.random.default_rng(seed)
    pts = src[rng.choice(len(src), min(len(src), sample), replace=False)]
    centre = pts.mean(axis=0)  # work about the centroid: large UTM coordinates make rotations ill-conditioned
    cur = pts - centre
    total = Similarity.identity()
    for _ in range(iterations):
        d, i = tree.query(cur + centre)  # type: ignore[attr-defined]
        keep = d <= np.quantile(d, trim)
        step = umeyama(cur[keep], ref[i[keep]] - centre, with_scale=False)
        cur = step.apply(cur)
        total = total.then(step)
        if np.linalg.norm(step.t) < 1e-5 and abs(np.trace(step.R) - 3) < 1e-10:
            break
    # total acts on centred points: x -> R (x - c) + t + c
    return Similarity(1.0, total.R, total.t + centre - total.R @ centre)


def compare_clouds(cloud: np.ndarray, reference: np.ndarray, cover_radius: float = 0.2) -> Comparison:
    """Distances of `cloud` to `reference` (same CRS) before and after a rigid ICP."""
    from scipy.spatial import cKDTree

    tree = cKDTree(reference)
    d0, i0 = tree.query(cloud)
    offset = (reference[i0] - cloud).mean(axis=0)
    icp = rigid_icp(cloud, tree, reference)
    moved = icp.apply(cloud)
    d1, _ = tree.query(moved)
    lo, hi = moved[:, :2].min(axis=0), moved[:, :2].max(axis=0)
    inside = np.all((reference[:, :2] >= lo) & (reference[:, :2] <= hi), axis=1)
    dc, _ = cKDTree(moved).query(reference[inside], distance_upper_bound=cover_radius)
    angle = float(np.degrees(np.arccos(np.clip((np.trace(icp.R) - 1) / 2, -1, 1))))
    return Comparison(offset, float(np.median(d0)), float(np.median(d1)), float(np.quantile(d1, 0.9)), icp, angle,
                      float(np.mean(np.isfinite(dc))) if inside.any() else 0.0)  # fmt: skip
