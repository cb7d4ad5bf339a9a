"""COLMAP images as Blender cameras, in the same local frame as the imported clouds."""

from __future__ import annotations

from pathlib import Path

import bpy
from mathutils import Matrix

from .io import colmap

COLLECTION = "DebrisTwin COLMAP cameras"
SENSOR_MM = 36.0
# COLMAP cameras look down +z with y down; Blender's look down -z with y up.
_FLIP = Matrix(((1, 0, 0), (0, -1, 0), (0, 0, -1)))


def camera_matrix(image: colmap.Image) -> Matrix:
    """Blender world matrix of a COLMAP image's camera."""
    r = Matrix([list(row) for row in image.rotation])
    world = (r.transposed() @ _FLIP).to_4x4()
    world.translation = tuple(float(v) for v in image.centre)
    return world


def apply_intrinsics(data: bpy.types.Camera, cam: colmap.Camera) -> None:
    """Focal length and principal point; the scene must render at cam.width x cam.height to match."""
    big = max(cam.width, cam.height)
    data.type = "PERSP"
    data.sensor_fit = "HORIZONTAL" if cam.width >= cam.height else "VERTICAL"
    data.sensor_width = data.sensor_height = SENSOR_MM
    if data.sensor_fit == "HORIZONTAL":
        data.lens = cam.fx * SENSOR_MM / cam.width
    else:
        data.lens = cam.fy * SENSOR_MM / cam.height
    data.shift_x = (cam.width / 2 - cam.cx) / big
    data.shift_y = (cam.cy - cam.height / 2) / big


def import_cameras(scene: bpy.types.Scene, folder: Path) -> list[bpy.types.Object]:
    """One camera object per registered image, in a collection of their own. Raises InputError."""
    cameras, images = colmap.read_model(folder)
    collection = bpy.data.collections.get(COLLECTION) or bpy.data.collections.new(COLLECTION)
    if collection.name not in scene.collection.children:
        scene.collection.children.link(collection)
    out = []
    for image in images:
        cam = cameras[image.camera_id]
        data = bpy.data.cameras.new(image.name)
        apply_intrinsics(data, cam)
        data.display_size = 0.5
        obj = bpy.data.objects.new(image.name, data)
        collection.objects.link(obj)
        obj.matrix_world = camera_matrix(image)
        obj["colmap_image_id"] = image.id
        obj["colmap_camera_id"] = cam.id
        obj["colmap_model"] = cam.model
        obj["colmap_size"] = [cam.width, cam.height]
        obj["colmap_params"] = list(cam.params)
        if cam.model not in colmap.UNDISTORTED or abs(cam.fx - cam.fy) > 1e-6 * cam.fx:
            obj["colmap_note"] = "lens distortion and fx != fy are not modelled by the Blender camera"
        out.append(obj)
    return out
