"""Turn a debris-twin PointCloud into arrays ready for Blender attributes; numpy only, no bpy.

Blender stores positions and float attributes as float32 and integers as int32. Every PLY property
maps to the narrowest Blender type that holds its values exactly; where none does (float64 other
than x, y, z, or uint32 above 2**31 - 1) the value is rounded and the import says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ...core.errors import InputError
from ...core.io.plyio import PointCloud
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
