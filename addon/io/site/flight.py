"""Drone flight plans (no bpy): a lawnmower grid of nadir photos plus optional oblique passes.

Poses are COLMAP's cam_from_world (x right, y down, z forward). On a nadir line the top of the
image points the way the drone flies, so return lines are turned 180 degrees, as on a real
mission; oblique passes look forward and down at `tilt_deg` from the vertical, one pass per
heading (heading, heading + 90, ...), flown back from the site so that their views cover it.
Footprints are computed on the plane through the site centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ....core.errors import InputError
from ....core.io.cameras import look_at
from ....core.synth.site_spec import SiteSpec


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def of(cls, spec: SiteSpec) -> Intrinsics:
        w, h = spec.camera.resolution
        f = spec.camera.focal_mm / spec.camera.sensor_width_mm * w
        return cls(w, h, f, f, w / 2.0, h / 2.0)

    def corner_rays(self) -> np.ndarray:
        """(4, 3) camera-frame directions (z = 1) through the image corners."""
        u = np.array([0.0, self.width, self.width, 0.0])
        v = np.array([0.0, 0.0, self.height, self.height])
        return np.column_stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones(4)])


@dataclass(frozen=True)
class Shot:
    name: str
    R: np.ndarray  # cam_from_world rotation
    t: np.ndarray
    kind: str  # "nadir" or "oblique"
    line: int

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


def _line_counts(lengths: np.ndarray, total: int) -> np.ndarray:
    """Photos per line for `total` photos spread by length (largest remainder), at least one each."""
    if total < len(lengths):
        raise ValueError(f"{total} images cannot cover {len(lengths)} flight lines")
    share = lengths / lengths.sum() * total
    counts = np.maximum(np.floor(share).astype(int), 1)
    while counts.sum() > total:
        counts[np.argmax(counts - share)] -= 1
    order = np.argsort(-(share - counts), kind="stable")
    k = 0
    while counts.sum() < total:
        counts[order[k % len(order)]] += 1
        k += 1
    return counts


def _grid_lines(
    extent: tuple[float, float, float, float], heading_rad: float, across_m: float, along_m: float,
    sidelap: float, overlap: float, shift: np.ndarray,
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Flight lines [(start, end, photos)] over the extent along `heading`, serpentine."""
    xmin, xmax, ymin, ymax = extent
    d = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    c = np.array([-d[1], d[0]])
    corners = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]])
    centre = corners.mean(axis=0)
    pd, pc = (corners - centre) @ d, (corners - centre) @ c
    span_d, span_c = pd.max() - pd.min(), pc.max() - pc.min()
    step_c = max((1.0 - sidelap) * across_m, 1e-3)
    step_d = max((1.0 - overlap) * along_m, 1e-3)
    # Enough lines that the outer footprints reach the extent's edges.
    n_lines = max(1, math.ceil(max(span_c - across_m, 0.0) / step_c) + 1)
    n_photos = max(1, math.ceil(max(span_d - along_m, 0.0) / step_d) + 1)
    half_d = (n_photos - 1) * step_d / 2
    lines = []
    for i in range(n_lines):
        offset = (i - (n_lines - 1) / 2) * step_c
        a = centre + c * offset - d * half_d + shift
        b = centre + c * offset + d * half_d + shift
        lines.append((a, b, n_photos) if i % 2 == 0 else (b, a, n_photos))
    return lines


def plan(spec: SiteSpec, ground_z: float) -> list[Shot]:
    """The shots of the whole flight, in flying order, named 0000.jpg, 0001.jpg, ..."""
    fl = spec.flight
    k = Intrinsics.of(spec)
    rng = np.random.default_rng([spec.seed, 5])
    alt = fl.altitude_m
    m = fl.margin_m
    xmin, xmax, ymin, ymax = spec.extent
    extent = (xmin - m, xmax + m, ymin - m, ymax + m)
    heading = math.radians(fl.heading_deg)
    across = alt * k.width / k.fx  # image x runs across the track
    along = alt * k.height / k.fy
    passes: list[tuple[str, float, float, list]] = [
        ("nadir", heading, 0.0, _grid_lines(extent, heading, across, along, fl.sidelap, fl.overlap, np.zeros(2)))
    ]
    ob = fl.oblique
    tilt = math.radians(ob.tilt_deg)
    for p in range(ob.passes):
        look = heading + p * math.pi / 2
        d = np.array([math.cos(look), math.sin(look)])
        slant = alt / math.cos(tilt)
        # Fly back from the site by the forward reach of the view, so the view centres fall on it.
        shift = -d * alt * math.tan(tilt)
        lines = _grid_lines(extent, look, slant * k.width / k.fx, slant * k.height / k.fy / math.cos(tilt),
                            ob.sidelap, ob.overlap, shift)  # fmt: skip
        passes.append(("oblique", look, tilt, lines))
    all_lines = [(kind, look, tl, a, b, n) for kind, look, tl, lines in passes for a, b, n in lines]
    if fl.images:
        lengths = np.array([np.hypot(*(b - a)) + 1.0 for _, _, _, a, b, _ in all_lines])
        if fl.images < len(all_lines):
            raise InputError(
                f"{spec.source}: key 'flight.images' {fl.images} is fewer than the {len(all_lines)} flight lines "
                "that overlap and sidelap give (raise it, or lower the sidelap)"
            )
        counts = _line_counts(lengths, fl.images)
        all_lines = [(kind, look, tl, a, b, int(n)) for (kind, look, tl, a, b, _), n in zip(all_lines, counts,
                                                                                            strict=True)]  # fmt: skip
    shots = []
    z = ground_z + alt
    for line_no, (kind, look, tl, a, b, n) in enumerate(all_lines):
        fractions = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
        length = float(np.hypot(*(b - a)))
        # A line can shrink to one point when the footprint spans the site; it still has a heading.
        heading = math.radians(fl.heading_deg)
        travel = (b - a) / length if length > 1e-6 else np.array([math.cos(heading), math.sin(heading)])
        for s in fractions:
            xy = a + (b - a) * s
            centre = np.array([xy[0], xy[1], z]) + rng.normal(0.0, fl.position_jitter_m, 3)
            if kind == "nadir":
                target = centre - np.array([0.0, 0.0, 1.0])
                up = np.array([travel[0], travel[1], 0.0])
            else:
                ahead = np.array([math.cos(look), math.sin(look), 0.0])
                target = centre + ahead * math.sin(tl) - np.array([0.0, 0.0, math.cos(tl)])
                up = np.array([0.0, 0.0, 1.0])
            R, _ = look_at(centre, target, up)
            R = _jitter(rng, fl.attitude_jitter_deg) @ R
            shots.append(Shot(f"{len(shots):04d}.jpg", R, -R @ centre, kind, line_no))
    return shots


def gps_errors(spec: SiteSpec, n_shots: int, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) ENU metres added to the true camera centres to make the photos' GPS, in flying order.

    The spec's noise model: independent normal errors with `gps_noise_m` east and north and
    `gps_vertical_noise_m` up (1.5 x the horizontal when not given), plus an altitude drift growing
    linearly from 0 at the first photo to `gps_altitude_drift_m` at the last, as a consumer camera's
    barometric or GPS height wanders over a flight. The draws are those made before the drift existed,
    so a spec without the newer keys gives the same positions as before.
    """
    fl = spec.flight
    vertical = 1.5 * fl.gps_noise_m if fl.gps_vertical_noise_m is None else fl.gps_vertical_noise_m
    noise = rng.normal(0.0, 1.0, (n_shots, 3)) * np.array([fl.gps_noise_m, fl.gps_noise_m, vertical])
    if fl.gps_altitude_drift_m and n_shots > 1:
        noise[:, 2] += fl.gps_altitude_drift_m * np.linspace(0.0, 1.0, n_shots)
    return noise


def _jitter(rng: np.random.Generator, degrees: float) -> np.ndarray:
    """A small random rotation (roll, pitch, yaw about the camera axes), as a gimbal holds it."""
    if degrees <= 0:
        return np.eye(3)
    rx, ry, rz = np.radians(rng.normal(0.0, degrees, 3))
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def ground_footprint(shots: list[Shot], k: Intrinsics, plane_z: float) -> tuple[float, float, float, float]:
    """Plan bounding box of where all views' corner rays meet the plane z = plane_z."""
    rays_cam = k.corner_rays()
    pts = []
    for s in shots:
        rays = rays_cam @ s.R  # world directions (R^T applied to each row)
        c = s.center
        t = (plane_z - c[2]) / rays[:, 2]
        pts.append(c[:2] + rays[:, :2] * t[:, None])
    p = np.concatenate(pts)
    return float(p[:, 0].min()), float(p[:, 0].max()), float(p[:, 1].min()), float(p[:, 1].max())
