"""Blender glue of debris-twin. Format and science code lives in ../core, reached by relative import.

io/ holds what needs no bpy, the numbers and file formats (scales, cloudprep, framing, colmap, and
io/site/ for the synthetic sites); the modules here turn them into Blender data, in the manner of
Blender's glTF add-on: cloud (import), nodes (geometry nodes, material), scene (camera, title and
legend), animate (keyframes), render_output (render settings, PNG, MP4), render_job (what to render
for a cloud, and renders.json), render_cli (the same from a command line), colmap_cameras, gpu and
cloud_ui (operators and the sidebar panel). site/ builds and renders synthetic sites in Blender.
"""


def register() -> None:
    from . import cloud_ui
    from .site import site_ui

    cloud_ui.register()
    site_ui.register()  # after cloud_ui: its panel sits in the Debris Twin tab that cloud_ui makes


def unregister() -> None:
    from . import cloud_ui
    from .site import site_ui

    site_ui.unregister()
    cloud_ui.unregister()
