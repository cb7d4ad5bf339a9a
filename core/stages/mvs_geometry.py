"""The last two steps of the CPU stereo (stages/mvs.py): geometric consistency, and normals from depth.

5. Geometric consistency: a depth survives where at least `min_consistent` sources see the same
   surface (their depth reprojects within `max_reproj_px` and `max_rel_depth`), which removes
   mismatches that a single pair can support. Where fewer than `cost_sources` main sources image the
   pixel, the edge sources count too and `edge_agree` must agree (stages/mvs_sources.py).
6. Normals from the depth map's local plane (camera frame, towards the camera), as fusion needs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..stages.mvs import DenseView, MvsOptions


def pixel_rays(K: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised camera coordinates of the pixel centres: x (1, W) and y (H, 1), float32."""
    x = (np.arange(w, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
    y = (np.arange(h, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
    return x.astype(np.float32)[None, :], y.astype(np.float32)[:, None]


def consistency_filter(
    i: int, views: list[DenseView], depths: dict[int, np.ndarray], options: MvsOptions
) -> np.ndarray:
    """The depth map of view i where at least `min_consistent` of its sources agree, else 0."""
    import cv2

    ref = views[i]
    d = depths[i]
    h, w = d.shape
    # Written out per coordinate: full-size (H, W, 3) @ (3, 3) products are several times slower.
    xr, yr = pixel_rays(ref.K, h, w)
    X = (xr * d, yr * d, d)  # reference camera frame
    cols = np.arange(w, dtype=np.float32)[None, :] + np.float32(0.5)
    rows = np.arange(h, dtype=np.float32)[:, None] + np.float32(0.5)
    fx_r, fy_r, cx_r, cy_r = ref.K[0, 0], ref.K[1, 1], ref.K[0, 2], ref.K[1, 2]
    has_depth = d > 0
    count = np.zeros((h, w), np.int32)
    n_main = len(ref.sources) if ref.n_main is None else ref.n_main
    has_edge = n_main < len(ref.sources)
    main_seen = np.zeros((h, w), np.int32)  # main sources that image the pixel's point (listed first)
    with np.errstate(divide="ignore", invalid="ignore"):
        for n, j in enumerate(ref.sources):
            s = views[j]
            ds = depths.get(j)
            if ds is None:
                continue
            A = s.R @ ref.R.T  # source from reference: Xs = A X + b
            b = s.t - A @ ref.t
            Xs = [A[k, 0] * X[0] + A[k, 1] * X[1] + A[k, 2] * X[2] + b[k] for k in range(3)]
            fx, fy, cx, cy = s.K[0, 0], s.K[1, 1], s.K[0, 2], s.K[1, 2]
            u = (fx * Xs[0] / Xs[2] + cx - 0.5).astype(np.float32)
            v = (fy * Xs[1] / Xs[2] + cy - 0.5).astype(np.float32)
            u[~(Xs[2] > 0)] = -1e6
            if has_edge and n < n_main:
                main_seen += (u >= 0) & (u <= s.width - 1) & (v >= 0) & (v <= s.height - 1)
            # The source depth interpolated at the exact projection, so that the test measures disagreement
            # in depth, not the rounding to the source's pixel grid (large where the source sees the area
            # at another scale, as oblique views do). A sample touching an empty pixel does not count.
            dsrc = cv2.remap(ds, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            full = cv2.remap((ds > 0).astype(np.float32), u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0.0) > 0.999  # fmt: skip
            # That source point back in the reference frame: X = A^T (Xs - b).
            Y = ((u + 0.5 - cx) / fx * dsrc - b[0], (v + 0.5 - cy) / fy * dsrc - b[1], dsrc - b[2])
            Xb = [A[0, k] * Y[0] + A[1, k] * Y[1] + A[2, k] * Y[2] for k in range(3)]
            err = np.hypot(fx_r * Xb[0] / Xb[2] + cx_r - cols, fy_r * Xb[1] / Xb[2] + cy_r - rows)
            rel = np.abs(Xb[2] - d) / d
            good = full & has_depth & (err <= options.max_reproj_px) & (rel <= options.max_rel_depth)
            if n >= n_main:  # an edge source speaks only where the main ones fall short
                good &= main_seen < options.cost_sources
            count += good
    need = np.full((h, w), max(1, min(options.min_consistent, len(ref.sources))), np.int32)
    if has_edge:
        need[main_seen < options.cost_sources] = max(int(need[0, 0]), options.edge_agree)
    return np.where(count >= need, d, 0.0).astype(np.float32)


def normals_from_depth(depth: np.ndarray, K: np.ndarray, radius: int = 2) -> np.ndarray:
    """(H, W, 3) unit normals in the camera frame, facing the camera; 0 where depth is 0."""
    import cv2

    h, w = depth.shape
    xr, yr = pixel_rays(K, h, w)
    valid = (depth > 0).astype(np.float32)
    # Smoothed depth ignoring holes, so that the normal is the local plane over a (2r+1)^2 patch.
    ks = (2 * radius + 1, 2 * radius + 1)
    wsum = cv2.boxFilter(valid, cv2.CV_32F, ks, normalize=False)
    dsm = cv2.boxFilter(depth * valid, cv2.CV_32F, ks, normalize=False) / np.maximum(wsum, 1e-6)
    X = (xr * dsm, yr * dsm, dsm)
    du = [np.zeros_like(dsm) for _ in range(3)]
    dv = [np.zeros_like(dsm) for _ in range(3)]
    for k in range(3):
        du[k][:, 1:-1] = X[k][:, 2:] - X[k][:, :-2]
        dv[k][1:-1] = X[k][2:] - X[k][:-2]
    n = np.stack([du[1] * dv[2] - du[2] * dv[1], du[2] * dv[0] - du[0] * dv[2], du[0] * dv[1] - du[1] * dv[0]], -1)
    norm = np.sqrt(np.einsum("ijk,ijk->ij", n, n))
    with np.errstate(divide="ignore", invalid="ignore"):
        n *= np.where(norm > 0, 1.0 / norm, 0.0).astype(np.float32)[..., None]
    flip = n[..., 0] * X[0] + n[..., 1] * X[1] + n[..., 2] * X[2] > 0
    n[flip] *= -1.0
    n[(norm == 0) & (depth > 0)] = (0.0, 0.0, -1.0)
    n[depth <= 0] = 0.0
    return n.astype(np.float32, copy=False)


__all__ = ["consistency_filter", "normals_from_depth", "pixel_rays"]
