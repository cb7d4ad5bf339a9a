"""Cycles on a GPU, for renders that ask for one (site authoring and heatmap renders alike)."""

from __future__ import annotations

import bpy

from ..core.errors import DebrisTwinError


def use_gpu(what: str) -> None:
    """Enable every GPU device of the first backend that has one; `what` names the option in the error."""
    prefs = bpy.context.preferences.addons["cycles"].preferences
    for kind in ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL"):
        try:
            prefs.compute_device_type = kind
        except TypeError:  # a backend this build of Blender does not have
            continue
        prefs.get_devices()
        devices = [d for d in prefs.devices if d.type == kind]
        if devices:
            for d in devices:
                d.use = True
            return
    raise DebrisTwinError(f"{what}: Cycles finds no GPU here")
