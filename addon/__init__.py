"""Blender glue of debris-twin. Format and science code lives in ../core, reached by relative import.

Modules without bpy (scales, cloudprep, framing, colmap) hold the numbers and file formats; the
others turn them into Blender data, in the manner of Blender's glTF add-on.
"""


def register() -> None:
    from . import ui
    from .site import ui as site_ui

    ui.register()
    site_ui.register()  # after ui: its panel sits in the Debris Twin tab that ui makes


def unregister() -> None:
    from . import ui
    from .site import ui as site_ui

    site_ui.unregister()
    ui.unregister()
