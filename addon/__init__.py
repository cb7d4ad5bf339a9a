"""Blender glue of debris-twin. Format and science code lives in ../core, reached by relative import."""

import bpy

_classes: list[type] = []


def register() -> None:
    for cls in _classes:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
