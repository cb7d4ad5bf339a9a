"""Camera poses that fit a site's bounding box into the part of the frame the legend leaves free.

numpy only, no bpy: scene.py applies the poses. Frame coordinates u (right) and v (up) run 0..1
over the rendered image, like bpy_extras.object_utils.world_to_camera_view. The site goes into
`site_region`; the title band above it and the legend column on the right stay clear.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SENSOR_MM = 36.0
LENS_MM = 35.0
TITLE_BAND = 0.13  # top fraction of the frame kept for title and subtitle
LEGEND_WIDTH_H = 0.40  # legend column width, in frame heights
EDGE = 0.03  # free border, in frame heights


@dataclass(frozen=True)
class Region:
    u0: float
    u1: float
    v0: float
    v1: float

    @property
    def centre(self) -> tuple[float, float]:
        return (self.u0 + self.u1) / 2, (self.v0 + self.v1) / 2


@dataclass(frozen=True)
class Pose:
    location: np.ndarray  # (3,) world position
    rotation: np.ndarray  # (3, 3) camera-to-world rotation; columns are camera x, y, z axes
    ortho: bool
    ortho_scale: float
    lens_mm: float
    shift_x: float
    shift_y: float
    clip_start: float
    clip_end: float


def site_region(width: int, height: int) -> Region:
    aspect = width / height
    edge_u = EDGE / aspect
    return Region(edge_u, 1.0 - LEGEND_WIDTH_H / aspect - edge_u, EDGE, 1.0 - TITLE_BAND)


def _shift(region: Region, width: int, height: int) -> tuple[float, float]:
    # Blender shifts in units of the frame's larger side; the optical axis lands at the region centre.
    big = max(width, height)
    uc, vc = region.centre
    return (0.5 - uc) * width / big, (0.5 - vc) * height / big


def _corners(bmin: np.ndarray, bmax: np.ndarray) -> np.ndarray:
    return np.array([[x, y, z] for x in (bmin[0], bmax[0]) for y in (bmin[1], bmax[1]) for z in (bmin[2], bmax[2])])


def view_axes(azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera right, up and forward for a camera at compass azimuth (0 north, 90 east) and elevation."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    towards_camera = np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])
    forward = -towards_camera
    if elevation_deg >= 89.999:
        # Straight down the azimuth would be undefined: north is up in the image.
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return right, up, forward


def _rotation(right: np.ndarray, up: np.ndarray, forward: np.ndarray) -> np.ndarray:
    return np.column_stack([right, up, -forward])


def _half_tan(region: Region, width: int, height: int, lens_mm: float) -> tuple[float, float]:
    big = max(width, height)
    t = SENSOR_MM / 2.0 / lens_mm
    return t * width / big * (region.u1 - region.u0), t * height / big * (region.v1 - region.v0)


def perspective_distance(
    bmin: np.ndarray, bmax: np.ndarray, axes: tuple[np.ndarray, np.ndarray, np.ndarray],
    region: Region, width: int, height: int, lens_mm: float = LENS_MM, margin: float = 1.04,
) -> float:  # fmt: skip
    """Distance from the box centre along -forward at which every corner falls inside the region."""
    right, up, forward = axes
    centre = (bmin + bmax) / 2
    q = _corners(bmin, bmax) - centre
    ax, ay = _half_tan(region, width, height, lens_mm)
    x, y, z = q @ right, q @ up, q @ forward
    need = np.maximum(np.abs(x) * margin / ax - z, np.abs(y) * margin / ay - z)
    return float(max(need.max(), 1e-3 - z.min()))


def oblique_pose(
    bmin: np.ndarray, bmax: np.ndarray, width: int, height: int, *,
    azimuth_deg: float = 225.0, elevation_deg: float = 35.0, lens_mm: float = LENS_MM,
    distance: float | None = None,
) -> Pose:  # fmt: skip
    bmin, bmax = np.asarray(bmin, float), np.asarray(bmax, float)
    region = site_region(width, height)
    axes = view_axes(azimuth_deg, elevation_deg)
    if distance is None:
        distance = perspective_distance(bmin, bmax, axes, region, width, height, lens_mm)
    centre = (bmin + bmax) / 2
    diag = float(np.linalg.norm(bmax - bmin))
    sx, sy = _shift(region, width, height)
    return Pose(
        location=centre - distance * axes[2],
        rotation=_rotation(*axes),
        ortho=False,
        ortho_scale=1.0,
        lens_mm=lens_mm,
        shift_x=sx,
        shift_y=sy,
        clip_start=min(0.1, distance / 100.0),
        clip_end=distance + 2.0 * diag + 100.0,
    )


def orbit_distance(
    bmin: np.ndarray, bmax: np.ndarray, width: int, height: int, *,
    elevation_deg: float = 35.0, lens_mm: float = LENS_MM, steps: int = 36,
) -> float:  # fmt: skip
    """One distance that fits the site from every azimuth of an orbit."""
    bmin, bmax = np.asarray(bmin, float), np.asarray(bmax, float)
    region = site_region(width, height)
    return max(
        perspective_distance(bmin, bmax, view_axes(360.0 * k / steps, elevation_deg), region, width, height, lens_mm)
        for k in range(steps)
    )


def top_pose(bmin: np.ndarray, bmax: np.ndarray, width: int, height: int, margin: float = 1.04) -> Pose:
    """Orthographic map view, north up."""
    bmin, bmax = np.asarray(bmin, float), np.asarray(bmax, float)
    region = site_region(width, height)
    big = max(width, height)
    extent = np.maximum(bmax - bmin, 1e-3)
    scale = margin * max(
        extent[0] / (width / big * (region.u1 - region.u0)),
        extent[1] / (height / big * (region.v1 - region.v0)),
    )
    centre = (bmin + bmax) / 2
    clearance = max(float(extent.max()), 10.0)
    sx, sy = _shift(region, width, height)
    return Pose(
        location=np.array([centre[0], centre[1], bmax[2] + clearance]),
        rotation=_rotation(*view_axes(0.0, 90.0)),
        ortho=True,
        ortho_scale=float(scale),
        lens_mm=LENS_MM,
        shift_x=sx,
        shift_y=sy,
        clip_start=0.1,
        clip_end=clearance + float(extent[2]) + 100.0,
    )
