"""Render settings, stills, frame sequences, and MP4 through Blender's own FFmpeg output.

Animations render each distinct state once (a held category is one PNG) and the video sequencer
holds it for its frames while encoding, so five categories cost five renders, not five seconds of
frames.
"""

from __future__ import annotations

import time
from pathlib import Path

import bpy

from ..core.errors import DebrisTwinError
from . import scene as scenemod

ENCODE_SCENE = "DebrisTwin Encode"


def engine_id(engine: str) -> str:
    """Blender's identifier for 'cycles' or 'eevee' (EEVEE is BLENDER_EEVEE_NEXT in 4.2-4.5)."""
    if engine == "cycles":
        return "CYCLES"
    items = [i.identifier for i in bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items]
    for candidate in ("BLENDER_EEVEE_NEXT", "BLENDER_EEVEE"):
        if candidate in items:
            return candidate
    raise DebrisTwinError(f"this Blender has no EEVEE engine (engines: {', '.join(items)})")


def _image_output(settings: bpy.types.ImageFormatSettings) -> None:
    if hasattr(settings, "media_type"):  # Blender 5.0 splits images from video
        settings.media_type = "IMAGE"
    settings.file_format = "PNG"
    settings.color_mode = "RGB"
    settings.color_depth = "8"
    settings.compression = 15


def configure(
    scene: bpy.types.Scene,
    *,
    engine: str = "cycles",
    samples: int = 16,
    resolution: tuple[int, int] = (1280, 720),
    denoise: bool = False,
    device: str = "CPU",
) -> None:
    """Engine, size and a look in which the stored colours come out unchanged."""
    render = scene.render
    render.engine = engine_id(engine)
    render.resolution_x, render.resolution_y = resolution
    render.resolution_percentage = 100
    render.pixel_aspect_x = render.pixel_aspect_y = 1.0
    _image_output(render.image_settings)
    if render.engine == "CYCLES":
        scene.cycles.device = device
        scene.cycles.samples = samples
        scene.cycles.preview_samples = min(samples, 16)
        # Emission-only shading has no lighting noise to remove; denoising would only blur edges.
        scene.cycles.use_denoising = denoise
    else:
        scene.eevee.taa_render_samples = samples
    scenemod.configure_look(scene)


def render_still(scene: bpy.types.Scene, path: Path) -> float:
    """Render the current frame to a PNG; returns seconds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    scene.render.filepath = str(path)
    start = time.perf_counter()
    with _ActiveScene(scene):
        bpy.ops.render.render(write_still=True)
    if not path.is_file():
        raise DebrisTwinError(f"{path}: Blender did not write the render")
    return time.perf_counter() - start


class _ActiveScene:
    """Make `scene` the window's scene while rendering (the render operator renders that one)."""

    def __init__(self, scene: bpy.types.Scene) -> None:
        self.scene = scene
        self.window = bpy.context.window
        self.previous = None

    def __enter__(self) -> None:
        if self.window is not None and self.window.scene != self.scene:
            self.previous = self.window.scene
            self.window.scene = self.scene

    def __exit__(self, *exc: object) -> None:
        if self.previous is not None:
            self.window.scene = self.previous


def encode_video(scene: bpy.types.Scene, frames: list[tuple[Path, int]], path: Path, fps: int) -> float:
    """MP4 (H.264) of PNGs each held for its number of frames; returns seconds."""
    if not bpy.app.build_options.codec_ffmpeg:
        raise DebrisTwinError("this Blender build has no FFmpeg: no MP4 (the PNG frames are written)")
    start = time.perf_counter()
    old = bpy.data.scenes.get(ENCODE_SCENE)
    if old is not None:
        bpy.data.scenes.remove(old)
    enc = bpy.data.scenes.new(ENCODE_SCENE)
    try:
        editor = enc.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences  # 4.2 calls them sequences
        first = 1
        for i, (png, hold) in enumerate(frames):
            strip = strips.new_image(name=f"frame{i}", filepath=str(png), channel=1, frame_start=first)
            strip.frame_final_duration = hold
            first += hold
        enc.frame_start, enc.frame_end = 1, first - 1
        render = enc.render
        render.resolution_x = scene.render.resolution_x
        render.resolution_y = scene.render.resolution_y
        render.resolution_percentage = 100
        render.fps, render.fps_base = fps, 1.0
        render.use_sequencer = True
        settings = render.image_settings
        if hasattr(settings, "media_type"):
            settings.media_type = "VIDEO"
        settings.file_format = "FFMPEG"
        render.ffmpeg.format = "MPEG4"
        render.ffmpeg.codec = "H264"
        render.ffmpeg.constant_rate_factor = "HIGH"
        render.ffmpeg.ffmpeg_preset = "GOOD"
        render.ffmpeg.gopsize = max(1, fps)
        render.ffmpeg.audio_codec = "NONE"
        enc.view_settings.view_transform = "Standard"
        enc.render.dither_intensity = 0.0
        path.parent.mkdir(parents=True, exist_ok=True)
        render.filepath = str(path)
        render.use_file_extension = False
        with _ActiveScene(enc):
            bpy.ops.render.render(animation=True, scene=enc.name)
    finally:
        bpy.data.scenes.remove(enc)
    if not path.is_file() or path.stat().st_size == 0:
        raise DebrisTwinError(f"{path}: Blender's FFmpeg output wrote no video")
    return time.perf_counter() - start
