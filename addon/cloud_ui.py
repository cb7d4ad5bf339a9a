"""Operators, the File > Import entry and the sidebar panel (View3D > Sidebar > Debris Twin).

The panel's colouring, category, highlighted class and shape are views of the geometry-node
modifier's inputs (get/set, no copy), so what the panel shows is what renders, keyframes included.
"""

from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import EnumProperty, FloatProperty, IntProperty, PointerProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from ..core.errors import DebrisTwinError
from . import animate, colmap_cameras, nodes, render_job, scene
from . import cloud as cloudmod
from .io import cloudprep, scales

MODE_ITEMS = [
    ("CLASS", "Class", "Class-table colours", 0),
    ("KE", "Kinetic energy", "Kinetic energy at the chosen category, one log scale for all categories", 1),
    ("VOLUME", "Volume", "Volume of the object each point belongs to", 2),
    ("CONFIDENCE", "Confidence", "Confidence of each point's label", 3),
]
SHAPE_ITEMS = [
    ("DISC", "Disc", "Camera-facing discs (light: 6 triangles a point)", 0),
    ("SPHERE", "Sphere", "Icospheres (20 triangles a point)", 1),
]


def _active_cloud(context: bpy.types.Context) -> bpy.types.Object | None:
    obj = context.active_object
    return obj if cloudmod.is_cloud(obj) else None


def _refresh_hud(obj: bpy.types.Object) -> None:
    """Rebuild a still's title and legend after a panel change; animated HUDs keep their keys."""
    sc = bpy.context.scene
    hud = bpy.data.collections.get(scene.HUD_COLLECTION)
    cam = sc.camera
    if hud is None or cam is None or cam.name != scene.CAMERA_NAME:
        return
    if any(o.animation_data is not None for o in hud.objects):
        return
    mode = cloudmod.mode_of(obj)
    if cloudprep.missing_for_mode(cloudmod.attribute_names(obj), mode):
        return
    highlight = int(nodes.get_input(obj, "Highlight class"))
    state = scene.hud_state(obj, mode, category=cloudmod.category_of(obj), highlight=highlight)
    scene.build_hud(sc, cam, [state])


def _owner(props: bpy.types.PropertyGroup) -> bpy.types.Object:
    return props.id_data


def _get_mode(self: bpy.types.PropertyGroup) -> int:
    obj = _owner(self)
    return int(nodes.get_input(obj, "Mode")) if cloudmod.is_cloud(obj) else 0


def _set_mode(self: bpy.types.PropertyGroup, value: int) -> None:
    obj = _owner(self)
    if cloudmod.is_cloud(obj):
        nodes.set_input(obj, "Mode", value)
        _refresh_hud(obj)


def _get_category(self: bpy.types.PropertyGroup) -> int:
    obj = _owner(self)
    return cloudmod.category_of(obj) if cloudmod.is_cloud(obj) else 1


def _set_category(self: bpy.types.PropertyGroup, value: int) -> None:
    obj = _owner(self)
    if cloudmod.is_cloud(obj):
        cloudmod.set_category(obj, value)
        _refresh_hud(obj)


# Blender needs the strings of dynamic enum items kept alive by Python.
_highlight_items_cache: dict[str, list[tuple[str, str, str, int]]] = {}


def _highlight_items(self: bpy.types.PropertyGroup, context: bpy.types.Context | None) -> list:
    obj = _owner(self)
    items = [("ALL", "All classes", "Every class in its colour", 0)]
    if cloudmod.is_cloud(obj):
        present = set(obj.get("dt_class_ids", []))
        for c in scene.cloud_info(obj)["classes"]:
            if c["id"] in present:
                items.append((c["name"], c["label"], f"Only {c['label']} in colour", c["id"] + 1))
    _highlight_items_cache[obj.name] = items
    return items


def _get_highlight(self: bpy.types.PropertyGroup) -> int:
    obj = _owner(self)
    return int(nodes.get_input(obj, "Highlight class")) + 1 if cloudmod.is_cloud(obj) else 0


def _set_highlight(self: bpy.types.PropertyGroup, value: int) -> None:
    obj = _owner(self)
    if cloudmod.is_cloud(obj):
        nodes.set_input(obj, "Highlight class", value - 1)
        _refresh_hud(obj)


def _get_shape(self: bpy.types.PropertyGroup) -> int:
    obj = _owner(self)
    return int(nodes.get_input(obj, "Shape")) if cloudmod.is_cloud(obj) else 0


def _set_shape(self: bpy.types.PropertyGroup, value: int) -> None:
    obj = _owner(self)
    if cloudmod.is_cloud(obj):
        nodes.set_input(obj, "Shape", value)


class DEBRIS_TWIN_PG_cloud(bpy.types.PropertyGroup):
    color_mode: EnumProperty(name="Colour by", items=MODE_ITEMS, get=_get_mode, set=_set_mode)
    category: IntProperty(name="Category", min=1, max=5, get=_get_category, set=_set_category,
                          description="Saffir-Simpson category whose kinetic energy is shown")  # fmt: skip
    highlight: EnumProperty(name="Highlight", items=_highlight_items, get=_get_highlight, set=_set_highlight)
    shape: EnumProperty(name="Shape", items=SHAPE_ITEMS, get=_get_shape, set=_set_shape)


def _report_error(op: bpy.types.Operator, exc: Exception) -> set[str]:
    op.report({"ERROR"}, str(exc))
    return {"CANCELLED"}


class DEBRIS_TWIN_OT_import_cloud(bpy.types.Operator, ImportHelper):
    """Import a debris-twin labelled, measured or risk PLY, or its LAS/LAZ export, as a coloured point cloud"""

    bl_idname = "debris_twin.import_cloud"
    bl_label = "Import Debris Twin Cloud"
    bl_options = {"REGISTER", "UNDO", "PRESET"}

    filename_ext = ".ply"
    filter_glob: StringProperty(default="*.ply;*.las;*.laz", options={"HIDDEN"})
    shape: EnumProperty(name="Shape", items=SHAPE_ITEMS, default="DISC")
    radius: FloatProperty(name="Point radius", default=0.0, min=0.0, unit="LENGTH",
                          description="Radius of every drawn point; 0 sizes each by its local spacing")  # fmt: skip
    classes_path: StringProperty(name="Class table", subtype="FILE_PATH", description="TOML; empty: built-in")
    categories_path: StringProperty(name="Categories", subtype="FILE_PATH", description="TOML; empty: built-in")
    max_points: IntProperty(name="Most points", default=0, min=0,
                            description="Draw at most this many, one per cube of a grid, for a cloud too large "
                            "for this machine; 0: every point")  # fmt: skip
    setup_view: bpy.props.BoolProperty(
        name="Camera, legend and look",
        default=True,
        description="Frame an oblique camera with title and legend, and set the Standard view transform "
        "so rendered colours match the legend",
    )

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            obj, warnings = cloudmod.import_cloud(
                self.filepath,
                collection=context.collection,
                shape=self.shape,
                radius=self.radius,
                classes_path=self.classes_path or None,
                categories_path=self.categories_path or None,
                max_points=self.max_points or None,
            )
        except DebrisTwinError as exc:
            return _report_error(self, exc)
        for warning in warnings:
            self.report({"WARNING"}, f"{Path(self.filepath).name}: {warning}")
        context.view_layer.update()  # the view layer lists a new object only after an update
        for other in context.view_layer.objects:
            other.select_set(False)
        if obj.name in context.view_layer.objects:
            obj.select_set(True)
            context.view_layer.objects.active = obj
        if self.setup_view:
            scene.configure_look(context.scene)
            cam = scene.frame_view(context.scene, obj, "OBLIQUE")
            state = scene.hud_state(obj, cloudmod.mode_of(obj), category=cloudmod.category_of(obj))
            scene.build_hud(context.scene, cam, [state])
        self.report({"INFO"}, f"imported {obj['dt_points']:,} points from {Path(self.filepath).name}")
        return {"FINISHED"}


class _CloudOperator:
    @classmethod
    def poll(cls, context: bpy.types.Context) -> bool:
        return _active_cloud(context) is not None


class DEBRIS_TWIN_OT_frame_view(_CloudOperator, bpy.types.Operator):
    """Point the debris-twin camera at the whole site, with title and legend"""

    bl_idname = "debris_twin.frame_view"
    bl_label = "Frame Site"
    bl_options = {"REGISTER", "UNDO"}

    view: EnumProperty(name="View", items=[("TOP", "Top", "Orthographic map, north up"),
                                           ("OBLIQUE", "Oblique", "From the south-west, 35 degrees up")])  # fmt: skip

    def execute(self, context: bpy.types.Context) -> set[str]:
        obj = _active_cloud(context)
        mode = cloudmod.mode_of(obj)
        try:
            cloudmod.require(obj, mode)
        except DebrisTwinError as exc:
            return _report_error(self, exc)
        animate.clear_keys(obj)
        cam = scene.frame_view(context.scene, obj, self.view)
        highlight = int(nodes.get_input(obj, "Highlight class"))
        state = scene.hud_state(obj, mode, category=cloudmod.category_of(obj), highlight=highlight)
        scene.build_hud(context.scene, cam, [state])
        return {"FINISHED"}


class DEBRIS_TWIN_OT_animate(_CloudOperator, bpy.types.Operator):
    """Key an animation: categories 1 to 5, each debris class in turn, or an orbit of the site"""

    bl_idname = "debris_twin.animate"
    bl_label = "Animate"
    bl_options = {"REGISTER", "UNDO"}

    kind: EnumProperty(name="Animation", items=[
        ("CATEGORIES", "Categories", "Wind speed steps through categories 1 to 5"),
        ("CLASSES", "Classes", "Each debris class in colour in turn"),
        ("ORBIT", "Orbit", "The camera circles the site"),
    ])  # fmt: skip
    hold: FloatProperty(name="Seconds per step", default=1.5, min=0.05)
    frames: IntProperty(name="Orbit frames", default=72, min=2)

    def execute(self, context: bpy.types.Context) -> set[str]:
        obj = _active_cloud(context)
        sc = context.scene
        fps = sc.render.fps / sc.render.fps_base
        hold = max(1, round(self.hold * fps))
        mode = cloudmod.mode_of(obj)
        highlight = int(nodes.get_input(obj, "Highlight class"))
        try:
            if self.kind == "ORBIT":
                animate.orbit(sc, obj, self.frames, mode, highlight)
            else:
                view = sc.camera.get("dt_view", "OBLIQUE") if sc.camera else "OBLIQUE"
                cam = scene.frame_view(sc, obj, "TOP" if view == "TOP" else "OBLIQUE")
                if self.kind == "CATEGORIES":
                    animate.categories(sc, obj, cam, hold, highlight)
                else:
                    animate.classes(sc, obj, cam, hold, mode)
        except DebrisTwinError as exc:
            return _report_error(self, exc)
        return {"FINISHED"}


class DEBRIS_TWIN_OT_render(_CloudOperator, bpy.types.Operator):
    """Render heatmap stills (top and oblique) or an animation with PNG and MP4 into a folder"""

    bl_idname = "debris_twin.render"
    bl_label = "Render Heatmaps"

    directory: StringProperty(name="Folder", subtype="DIR_PATH")
    what: EnumProperty(name="Render", items=[
        ("STILLS", "Stills", "Top and oblique views in the panel's colouring"),
        ("CATEGORIES", "Categories animation", ""),
        ("CLASSES", "Classes animation", ""),
        ("ORBIT", "Orbit animation", ""),
    ])  # fmt: skip
    engine: EnumProperty(name="Engine", items=[("cycles", "Cycles", ""), ("eevee", "EEVEE", "")])
    samples: IntProperty(name="Samples", default=16, min=1)

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        obj = _active_cloud(context)
        sc = context.scene
        if not self.directory:
            self.report({"ERROR"}, "choose a folder to render into")
            return {"CANCELLED"}
        mode = cloudmod.mode_of(obj)
        highlight = int(nodes.get_input(obj, "Highlight class"))
        names = {c["id"]: c["name"] for c in scene.cloud_info(obj)["classes"]}
        job = render_job.RenderJob(
            outdir=Path(bpy.path.abspath(self.directory)),
            views=render_job.VIEWS if self.what == "STILLS" else ("OBLIQUE",),
            animation=None if self.what == "STILLS" else self.what,
            color=mode,
            category=cloudmod.category_of(obj),
            highlight=names.get(highlight),
            engine=self.engine,
            resolution=(sc.render.resolution_x, sc.render.resolution_y),
            samples=self.samples,
            fps=max(1, round(sc.render.fps / sc.render.fps_base)),
        )
        try:
            manifest = render_job.run(sc, obj, job, log=lambda line: None)
        except (DebrisTwinError, OSError) as exc:
            return _report_error(self, exc)
        self.report({"INFO"}, f"rendered {len(job.outputs)} files; see {manifest}")
        return {"FINISHED"}


class DEBRIS_TWIN_OT_import_cameras(bpy.types.Operator):
    """Import the cameras of a COLMAP model (cameras and images, .txt or .bin) as Blender cameras"""

    bl_idname = "debris_twin.import_cameras"
    bl_label = "Import COLMAP Cameras"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(name="Model folder", subtype="DIR_PATH")

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context: bpy.types.Context) -> set[str]:
        try:
            cams = colmap_cameras.import_cameras(context.scene, Path(bpy.path.abspath(self.directory)))
        except DebrisTwinError as exc:
            return _report_error(self, exc)
        self.report({"INFO"}, f"imported {len(cams)} cameras")
        return {"FINISHED"}


class DEBRIS_TWIN_PT_panel(bpy.types.Panel):
    bl_label = "Debris Twin"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Debris Twin"

    def draw(self, context: bpy.types.Context) -> None:
        layout = self.layout
        obj = _active_cloud(context)
        if obj is None:
            layout.label(text="Select an imported cloud, or:")
            layout.operator(DEBRIS_TWIN_OT_import_cloud.bl_idname, icon="IMPORT")
            layout.operator(DEBRIS_TWIN_OT_import_cameras.bl_idname, icon="CAMERA_DATA")
            return
        props = obj.debris_twin
        col = layout.column()
        col.label(text=f"{obj.get('dt_file', obj.name)}: {obj.get('dt_points', 0):,} points")
        col.prop(props, "color_mode")
        missing = cloudprep.missing_for_mode(cloudmod.attribute_names(obj), props.color_mode)
        if missing:
            box = col.box()
            box.alert = True
            box.label(text=f"The file has no {', '.join(missing)}", icon="ERROR")
        if props.color_mode == "KE":
            col.prop(props, "category")
            cats = {c["number"]: c for c in scene.cloud_info(obj)["categories"]}
            if props.category in cats:
                col.label(text=scales.category_label(cats[props.category]))
        col.prop(props, "highlight")

        mod = obj.modifiers[nodes.MODIFIER_NAME]
        box = layout.box()
        box.label(text="Display")
        box.prop(props, "shape")
        inputs = (
            ("Point size", "Size"),
            ("Point radius", "Fixed radius"),
            ("KE min", "KE min (J)"),
            ("KE max", "KE max (J)"),
            ("Volume max", "Volume max (m³)"),
        )
        for name, label in inputs:
            box.prop(mod, f'["{nodes.input_identifier(name)}"]', text=label)
        material = bpy.data.materials.get(nodes.MATERIAL_NAME)
        relief = material.node_tree.nodes.get("Relief") if material and material.node_tree else None
        if relief is not None:
            box.prop(relief.outputs[0], "default_value", text="Relief")

        box = layout.box()
        box.label(text="Camera")
        row = box.row(align=True)
        row.operator(DEBRIS_TWIN_OT_frame_view.bl_idname, text="Top").view = "TOP"
        row.operator(DEBRIS_TWIN_OT_frame_view.bl_idname, text="Oblique").view = "OBLIQUE"
        box.label(text="Animate")
        row = box.row(align=True)
        for kind, text in (("CATEGORIES", "Categories"), ("CLASSES", "Classes"), ("ORBIT", "Orbit")):
            row.operator(DEBRIS_TWIN_OT_animate.bl_idname, text=text).kind = kind
        layout.operator(DEBRIS_TWIN_OT_render.bl_idname, icon="RENDER_STILL")
        layout.operator(DEBRIS_TWIN_OT_import_cameras.bl_idname, icon="CAMERA_DATA")


def menu_import(self: bpy.types.Menu, context: bpy.types.Context) -> None:
    self.layout.operator(DEBRIS_TWIN_OT_import_cloud.bl_idname, text="Debris twin cloud (.ply, .las, .laz)")


CLASSES = (
    DEBRIS_TWIN_PG_cloud,
    DEBRIS_TWIN_OT_import_cloud,
    DEBRIS_TWIN_OT_frame_view,
    DEBRIS_TWIN_OT_animate,
    DEBRIS_TWIN_OT_render,
    DEBRIS_TWIN_OT_import_cameras,
    DEBRIS_TWIN_PT_panel,
)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Object.debris_twin = PointerProperty(type=DEBRIS_TWIN_PG_cloud)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    del bpy.types.Object.debris_twin
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    _highlight_items_cache.clear()
