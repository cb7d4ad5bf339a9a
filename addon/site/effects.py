"""A consumer drone camera's flaws on a rendered photo: vignetting, sensor noise, motion blur, haze.

The spec's [camera_effects] (core/synth/site_extras.py) turns them on; all are off by default, and then the
render's JPEG is the photo, exactly as before. With any of them on, the render is saved losslessly
(PNG), these effects are applied in numpy, and the photo is written once as JPEG at the spec's
`render.jpeg_quality` (JPEG artefacts being the last flaw). Each view draws its noise from its own
generator (seed, stream 13, view), so a resumed render gives the same photos. The truth (labels,
depth, instances) is geometry and does not change.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...core.synth.site_extras import CameraEffects

STREAM_EFFECTS = 13
HAZE_COLOUR = np.array([0.78, 0.8, 0.83])


def _linear(srgb: np.ndarray) -> np.ndarray:
    return np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)


def _srgb(linear: np.ndarray) -> np.ndarray:
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, linear * 12.92, 1.055 * linear ** (1 / 2.4) - 0.055)


def motion_blur(image: np.ndarray, length_px: float, direction: tuple[float, float]) -> np.ndarray:
    """Average of copies shifted along `direction` (x right, y down) over `length_px`, edges clamped."""
    if length_px <= 0:
        return image
    dx, dy = direction
    norm = math.hypot(dx, dy) or 1.0
    dx, dy = dx / norm, dy / norm
    h, w = image.shape[:2]
    taps = max(2, math.ceil(length_px) + 1)
    rows, cols = np.arange(h)[:, None], np.arange(w)[None, :]
    out = np.zeros_like(image)
    for s in np.linspace(-length_px / 2, length_px / 2, taps):
        r = np.clip(np.rint(rows + s * dy).astype(int), 0, h - 1)
        c = np.clip(np.rint(cols + s * dx).astype(int), 0, w - 1)
        out += image[r, c]
    return out / taps


def apply(image: np.ndarray, fx: CameraEffects, rng: np.random.Generator,
          direction: tuple[float, float] = (1.0, 0.0)) -> np.ndarray:  # fmt: skip
    """(H, W, 3) sRGB in [0, 1] (rows top down) through the lens, the motion, the air and the sensor."""
    h, w = image.shape[:2]
    lin = _linear(np.asarray(image, np.float64))
    lin = motion_blur(lin, fx.motion_blur_px, direction)
    if fx.haze:
        lin = lin * (1.0 - fx.haze) + fx.haze * _linear(HAZE_COLOUR)
    if fx.vignetting:
        y, x = np.mgrid[0:h, 0:w]
        r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        lin = lin * (1.0 - fx.vignetting * (1.0 - (1.0 - r2 * 0.5) ** 4) / (1.0 - 0.5**4))[..., None]
    out = _srgb(lin)
    if fx.noise:
        # Shot noise grows with the signal, read noise does not; `noise` is the total at mid-grey. A little of
        # it is shared by the three channels, as a Bayer sensor's demosaicking makes it.
        sigma = fx.noise / 255.0 * np.sqrt(0.2 + 0.8 * lin / 0.214)
        grain = rng.normal(0.0, 1.0, (h, w, 3)) * 0.8 + rng.normal(0.0, 1.0, (h, w, 1)) * 0.6
        out = out + sigma * grain
    return np.clip(out, 0.0, 1.0)


def finish_photo(png: Path, jpg: Path, fx: CameraEffects, rng: np.random.Generator, direction: tuple[float, float],
                 quality: int) -> None:  # fmt: skip
    """Read a lossless render through Blender's image loader, apply the effects and write the JPEG."""
    import bpy

    image = bpy.data.images.load(str(png), check_existing=False)
    try:
        w, h = image.size
        px = np.empty(w * h * 4, np.float32)
        image.pixels.foreach_get(px)
        rgba = px.reshape(h, w, 4)[::-1].copy()  # Blender's rows start at the bottom
        rgba[..., :3] = apply(rgba[..., :3], fx, rng, direction)
        out = bpy.data.images.new(f"{png.stem}_photo", w, h, alpha=False)
        try:
            out.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).ravel())
            out.file_format = "JPEG"
            out.save(filepath=str(jpg), quality=quality)
        finally:
            bpy.data.images.remove(out)
    finally:
        bpy.data.images.remove(image)
    png.unlink()


def image_direction(R: np.ndarray, motion: np.ndarray) -> tuple[float, float]:
    """The drone's motion (world) as a direction in the photo: x right, y down (COLMAP's camera axes)."""
    d = (float(R[0] @ motion), float(R[1] @ motion))
    return d if math.hypot(*d) > 1e-9 else (1.0, 0.0)
