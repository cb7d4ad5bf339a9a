"""The add-on's side of make_site: an operator and a panel in the 3D view's sidebar (Debris Twin tab).

The operator builds the site of a spec into a new scene of the open file, renders every view into
the chosen folder (resuming a folder made from the same spec) and reports progress in the status
bar; it blocks Blender while it renders, as a still render does.
"""

from __future__ import annotations

from pathlib import Path

import bpy

from ...core.errors import DebrisTwinError


class DEBRIS_TWIN_OT_make_site(bpy.types.Operator):
    """Build a synthetic jobsite from a scene spec (TOML) and render its drone photos with their truth"""

    bl_idname = "debris_twin.make_site"
    bl_label = "Make Synthetic Site"
    bl_options = {"REGISTER"}

    spec_path: bpy.props.StringProperty(name="Spec", subtype="FILE_PATH", description="Scene spec (TOML)")
    site_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH", description="SITEDIR to write")
    overwrite: bpy.props.BoolProperty(name="Overwrite", description="Replace a site made from another spec")
    limit: bpy.props.IntProperty(name="Limit", default=0, min=0, description="Render at most this many views (0: all)")

    def execute(self, context: bpy.types.Context) -> set[str]:
        from .sitedir import make_site

        if not self.spec_path or not self.site_dir:
            self.report({"ERROR"}, "Choose a spec file and an output folder")
            return {"CANCELLED"}
        wm = context.window_manager
        wm.progress_begin(0, 100)

        def on_view(done: int, total: int) -> None:
            wm.progress_update(int(100 * done / max(total, 1)))

        try:
            record = make_site(
                Path(bpy.path.abspath(self.spec_path)), Path(bpy.path.abspath(self.site_dir)), fresh=False,
                overwrite=self.overwrite, limit=self.limit or None, progress=False, on_view=on_view,
            )  # fmt: skip
        except DebrisTwinError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            wm.progress_end()
        done = "complete" if record.get("complete") else "partial (run again to resume)"
        self.report({"INFO"}, f"{record['name']}: {record['images']} views, {done}")
        return {"FINISHED"}

    def invoke(self, context: bpy.types.Context, event: bpy.types.Event) -> set[str]:
        settings = context.scene.debris_twin_site
        self.spec_path, self.site_dir = settings.spec_path, settings.site_dir
        self.overwrite, self.limit = settings.overwrite, settings.limit
        return self.execute(context)


class DEBRIS_TWIN_PG_site(bpy.types.PropertyGroup):
    spec_path: bpy.props.StringProperty(name="Spec", subtype="FILE_PATH", description="Scene spec (TOML)")
    site_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH", description="SITEDIR to write")
    overwrite: bpy.props.BoolProperty(name="Overwrite", description="Replace a site made from another spec")
    limit: bpy.props.IntProperty(name="Limit", default=0, min=0, description="Render at most this many views (0: all)")


class DEBRIS_TWIN_PT_site(bpy.types.Panel):
    bl_label = "Synthetic Site"
    bl_idname = "DEBRIS_TWIN_PT_site"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Debris Twin"

    def draw(self, context: bpy.types.Context) -> None:
        settings = context.scene.debris_twin_site
        layout = self.layout
        layout.prop(settings, "spec_path")
        layout.prop(settings, "site_dir")
        row = layout.row()
        row.prop(settings, "limit")
        row.prop(settings, "overwrite")
        layout.operator(DEBRIS_TWIN_OT_make_site.bl_idname, icon="RENDER_STILL")


CLASSES = (DEBRIS_TWIN_PG_site, DEBRIS_TWIN_OT_make_site, DEBRIS_TWIN_PT_site)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.debris_twin_site = bpy.props.PointerProperty(type=DEBRIS_TWIN_PG_site)


def unregister() -> None:
    del bpy.types.Scene.debris_twin_site
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
