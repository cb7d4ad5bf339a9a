"""Import a debris-twin PLY, LAS or LAZ as a vertex-only mesh with one named attribute per PLY property
(a LAS file's class from its classification and its extra dimensions: the same attributes, io/cloudprep.py).

Arrays go in through foreach_set (no per-point Python), coordinates stay local, and the geographic
origin rides along as custom properties (Python floats in IDProperties are doubles, so nothing of
the georeference is lost to Blender's float32 geometry).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import bpy

from ..core.errors import InputError
from ..core.io import plyio, tables
from . import nodes
from .io import cloudprep, scales

SHAPE_INDEX = {"DISC": 0, "SPHERE": 1}
DEFAULT_CATEGORY = 3  # the first "major hurricane" category on the Saffir-Simpson scale


def _store_geo(obj: bpy.types.Object, geo: plyio.GeoOrigin | None) -> None:
    if geo is None:
        return
    obj["geo_origin"] = geo.to_json()
    for key in ("lat", "lon", "alt"):
        value = getattr(geo, key)
        if value is not None:
            obj[f"geo_{key}"] = float(value)
    if geo.epsg is not None:
        obj["geo_epsg"] = int(geo.epsg)
    if geo.offset is not None:
        obj["geo_offset"] = [float(v) for v in geo.offset]


def _category_speeds(categories: tuple[tables.Category, ...], source: str) -> list[float]:
    by_number = {c.number: c for c in categories}
    missing = [n for n in range(1, 6) if n not in by_number]
    if missing:
        raise InputError(f"{source}: categories {missing} are missing (the risk PLY has ke_cat1..ke_cat5)")
    return [by_number[n].lower_mps for n in range(1, 6)]


def import_cloud(
    path: str | os.PathLike[str],
    *,
    collection: bpy.types.Collection | None = None,
    shape: str = "DISC",
    radius: float = 0.0,
    classes_path: str | None = None,
    categories_path: str | None = None,
    max_points: int | None = None,
) -> tuple[bpy.types.Object, list[str]]:
    """Read a measured/risk PLY, or a LAS/LAZ (debris-twin export's or any classified one), into a new object;
    returns it and the warnings. Raises InputError.

    `max_points`: draw at most this many, one per cube of a grid (cloudprep.thin; the object's
    dt_points_in_file and dt_thinned_to_m say so). None, as for the interactive import: every point."""
    path = Path(path)
    classes = tables.load_classes(classes_path)
    read_warnings: list[str] = []
    if cloudprep.is_las(path):
        cloud, read_warnings = cloudprep.read_las(path, classes)
    else:
        cloud = plyio.read_ply(path)
    in_file = len(cloud)
    cloud, thinned_to = cloudprep.thin(cloud, max_points or 0)
    categories = tables.load_categories(categories_path)
    speeds = _category_speeds(categories, categories_path or "<built-in saffir_simpson.toml>")
    prep = cloudprep.prepare(cloud, str(path), classes)
    n = len(prep.xyz)

    mesh = bpy.data.meshes.new(path.stem)
    mesh.vertices.add(n)
    mesh.attributes["position"].data.foreach_set("vector", prep.xyz.ravel())
    for attr in prep.attributes:
        layer = mesh.attributes.new(attr.name, attr.kind, "POINT")
        if attr.kind == "BYTE_COLOR":
            layer.data.foreach_set("color_srgb", attr.values.ravel())
        else:
            layer.data.foreach_set("value", attr.values)
    mesh.update()

    obj = bpy.data.objects.new(path.stem, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    obj["dt_source"] = str(path.resolve())
    obj["dt_file"] = path.name
    obj["dt_points"] = n
    obj["dt_points_in_file"] = in_file
    if thinned_to is not None:
        obj["dt_thinned_to_m"] = thinned_to
    obj["dt_bbox_min"] = list(prep.bbox_min)
    obj["dt_bbox_max"] = list(prep.bbox_max)
    obj["dt_spacing"] = prep.spacing
    obj["dt_local_shift"] = list(prep.shift)
    obj["dt_class_ids"] = list(prep.class_ids)
    obj["dt_attributes"] = json.dumps(
        [{"name": a.name, "source": a.source, "type": a.kind, "exact": a.exact} for a in prep.attributes]
    )
    obj["dt_classes"] = json.dumps(
        [{"id": c.id, "name": c.name, "label": c.label, "color": c.color} for c in classes.classes]
    )
    obj["dt_categories"] = json.dumps(
        [{"number": c.number, "lower_mps": c.lower_mps, "mph": c.mph, "knots": c.knots} for c in categories]
    )
    obj["dt_meta"] = json.dumps(cloud.meta)
    _store_geo(obj, cloud.geo)

    names = prep.names()
    mode = "KE" if not cloudprep.missing_for_mode(names, "KE") else "CLASS"
    values: dict[str, float | int] = {
        "Mode": scales.MODE_INDEX[mode],
        "Wind speed": speeds[DEFAULT_CATEGORY - 1],
        "KE min": prep.ke_min,
        "KE max": prep.ke_max,
        "Volume max": prep.volume_max,
        "Highlight class": -1,
        "Point radius": radius,
        "Shape": SHAPE_INDEX[shape],
    }
    for k, speed in enumerate(speeds, start=1):
        values[f"Category {k} speed"] = speed
    nodes.add_modifier(obj, values)
    return obj, read_warnings + prep.warnings


def is_cloud(obj: bpy.types.Object | None) -> bool:
    return obj is not None and obj.type == "MESH" and "dt_source" in obj and nodes.MODIFIER_NAME in obj.modifiers


def attribute_names(obj: bpy.types.Object) -> list[str]:
    return [a["name"] for a in json.loads(obj.get("dt_attributes", "[]"))]


def category_of(obj: bpy.types.Object) -> int:
    """The category the modifier's wind speed falls in (1..5), as the node group computes it."""
    wind = float(nodes.get_input(obj, "Wind speed"))
    reached = sum(wind + 1e-4 > float(nodes.get_input(obj, f"Category {k} speed")) for k in range(1, 6))
    return min(max(reached, 1), 5)


def set_category(obj: bpy.types.Object, number: int) -> None:
    nodes.set_input(obj, "Wind speed", float(nodes.get_input(obj, f"Category {number} speed")))


def mode_of(obj: bpy.types.Object) -> str:
    return scales.MODES[int(nodes.get_input(obj, "Mode"))]


def require(obj: bpy.types.Object, mode: str) -> None:
    """Raise InputError naming the file if the cloud lacks what a colouring mode needs."""
    missing = cloudprep.missing_for_mode(attribute_names(obj), mode)
    if missing:
        hint = " (run `debris-twin risk` first)" if any(m.startswith("ke_cat") for m in missing) else ""
        raise InputError(
            f"{obj.get('dt_source', obj.name)}: colouring by {mode.lower()} needs per-point "
            f"{', '.join(missing)}, which the file does not have{hint}"
        )
