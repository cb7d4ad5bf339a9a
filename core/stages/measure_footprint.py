"""measure's footprints (step 3 of stages/measure.py): which class each location in plan belongs to, at cell
centres and at sub-samples of the outline cells, and the plan shape of an object."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..io.tables import ClassTable
from .measure_ground import _Grid

if TYPE_CHECKING:
    from .measure import MeasureParams

SUBSAMPLES = 3  # per cell side, for the share of an outline cell inside an object


def steep_points(points: np.ndarray, neighbours: int = 10, max_tilt_deg: float = 70.0) -> np.ndarray:
    """True where the local surface (PCA of the nearest points) is tilted more than max_tilt from level."""
    from scipy.spatial import cKDTree

    if len(points) <= neighbours:
        return np.zeros(len(points), dtype=bool)
    _, index = cKDTree(points).query(points, k=neighbours, workers=-1)
    nbrs = points[index] - points[index].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nbrs, nbrs)
    _, vectors = np.linalg.eigh(cov)
    normal_z = np.abs(vectors[:, 2, 0])  # eigenvector of the smallest eigenvalue
    return normal_z < np.cos(np.radians(max_tilt_deg))


class _PlanClassifier:
    """Which class a location in plan belongs to: debris or ground, whichever is nearer.

    For walled objects distances are measured in units of each side's local point spacing. The
    top of an object is seen from every pass while the ground beside it is shadowed in some, so
    the object is the denser side; a plain nearest-point rule would move every outline outward
    towards the sparser ground by a fraction of the spacing, several per cent of a girder's width.
    """

    def __init__(
        self,
        debris_xyz: np.ndarray,
        debris_class: np.ndarray,
        debris_walled: np.ndarray,
        ground_xyz: np.ndarray,
        max_gap: float,
    ) -> None:
        from scipy.spatial import cKDTree

        self.max_gap = max_gap
        self.debris_class = debris_class
        self.debris_walled = debris_walled
        self.debris = cKDTree(debris_xyz[:, :2]) if len(debris_xyz) else None
        self.ground = cKDTree(ground_xyz[:, :2]) if len(ground_xyz) else None
        # Spacing in plan: the rim of a wall crowds points onto the outline, and their small
        # plan spacing is what keeps them from claiming the ground beyond it.
        self.debris_spacing = self._spacing(debris_xyz[:, :2])
        self.ground_spacing = self._spacing(ground_xyz[:, :2])

    @staticmethod
    def _spacing(xyz: np.ndarray, k: int = 4) -> np.ndarray:
        from scipy.spatial import cKDTree

        k = min(k + 1, len(xyz))
        if k < 2:
            return np.ones(len(xyz))
        distance, _ = cKDTree(xyz).query(xyz, k=k, workers=-1)
        return np.maximum(distance[:, 1:].mean(axis=1), 1e-6)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        out = np.full(len(xy), -1, dtype=np.int64)
        if self.debris is None:
            return out
        d_debris, i_debris = self.debris.query(xy, k=1, workers=-1)
        near = d_debris <= self.max_gap
        if self.ground is None:
            return np.where(near, self.debris_class[i_debris], -1)
        d_ground, i_ground = self.ground.query(xy, k=1, workers=-1)
        # A pipe's flanks crowd its points in plan as well, but they are its real outline: no
        # correction there.
        debris_wins = np.where(
            self.debris_walled[i_debris],
            d_debris / self.debris_spacing[i_debris] < d_ground / self.ground_spacing[i_ground],
            d_debris < d_ground,
        )
        out = np.where(d_ground <= self.max_gap, 0, -1)
        return np.where(near & debris_wins, self.debris_class[i_debris], out)


def _perimeter_cells(mask: np.ndarray) -> int:
    padded = np.pad(mask, 1).astype(np.int8)
    return int(np.abs(np.diff(padded, axis=0)).sum() + np.abs(np.diff(padded, axis=1)).sum())


def _plan_extent(q_xy: np.ndarray) -> tuple[float, float]:
    """Length and width of a point set along its principal axes in plan."""
    if len(q_xy) < 2:
        return 0.0, 0.0
    centred = q_xy - q_xy.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    along = centred @ vt.T
    extent = np.percentile(along, 99.5, axis=0) - np.percentile(along, 0.5, axis=0)
    return float(extent[0]), float(extent[1])


@dataclass
class _PlanCover:
    """Which class each location in plan belongs to, at cell centres and at outline sub-samples."""

    centre_class: np.ndarray  # (ny, nx) class id at each cell centre, 0 ground, -1 nothing near
    plan_points: np.ndarray  # indices of the debris points that speak for the plan (walls left out)
    sampled: tuple[np.ndarray, np.ndarray]  # rows, cols of the sub-sampled cells
    sample_class: np.ndarray  # (n sampled, SUBSAMPLES^2) class ids

    def coverage(self, class_id: int) -> np.ndarray:
        """Share of each cell's area on objects of this class."""
        cover = (self.centre_class == class_id).astype(np.float64)
        cover[self.sampled] = (self.sample_class == class_id).mean(axis=1)
        return cover


def _plan_cover(
    q: np.ndarray,
    cls: np.ndarray,
    grid: _Grid,
    classes: ClassTable,
    params: MeasureParams,
    candidates: np.ndarray,
    hidden: np.ndarray,
) -> _PlanCover:
    from scipy import ndimage

    gs = grid.size
    centre_class = np.full(grid.shape, -1, dtype=np.int64)
    rows, cols = np.nonzero(candidates)
    # Side walls seen by oblique views stand on the outline in plan; left in, they would claim the
    # cells just outside every object. Round sections (a pipe lying, envelope fill < 1) have no
    # walls: their steep flanks are inside the outline, and dropping them would narrow every pipe.
    walled = np.isin(cls, [c.id for c in classes.debris if c.envelope_fill >= 1.0])
    plan_points = np.flatnonzero(cls != 0)
    plan_points = plan_points[~(steep_points(q[plan_points]) & walled[plan_points])]
    region = ndimage.binary_dilation(candidates, structure=np.ones((3, 3), bool), iterations=2).ravel()
    ground_points = np.flatnonzero((cls == 0) & ~hidden & region[grid.cell])
    max_gap = params.max_gap_m if params.max_gap_m is not None else gs
    classify = _PlanClassifier(q[plan_points], cls[plan_points], walled[plan_points], q[ground_points], max_gap)
    cx, cy = grid.centres(rows, cols)
    centre_class[rows, cols] = classify(np.column_stack([cx, cy]))
    # Outline cells count by the share of their area inside the object (3 x 3 samples), which takes
    # the outline from a cell's resolution to a third of it. Sampled too: cells that hold an
    # object's points but whose centre is off it, the usual case along a pipe two cells wide.
    plan_occupied = np.zeros(grid.shape, dtype=bool)
    plan_occupied.ravel()[grid.cell[plan_points]] = True
    outline = candidates & (
        (ndimage.maximum_filter(centre_class, size=3) != ndimage.minimum_filter(centre_class, size=3))
        | (plan_occupied & (centre_class <= 0))
    )
    o_rows, o_cols = np.nonzero(outline)
    ox, oy = grid.centres(o_rows, o_cols)
    offsets = (np.arange(SUBSAMPLES) - (SUBSAMPLES - 1) / 2) * gs / SUBSAMPLES
    sx = (ox[:, None, None] + offsets[None, None, :]).repeat(SUBSAMPLES, axis=1)
    sy = (oy[:, None, None] + offsets[None, :, None]).repeat(SUBSAMPLES, axis=2)
    sample_class = classify(np.column_stack([sx.ravel(), sy.ravel()])).reshape(len(o_rows), SUBSAMPLES * SUBSAMPLES)
    return _PlanCover(centre_class, plan_points, (o_rows, o_cols), sample_class)
