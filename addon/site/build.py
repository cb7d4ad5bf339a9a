"""Blender scene of a laid-out site: meshes, materials, per-object pass indices, sun and sky, camera."""

from __future__ import annotations

import math

import bpy
import numpy as np
from mathutils import Matrix, Vector

from ..io.site.geometry import Mesh
from ..io.site.layout import GROUND_ID, Placed, Site
from . import materials

COLLECTION = "DebrisTwin Site"
CAMERA = "drone_camera"

# Colours per preset family, picked by each object's seeded tint (linear RGB).
PALETTES = {
    "portable_toilet": [(0.03, 0.12, 0.45), (0.05, 0.3, 0.08), (0.75, 0.25, 0.02), (0.5, 0.4, 0.25), (0.3, 0.32, 0.35)],
    "girder": [(0.3, 0.06, 0.03), (0.25, 0.25, 0.27), (0.1, 0.13, 0.2), (0.5, 0.38, 0.12)],
    "metal_pipe": [(0.05, 0.05, 0.05), (0.4, 0.41, 0.42), (0.22, 0.11, 0.05)],
    "container": [(0.4, 0.05, 0.03), (0.04, 0.12, 0.35), (0.08, 0.25, 0.1), (0.7, 0.3, 0.04), (0.7, 0.7, 0.68)],
    "vehicle": [(0.8, 0.8, 0.8), (0.45, 0.46, 0.48), (0.5, 0.04, 0.03), (0.03, 0.03, 0.03), (0.75, 0.5, 0.02)],
    "fence": [(0.04, 0.18, 0.06), (0.03, 0.03, 0.03), (0.04, 0.08, 0.25)],
    "plywood": [(1.0, 0.97, 0.9), (0.95, 0.88, 0.75), (1.0, 0.92, 0.8)],
}


def _colour(obj: Placed) -> tuple[float, float, float, float]:
    family = {"pipe": "metal_pipe", "pipe_bundle": "metal_pipe", "plywood_stack": "plywood"}.get(obj.kind, obj.kind)
    if obj.class_id == 3:
        return (1.0, 1.0, 1.0, 1.0)
    palette = PALETTES.get(family)
    if palette is None:
        return (0.8, 0.8, 0.8, 1.0)
    return (*palette[int(obj.tint * len(palette)) % len(palette)], 1.0)


def mesh_data(name: str, mesh: Mesh, slots: tuple[str, ...]) -> bpy.types.Mesh:
    """A Blender mesh from arrays with foreach_set (no Python loop over vertices or faces)."""
    me = bpy.data.meshes.new(name)
    n, m = len(mesh.vertices), len(mesh.faces)
    me.vertices.add(n)
    me.vertices.foreach_set("co", mesh.vertices.astype(np.float32).ravel())
    me.loops.add(3 * m)
    me.loops.foreach_set("vertex_index", mesh.faces.astype(np.int32).ravel())
    me.polygons.add(m)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
    me.polygons.foreach_set("material_index", mesh.material.astype(np.int32))
    me.polygons.foreach_set("use_smooth", mesh.smooth)
    part = me.attributes.new("part", "FLOAT", "FACE")
    part.data.foreach_set("value", mesh.part.astype(np.float32))
    me.update()
    for slot in slots:
        me.materials.append(materials.get(slot))
    return me


def _link(collection: bpy.types.Collection, name: str, data: bpy.types.ID | None) -> bpy.types.Object:
    ob = bpy.data.objects.new(name, data)
    collection.objects.link(ob)
    return ob


def build_scene(site: Site, scene: bpy.types.Scene) -> bpy.types.Object:
    """Fill `scene` with the site; returns the camera object (posed per shot by the renderer)."""
    collection = bpy.data.collections.new(COLLECTION)
    scene.collection.children.link(collection)

    ground_mesh = site.ground.mesh()
    me = mesh_data("ground", ground_mesh, ("ground_photo" if site.spec.ground.texture == "photo" else "ground",))
    for name, values in (("gravel", site.ground.gravel), ("grass", site.ground.grass)):
        attr = me.attributes.new(name, "FLOAT", "POINT")
        attr.data.foreach_set("value", values.astype(np.float32).ravel())
    ground = _link(collection, "ground", me)
    ground.pass_index = GROUND_ID

    for obj in site.objects:
        ob = _link(collection, obj.name, mesh_data(obj.name, obj.mesh, obj.materials))
        ob.matrix_world = Matrix(obj.matrix.tolist())
        ob.pass_index = obj.id
        ob.color = _colour(obj)
        ob["debris_twin_id"] = obj.id
        ob["debris_twin_class"] = obj.class_id
        if obj.kind == "tree_shadow":  # casts its shadow on the site; the drone's camera never sees it
            ob.visible_camera = False

    light = site.lighting
    sun_data = bpy.data.lights.new("sun", "SUN")
    # Overcast (a camera effect of the spec): the sun fades behind cloud, its shadows soften, the grey sky fills.
    overcast = site.spec.camera_effects.overcast
    sun_data.energy = light.sun_strength * (1.0 - 0.9 * overcast)
    sun_data.color = light.sun_color
    sun_data.angle = math.radians(light.sun_angle_deg + 60.0 * overcast)
    sun = _link(collection, "sun", sun_data)
    el, az = math.radians(light.sun_elevation_deg), math.radians(light.sun_azimuth_deg)
    towards_sun = Vector((math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)))
    # A sun light shines along its local -Z.
    sun.rotation_euler = towards_sun.to_track_quat("Z", "Y").to_euler()

    world = bpy.data.worlds.new("site_sky")
    if world.node_tree is None:  # Blender before 5.0 makes worlds without nodes
        world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    sky = np.array(light.sky_color) * (1.0 - overcast) + np.array([0.85, 0.87, 0.9]) * overcast
    background.inputs["Color"].default_value = (*sky, 1.0)
    background.inputs["Strength"].default_value = light.sky_strength * (1.0 + 2.5 * overcast)
    scene.world = world

    k = site.intrinsics
    cam_data = bpy.data.cameras.new(CAMERA)
    cam_data.lens = site.spec.camera.focal_mm
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = site.spec.camera.sensor_width_mm
    cam_data.clip_start = 0.1
    cam_data.clip_end = 10000.0
    camera = _link(collection, CAMERA, cam_data)
    scene.camera = camera
    scene.render.resolution_x, scene.render.resolution_y = k.width, k.height
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    if site.shots:
        pose_camera(camera, site.shots[0].R, site.shots[0].t)
    return camera


def blender_from_colmap(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix_world of a Blender camera (looks down -Z, +Y up) with COLMAP pose cam_from_world (R, t)."""
    m = np.eye(4)
    # Camera axes in world: x right = R[0], Blender y up = -(image down) = -R[1], Blender z back = -R[2].
    m[:3, :3] = np.column_stack([R[0], -R[1], -R[2]])
    m[:3, 3] = -R.T @ t
    return m


def pose_camera(camera: bpy.types.Object, R: np.ndarray, t: np.ndarray) -> None:
    camera.matrix_world = Matrix(blender_from_colmap(R, t).tolist())
