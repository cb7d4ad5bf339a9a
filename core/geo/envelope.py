"""Volumes of triangle meshes: solid volume of a closed mesh and the 2.5D envelope of Eq. 2.

The 2.5D envelope is what a drone survey can measure: the column between the ground (the base
plane) and the object's top surface. It is computed here by rasterising the mesh from above on a
grid and keeping the highest surface over every cell centre, so it is exact for anything the mesh
describes (a stack with offset sheets, a bundle of pipes, a toilet with an overhanging roof).
For a box it equals the solid volume; for a pipe of radius r and length L lying on the ground it is
(2 + pi/2) r^2 L.

`rasterize` is the same operation in general form (any per-vertex value, interpolated linearly in
the grid plane, max or min per cell, which triangle won), so it also renders label and depth maps
of meshes through a camera (pass 1/z, keep the max) for checking rendered truth.
"""

from __future__ import annotations

import numpy as np

_PAIR_BUDGET = 1 << 22  # (triangle, cell) candidates per chunk: bounds memory to a few hundred MB


def closed_mesh_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a closed triangle mesh (divergence theorem); > 0 for outward faces."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.size == 0:
        return 0.0
    # Shifting to the centroid keeps the triple products small, so large coordinates lose no digits.
    v = v - v.mean(axis=0)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def is_closed(faces: np.ndarray) -> bool:
    """True if every edge is used by exactly two triangles, once in each direction (closed, oriented)."""
    f = np.asarray(faces, dtype=np.int64)
    if f.size == 0:
        return False
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    forward = np.unique(directed, axis=0)
    if len(forward) != len(directed):
        return False  # the same directed edge twice: a non-manifold edge or flipped neighbours
    backward = np.unique(directed[:, ::-1], axis=0)
    return bool(np.array_equal(forward, backward))


def rasterize(
    tri_uv: np.ndarray,
    tri_value: np.ndarray,
    shape: tuple[int, int],
    mode: str = "max",
) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise triangles on a grid of cells; cell (col, row) has its centre at (col + 0.5, row + 0.5).

    tri_uv: (M, 3, 2) vertex positions in grid units (u along columns, v along rows);
    tri_value: (M, 3) per-vertex values, interpolated linearly over each triangle.
    Returns (value (rows, cols) float64, NaN where no triangle covers the centre;
    winner (rows, cols) int64, the index of the triangle that gave the value, -1 where none).
    """
    if mode not in ("max", "min"):
        raise ValueError(f"mode must be 'max' or 'min', got {mode!r}")
    rows, cols = int(shape[0]), int(shape[1])
    uv = np.asarray(tri_uv, dtype=np.float64)
    val = np.asarray(tri_value, dtype=np.float64)
    sign = 1.0 if mode == "max" else -1.0
    best = np.full(rows * cols, -np.inf)
    winner = np.full(rows * cols, -1, dtype=np.int64)
    if len(uv) == 0:
        return np.full((rows, cols), np.nan), winner.reshape(rows, cols)

    u0, v0 = uv[:, 0, 0], uv[:, 0, 1]
    e1 = uv[:, 1] - uv[:, 0]
    e2 = uv[:, 2] - uv[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    ok = np.isfinite(area) & (np.abs(area) > 1e-14) & np.isfinite(val).all(axis=1)
    # Cells whose centres may lie inside: centre c + 0.5 in [min, max].
    c_lo = np.clip(np.ceil(uv[:, :, 0].min(axis=1) - 0.5), 0, cols)
    c_hi = np.clip(np.floor(uv[:, :, 0].max(axis=1) - 0.5), -1, cols - 1)
    r_lo = np.clip(np.ceil(uv[:, :, 1].min(axis=1) - 0.5), 0, rows)
    r_hi = np.clip(np.floor(uv[:, :, 1].max(axis=1) - 0.5), -1, rows - 1)
    width = np.where(ok, np.maximum(c_hi - c_lo + 1, 0), 0).astype(np.int64)
    height = np.where(ok, np.maximum(r_hi - r_lo + 1, 0), 0).astype(np.int64)
    counts = width * height
    todo = np.flatnonzero(counts)
    if todo.size == 0:
        return np.full((rows, cols), np.nan), winner.reshape(rows, cols)
    cum = np.cumsum(counts[todo])
    # Split the triangles into chunks of about _PAIR_BUDGET candidates (a huge triangle is a chunk alone).
    bounds = np.searchsorted(cum, np.arange(_PAIR_BUDGET, cum[-1] + _PAIR_BUDGET, _PAIR_BUDGET), side="right")
    bounds = np.unique(np.concatenate([[0], np.maximum(bounds, 1), [todo.size]]))
    for start, stop in zip(bounds[:-1], bounds[1:], strict=True):
        tri = todo[start:stop]
        n = counts[tri]
        t = np.repeat(tri, n)
        first = np.repeat(np.cumsum(n) - n, n)
        k = np.arange(t.size, dtype=np.int64) - first
        col = c_lo[t].astype(np.int64) + k % width[t]
        row = r_lo[t].astype(np.int64) + k // width[t]
        pu = col + 0.5 - u0[t]
        pv = row + 0.5 - v0[t]
        inv = 1.0 / area[t]
        b1 = (pu * e2[t, 1] - pv * e2[t, 0]) * inv
        b2 = (e1[t, 0] * pv - e1[t, 1] * pu) * inv
        b0 = 1.0 - b1 - b2
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        t, col, row = t[inside], col[inside], row[inside]
        z = sign * (b0[inside] * val[t, 0] + b1[inside] * val[t, 1] + b2[inside] * val[t, 2])
        cell = row * cols + col
        # Best candidate per cell in this chunk: sort by cell, then value, and keep each cell's last.
        order = np.lexsort((z, cell))
        cell, z, t = cell[order], z[order], t[order]
        last = np.flatnonzero(np.append(cell[1:] != cell[:-1], True))
        cell, z, t = cell[last], z[last], t[last]
        better = z > best[cell]
        best[cell[better]] = z[better]
        winner[cell[better]] = t[better]
    out = np.where(winner >= 0, sign * best, np.nan)
    return out.reshape(rows, cols), winner.reshape(rows, cols)


def top_surface(
    vertices: np.ndarray, faces: np.ndarray, cells: int = 512
) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Height of the highest surface over a grid spanning the mesh's plan bounding box.

    Returns (z (rows, cols), NaN where the mesh does not cover the cell; (xmin, xmax, ymin, ymax)).
    The grid has `cells` cells along each axis, so thin objects (a pipe, a girder) get the same
    relative resolution across as along.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    xmin, ymin = v[:, :2].min(axis=0)
    xmax, ymax = v[:, :2].max(axis=0)
    dx = max(xmax - xmin, 1e-12) / cells
    dy = max(ymax - ymin, 1e-12) / cells
    tri = v[f]
    if closed_mesh_volume(v, f) > 0:
        # Only faces seen from above can be the top surface of an outward-facing closed mesh, and
        # leaving out the others halves the work for stacks of sheets.
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        tri = tri[(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) > 0]
    uv = np.stack([(tri[:, :, 0] - xmin) / dx, (tri[:, :, 1] - ymin) / dy], axis=-1)
    z, _ = rasterize(uv, tri[:, :, 2], (cells, cells), mode="max")
    return z, (float(xmin), float(xmax), float(ymin), float(ymax))


def envelope_volume(
    vertices: np.ndarray, faces: np.ndarray, base_z: float | None = None, cells: int = 512
) -> float:
    """2.5D envelope volume: sum over plan cells of (top surface - base_z) x cell area.

    Coordinates are in the object's ground frame (z up from the plane it rests on); base_z defaults
    to the lowest vertex. Cells the mesh does not cover add nothing.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) == 0:
        return 0.0
    base = float(v[:, 2].min()) if base_z is None else float(base_z)
    z, (xmin, xmax, ymin, ymax) = top_surface(v, faces, cells)
    cell_area = (xmax - xmin) / cells * (ymax - ymin) / cells
    heights = np.clip(z - base, 0.0, None)
    return float(np.nansum(heights) * cell_area)
