"""Cycles settings and one view's render: the photo (JPEG) plus its Depth and Object Index passes.

Every sample of a pixel goes through the pixel's centre (filter width 0.01 px): Cycles writes the
Depth and Object Index passes from a pixel's first sample, so with the usual 1.5 px filter they
would come from a random point in the pixel and disagree with the camera model at every edge; at
the centre they are exactly what a pinhole camera in COLMAP's convention sees at (col + 0.5,
row + 0.5). At one or two samples per pixel the photo loses nothing by it: with so few samples the
filter only adds jitter. Depth in Cycles is the distance along the optical axis for perspective
cameras (z in the camera frame), which is what the truth depth maps hold.

The passes come out of a multilayer EXR written by the render itself (no compositor, so the same
code runs on Blender 4.2 to 5.x) and are read with addon/io/site/exr.py.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ...core.synth.site_spec import RenderSpec
from ..gpu import use_gpu
from ..io.site import exr

NO_HIT_DEPTH = 1e9  # Cycles writes 1e10 where a ray leaves the scene


def configure(scene: bpy.types.Scene, settings: RenderSpec, seed: int) -> None:
    scene.render.engine = "CYCLES"
    cycles = scene.cycles
    if settings.device == "GPU":
        use_gpu("render.device = 'GPU'")
        cycles.device = "GPU"
    else:
        cycles.device = "CPU"
    cycles.samples = settings.samples
    cycles.use_adaptive_sampling = False
    cycles.use_denoising = settings.denoise
    cycles.seed = seed
    cycles.filter_width = 0.01
    cycles.max_bounces = settings.max_bounces
    cycles.diffuse_bounces = min(settings.max_bounces, 2)
    cycles.glossy_bounces = min(settings.max_bounces, 1)
    cycles.transmission_bounces = 0
    cycles.volume_bounces = 0
    cycles.transparent_max_bounces = 2
    cycles.caustics_reflective = False
    cycles.caustics_refractive = False
    cycles.sample_clamp_indirect = 5.0
    scene.render.use_persistent_data = True  # build the BVH once for all views
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "AgX"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    layer = scene.view_layers[0]
    layer.use_pass_z = True
    layer.use_pass_object_index = True


def _exr_settings(scene: bpy.types.Scene) -> None:
    s = scene.render.image_settings
    if hasattr(s, "media_type"):  # Blender 5.0 splits image, multilayer and video
        s.media_type = "MULTI_LAYER_IMAGE"
    s.file_format = "OPEN_EXR_MULTILAYER"
    s.color_depth = "32"  # depth to full float precision
    s.exr_codec = "NONE"  # fastest to write and read; the file is deleted right after


def _jpeg_settings(scene: bpy.types.Scene, quality: int) -> None:
    s = scene.render.image_settings
    if hasattr(s, "media_type"):
        s.media_type = "IMAGE"
    s.file_format = "JPEG"
    s.color_mode = "RGB"
    s.quality = quality


def _png_settings(scene: bpy.types.Scene) -> None:
    s = scene.render.image_settings
    if hasattr(s, "media_type"):
        s.media_type = "IMAGE"
    s.file_format = "PNG"
    s.color_mode = "RGB"
    s.color_depth = "16"
    s.compression = 0


def render_view(scene: bpy.types.Scene, workdir: Path, stem: str, quality: int,
                lossless: bool = False) -> tuple[Path, np.ndarray, np.ndarray]:  # fmt: skip
    """Render the scene's camera: (JPEG path in workdir, depth (H, W) float32 with inf for no hit, ids (H, W)).
    lossless: a 16-bit PNG instead of the JPEG, for camera effects to finish (addon/site/effects.py)."""
    exr_path = workdir / f"{stem}.exr"
    jpg_path = workdir / f"{stem}.png" if lossless else workdir / f"{stem}.jpg"
    _exr_settings(scene)
    scene.render.filepath = str(exr_path)
    # Named, so the add-on's operator renders the site's scene, not whichever one the window shows.
    bpy.ops.render.render(write_still=True, scene=scene.name)
    if lossless:
        _png_settings(scene)
    else:
        _jpeg_settings(scene, quality)
    bpy.data.images["Render Result"].save_render(str(jpg_path), scene=scene)
    parts = exr.read_parts(exr_path)
    exr_path.unlink()
    depth = exr.find_pass(parts, "Depth").astype(np.float32)
    index = exr.find_pass(parts, "Object Index")
    ids = np.rint(index).astype(np.int64)
    depth = np.where((depth > 0) & (depth < NO_HIT_DEPTH) & (ids > 0), depth, np.inf).astype(np.float32)
    return jpg_path, depth, ids
