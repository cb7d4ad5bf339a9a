"""The three animations as ordinary keyframes, so a saved .blend plays them in Blender as well.

- categories: the modifier's wind speed steps through the category lower bounds (constant
  interpolation); the node group picks ke_catN from it, and each category's title is keyed visible.
- classes: the modifier's highlighted class steps through the debris classes present.
- orbit: an empty at the site centre turns once; the camera rides on it.

Each returns the frames that show a new state, so rendering can skip the held frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import bpy

from ..core.errors import InputError
from . import cloud as cloudmod
from . import nodes, scene
from .io import scales


@dataclass(frozen=True)
class Step:
    frame: int  # first frame of the state
    length: int  # frames the state is held
    label: str  # for file names and the report


def _fcurves(idblock: bpy.types.ID) -> bpy.types.bpy_prop_collection | None:
    """idblock's F-curves, on Blender 4.2's flat actions and 4.4+'s slotted ones."""
    anim = idblock.animation_data
    if anim is None or anim.action is None:
        return None
    action = anim.action
    if hasattr(action, "fcurves") and not getattr(action, "is_action_layered", False):
        return action.fcurves
    from bpy_extras import anim_utils

    channelbag = anim_utils.action_get_channelbag_for_slot(action, anim.action_slot)
    return channelbag.fcurves if channelbag else None


def fcurve(idblock: bpy.types.ID, path: str, index: int = 0) -> bpy.types.FCurve | None:
    curves = _fcurves(idblock)
    return curves.find(path, index=index) if curves is not None else None


def clear_keys(cloud: bpy.types.Object) -> None:
    """Drop the keys this add-on put on the cloud's modifier inputs; other animation stays."""
    curves = _fcurves(cloud)
    prefix = f'modifiers["{nodes.MODIFIER_NAME}"]'
    for curve in [c for c in curves or () if c.data_path.startswith(prefix)]:
        curves.remove(curve)


def key(idblock: bpy.types.ID, path: str, frame: int, interpolation: str, index: int = -1) -> None:
    """Keyframe a scalar (or one array element) at its current value with this interpolation."""
    idblock.keyframe_insert(path, index=index, frame=frame)
    curve = fcurve(idblock, path, max(index, 0))
    for point in curve.keyframe_points if curve is not None else ():
        if int(round(point.co.x)) == frame:
            point.interpolation = interpolation


def _key_states(states: list[list[bpy.types.Object]], steps: list[Step]) -> None:
    for k, objs in enumerate(states):
        for obj in objs:
            for j, step in enumerate(steps):
                obj.hide_render = obj.hide_viewport = j != k
                key(obj, "hide_render", step.frame, "CONSTANT")
                key(obj, "hide_viewport", step.frame, "CONSTANT")


def _timeline(sc: bpy.types.Scene, steps: list[Step]) -> None:
    sc.frame_start = steps[0].frame
    sc.frame_end = steps[-1].frame + steps[-1].length - 1
    sc.frame_set(sc.frame_start)


def categories(sc: bpy.types.Scene, cloud: bpy.types.Object, camera: bpy.types.Object, hold: int,
               highlight: int = -1) -> list[Step]:  # fmt: skip
    """Step the wind speed through categories 1..5, colouring by kinetic energy."""
    cloudmod.require(cloud, "KE")
    clear_keys(cloud)
    nodes.set_input(cloud, "Mode", scales.MODE_INDEX["KE"])
    nodes.set_input(cloud, "Highlight class", highlight)
    steps = [Step(1 + k * hold, hold, f"cat{k + 1}") for k in range(5)]
    path = nodes.data_path("Wind speed")
    for k, step in enumerate(steps, start=1):
        cloudmod.set_category(cloud, k)
        key(cloud, path, step.frame, "CONSTANT")
    states = scene.build_hud(
        sc, camera, [scene.hud_state(cloud, "KE", category=k, highlight=highlight) for k in range(1, 6)]
    )
    _key_states(states, steps)
    _timeline(sc, steps)
    return steps


def classes(sc: bpy.types.Scene, cloud: bpy.types.Object, camera: bpy.types.Object, hold: int,
            mode: str = "CLASS") -> list[Step]:  # fmt: skip
    """Show each debris class present in colour in turn, the others greyed."""
    cloudmod.require(cloud, mode)
    ids = [c for c in cloud.get("dt_class_ids", []) if c != 0]
    if not ids:
        raise InputError(f"{cloud.get('dt_source', cloud.name)}: no debris classes (only background) to step through")
    info = scene.cloud_info(cloud)
    names = {c["id"]: c["name"] for c in info["classes"]}
    clear_keys(cloud)
    nodes.set_input(cloud, "Mode", scales.MODE_INDEX[mode])
    category = cloudmod.category_of(cloud)
    steps = [Step(1 + k * hold, hold, names.get(c, f"class{c}")) for k, c in enumerate(ids)]
    path = nodes.data_path("Highlight class")
    for step, class_id in zip(steps, ids, strict=True):
        nodes.set_input(cloud, "Highlight class", class_id)
        key(cloud, path, step.frame, "CONSTANT")
    states = scene.build_hud(
        sc, camera, [scene.hud_state(cloud, mode, category=category, highlight=c) for c in ids]
    )
    _key_states(states, steps)
    _timeline(sc, steps)
    return steps


def orbit(sc: bpy.types.Scene, cloud: bpy.types.Object, frames: int, mode: str,
          highlight: int = -1) -> tuple[bpy.types.Object, list[Step]]:  # fmt: skip
    """One turn around the site in `frames` frames; the last frame stops one step short of the first."""
    cloudmod.require(cloud, mode)
    if frames < 2:
        raise InputError(f"an orbit needs at least 2 frames, got {frames}")
    clear_keys(cloud)
    nodes.set_input(cloud, "Mode", scales.MODE_INDEX[mode])
    nodes.set_input(cloud, "Highlight class", highlight)
    camera, pivot = scene.setup_orbit(sc, cloud)
    pivot.rotation_euler = (0.0, 0.0, 0.0)
    key(pivot, "rotation_euler", 1, "LINEAR", index=2)
    pivot.rotation_euler = (0.0, 0.0, 2.0 * math.pi)
    key(pivot, "rotation_euler", frames + 1, "LINEAR", index=2)
    state = scene.hud_state(cloud, mode, category=cloudmod.category_of(cloud), highlight=highlight)
    scene.build_hud(sc, camera, [state])
    steps = [Step(f, 1, f"frame_{f:04d}") for f in range(1, frames + 1)]
    _timeline(sc, steps)
    return camera, steps
