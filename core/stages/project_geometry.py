"""project's geometry: the cloud in columns that a view's frustum culls, each view's pixels and depths of the
points, and the z-buffer of patches that tells the visible ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write
from ..io.cameras import Camera, View

NEAR_M = 1e-3
TILE_POINTS = 4096  # points per column of the culling grid, on average


class _TiledCloud:
    """The points sorted into columns of a horizontal grid, so that a view projects only the columns
    its frustum can reach (a nadir view of a survey sees a small part of the site).

    Coordinates are stored relative to their mean as float32 (3, N): that keeps millimetres on any
    site and the rows contiguous for R @ P. Results are in this sorted order; `order` maps back.
    """

    def __init__(self, xyz: np.ndarray) -> None:
        n = len(xyz)
        finite = np.isfinite(xyz).all(axis=1)
        self.origin = xyz[finite].mean(axis=0) if finite.any() else np.zeros(3)
        local = (xyz - self.origin).astype(np.float32)
        side = int(np.clip(np.sqrt(n / TILE_POINTS), 1, 64))
        tile = np.full(n, side * side, dtype=np.int64)  # non-finite points go to a last, unused tile
        if finite.any():
            lo, hi = local[finite, :2].min(axis=0), local[finite, :2].max(axis=0)
            cell = np.floor((local[finite, :2] - lo) / np.maximum(hi - lo, 1e-6) * side).astype(np.int64)
            cell = np.clip(cell, 0, side - 1)
            tile[finite] = cell[:, 0] * side + cell[:, 1]
        self.order = np.argsort(tile, kind="stable")
        self.P = np.ascontiguousarray(local[self.order].T)
        counts = np.bincount(tile, minlength=side * side + 1)[: side * side]
        starts = np.cumsum(counts) - counts
        keep = counts > 0
        self.starts, self.counts = starts[keep], counts[keep]
        self.n_finite = int(counts.sum())
        finite_part = self.P[:, : self.n_finite]  # reduceat's last range would run into the non-finite points
        lo = np.minimum.reduceat(finite_part, self.starts, axis=1) if len(self.starts) else np.zeros((3, 0))
        hi = np.maximum.reduceat(finite_part, self.starts, axis=1) if len(self.starts) else np.zeros((3, 0))
        # (tiles, 8, 3) corners of each column's bounding box.
        pick = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=bool)
        self.corners = np.where(pick[None], hi.T[:, None, :], lo.T[:, None, :]).astype(np.float64)
        self._bounds: dict = {}

    def _frustum(self, cam: Camera) -> tuple[float, float, float, float] | None:
        """Normalised image extents (x_min, x_max, y_min, y_max), or None when culling is not safe."""
        if cam not in self._bounds:
            w, h = cam.width, cam.height
            edge = np.linspace(0, 1, 65)
            border = np.concatenate([
                np.column_stack([edge * w, np.zeros_like(edge)]), np.column_stack([edge * w, np.full_like(edge, h)]),
                np.column_stack([np.zeros_like(edge), edge * h]), np.column_stack([np.full_like(edge, w), edge * h]),
            ])  # fmt: skip
            xd, yd = (border[:, 0] - cam.cx) / cam.fx, (border[:, 1] - cam.cy) / cam.fy
            x, y = cam.undistort(xd, yd)
            back = cam.distort(x, y)
            exact = np.isfinite(x).all() and np.abs(back[0] - xd).max() < 1e-6 and np.abs(back[1] - yd).max() < 1e-6
            # A 5 % margin covers the distortion between the sampled border points.
            pad = 0.05 * max(np.ptp(x), np.ptp(y)) if exact else 0.0
            bounds = (x.min() - pad, x.max() + pad, y.min() - pad, y.max() + pad)
            self._bounds[cam] = bounds if exact else None
        return self._bounds[cam]

    def _out_of_view(self, view: View) -> np.ndarray | None:
        """Per column: whether the view's frustum misses it; None when culling is not safe."""
        bounds = self._frustum(view.camera)
        if bounds is None or len(self.starts) == 0:
            return None
        x0, x1, y0, y1 = bounds
        c = self.corners @ view.R.T + (view.R @ self.origin + view.t)
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        return (
            (z <= NEAR_M).all(axis=1) | (x > x1 * z).all(axis=1) | (x < x0 * z).all(axis=1)
            | (y > y1 * z).all(axis=1) | (y < y0 * z).all(axis=1)
        )  # fmt: skip

    def selected_count(self, view: View) -> int:
        """How many points `select` gives the view (all of them where it culls none): what its projection
        works on, for project's memory plan."""
        out = self._out_of_view(view)
        return len(self.order) if out is None or not out.any() else int(self.counts[~out].sum())

    def select(self, view: View) -> np.ndarray | None:
        """Sorted-order indices of the points in columns that may be in view; None for all points."""
        out = self._out_of_view(view)
        if out is None or not out.any():
            return None  # non-finite points, if any, fail every comparison later
        starts, counts = self.starts[~out], self.counts[~out]
        total = int(counts.sum())
        offsets = np.repeat(starts - (np.cumsum(counts) - counts), counts)
        return np.arange(total, dtype=np.int64) + offsets

    def project(self, view: View) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Sorted-order indices of the points inside the image, their pixel column, row and depth."""
        cam = view.camera
        sel = self.select(view)
        P = self.P if sel is None else self.P[:, sel]
        t = view.R @ self.origin + view.t
        R = view.R.astype(np.float32)
        z = R[2] @ P + np.float32(t[2])
        front = np.flatnonzero(z > NEAR_M)
        if len(front) < len(z):
            P, z = P[:, front], z[front]
        else:
            front = None
        x = (R[0] @ P + np.float32(t[0])) / z
        y = (R[1] @ P + np.float32(t[1])) / z
        if cam.has_distortion:
            fold = x * x + y * y < cam.max_radius2
            x, y = cam.distort(x, y)
            x = np.where(fold, x, np.float32(np.inf))
        u = x * np.float32(cam.fx) + np.float32(cam.cx)
        v = y * np.float32(cam.fy) + np.float32(cam.cy)
        inside = np.flatnonzero((u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height))
        # Truncation is floor here since u, v >= 0; pixel c covers [c, c + 1) as in COLMAP.
        col = np.minimum(u[inside].astype(np.int32), cam.width - 1)
        row = np.minimum(v[inside].astype(np.int32), cam.height - 1)
        idx = inside if front is None else front[inside]
        if sel is not None:
            idx = sel[idx]
        return idx, col, row, z[inside]


def _zbuffer(col: np.ndarray, row: np.ndarray, z: np.ndarray, view: View, patch: int) -> np.ndarray:
    """Nearest depth per patch, (ceil(H / patch), ceil(W / patch)) float32, inf where no point falls."""
    gw = -(-view.camera.width // patch)
    gh = -(-view.camera.height // patch)
    grid = np.full(gh * gw, np.inf, dtype=np.float32)
    np.minimum.at(grid, (row // patch) * gw + col // patch, z)
    return grid.reshape(gh, gw)


def _full_res(grid: np.ndarray, patch: int, view: View) -> np.ndarray:
    full = np.repeat(np.repeat(grid, patch, axis=0), patch, axis=1)[: view.camera.height, : view.camera.width]
    return np.where(np.isfinite(full), full, 0).astype(np.float32)


def _save_depth(directory: Path, view: View, depth: np.ndarray) -> None:
    with atomic_write(directory / f"{view.stem}.npy", "wb") as handle:
        np.save(handle, np.ascontiguousarray(depth, dtype=np.float32))
