"""Blender extension entry point: the repo root is the extension. No import-time work here,
so pytest (which sees the root as a package) and Blender both load it cheaply."""


def register() -> None:
    from .addon import register as _register

    _register()


def unregister() -> None:
    from .addon import unregister as _unregister

    _unregister()
