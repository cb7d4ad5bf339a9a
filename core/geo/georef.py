"""Georeferencing: WGS84, a local east-north-up frame in metres, UTM, and robust similarity fits.

Geodetic, ECEF and ENU are vectorised numpy with WGS84 constants, so that they also run inside
Blender's Python, which has no pyproj (the add-on imports this module through io/exif.py):
- geodetic (lat, lon in degrees, ellipsoidal height in m) <-> ECEF <-> local ENU around an origin;
- UTM (EPSG 326zz north, 327zz south) through pyproj (geo/crs.py, imported when first called);
- a similarity (scale, rotation, translation) between two point sets (Umeyama), and a robust one
  (RANSAC on minimal triples with local optimisation on the inliers) for camera centres vs GPS;
- the two sidecar formats OpenDroneMap uses, which survey people already have:

geo.txt (image positions; `--geo`):

    EPSG:4326
    DJI_0018.JPG -91.9945599 46.8426071 198.309
    # image_name geo_x geo_y [geo_z [omega phi kappa [horizontal_accuracy vertical_accuracy]]]

gcp_list.txt (ground control points; `--gcp`): the CRS line, then one line per observation of a point
in an image; a point needs observations in two or more registered images, and three or more points
are needed:

    EPSG:32615
    576700.12 5188150.40 158.20 812.5 431.0 DJI_0020.JPG gcp1
    # geo_x geo_y geo_z im_x im_y image_name [gcp_name]

The CRS line is anything geo/crs.py reads: an EPSG code (`EPSG:4326`: geo_x = longitude, geo_y =
latitude, degrees; `EPSG:32615`, `EPSG:6346` NAD83(2011) / UTM 17N, `EPSG:2236` Florida East in US
survey feet), a compound CRS (`EPSG:6346+5703`, with NAVD88 heights), `WGS84 UTM 15N`, a PROJ string
(`+proj=utm +zone=15 +ellps=GRS80`) or WKT. Projected coordinates are in the CRS's own unit and heights
in its vertical unit (the horizontal one for a projected CRS without a vertical part: feet in Florida
East): both are read into metres. Pixel coordinates have (0, 0) at the top-left
corner of the image (the centre of the first pixel is (0.5, 0.5)), in the original image's pixels.
Heights are used as given: EXIF GPS altitude is above sea level, so a few tens of metres of geoid
separation shift the whole site vertically, which does not change any volume or distance.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.plyio import GeoOrigin

if TYPE_CHECKING:
    import pyproj

WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B = WGS84_A * (1.0 - WGS84_F)
UTM_K0 = 0.9996


def ecef_from_geodetic(lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(N, 3) Earth-centred Earth-fixed metres of WGS84 latitude, longitude (degrees) and height (m)."""
    lat, lon = np.radians(np.asarray(lat, np.float64)), np.radians(np.asarray(lon, np.float64))
    h = np.asarray(h, np.float64)
    sl, cl = np.sin(lat), np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sl * sl)
    return np.stack([(n + h) * cl * np.cos(lon), (n + h) * cl * np.sin(lon), (n * (1.0 - WGS84_E2) + h) * sl], -1)


def geodetic_from_ecef(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Latitude, longitude (degrees) and height (m) of (N, 3) ECEF points (Bowring, then Newton steps)."""
    xyz = np.asarray(xyz, np.float64)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    ep2 = WGS84_E2 / (1.0 - WGS84_E2)
    theta = np.arctan2(z * WGS84_A, p * WGS84_B)
    lat = np.arctan2(z + ep2 * WGS84_B * np.sin(theta) ** 3, p - WGS84_E2 * WGS84_A * np.cos(theta) ** 3)
    for _ in range(2):  # Bowring is already at the 0.1 mm level near the surface; two steps make it exact
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    sl, cl = np.sin(lat), np.cos(lat)
    h = p * cl + z * sl - WGS84_A * WGS84_A / n  # stable at every latitude
    return np.degrees(lat), np.degrees(lon), h


@dataclass(frozen=True)
class LocalFrame:
    """East-north-up metres on the tangent plane at a WGS84 origin (what every output uses)."""

    lat: float
    lon: float
    alt: float

    @property
    def rotation(self) -> np.ndarray:
        """Rows: east, north, up unit vectors in ECEF."""
        la, lo = np.radians(self.lat), np.radians(self.lon)
        sla, cla, slo, clo = np.sin(la), np.cos(la), np.sin(lo), np.cos(lo)
        return np.array([[-slo, clo, 0.0], [-sla * clo, -sla * slo, cla], [cla * clo, cla * slo, sla]])

    @property
    def ecef_origin(self) -> np.ndarray:
        return ecef_from_geodetic(np.array([self.lat]), np.array([self.lon]), np.array([self.alt]))[0]

    def enu_from_geodetic(self, lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> np.ndarray:
        return (ecef_from_geodetic(lat, lon, h) - self.ecef_origin) @ self.rotation.T

    def geodetic_from_enu(self, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return geodetic_from_ecef(np.asarray(enu, np.float64) @ self.rotation + self.ecef_origin)

    @property
    def geo_origin(self) -> GeoOrigin:
        return GeoOrigin(lat=self.lat, lon=self.lon, alt=self.alt)

    @classmethod
    def from_geo_origin(cls, geo: GeoOrigin) -> LocalFrame:
        if geo.lat is None or geo.lon is None:
            raise InputError("the geographic origin has no latitude/longitude (an EPSG offset origin)")
        return cls(float(geo.lat), float(geo.lon), float(geo.alt or 0.0))

    @classmethod
    def around(cls, lat: np.ndarray, lon: np.ndarray, h: np.ndarray) -> LocalFrame:
        """An origin at the centroid of the positions, rounded (1e-6 deg, 1 m) so that it reads well."""
        c = ecef_from_geodetic(lat, lon, h).mean(axis=0)
        la, lo, hh = geodetic_from_ecef(c[None])
        return cls(round(float(la[0]), 6), round(float(lo[0]), 6), float(np.round(hh[0])))


# --- UTM (through pyproj: geo/crs.py) -------------------------------------------------------


def utm_from_geodetic(lat: np.ndarray, lon: np.ndarray, zone: int, south: bool) -> tuple[np.ndarray, np.ndarray]:
    """Easting and northing (m) in a given WGS84 UTM zone (PROJ's transverse Mercator, via geo/crs.py)."""
    from .crs import from_lonlat, utm_epsg

    return from_lonlat(utm_epsg(zone, south), lon, lat)


def geodetic_from_utm(
    easting: np.ndarray, northing: np.ndarray, zone: int, south: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Latitude and longitude (degrees) of WGS84 UTM coordinates (via geo/crs.py)."""
    from .crs import to_lonlat, utm_epsg

    lon, lat = to_lonlat(utm_epsg(zone, south), easting, northing)
    return lat, lon


# --- Coordinate reference systems of the sidecar files -----------------------------------------


@dataclass(frozen=True)
class Crs:
    """The CRS of a sidecar file (any that geo/crs.py reads), with what the readers need of it.

    `epsg`: the code of its horizontal part where it has one (6346 of EPSG:6346+5703), else None;
    `definition`: text geo/crs.parse_crs reads back into the same CRS. Crs(32615) still means
    EPSG:32615.
    """

    epsg: int | None
    definition: str = ""
    _crs: pyproj.CRS | None = field(default=None, compare=False, repr=False)

    @property
    def pyproj_crs(self) -> pyproj.CRS:
        if self._crs is not None:
            return self._crs
        from .crs import parse_crs as parse

        return parse(self.definition or f"EPSG:{self.epsg}", "CRS")

    @property
    def utm(self) -> tuple[int, bool] | None:
        """(zone, south) where the horizontal part is WGS 84 / UTM, else None."""
        from .crs import wgs84_utm_zone

        return wgs84_utm_zone(self.pyproj_crs)

    def geodetic(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 (lat, lon) of coordinates in this CRS (x = lon or easting, y = lat or northing, in the
        CRS's units); NaN where PROJ cannot convert a point."""
        from .crs import to_lonlat

        lon, lat = to_lonlat(self.pyproj_crs, x, y)
        return lat, lon

    def geodetic_height(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """WGS84 (lat, lon) and the heights in metres (as given otherwise: no geoid) of coordinates in
        this CRS, heights in its vertical unit."""
        from .crs import to_lonlat

        lon, lat, h = to_lonlat(self.pyproj_crs, x, y, z)
        return lat, lon, h


_CRS_FORMS = ("EPSG:4326, EPSG:32617, EPSG:6346, EPSG:2236, EPSG:6346+5703, 'WGS84 UTM 17N', a PROJ string "
              "or WKT")  # fmt: skip


def parse_crs(text: str, where: str) -> Crs:
    """The CRS line of an OpenDroneMap sidecar file, through geo/crs.py (pyproj, imported now)."""
    from . import crs as C

    try:
        pcrs = C.parse_crs(text, where)
    except InputError as exc:
        detail = str(exc).removeprefix(f"{where}: ")
        raise InputError(f"{where}: first line must name the CRS ({_CRS_FORMS}): {detail}") from None
    h_code = equivalent_epsg(C.horizontal_crs(pcrs))
    code = equivalent_epsg(pcrs)
    if code is not None and not pcrs.is_compound:
        definition = f"EPSG:{code}"
    else:
        definition = pcrs.to_wkt("WKT2_2019", pretty=False)
    return Crs(h_code, definition, pcrs)


def equivalent_epsg(crs: pyproj.CRS) -> int | None:
    """The EPSG code of a CRS, also of one given without it ("+proj=utm +zone=15 +datum=WGS84" is
    EPSG:32615): the first EPSG CRS that PROJ finds like it and that is the same CRS in every parameter
    (datum, ellipsoid, projection, units; axis order aside). "+proj=utm +zone=17 +ellps=GRS80" has
    none: NAD83 / UTM 17N is on GRS80 too, but names a datum the string does not."""
    from .crs import epsg_code

    exact = epsg_code(crs)
    if exact is not None:
        return exact
    import pyproj as _pyproj

    for match in crs.list_authority(min_confidence=70):
        if match.auth_name == "EPSG" and match.code.isdigit():
            candidate = _pyproj.CRS.from_epsg(int(match.code))
            if candidate.equals(crs, ignore_axis_order=True):
                return int(match.code)
    return None


@dataclass(frozen=True)
class GeoPosition:
    lat: float
    lon: float
    alt: float | None


def _data_lines(path: Path) -> tuple[str, list[tuple[int, list[str]]]]:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable ({exc})") from None
    lines = [(i, ln.split("#", 1)[0].strip()) for i, ln in enumerate(text.splitlines(), start=1)]
    lines = [(i, ln) for i, ln in lines if ln]
    if not lines:
        raise InputError(f"{path}: empty file")
    return lines[0][1], [(i, ln.split()) for i, ln in lines[1:]]


def read_geo_txt(path: str | os.PathLike[str]) -> dict[str, GeoPosition]:
    """Image positions from an OpenDroneMap geo.txt, by image name."""
    path = Path(path)
    header, rows = _data_lines(path)
    crs = parse_crs(header, str(path))
    names, xs, ys, zs = [], [], [], []
    for line_no, words in rows:
        if len(words) < 3:
            raise InputError(f"{path}:{line_no}: expected 'image_name geo_x geo_y [geo_z ...]'")
        try:
            x, y = float(words[1]), float(words[2])
            z = float(words[3]) if len(words) > 3 else np.nan
        except ValueError:
            raise InputError(f"{path}:{line_no}: coordinates must be numbers, got {' '.join(words[1:4])!r}") from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise InputError(f"{path}:{line_no}: non-finite coordinates")
        names.append(words[0])
        xs.append(x)
        ys.append(y)
        zs.append(z)
    if not names:
        raise InputError(f"{path}: no image positions after the CRS line")
    lat, lon, h = crs.geodetic_height(np.array(xs), np.array(ys), np.array(zs))
    _check_converted(path, names, lat, lon)
    return {
        n: GeoPosition(float(a), float(o), None if np.isnan(z) else float(z))
        for n, a, o, z in zip(names, lat, lon, h, strict=True)
    }


def _check_converted(path: Path, names: list[str], lat: np.ndarray, lon: np.ndarray) -> None:
    failed = ~(np.isfinite(lat) & np.isfinite(lon))
    if failed.any():
        raise InputError(f"{path}: {int(failed.sum())} position(s) cannot be converted from the file's CRS to "
                         f"WGS84 (first: {names[int(np.argmax(failed))]}); is the CRS line right?")  # fmt: skip
    if np.any(np.abs(lat) > 90) or np.any(np.abs(lon) > 180):
        raise InputError(f"{path}: latitude/longitude out of range (is the CRS line right? x is the longitude)")


@dataclass(frozen=True)
class GcpObservation:
    name: str
    lat: float
    lon: float
    alt: float
    image: str
    x: float
    y: float


def read_gcp_file(path: str | os.PathLike[str]) -> list[GcpObservation]:
    """Ground control point observations from an OpenDroneMap gcp_list.txt."""
    path = Path(path)
    header, rows = _data_lines(path)
    crs = parse_crs(header, str(path))
    raw = []
    for line_no, words in rows:
        if len(words) < 6:
            raise InputError(f"{path}:{line_no}: expected 'geo_x geo_y geo_z im_x im_y image_name [gcp_name]'")
        try:
            vals = [float(w) for w in words[:5]]
        except ValueError:
            raise InputError(f"{path}:{line_no}: the first five fields must be numbers") from None
        if not np.isfinite(vals).all():
            raise InputError(f"{path}:{line_no}: non-finite value")
        # Without a name, observations of one point are recognised by identical coordinates.
        name = words[6] if len(words) > 6 else f"{words[0]},{words[1]},{words[2]}"
        raw.append((name, vals, words[5]))
    if not raw:
        raise InputError(f"{path}: no control point observations after the CRS line")
    lat, lon, h = crs.geodetic_height(*(np.array([v[k] for _, v, _ in raw]) for k in range(3)))
    _check_converted(path, [f"{image} {name}" for name, _, image in raw], lat, lon)
    return [
        GcpObservation(name, float(la), float(lo), float(hh), image, v[3], v[4])
        for (name, v, image), la, lo, hh in zip(raw, lat, lon, h, strict=True)
    ]


# --- Similarity transforms --------------------------------------------------------------------


@dataclass(frozen=True)
class Similarity:
    """x_new = scale * R @ x_old + t."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    @classmethod
    def identity(cls) -> Similarity:
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, xyz: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(xyz, np.float64) @ self.R.T + self.t

    def then(self, other: Similarity) -> Similarity:
        """other after self."""
        return Similarity(other.scale * self.scale, other.R @ self.R, other.scale * other.R @ self.t + other.t)

    def inverse(self) -> Similarity:
        Rt = self.R.T
        return Similarity(1.0 / self.scale, Rt, -(Rt @ self.t) / self.scale)

    def close_to(self, other: Similarity) -> bool:
        """The same transform up to float rounding (as written to and read back from JSON)."""
        return bool(np.isclose(self.scale, other.scale, rtol=1e-12, atol=0.0) and np.allclose(self.R, other.R, rtol=0,
                    atol=1e-12) and np.allclose(self.t, other.t, rtol=1e-12, atol=1e-9))  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> Similarity:
        return cls(float(d["scale"]), np.asarray(d["rotation"], np.float64).reshape(3, 3),
                   np.asarray(d["translation"], np.float64).reshape(3))  # fmt: skip

    def to_pycolmap(self):  # noqa: ANN201 (pycolmap is imported lazily)
        import pycolmap

        return pycolmap.Sim3d(self.scale, pycolmap.Rotation3d(self.R), self.t.reshape(3, 1))

    def to_dict(self) -> dict:
        return {"scale": self.scale, "rotation": self.R.tolist(), "translation": self.t.tolist()}


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity taking src (N, 3) onto dst (N, 3) (Umeyama 1991)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    s = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2] = -1.0
    R = u @ np.diag(s) @ vt
    var = (a * a).sum() / len(src)
    scale = float((d * s).sum() / var) if with_scale and var > 0 else 1.0
    return Similarity(scale, R, md - scale * R @ ms)


def ground_sample(georef: dict) -> tuple[float, int] | None:
    """(m of ground per photo pixel, photo long side in px) from the "georef" part of a
    reconstruction.json; None when the reconstruction is not metric or states no figure."""
    gsd = georef.get("gsd") or {}
    if georef.get("unscaled") or not gsd.get("per_pixel") or not gsd.get("image_size"):
        return None
    return float(gsd["per_pixel"]), int(gsd["image_size"])


def scale_sigma(dst: np.ndarray, residuals: np.ndarray) -> float | None:
    """Relative standard deviation of a fitted similarity's scale (0.01: 1 %), from its residuals.

    With the positions' noise isotropic, sigma per axis, and the model side exact, least squares
    gives var(s) / s^2 = sigma^2 / sum |dst_i - mean|^2; sigma comes from the residuals with the
    7 parameters of the similarity taken off the 3 N degrees of freedom. Volumes scale with s^3, so
    their share of this error is three times it. None when there are too few positions to tell.
    """
    dst = np.asarray(dst, np.float64)
    r = np.asarray(residuals, np.float64)
    dof = 3 * len(dst) - 7
    spread = float(((dst - dst.mean(axis=0)) ** 2).sum())
    if dof <= 0 or spread <= 0:
        return None
    sigma = np.sqrt(float((r * r).sum()) / dof)
    return float(sigma / np.sqrt(spread))


def _planarity(points: np.ndarray) -> np.ndarray:
    """Singular values of the centred points, largest first."""
    return np.linalg.svd(points - points.mean(axis=0), compute_uv=False)


def ransac_similarity(
    src: np.ndarray, dst: np.ndarray, threshold: float, iterations: int = 2000, seed: int = 0
) -> tuple[Similarity, np.ndarray]:
    """A similarity from src onto dst robust to outliers (bad GPS fixes), and the inlier mask.

    Minimal samples of three non-collinear pairs; the model with most inliers (ties: lowest squared
    error) is refined on its inliers until the inlier set stops changing (LO-RANSAC).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    n = len(src)
    if n < 3:
        raise InputError(f"a similarity needs at least 3 positions, got {n}")
    rng = np.random.default_rng(seed)
    thr2 = threshold * threshold
    if n <= 12:
        from itertools import combinations

        samples = np.array(list(combinations(range(n), 3)))
    else:
        samples = np.array([rng.choice(n, 3, replace=False) for _ in range(iterations)])
    best_key, best_mask = None, None
    for idx in samples:
        sv = _planarity(dst[idx])
        if sv[1] < 1e-3 * max(sv[0], 1e-12):
            continue  # collinear triple: rotation about the line is undetermined
        sim = umeyama(src[idx], dst[idx])
        r2 = ((sim.apply(src) - dst) ** 2).sum(axis=1)
        mask = r2 < thr2
        key = (int(mask.sum()), -float(np.minimum(r2, thr2).sum()))
        if best_key is None or key > best_key:
            best_key, best_mask = key, mask
    if best_mask is None or best_mask.sum() < 3:
        raise InputError(
            "positions are collinear or agree with no similarity (all on one line, or no three within "
            f"{threshold:g} m of a common fit)"
        )
    mask = best_mask
    for _ in range(20):
        sim = umeyama(src[mask], dst[mask])
        r2 = ((sim.apply(src) - dst) ** 2).sum(axis=1)
        new = r2 < thr2
        if new.sum() < 3 or np.array_equal(new, mask):
            break
        mask = new
    return umeyama(src[mask], dst[mask]), mask


def is_collinear(points: np.ndarray, tol: float = 0.02) -> bool:
    """True when the points spread along one line only (a single flight line)."""
    sv = _planarity(np.asarray(points, np.float64))
    return bool(sv[1] < tol * max(sv[0], 1e-12))


def triangulate_rays(centers: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares point nearest to all rays (centres (N, 3), directions (N, 3)), and the largest
    angle between two of the rays in degrees (a small one means a poorly determined point)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = proj.sum(axis=0)
    b = np.einsum("nij,nj->i", proj, centers)
    point = np.linalg.lstsq(A, b, rcond=None)[0]
    cosines = np.clip(d @ d.T, -1.0, 1.0)
    return point, float(np.degrees(np.arccos(cosines.min())))
