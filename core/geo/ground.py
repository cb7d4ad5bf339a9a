"""Ground registration: robust plane fits and the rotation that makes the ground the xy plane."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Plane:
    """Plane through `point` with unit `normal` pointing up (+z side)."""

    normal: np.ndarray
    point: np.ndarray
    rms: float  # of the inliers' distances to the plane
    n_inliers: int

    @property
    def slope_deg(self) -> float:
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1.0, 1.0))))

    def rotation_to_horizontal(self) -> np.ndarray:
        """R with R @ normal = +z, the smallest such rotation (Rodrigues), so azimuths are kept."""
        n = self.normal
        axis = np.cross(n, [0.0, 0.0, 1.0])
        s = np.linalg.norm(axis)
        c = n[2]
        if s < 1e-12:
            return np.eye(3)
        k = axis / s
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total least squares plane (normal up, centroid) through (N, 3) points."""
    centroid = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centroid, full_matrices=False)
    normal = vt[-1]
    if normal[2] < 0:
        normal = -normal
    return normal, centroid


def fit_plane_ransac(
    points: np.ndarray,
    tolerance: float,
    iterations: int = 256,
    seed: int = 0,
    max_points: int = 20000,
    refine_points: np.ndarray | None = None,
) -> Plane:
    """RANSAC (vectorised over all hypotheses at once), then least squares on the inliers.

    `refine_points` (default: `points`) are the points the final least-squares fit uses: RANSAC
    can run on a robust subset (the lowest point per cell) while the fit uses all the ground,
    which the lowest points alone would put a few noise sigmas too low.

    Hypotheses steeper than 45 degrees are discarded: the ground of a jobsite is never a wall,
    and a wall of a building frame can otherwise win on a small site.
    """
    rng = np.random.default_rng(seed)
    candidates = points
    if len(candidates) > max_points:
        candidates = candidates[rng.choice(len(candidates), max_points, replace=False)]
    triples = candidates[rng.integers(0, len(candidates), size=(iterations, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    valid = lengths > 1e-9
    normals[valid] /= lengths[valid, None]
    valid &= np.abs(normals[:, 2]) > np.cos(np.radians(45.0))
    if not valid.any():
        normal, centroid = fit_plane_lsq(candidates)
    else:
        normals, origins = normals[valid], triples[valid, 0]
        distances = np.abs((candidates[None, :, :] - origins[:, None, :]) @ normals[..., None])[..., 0]
        best = int(np.argmax((distances < tolerance).sum(axis=1)))
        inliers = candidates[distances[best] < tolerance]
        normal, centroid = fit_plane_lsq(inliers)
    # Refine on every point near the plane, not only the sampled candidates.
    points = points if refine_points is None else refine_points
    if len(points) > 10 * max_points:
        points = points[rng.choice(len(points), 10 * max_points, replace=False)]
    for _ in range(3):
        d = (points - centroid) @ normal
        near = np.abs(d) < tolerance
        if near.sum() < 3:
            break
        normal, centroid = fit_plane_lsq(points[near])
    d = (points - centroid) @ normal
    near = np.abs(d) < tolerance
    rms = float(np.sqrt(np.mean(d[near] ** 2))) if near.any() else float("nan")
    return Plane(normal, centroid, rms, int(near.sum()))


def fit_height_plane_robust(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, min_sigma: float = 0.01, rounds: int = 4
) -> tuple[np.ndarray, np.ndarray, float]:
    """z = a x + b y + c by least squares with MAD outlier rejection.

    Returns (coefficients [a, b, c], inlier mask, inlier RMS). Rejection handles clutter
    (a container's roof, a kerb) that can sit in the ring of ground around an object.
    """
    design = np.column_stack([x, y, np.ones_like(x)])
    # Start from the lower half: clutter in a ring is above the ground (a roof, a pallet), and a
    # first fit through it can tilt far enough that rejection then keeps the clutter.
    spread = max(1.4826 * float(np.median(np.abs(z - np.median(z)))), min_sigma)
    keep = z <= np.median(z) + 3.0 * spread
    if keep.sum() < 3:
        keep = np.ones(len(z), dtype=bool)
    coef = np.zeros(3)
    for _ in range(rounds):
        coef, *_ = np.linalg.lstsq(design[keep], z[keep], rcond=None)
        residual = z - design @ coef
        mad = np.median(np.abs(residual[keep] - np.median(residual[keep])))
        limit = 3.0 * max(1.4826 * mad, min_sigma)
        new_keep = np.abs(residual) <= limit
        if new_keep.sum() < 3 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    residual = z - design @ coef
    rms = float(np.sqrt(np.mean(residual[keep] ** 2)))
    return coef, keep, rms
