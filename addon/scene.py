"""Cameras, the on-screen title and legend, and the render look (world, colour management).

The title and legend are real objects parented to the camera just beyond its near clip plane,
drawn with emission materials: they are part of every Cycles or EEVEE render and of every frame of
an animation, and they show up in the viewport's camera view too. Their text and colours come from
scales.Legend, which uses the very ramp stops the point colours use.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import bpy
from mathutils import Matrix, Vector

from . import nodes
from .io import framing, scales

CAMERA_NAME = "DebrisTwin Camera"
PIVOT_NAME = "DebrisTwin Orbit"
HUD_COLLECTION = "DebrisTwin HUD"
TEXT_MATERIAL = "DebrisTwin Text"


@dataclass(frozen=True)
class HudState:
    """One title + legend. An animation has several; visibility keyframes pick one per frame."""

    title: str
    subtitle: str
    legend: scales.Legend


def configure_look(scene: bpy.types.Scene) -> None:
    """White page, Standard view and no dither: rendered colours are the stored sRGB colours."""
    world = scene.world or bpy.data.worlds.new("DebrisTwin World")
    scene.world = world
    if world.node_tree is None:  # Blender 4.x worlds start without nodes
        world.use_nodes = True
    background = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None)
    if background is None:
        background = world.node_tree.nodes.new("ShaderNodeBackground")
        output = next((n for n in world.node_tree.nodes if n.type == "OUTPUT_WORLD"), None)
        output = output or world.node_tree.nodes.new("ShaderNodeOutputWorld")
        world.node_tree.links.new(background.outputs[0], output.inputs["Surface"])
    page = scales.hex_to_linear(scales.PAGE_COLOR)
    background.inputs["Color"].default_value = (*page, 1.0)
    background.inputs["Strength"].default_value = 1.0
    world.color = page
    scene.display_settings.display_device = "sRGB"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.view_settings.use_curve_mapping = False
    scene.render.dither_intensity = 0.0
    scene.render.film_transparent = False


def ensure_camera(scene: bpy.types.Scene) -> bpy.types.Object:
    cam = bpy.data.objects.get(CAMERA_NAME)
    if cam is None or cam.type != "CAMERA":
        cam = bpy.data.objects.new(CAMERA_NAME, bpy.data.cameras.new(CAMERA_NAME))
    if cam.name not in scene.collection.objects:
        scene.collection.objects.link(cam)
    cam.data.sensor_fit = "AUTO"
    cam.data.sensor_width = framing.SENSOR_MM
    scene.camera = cam
    return cam


def apply_pose(cam: bpy.types.Object, pose: framing.Pose) -> None:
    data = cam.data
    data.type = "ORTHO" if pose.ortho else "PERSP"
    data.ortho_scale = pose.ortho_scale
    data.lens = pose.lens_mm
    data.shift_x = pose.shift_x
    data.shift_y = pose.shift_y
    data.clip_start = pose.clip_start
    data.clip_end = pose.clip_end
    rot = Matrix([list(row) for row in pose.rotation]).to_4x4()
    world = Matrix.Translation(Vector(pose.location.tolist())) @ rot
    cam.matrix_world = world  # Blender works out the local transform under any parent


def cloud_bounds(cloud: bpy.types.Object) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """World-space box of the imported points (the object's transform applied)."""
    lo = Vector(cloud["dt_bbox_min"])
    hi = Vector(cloud["dt_bbox_max"])
    corners = [cloud.matrix_world @ Vector((x, y, z)) for x in (lo.x, hi.x) for y in (lo.y, hi.y) for z in (lo.z, hi.z)]
    return (
        tuple(min(c[i] for c in corners) for i in range(3)),
        tuple(max(c[i] for c in corners) for i in range(3)),
    )


def remove_orbit(scene: bpy.types.Scene) -> None:
    cam = bpy.data.objects.get(CAMERA_NAME)
    if cam is not None and cam.parent is not None:
        world = cam.matrix_world.copy()
        cam.parent = None
        cam.matrix_world = world
    pivot = bpy.data.objects.get(PIVOT_NAME)
    if pivot is not None:
        bpy.data.objects.remove(pivot)
    if cam is not None and cam.animation_data is not None:
        cam.animation_data_clear()


def frame_view(scene: bpy.types.Scene, cloud: bpy.types.Object, view: str) -> bpy.types.Object:
    """Point the debris-twin camera at the whole site: 'TOP' (orthographic map) or 'OBLIQUE'."""
    remove_orbit(scene)
    cam = ensure_camera(scene)
    bmin, bmax = cloud_bounds(cloud)
    w, h = scene.render.resolution_x, scene.render.resolution_y
    if view == "TOP":
        pose = framing.top_pose(bmin, bmax, w, h)
    elif view == "OBLIQUE":
        pose = framing.oblique_pose(bmin, bmax, w, h)
    else:
        raise ValueError(f"unknown view {view!r}")
    apply_pose(cam, pose)
    cam["dt_view"] = view
    return cam


def setup_orbit(scene: bpy.types.Scene, cloud: bpy.types.Object) -> tuple[bpy.types.Object, bpy.types.Object]:
    """Camera on an empty at the site centre; one distance fits the site from every side."""
    remove_orbit(scene)
    cam = ensure_camera(scene)
    bmin, bmax = cloud_bounds(cloud)
    w, h = scene.render.resolution_x, scene.render.resolution_y
    distance = framing.orbit_distance(bmin, bmax, w, h)
    centre = Vector([(a + b) / 2 for a, b in zip(bmin, bmax, strict=True)])
    pivot = bpy.data.objects.new(PIVOT_NAME, None)
    scene.collection.objects.link(pivot)
    pivot.location = centre
    # Azimuth 180 (from the south) at rotation 0, so the pivot's rotation is the orbit angle.
    pose = framing.oblique_pose(bmin, bmax, w, h, azimuth_deg=180.0, distance=distance)
    cam.parent = pivot
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    apply_pose(cam, pose)
    cam["dt_view"] = "ORBIT"
    return cam, pivot


# --- title and legend -------------------------------------------------------------------------


def _material(name: str, color: str) -> bpy.types.Material:
    material = bpy.data.materials.get(name)
    if material is None:
        material, _, emission = nodes.emission_material(name)
        emission.inputs["Color"].default_value = (*scales.hex_to_linear(color), 1.0)
    return material


def _bar_material(stops: tuple[str, ...]) -> bpy.types.Material:
    name = "DebrisTwin Bar " + "-".join(s.lstrip("#") for s in stops)[:40]
    material = bpy.data.materials.get(name)
    if material is not None:
        return material
    material, t, emission = nodes.emission_material(name)
    coords = t.node("ShaderNodeTexCoord")
    split = t.node("ShaderNodeSeparateXYZ")
    t.link(coords.outputs["UV"], split.inputs[0])
    t.link(t.ramp(stops, split.outputs["Y"]), emission.inputs["Color"])
    return material


def _rect(
    name: str, frame: _Frame, u0: float, v0: float, u1: float, v1: float, material: bpy.types.Material
) -> bpy.types.Object:
    a, b = frame.at(u0, v0), frame.at(u1, v1)
    mesh = bpy.data.meshes.new(name)
    verts = [(a.x, a.y, a.z), (b.x, a.y, a.z), (b.x, b.y, a.z), (a.x, b.y, a.z)]
    mesh.from_pydata(verts, [], [(0, 1, 2, 3)])
    uv = mesh.uv_layers.new(name="UVMap")
    for loop, (x, y) in zip(uv.data, ((0, 0), (1, 0), (1, 1), (0, 1)), strict=True):
        loop.uv = (x, y)
    mesh.materials.append(material)
    return _hud_object(name, mesh, frame)


def _hud_object(name: str, data: bpy.types.ID, frame: _Frame) -> bpy.types.Object:
    obj = bpy.data.objects.new(name, data)
    frame.collection.objects.link(obj)
    obj.parent = frame.camera
    obj.hide_select = True
    for attr in ("visible_shadow", "visible_diffuse", "visible_glossy", "visible_transmission"):
        setattr(obj, attr, False)
    return obj


class _Frame:
    """Maps frame coordinates (u, v in 0..1) to the camera's local space just past its near clip."""

    def __init__(self, scene: bpy.types.Scene, camera: bpy.types.Object, collection: bpy.types.Collection):
        self.camera = camera
        self.collection = collection
        data = camera.data
        self.depth = data.clip_start * 1.5
        corners = data.view_frame(scene=scene)
        if data.type == "ORTHO":
            pts = [Vector((c.x, c.y, -self.depth)) for c in corners]
        else:
            pts = [c * (self.depth / -c.z) for c in corners]
        self.left = min(p.x for p in pts)
        self.right = max(p.x for p in pts)
        self.bottom = min(p.y for p in pts)
        self.top = max(p.y for p in pts)
        self.height = self.top - self.bottom
        self.width = self.right - self.left

    def at(self, u: float, v: float) -> Vector:
        return Vector((self.left + u * self.width, self.bottom + v * self.height, -self.depth))

    def text(
        self,
        name: str,
        body: str,
        u: float,
        v: float,
        size_h: float,
        *,
        align_x: str = "LEFT",
        align_y: str = "TOP",
        max_width_u: float | None = None,
    ) -> bpy.types.Object:
        curve = bpy.data.curves.new(name, "FONT")
        curve.body = body
        curve.size = size_h * self.height
        curve.align_x = align_x
        curve.align_y = align_y
        curve.materials.append(_material(TEXT_MATERIAL, scales.TEXT_COLOR))
        obj = _hud_object(name, curve, self)
        obj.location = self.at(u, v)
        obj["dt_max_width"] = (max_width_u if max_width_u is not None else 1.0 - u) * self.width
        return obj


def clear_hud() -> None:
    collection = bpy.data.collections.get(HUD_COLLECTION)
    if collection is None:
        return
    for obj in list(collection.objects):
        data = obj.data
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0:
            if isinstance(data, bpy.types.Curve):
                bpy.data.curves.remove(data)
            elif isinstance(data, bpy.types.Mesh):
                bpy.data.meshes.remove(data)


def build_hud(scene: bpy.types.Scene, camera: bpy.types.Object, states: list[HudState]) -> list[list[bpy.types.Object]]:
    """Title and legend objects for each state (all visible; animations keyframe which one shows)."""
    clear_hud()
    collection = bpy.data.collections.get(HUD_COLLECTION) or bpy.data.collections.new(HUD_COLLECTION)
    if collection.name not in scene.collection.children:
        scene.collection.children.link(collection)
    frame = _Frame(scene, camera, collection)
    aspect = frame.width / frame.height
    legend_u = 1.0 - (framing.LEGEND_WIDTH_H - framing.EDGE) / aspect
    edge_u = framing.EDGE / aspect
    out = []
    for k, state in enumerate(states):
        objs = [
            frame.text(f"DT title {k}", state.title, edge_u, 0.975, 0.048, max_width_u=1.0 - 2 * edge_u),
            frame.text(f"DT subtitle {k}", state.subtitle, edge_u, 0.915, 0.030, max_width_u=1.0 - 2 * edge_u),
        ]
        objs += _legend(frame, state.legend, legend_u, k)
        out.append(objs)
    fit_text(out)
    return out


def _legend(frame: _Frame, legend: scales.Legend, u0: float, k: int) -> list[bpy.types.Object]:
    sw = 0.05 * frame.height / frame.width  # swatch / bar width in u
    room = 1.0 - framing.EDGE * frame.height / frame.width - (u0 + 1.6 * sw)
    objs = [frame.text(f"DT legend heading {k}", legend.heading, u0, 0.84, 0.032, max_width_u=1.0 - u0)]
    top = 0.84 - 0.042 * (legend.heading.count("\n") + 1) - 0.025
    if legend.swatches:
        v = top
        for i, swatch in enumerate(legend.swatches):
            mat = _material(f"DebrisTwin Swatch {swatch.color}", swatch.color)
            objs.append(_rect(f"DT swatch {k}.{i}", frame, u0, v - 0.045, u0 + sw, v, mat))
            objs.append(frame.text(f"DT swatch label {k}.{i}", swatch.label, u0 + 1.6 * sw, v - 0.0225, 0.030,
                                   align_y="CENTER", max_width_u=room))  # fmt: skip
            v -= 0.07
        return objs
    bar_lo, bar_hi = 0.26, top - 0.015
    objs.append(_rect(f"DT bar {k}", frame, u0, bar_lo, u0 + sw, bar_hi, _bar_material(legend.stops)))
    tick_mat = _material(TEXT_MATERIAL, scales.TEXT_COLOR)
    for i, (t, label) in enumerate(legend.ticks):
        v = bar_lo + t * (bar_hi - bar_lo)
        objs.append(_rect(f"DT tick {k}.{i}", frame, u0 + sw, v - 0.002, u0 + 1.3 * sw, v + 0.002, tick_mat))
        objs.append(frame.text(f"DT tick label {k}.{i}", label, u0 + 1.6 * sw, v, 0.028,
                               align_y="CENTER", max_width_u=room))  # fmt: skip
    v = bar_lo - 0.06
    for i, swatch in enumerate(legend.extra):
        mat = _material(f"DebrisTwin Swatch {swatch.color}", swatch.color)
        objs.append(_rect(f"DT extra {k}.{i}", frame, u0, v - 0.045, u0 + sw, v, mat))
        objs.append(frame.text(f"DT extra label {k}.{i}", swatch.label, u0 + 1.6 * sw, v - 0.0225, 0.026,
                               align_y="CENTER", max_width_u=room))  # fmt: skip
        v -= 0.07
    return objs


def fit_text(states: list[list[bpy.types.Object]]) -> None:
    """Shrink any text wider than its room; Blender lays text out only when the depsgraph runs."""
    bpy.context.view_layer.update()
    for objs in states:
        for obj in objs:
            limit = obj.get("dt_max_width")
            if obj.type == "FONT" and limit and obj.dimensions.x > limit:
                obj.scale = (limit / obj.dimensions.x,) * 3


def set_state_visibility(states: list[list[bpy.types.Object]], visible: int) -> None:
    for k, objs in enumerate(states):
        for obj in objs:
            obj.hide_render = k != visible
            obj.hide_viewport = k != visible


def hud_state(cloud: bpy.types.Object, mode: str, *, category: int | None = None,
               highlight: int | None = None) -> HudState:  # fmt: skip
    """Title, subtitle and legend for a cloud in a colouring mode (a category for KE, a class)."""
    info = cloud_info(cloud)
    classes = info["classes"]
    names = {c["id"]: c["label"] for c in classes}
    highlight_label = names.get(highlight) if highlight is not None and highlight >= 0 else None
    cat = next((c for c in info["categories"] if c["number"] == category), None)
    title = scales.mode_title(mode, category=cat, highlight=highlight_label)
    parts = [cloud.get("dt_file", cloud.name), f"{cloud.get('dt_points', 0):,} points", "local metres"]
    if mode == "KE" and cat is not None:
        parts.insert(0, f"{scales.category_label(cat)}, 1-min sustained wind")
    subtitle = "  |  ".join(parts)
    if mode == "KE":
        legend = scales.ke_legend(float(nodes.get_input(cloud, "KE min")), float(nodes.get_input(cloud, "KE max")))
    elif mode == "VOLUME":
        legend = scales.volume_legend(float(nodes.get_input(cloud, "Volume max")))
    elif mode == "CONFIDENCE":
        legend = scales.confidence_legend()
    else:
        present = set(cloud.get("dt_class_ids", []))
        shown = [c for c in classes if c["id"] in present] or classes
        if highlight_label:
            shown = [dict(c, color=c["color"] if c["id"] == highlight else scales.DIMMED_GREY) for c in shown]
        legend = scales.class_legend(shown)
    return HudState(title, subtitle, legend)


def cloud_info(cloud: bpy.types.Object) -> dict:
    """The tables and attribute list the import stored on the object."""
    return {
        "classes": json.loads(cloud.get("dt_classes", "[]")),
        "categories": json.loads(cloud.get("dt_categories", "[]")),
        "attributes": json.loads(cloud.get("dt_attributes", "[]")),
    }
