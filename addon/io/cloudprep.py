"""Turn a debris-twin PointCloud into arrays ready for Blender attributes; numpy only, no bpy. A LAS/LAZ
cloud (a debris-twin export, or any LAS with classes) becomes the same PointCloud first (read_las).

Blender stores positions and float attributes as float32 and integers as int32. Every PLY property
maps to the narrowest Blender type that holds its values exactly; where none does (float64 other
than x, y, z, or uint32 above 2**31 - 1) the value is rounded and the import says so.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.geo.crs import US_SURVEY_FOOT_M, WGS84_GEOGRAPHIC
from ...core.io.plyio import GeoOrigin, PointCloud, make_points
from ...core.io.tables import ClassTable
from . import scales

# Names Blender gives a meaning of its own on meshes; a PLY property with one of these is renamed.
RESERVED = {
    "position", "id", "radius", "normal", "material_index", "sharp_face", "sharp_edge",
    "crease_vert", "crease_edge", "uv_seam", "bevel_weight_vert", "bevel_weight_edge",
}  # fmt: skip
RENAME_PREFIX = "ply_"
SPACING_ATTRIBUTE = "dt_spacing"
# Local coordinates farther than this from (0, 0, 0) lose millimetres in float32, so the import
# moves them near the origin and keeps the shift (as doubles) with the geographic origin.
LOCAL_LIMIT_M = 10_000.0


@dataclass
class Attribute:
    name: str  # Blender attribute name
    source: str  # PLY property name
    kind: str  # Blender attribute type: FLOAT, INT, BYTE_COLOR
    values: np.ndarray  # float32, int32, or (N, 4) float32 sRGB for BYTE_COLOR
    exact: bool = True


@dataclass
class Prepared:
    xyz: np.ndarray  # (N, 3) float32 local coordinates
    shift: tuple[float, float, float]  # added to xyz (float64) to get the file's coordinates
    attributes: list[Attribute]
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    spacing: float
    ke_min: float
    ke_max: float
    volume_max: float
    class_ids: tuple[int, ...]
    warnings: list[str] = field(default_factory=list)

    def names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.attributes)


def blender_name(source: str) -> str:
    if source in RESERVED or source.startswith("."):
        return RENAME_PREFIX + source
    return source


def _attribute(source: str, values: np.ndarray) -> Attribute | None:
    name = blender_name(source)
    kind = values.dtype.kind
    if kind == "f":
        exact = values.dtype.itemsize <= 4
        return Attribute(name, source, "FLOAT", values.astype(np.float32), exact)
    if kind in "iu":
        if values.dtype.itemsize < 4 or (values.dtype.itemsize == 4 and kind == "i"):
            return Attribute(name, source, "INT", values.astype(np.int32))
        if len(values) == 0 or (values.min() >= -(2**31) and values.max() < 2**31):
            return Attribute(name, source, "INT", values.astype(np.int32))
        return Attribute(name, source, "FLOAT", values.astype(np.float32), exact=False)
    if kind == "b":
        return Attribute(name, source, "INT", values.astype(np.int32))
    return None  # list or other properties: not per-point scalars


# A still needs about one visible point per pixel for its discs to close up; two allow for the part of the
# frame where the oblique view magnifies the near ground, and for the points hidden behind others.
# More only draws discs over discs, and Blender's memory grows with every one (a 39.5 M point cloud
# was killed for memory at 960 x 600).
RENDER_POINTS_PER_PIXEL = 2.0


def render_point_budget(resolution: tuple[int, int], per_pixel: float = RENDER_POINTS_PER_PIXEL) -> int:
    """The most points worth drawing in a still of `resolution` (width, height)."""
    return max(1, int(per_pixel * resolution[0] * resolution[1]))


def thin(cloud: PointCloud, max_points: int) -> tuple[PointCloud, float | None]:
    """At most `max_points` of the cloud, one per cube of a grid (returns the cloud and the cube's side,
    None when the cloud is kept whole). Cubes rather than every k-th point: the dense parts are thinned
    and the sparse ones kept, so what is drawn is even and a small object keeps the points it has."""
    n = len(cloud)
    if max_points <= 0 or n <= max_points:
        return cloud, None
    xyz = cloud.xyz
    xyz -= xyz.min(axis=0)
    # A drone cloud is a surface seen from above: its occupied cubes number about area / side^2. Walls,
    # piles and the surface's own noise add cubes, so the side is searched for: the finest grid within
    # the budget, to 20 % of it (each try is a sort of the whole cloud: 20 s for 39.5 M points).
    side = estimate_spacing(xyz) * math.sqrt(n / max_points)
    over = under = None  # sides known to give more, and at most, max_points cubes
    best: tuple[float, np.ndarray] | None = None
    for _ in range(12):
        _, keep = np.unique(_cube_keys(xyz, side), return_index=True)
        if len(keep) > max_points:
            over = side
        else:
            under, best = side, (side, keep)
            if len(keep) >= 0.8 * max_points:
                break
        if over is not None and under is not None:
            side = math.sqrt(over * under)
        else:
            side *= math.sqrt(len(keep) / max_points) * (1.02 if under is None else 0.98)
    if best is None:  # not reached on any cloud seen; the budget still holds
        best = (side, np.random.default_rng(0).choice(keep, max_points, replace=False))
    side, keep = best
    keep.sort()  # in file order
    return PointCloud(cloud.points[keep], cloud.geo, dict(cloud.meta)), float(side)


def _cube_keys(xyz: np.ndarray, side: float) -> np.ndarray:
    """One integer per cube of side `side` (xyz from 0 up), built a column at a time: an (N, 3) index
    array would be a gigabyte more on a 40 M point cloud."""
    key = np.zeros(len(xyz), dtype=np.int64)
    for axis in range(3):
        column = np.floor(xyz[:, axis] / side).astype(np.int64)
        key *= int(column.max()) + 1
        key += column
    return key


def estimate_spacing(xyz: np.ndarray) -> float:
    """Typical distance between neighbouring points, from the area the cloud covers seen from above.

    A grid twice as coarse as the even spread marks the occupied footprint; the spacing is what
    that footprint gives each point. Good for drone clouds, which are surfaces seen from above.
    """
    n = len(xyz)
    if n < 2:
        return 0.05
    lo = xyz[:, :2].min(axis=0)
    extent = xyz[:, :2].max(axis=0) - lo
    area = float(max(extent[0], 1e-6) * max(extent[1], 1e-6))
    cell = 2.0 * math.sqrt(area / n)
    if cell <= 0 or not math.isfinite(cell):
        return 0.05
    ij = np.floor((xyz[:, :2] - lo) / cell).astype(np.int64)
    cells = np.unique(ij[:, 0] * (int(ij[:, 1].max()) + 1) + ij[:, 1])
    occupied = len(cells) * cell * cell
    return float(max(math.sqrt(occupied / n), 1e-4))


def local_spacing(xyz: np.ndarray, typical: float) -> np.ndarray:
    """Per-point spacing from how many points share its voxel (three typical spacings wide).

    A surface crossing a voxel of side c holds about (c / s)^2 points at spacing s, whether it is
    ground seen from above or a wall, so dense and sparse parts each get discs that just close up.
    """
    cell = 3.0 * typical
    ijk = np.floor((xyz - xyz.min(axis=0)) / cell).astype(np.int64)
    dims = ijk.max(axis=0) + 1
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    spacing = cell / np.sqrt(counts[inverse].astype(np.float64))
    return np.clip(spacing, 0.25 * typical, 4.0 * typical).astype(np.float32)


def prepare(cloud: PointCloud, where: str, classes: ClassTable) -> Prepared:
    """Check the cloud and convert its properties. Raises InputError naming `where` on bad input."""
    points = cloud.points
    names = cloud.names
    if "class" not in names:
        have = ", ".join(names)
        raise InputError(
            f"{where}: no per-point 'class' property (has {have}); "
            "import a labelled, measured or risk PLY (debris-twin project/measure/risk)"
        )
    if points.dtype["class"].kind not in "iu":
        raise InputError(f"{where}: property 'class' must be an integer type, got {points.dtype['class']}")
    if len(points) == 0:
        raise InputError(f"{where}: the cloud has no points")
    xyz64 = cloud.xyz
    if not np.isfinite(xyz64).all():
        bad = int((~np.isfinite(xyz64).all(axis=1)).sum())
        raise InputError(f"{where}: {bad} points have non-finite x, y or z")
    warnings: list[str] = []
    shift = np.zeros(3)
    centre = (xyz64.min(axis=0) + xyz64.max(axis=0)) / 2
    if np.abs(centre).max() > LOCAL_LIMIT_M:
        shift = np.round(centre)
        warnings.append(
            f"coordinates are {np.abs(centre).max():.0f} m from the local origin; moved by "
            f"{shift.tolist()} m (kept in the object's dt_local_shift) to stay precise in float32"
        )
    xyz = (xyz64 - shift).astype(np.float32)

    cls = np.asarray(points["class"])
    if cls.min() < 0 or cls.max() > 255:
        raise InputError(f"{where}: class ids must be 0..255, found {int(cls.min())}..{int(cls.max())}")
    class_ids = tuple(int(c) for c in np.unique(cls))
    unknown = [c for c in class_ids if c not in set(classes.ids.tolist())]
    if unknown:
        warnings.append(f"class ids {unknown} are not in {classes.source}; drawn magenta")

    attributes: list[Attribute] = []
    for source in names:
        if source in ("x", "y", "z"):
            continue
        values = np.asarray(points[source])
        if values.ndim != 1:
            warnings.append(f"property '{source}' is not one number per point; skipped")
            continue
        for check in scales.KE_FIELDS + ("volume", "confidence"):
            if source == check and values.dtype.kind == "f" and not np.isfinite(values).all():
                raise InputError(f"{where}: property '{source}' has non-finite values")
        attr = _attribute(source, values)
        if attr is None:
            warnings.append(f"property '{source}' ({values.dtype}) has no Blender attribute type; skipped")
            continue
        if attr.name != source:
            warnings.append(f"property '{source}' is a Blender built-in name; imported as '{attr.name}'")
        if not attr.exact:
            warnings.append(f"property '{source}' ({values.dtype}) is rounded to float32")
        attributes.append(attr)

    lut = classes.color_lut().astype(np.float32) / 255.0
    rgba = np.ones((len(points), 4), dtype=np.float32)
    rgba[:, :3] = lut[cls.astype(np.int64)]
    attributes.append(Attribute("dt_class_color", "class", "BYTE_COLOR", rgba))

    spacing = estimate_spacing(xyz)
    attributes.append(Attribute(SPACING_ATTRIBUTE, "(derived)", "FLOAT", local_spacing(xyz, spacing)))

    ke_min, ke_max = scales.ke_range(points)
    # Frame the site, not the stray points a stereo reconstruction scatters around it: the box holds
    # 99 % of the points on each axis plus a small margin, and every debris point.
    low, high = np.percentile(xyz, [0.5, 99.5], axis=0)
    pad = 0.01 * (high - low)
    low, high = low - pad, high + pad
    if "class" in names:
        debris = xyz[np.asarray(points["class"]) > 0]
        if len(debris):
            low, high = np.minimum(low, debris.min(axis=0)), np.maximum(high, debris.max(axis=0))
    volume_max = scales.nice_max(float(points["volume"].max())) if "volume" in names else 1.0
    return Prepared(
        xyz=xyz,
        shift=(float(shift[0]), float(shift[1]), float(shift[2])),
        attributes=attributes,
        bbox_min=tuple(float(v) for v in low),  # type: ignore[arg-type]
        bbox_max=tuple(float(v) for v in high),  # type: ignore[arg-type]
        spacing=spacing,
        ke_min=ke_min,
        ke_max=ke_max,
        volume_max=volume_max,
        class_ids=class_ids,
        warnings=warnings,
    )


def missing_for_mode(names: tuple[str, ...] | list[str], mode: str) -> list[str]:
    """The per-point properties a colouring mode needs that a cloud lacks."""
    return [n for n in scales.MODE_NEEDS[mode] if n not in names]


# --- LAS and LAZ ----------------------------------------------------------------------------------
#
# A debris-twin export (stages/export.py) holds the class as its ASPRS code (ground 2, other background 1,
# a debris class at the table's asprs_code), and instance, confidence, volume, ke_cat1..5 and n_views as
# extra bytes: read back, they are the PLY's properties, values and types. Blender's Python has no
# pyproj, so the CRS is read from the file's WKT (or GeoTIFF keys) here, without it: the horizontal EPSG
# code and the units, which is all the local frame needs (GeoOrigin.of_crs's origin, as lasio.py gives).

LAS_SUFFIXES = (".las", ".laz")
_GEOKEY_PROJECTED, _GEOKEY_GEOGRAPHIC, _GEOKEY_LINEAR_UNIT = 3072, 2048, 3076
_GEOKEY_VERTICAL, _GEOKEY_VERTICAL_UNIT = 4096, 4099
_GEOTIFF_UNITS_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0}  # metre, foot, US survey foot


def is_las(path: str | os.PathLike[str]) -> bool:
    return Path(path).suffix.lower() in LAS_SUFFIXES


@dataclass
class _Wkt:
    keyword: str
    args: list  # str (quoted or bare) and _Wkt nodes

    def children(self, *keywords: str) -> list[_Wkt]:
        return [a for a in self.args if isinstance(a, _Wkt) and a.keyword in keywords]

    def epsg(self) -> int | None:
        for node in self.children("AUTHORITY", "ID"):
            if len(node.args) >= 2 and str(node.args[0]).upper() == "EPSG":
                try:
                    return int(float(node.args[1]))
                except ValueError:
                    return None
        return None

    def unit_m(self) -> float | None:
        """Metres per unit of this CRS's axes: its own UNIT / LENGTHUNIT (WKT1, WKT2 with one for all
        axes), else its first axis's (WKT2)."""
        for node in self.children("UNIT", "LENGTHUNIT") or [u for a in self.children("AXIS")
                                                              for u in a.children("UNIT", "LENGTHUNIT")]:
            try:
                factor = float(node.args[1])
            except (IndexError, ValueError):
                continue
            return US_SURVEY_FOOT_M if math.isclose(factor, US_SURVEY_FOOT_M, rel_tol=1e-12) else factor
        return None


_WKT_TOKEN = re.compile(r'\s*(?:("(?:[^"]|"")*")|([\[(])|([\])])|(,)|([^\s\[\]()",]+))')


def _parse_wkt(text: str) -> _Wkt:
    """WKT1 or WKT2 as a tree of keyword[args]; ValueError when it is not one."""
    tokens = []
    pos = 0
    text = text.strip("\0 \n\r\t")
    while pos < len(text):
        m = _WKT_TOKEN.match(text, pos)
        if not m or m.end() == pos:
            if text[pos:].strip() == "":
                break
            raise ValueError(f"unexpected {text[pos:pos + 10]!r}")
        pos = m.end()
        quoted, opening, closing, comma, word = m.groups()
        tokens.append(("s", quoted[1:-1].replace('""', '"')) if quoted else ("[", None) if opening else
                      ("]", None) if closing else (",", None) if comma else ("w", word))  # fmt: skip
    index = 0

    def node() -> _Wkt:
        nonlocal index
        kind, keyword = tokens[index]
        if kind != "w" or index + 1 >= len(tokens) or tokens[index + 1][0] != "[":
            raise ValueError("a WKT node is a keyword and its bracketed arguments")
        index += 2
        args: list = []
        while index < len(tokens) and tokens[index][0] != "]":
            kind, value = tokens[index]
            if kind == ",":
                index += 1
            elif kind == "w" and index + 1 < len(tokens) and tokens[index + 1][0] == "[":
                args.append(node())
            else:
                args.append(value)
                index += 1
        if index >= len(tokens):
            raise ValueError("unbalanced brackets")
        index += 1
        return _Wkt(keyword.upper(), args)

    return node()


@dataclass(frozen=True)
class LasCrs:
    """What the local frame needs of a LAS file's CRS, read without pyproj."""

    horizontal_epsg: int | None
    vertical_epsg: int | None
    geographic: bool
    unit_m: float  # metres per horizontal unit (1 for a geographic CRS's heights in metres)
    vertical_unit_m: float
    text: str | None  # the CRS as GeoOrigin.crs keeps it where "epsg" does not say it all
    name: str


_PROJECTED = ("PROJCS", "PROJCRS", "PROJECTEDCRS")
_GEOGRAPHIC = ("GEOGCS", "GEOGCRS", "GEOGRAPHICCRS", "GEODCRS", "GEODETICCRS")
_VERTICAL = ("VERT_CS", "VERTCRS", "VERTICALCRS")
_COMPOUND = ("COMPD_CS", "COMPOUNDCRS")


def _las_vlrs(las: object) -> list:
    header = las.header  # type: ignore[attr-defined]
    return list(header.vlrs or []) + list(getattr(header, "evlrs", None) or [])


def crs_of_wkt(wkt: str) -> LasCrs | None:
    """The horizontal code, kind and units of a WKT1/WKT2 CRS (compound ones too); None for a local
    (engineering) frame; ValueError for text that is no CRS."""
    root = _parse_wkt(wkt)
    parts = [p for p in root.args if isinstance(p, _Wkt)] if root.keyword in _COMPOUND else [root]
    horizontal = next((p for p in parts if p.keyword in _PROJECTED + _GEOGRAPHIC), None)
    vertical = next((p for p in parts if p.keyword in _VERTICAL), None)
    if horizontal is None:
        if root.keyword in ("LOCAL_CS", "ENGCRS", "ENGINEERINGCRS"):
            return None
        raise ValueError(f"no projected or geographic CRS in a {root.keyword}")
    geographic = horizontal.keyword in _GEOGRAPHIC
    unit = 1.0 if geographic else (horizontal.unit_m() or 1.0)
    v_unit = vertical.unit_m() if vertical is not None else None
    h_code, v_code = horizontal.epsg(), vertical.epsg() if vertical is not None else None
    if vertical is not None and h_code is not None and v_code is not None:
        text = f"EPSG:{h_code}+{v_code}"
    elif vertical is None and h_code is not None:
        text = None
    else:
        text = " ".join(wkt.strip("\0 \n\r\t").split())
    name = str(root.args[0]) if root.args and isinstance(root.args[0], str) else root.keyword
    return LasCrs(h_code, v_code, geographic, unit, v_unit or (1.0 if geographic else unit), text, name)


def las_file_crs(las: object, where: str) -> tuple[LasCrs | None, list[str]]:
    """The CRS a laspy LasData names (WKT VLR first, as lasio.py reads it, else GeoTIFF keys), and warnings."""
    for vlr in _las_vlrs(las):
        wkt = getattr(vlr, "string", None)
        if isinstance(wkt, bytes):
            wkt = wkt.decode("utf-8", errors="ignore")
        if isinstance(wkt, str) and wkt.strip("\0 \n"):
            try:
                return crs_of_wkt(wkt), []
            except (ValueError, IndexError) as exc:
                raise InputError(f"{where}: unreadable WKT coordinate system ({exc})") from None
    for vlr in _las_vlrs(las):
        keys = getattr(vlr, "geo_keys", None)
        if not keys:
            continue
        found = {k.id: k.value_offset for k in keys if k.tiff_tag_location == 0}
        codes = [found.get(key) for key in (_GEOKEY_PROJECTED, _GEOKEY_GEOGRAPHIC)]
        code = next((int(c) for c in codes if c is not None and 1024 <= c <= 32766), None)
        if code is None:
            continue
        geographic = found.get(_GEOKEY_PROJECTED) != code
        vertical = found.get(_GEOKEY_VERTICAL)
        vertical = int(vertical) if vertical is not None and 1024 <= vertical <= 32766 else None
        warnings = []
        unit = 1.0 if geographic else _GEOTIFF_UNITS_M.get(found.get(_GEOKEY_LINEAR_UNIT, -1))
        if unit is None:
            unit = 1.0
            warnings.append(f"the file names EPSG:{code} by GeoTIFF keys without its unit: coordinates taken as "
                            "metres")  # fmt: skip
        v_unit = _GEOTIFF_UNITS_M.get(found.get(_GEOKEY_VERTICAL_UNIT, -1), 1.0 if geographic else unit)
        text = f"EPSG:{code}+{vertical}" if vertical is not None else None
        return LasCrs(code, vertical, geographic, unit, v_unit, text, f"EPSG:{code}"), warnings
    return None, []


def _las_origin(xyz: np.ndarray, crs: LasCrs | None, where: str) -> tuple[np.ndarray, GeoOrigin | None, list[str]]:
    """Local metres and the origin that places them, as lasio.las_to_cloud gives them: around a round offset
    in the CRS's units for a projected CRS, east-north-up about a WGS84 origin for a geographic one."""
    if crs is None:
        return xyz, None, []
    if not crs.geographic:
        offset = np.round(xyz.mean(axis=0))
        scale = np.array([crs.unit_m, crs.unit_m, crs.vertical_unit_m])
        geo = GeoOrigin(epsg=crs.horizontal_epsg, offset=tuple(float(v) for v in offset), crs=crs.text)
        if crs.horizontal_epsg is None and crs.text is None:
            geo = None
        return (xyz - offset) * scale, geo, []
    from ...core.geo.georef import LocalFrame

    lon, lat, h = xyz[:, 0], xyz[:, 1], xyz[:, 2] * crs.vertical_unit_m
    if not (np.abs(lat) <= 90).all() or not (np.abs(lon) <= 360).all():
        raise InputError(f"{where}: {crs.name} is geographic, but the coordinates are not longitudes and latitudes")
    frame = LocalFrame.around(lat, lon, h)
    warnings = []
    if crs.horizontal_epsg != WGS84_GEOGRAPHIC:
        warnings.append(f"{crs.name} is placed as WGS 84 longitude and latitude, without a datum shift (under 2 m "
                        "for NAD83): the add-on has no pyproj")  # fmt: skip
    return frame.enu_from_geodetic(lat, lon, h), frame.geo_origin, warnings


def read_las(path: str | os.PathLike[str], classes: ClassTable) -> tuple[PointCloud, list[str]]:
    """A LAS/LAZ cloud as the PointCloud its debris-twin PLY is: class from the classification (the class
    table's asprs_code; ground and every other code: background), the extra dimensions under their names,
    colour in 8 bits, local metres with the origin; and warnings. InputError naming the file."""
    path = Path(path)
    where = str(path)
    try:
        import laspy
    except ImportError:
        raise InputError(f"{where}: reading LAS/LAZ needs the laspy package, which the extension's wheels "
                         "install (reinstall the extension)") from None  # fmt: skip
    if path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        raise InputError(f"{where}: LAZ needs the lazrs package, which the extension bundles only for Linux x64, "
                         "macOS and Windows x64 on Python 3.11 and 3.13; decompress it to LAS first (pdal "
                         "translate in.laz out.las) or import the PLY")  # fmt: skip
    if not path.is_file():
        raise InputError(f"{where}: no such file")
    try:
        las = laspy.read(where)
    except Exception as exc:  # laspy raises its own errors and plain ones for broken or compressed files
        raise InputError(f"{where}: unreadable LAS/LAZ ({type(exc).__name__}: {exc})") from None
    if len(las.points) == 0:
        raise InputError(f"{where}: the cloud has no points")
    crs, warnings = las_file_crs(las, where)
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]).astype(np.float64)
    local, geo, placed = _las_origin(xyz, crs, where)
    warnings += placed
    names = set(las.point_format.dimension_names)
    fields: dict[str, np.ndarray] = {}
    if {"red", "green", "blue"} <= names:
        rgb = [np.asarray(las[c]) for c in ("red", "green", "blue")]
        shift = 8 if max(int(c.max()) for c in rgb) > 255 else 0  # 16-bit colour, or 8-bit values in it
        fields.update({c: (a >> shift).astype(np.uint8) for c, a in zip(("red", "green", "blue"), rgb, strict=True)})
    codes = np.asarray(las.classification).astype(np.int64)
    lut = np.zeros(256, np.uint8)
    for debris in classes.debris:
        lut[debris.asprs_code] = debris.id
    fields["class"] = lut[np.clip(codes, 0, 255)]
    if classes.debris and not fields["class"].any():
        listed = ", ".join(str(d.asprs_code) for d in classes.debris)
        warnings.append(f"no point has a debris class's LAS code ({listed}): every point is background")
    for name in las.point_format.extra_dimension_names:
        values = np.asarray(las[name])
        if values.ndim != 1:
            warnings.append(f"extra dimension '{name}' is not one number per point; skipped")
            continue
        fields[name] = values
    return PointCloud(make_points(local, **fields), geo, {}), warnings
