"""Debris objects and their volumes over the registered ground (Eq. 2: V = GS^2 * sum of heights).

Steps, all on a grid of cell size GS in the ground-registered frame:
1. Register the ground: RANSAC on the lowest background point of each coarse cell (so roofs of
   containers and vehicles do not pull it), least squares on all background points near that
   plane, then the smallest rotation that makes it z = 0. Heights are measured along its normal.
2. Per cell and class: the top surface is the median of the points within a band of the
   cell's highest point, re-centred twice on that median (side points seen by oblique views do
   not pull it down, and noise does not push it up); the ground is the same from the lowest.
   For the ground and for flat or boxy tops the band is `top_band_m` or `noise_band_sigmas` (2.5)
   times the cloud's surface noise, whichever is wider; the noise is the median spread of the
   ground points within a cell. A stereo cloud scatters a few centimetres, and with only a few points per
   cell a narrower band makes each cell's top its highest point and its ground its lowest: the
   plywood stack of a 16-view test site came out 29 % high that way, 3 % with the wide band.
   Round sections (pipes lying, envelope fill < 1) keep `top_band_m`: their top is a crest, and a
   wide band reaches down their sides. Girders are rods with a flat top (the flange) and take the
   wide band: with `top_band_m` the median of a few points near the highest rode on the noise, and
   the case study's six girders came out 11-35 % high with true labels (now -4 to +14 %).
   A sheet stack's top is flat, so a cell of it whose top stands `stray_rise_m` over its
   neighbours' median on a band of a few points has a stray point for a top, and takes that
   median instead.
3. Footprints: a location belongs to an object of class c when the nearest debris point is of
   class c and nearer than the nearest ground point. For objects with walls (boxes, sheets,
   beams) wall points (tilted more than 70 degrees) are left out, as they stand on the outline,
   and distances count in units of each side's local plan spacing: the top is seen from every
   pass and the ground beside it is shadowed in some, and the denser side would otherwise win
   a fraction of the spacing all along the outline. Round sections (a pipe lying) have no walls
   and take plain distances. Cells whose centre is on an object count fully; outline cells and
   cells that hold an object's points count by the share of 3 x 3 samples inside.
   Counting every cell that merely holds a point would grow each object by a third of a cell
   along its whole outline. Background points more than `hidden_margin_m` (or the noise band)
   under an object's ring-fitted base and more than `hidden_inset_m` inside its outline take no
   part: the ground there cannot be seen, and they are stereo mismatches of the ground beside it.
   One-cell gaps are closed and enclosed holes filled. Connected components (8-neighbour) per
   class are the objects; fragments smaller than `min_object_area_m2` (0.02 m2: 8 cells at 5 cm)
   or with fewer than `min_object_points` (20) points are dropped as labelling noise. Objects of
   one class that touch are one object.
4. Base under each object: `global` is the registered plane; `local` fits a plane (least squares
   with MAD rejection) to the ground cells in a ring `ring_gap_m`..`ring_gap_m + ring_width_m`
   around the footprint, widening the ring when it holds too few ground cells and falling back
   to the global plane (flagged) when even that fails.
5. Footprint cells without top points (occlusion gaps) take the top of the nearest measured cell.

Uncertainty per object (one standard deviation, independent terms added in quadrature):
  edge:  sqrt(((GS / 3) / sqrt(12))^2 + s_outline^2) * P * h_mean  (P the outline's length). The first
         part is the rasterisation (a third of a cell); s_outline is where the cloud and its labels put
         the outline, which moves the whole outline at once: stereo smears depth edges outward and the
         network's edges sit a pixel or two in or out. It is `outline_sigma_spacings` times the debris
         points' spacing (about the photos' ground sample), fitted on held-out survey sites by
         `scripts/calibrate_uncertainty.py` (the smallest k that puts 95 % of their objects within two
         sigmas), or `outline_sigma_m` when given. Without it, 17-25 % of the case study's objects of
         0.1 m3 or more were within two stated sigmas (three reconstructions); with it, 96 %.
  base:  A * s_base; local: ring-fit RMS / sqrt(n ring cells); global: RMS of the ring's ground
         around the plane (how far the single plane is from this object's own ground)
  top:   GS^2 * sqrt(sum over cells of s_cell^2 / n_cell)  (per-cell top estimate noise)
  fill:  0.5 * GS^2 * sum of heights of filled cells  (an interpolated cell may be off by half)
  scale: 3 * s_scale * V  (s_scale the georeferencing fit's one-sigma scale, `scale_sigma` in the cloud's
         metadata, or `scale_sigma` when given). It moves every object's volume by the same fraction, so it
         does not change their order, but an object's true volume is as far off the stated one with it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import InputError
from ..geo.ground import Plane, fit_height_plane_robust, fit_plane_ransac
from ..io.plyio import PointCloud, check_coordinate_precision
from ..io.tables import ClassTable
from ..stages.plausibility import Measured, assess, per_object_evidence
from ..stages.rods import measure_rod

SUBSAMPLES = 3  # per cell side, for the share of an outline cell inside an object
TOP_HEIGHT_PERCENTILE = 90  # of an object's cell heights: its height for the plausibility check
# One sigma of the outline's position in debris-point spacings: scripts/calibrate_uncertainty.py on the
# four chain-calibration sites (seeds 7001-7004, the shipped network at 1280 px); figures in the README.
OUTLINE_SIGMA_SPACINGS = 1.46


@dataclass(frozen=True)
class MeasureParams:
    grid_size: float = 0.05
    ground: str = "local"  # "local" or "global"
    top_band_m: float = 0.03
    noise_band_sigmas: float = 2.5  # the ground's and flat tops' band: at least this many noise sigmas
    ground_tolerance_m: float = 0.10
    coarse_cell_m: float = 0.5
    ring_gap_m: float = 0.10
    ring_width_m: float = 0.50
    min_ring_cells: int = 12
    min_object_area_m2: float = 0.02
    min_object_points: int = 20
    max_gap_m: float | None = None  # None: one grid cell
    hidden_margin_m: float = 0.05  # background this far under an object's base is a mismatch (or the noise band)
    hidden_inset_m: float = 0.20  # ... but only this far inside the outline: the stereo smears outlines
    covered_depth_per_height: float = 0.25  # deeper inside than this x its height (or the inset): no ground
    stray_rise_m: float = 0.10  # a sheet stack's cell top this far (or two bands) over its neighbours' is a stray
    stray_max_points: int = 3  # ... when its band holds no more points than this
    outline_sigma_m: float | None = None  # where the outline is, one sigma; None: from the points' spacing
    outline_sigma_spacings: float = OUTLINE_SIGMA_SPACINGS  # ... this many debris-point spacings
    scale_sigma: float | None = None  # one sigma of the cloud's scale, a fraction; None: its metadata's, else 0

    def __post_init__(self) -> None:
        if not (self.grid_size > 0 and math.isfinite(self.grid_size)):
            raise InputError(f"--grid-size must be a positive number of metres, got {self.grid_size}")
        if self.outline_sigma_m is not None and not (self.outline_sigma_m >= 0 and math.isfinite(self.outline_sigma_m)):
            raise InputError(f"--outline-sigma must be zero or a positive number of metres, got {self.outline_sigma_m}")
        if self.scale_sigma is not None and not (0 <= self.scale_sigma < 1):
            raise InputError(f"--scale-sigma must be a fraction from 0 to 1, got {self.scale_sigma}")
        if self.ground not in ("local", "global"):
            raise InputError(f"--ground must be 'local' or 'global', got {self.ground!r}")


@dataclass
class DebrisObject:
    id: int
    class_id: int
    class_name: str
    n_points: int
    x: float
    y: float
    z: float
    footprint_m2: float
    height_m: float
    volume_m3: float
    volume_err_m3: float
    mass_kg: float
    base: str  # "local", "global", or "global-fallback"
    filled_share: float
    length_m: float  # longest plan dimension (for the flight model of rods)
    width_m: float
    unsurveyed_share: float = 0.0  # of the ground within UNSURVEYED_RING_M that the cloud does not reach
    # core/plausibility.py: "" when the object fits its class and the photos agree on it, else why not
    unclassified_reason: str = ""
    mean_confidence: float | None = None  # of its points' labels (None: the cloud has no confidence)
    mean_views: float | None = None  # photos that see each of its points, on average
    top_roughness_m: float | None = None  # spread of its top about a plane, inside its outline
    top_height_m: float | None = None  # TOP_HEIGHT_PERCENTILE of its cells' heights
    volume_method: str = "grid"  # or a rod's section fit: "cylinder", "rectangle", "outline" (core/rods.py)

    @property
    def is_unclassified(self) -> bool:
        return bool(self.unclassified_reason)


@dataclass
class MeasureResult:
    objects: list[DebrisObject]
    instance: np.ndarray  # int32 per point, -1 for none
    volume: np.ndarray  # float32 per point: its object's volume, 0 for none
    ground_plane: Plane
    params: MeasureParams
    warnings: list[str] = field(default_factory=list)
    outline_sigma_m: float = 0.0  # the one the uncertainties used
    scale_sigma: float | None = None  # the one the uncertainties used; None: the cloud did not say

    def summary(self) -> dict:
        return {
            "grid_size_m": self.params.grid_size,
            "outline_sigma_m": round(self.outline_sigma_m, 5),
            "scale_sigma": None if self.scale_sigma is None else round(self.scale_sigma, 6),
            "ground": self.params.ground,
            "ground_slope_deg": round(self.ground_plane.slope_deg, 4),
            "ground_rms_m": round(self.ground_plane.rms, 5),
            "n_objects": len(self.objects),
            "params": asdict(self.params),
            "warnings": list(self.warnings),  # for the report: its readers never see the terminal
        }


def validate_labelled(cloud: PointCloud, classes: ClassTable, where: str, grid_size: float | None = None) -> None:
    """Raise a one-line InputError for anything that would make the measurement meaningless."""
    if len(cloud) == 0:
        raise InputError(f"{where}: the cloud has no points")
    if not cloud.has("class"):
        raise InputError(f"{where}: vertex property 'class' is missing (label the cloud first)")
    if cloud.meta.get("unscaled"):
        raise InputError(
            f"{where}: the reconstruction is not metric (no GPS or control points); "
            "volumes and energies need a scale"
        )
    xyz = cloud.xyz
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        raise InputError(
            f"{where}: {int(bad.sum())} points have non-finite coordinates (first at index {int(np.argmax(bad))})"
        )
    cls = np.asarray(cloud.points["class"])
    if not np.issubdtype(cls.dtype, np.integer):
        raise InputError(f"{where}: vertex property 'class' must be an integer type, got {cls.dtype}")
    present = np.unique(cls)
    unknown = sorted(set(present.tolist()) - set(classes.ids.tolist()))
    if unknown:
        raise InputError(f"{where}: class ids {unknown} are not in the class table ({classes.source})")
    if not (cls == 0).any():
        raise InputError(f"{where}: no ground: no points of class 0 (background) to register the ground on")
    if grid_size is not None:
        check_coordinate_precision(cloud, grid_size, where)
        coarsest = coarsest_grid(classes)
        if coarsest is not None and grid_size > coarsest:
            # A cell wider than the thinnest object holds it and its ground together: it measures as a
            # fraction of a cell or not at all (a 10 m grid finds nothing on a site of pipes and stacks).
            raise InputError(f"{where}: --grid-size {grid_size:g} m is coarser than the smallest section the class "
                             f"table describes ({coarsest:g} m), which it could not measure; use {coarsest:g} m or "
                             f"less (default {MeasureParams.grid_size:g})")  # fmt: skip


def coarsest_grid(classes: ClassTable) -> float | None:
    """The coarsest grid that still spans the thinnest unit of the table's debris classes (m)."""
    sections = [min(c.unit_width_m, c.unit_height_m) for c in classes.debris
                if c.unit_width_m > 0 and c.unit_height_m > 0 and c.shape != "sheet"]  # fmt: skip
    return min(sections) if sections else None


def surface_noise(cell: np.ndarray, z: np.ndarray, min_points: int = 4) -> float:
    """Median over cells (with `min_points` or more) of the spread of z within the cell; 0 if none."""
    order = np.argsort(cell, kind="stable")
    cs, zs = cell[order], z[order]
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    counts = np.diff(np.r_[starts, len(cs)])
    sums = np.add.reduceat(zs, starts)
    centred = zs - np.repeat(sums / counts, counts)
    var = np.add.reduceat(centred * centred, starts) / np.maximum(counts - 1, 1)
    enough = counts >= min_points
    return float(np.sqrt(np.median(var[enough]))) if enough.any() else 0.0


def _group_stats(
    cell: np.ndarray, z: np.ndarray, band: float, from_top: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per occupied cell: (cell ids, band median, band std, band count).

    The band is the points within `band` of the cell's highest (from_top) or lowest point.
    """
    key = z if from_top else -z
    order = np.lexsort((key, cell))
    cs, ks = cell[order], key[order]
    starts = np.flatnonzero(np.r_[True, cs[1:] != cs[:-1]])
    ends = np.r_[starts[1:], len(cs)]
    group = np.repeat(np.arange(len(starts)), ends - starts)
    extreme = ks[ends - 1]
    in_band = ks >= extreme[group] - band
    count = np.bincount(group, weights=in_band, minlength=len(starts)).astype(np.int64)
    first = ends - count  # the band is the tail of each sorted group
    median = 0.5 * (ks[first + (count - 1) // 2] + ks[first + count // 2])
    # The band hangs from the extreme point, which noise pushes out: its median is biased by
    # about a noise sigma. Re-centring the window on the median removes that bias.
    for _ in range(2):
        in_band = np.abs(ks - median[group]) <= band
        below = np.bincount(group, weights=ks < median[group] - band, minlength=len(starts)).astype(np.int64)
        count = np.bincount(group, weights=in_band, minlength=len(starts)).astype(np.int64)
        first = starts + below
        median = 0.5 * (ks[first + (count - 1) // 2] + ks[first + count // 2])
    kb = np.where(in_band, ks, 0.0)
    mean = np.bincount(group, weights=kb, minlength=len(starts)) / count
    var = np.bincount(group, weights=kb * kb, minlength=len(starts)) / count - mean**2
    std = np.sqrt(np.maximum(var, 0.0))
    if not from_top:
        median = -median
    return cs[starts], median, std, count


# An object whose surroundings the cloud does not reach may reach past the cloud itself: a portable
# toilet at the demo's corner, seen by few photos and those at their edges, is half outside it and
# measured 59 % small even with its true labels. Cells with no point within the gap are unsurveyed;
# 16 % of the ring around that toilet is, under 1 % around every other object of the demo, of the
# case study and of calibration site a.
UNSURVEYED_GAP_M = 0.25
UNSURVEYED_RING_M = 1.0
MAX_UNSURVEYED_SHARE = 0.10
MIN_GRID_SPACINGS = 1.25  # the finest grid that still measures, in debris-point spacings (see measure_cloud)
# The whole-site rasters take about 100 bytes a cell: 150 M cells is some 15 GB.
MAX_GRID_CELLS = 150_000_000


def _check_grid_fits(q: np.ndarray, grid_size: float, where: str) -> None:
    """One line instead of running the machine out of memory (a 1 mm grid over a 20 m site is 250 M cells)."""
    extent = q[:, :2].max(axis=0) - q[:, :2].min(axis=0)
    cells = float(np.prod(np.floor(extent / grid_size) + 1))
    if cells > MAX_GRID_CELLS:
        finest = float(np.sqrt(np.prod(extent) / MAX_GRID_CELLS))
        raise InputError(f"{where}: a {grid_size:g} m grid over this {extent[0]:.0f} x {extent[1]:.0f} m cloud is "
                         f"{cells / 1e6:.0f} M cells, more than measure holds ({MAX_GRID_CELLS // 1_000_000} M); use "
                         f"--grid-size {math.ceil(finest * 1000) / 1000:g} or more, or split the site")  # fmt: skip


class _Grid:
    def __init__(self, q: np.ndarray, size: float) -> None:
        self.size = size
        self.x0 = math.floor(q[:, 0].min() / size) * size
        self.y0 = math.floor(q[:, 1].min() / size) * size
        self.ix = np.floor((q[:, 0] - self.x0) / size).astype(np.int64)
        self.iy = np.floor((q[:, 1] - self.y0) / size).astype(np.int64)
        self.nx = int(self.ix.max()) + 1
        self.ny = int(self.iy.max()) + 1
        self.cell = self.iy * self.nx + self.ix

    @property
    def shape(self) -> tuple[int, int]:
        return self.ny, self.nx

    def raster(self, cells: np.ndarray, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        out = np.full(self.ny * self.nx, fill, dtype=np.float64)
        out[cells] = values
        return out.reshape(self.shape)

    def centres(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.x0 + (cols + 0.5) * self.size, self.y0 + (rows + 0.5) * self.size


def register_ground(xyz: np.ndarray, cls: np.ndarray, params: MeasureParams, where: str) -> Plane:
    ground = xyz[cls == 0]
    coarse = params.coarse_cell_m
    cx = np.floor(ground[:, 0] / coarse).astype(np.int64)
    cy = np.floor(ground[:, 1] / coarse).astype(np.int64)
    key = (cy - cy.min()) * (cx.max() - cx.min() + 1) + (cx - cx.min())
    order = np.lexsort((ground[:, 2], key))
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    lowest = ground[first]
    if len(lowest) < 3:
        raise InputError(f"{where}: too little ground: background points cover fewer than 3 cells of {coarse} m")
    plane = fit_plane_ransac(lowest, params.ground_tolerance_m, refine_points=ground)
    if plane.n_inliers < 3:
        raise InputError(f"{where}: no ground plane found among the background points")
    return plane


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


@dataclass
class _Site:
    """What every object's measurement needs from the whole site, in the registered frame."""

    grid: _Grid
    params: MeasureParams
    plane: Plane
    ground_height: np.ndarray  # (ny, nx) ground surface height, NaN where no ground point
    debris_halo: np.ndarray  # (ny, nx) near any debris: never ground for a ring
    unsurveyed: np.ndarray  # no point of any class within UNSURVEYED_GAP_M; padded by _ring_pad() cells
    to_site: Callable[[np.ndarray], np.ndarray]  # registered frame -> input coordinates
    outline_sigma: float = 0.0  # m, one sigma of the outline's position (beyond the rasterisation)
    scale_sigma: float = 0.0  # one sigma of the cloud's scale, a fraction


def _object_near(site: _Site, name: str, fx: np.ndarray, fy: np.ndarray) -> str:
    """How a warning names an object: its class and where its footprint's cells are, in the input's frame."""
    where = site.to_site(np.array([[fx.mean(), fy.mean(), 0.0]]))[0]
    return f"{name} object near ({where[0]:.1f}, {where[1]:.1f})"


def _local_base(site: _Site, win: tuple[slice, slice], footprint: np.ndarray, fx: np.ndarray, fy: np.ndarray,
                name: str, warnings: list[str]) -> tuple[np.ndarray, float, str]:  # fmt: skip
    """Base height under each footprint cell, its standard error, and which base was used."""
    from scipy import ndimage

    params, gs = site.params, site.grid.size
    distance = ndimage.distance_transform_edt(~footprint) * gs
    ground_w = site.ground_height[win]
    usable = np.isfinite(ground_w) & ~site.debris_halo[win]
    width = params.ring_width_m
    for _ in range(3):  # widen the ring up to 4x where the ground around is mostly hidden
        ring = usable & (distance > params.ring_gap_m) & (distance <= params.ring_gap_m + width)
        if ring.sum() >= params.min_ring_cells:
            break
        width *= 2
    n_ring = int(ring.sum())
    if params.ground == "local" and n_ring >= params.min_ring_cells:
        rr, rc = np.nonzero(ring)
        rx, ry = site.grid.centres(rr + win[0].start, rc + win[1].start)
        coef, keep, ring_rms = fit_height_plane_robust(rx, ry, ground_w[ring])
        return coef[0] * fx + coef[1] * fy + coef[2], ring_rms / math.sqrt(max(int(keep.sum()), 1)), "local"
    kind = params.ground
    if kind == "local":
        kind = "global-fallback"
        warnings.append(f"{_object_near(site, name, fx, fy)}: too little ground around it "
                        "for a local base; used the global plane")  # fmt: skip
    ring_heights = ground_w[ring] if n_ring else np.array([site.plane.rms])
    return np.zeros(len(fx)), float(np.sqrt(np.mean(ring_heights**2))), kind


def _hidden_ground(q: np.ndarray, cls: np.ndarray, site: _Site, classes: ClassTable, margin: float) -> np.ndarray:
    """Background points inside a debris object's outline that cannot be ground anyone saw.

    Nobody can see the ground under a plywood stack. Background points there are stereo
    mismatches of the ground beside it, pushed along their rays under the object, and each one
    would claim a patch of the object's plan for the ground: on the case study's cloud they took
    7-18 % off the area of every large stack. So two kinds are left out:
    - more than `margin` below the object's base (the ring fit the volume uses), `hidden_inset_m`
      in from the outline (the cells holding the class's points): the stereo smears outlines
      outward by up to about that much, and the ground beside an object, however noisy, is real
      ground that must keep its share of the outline cells;
    - any, deeper inside than `covered_depth_per_height` times the object's height (the 95th
      percentile of its cells' tops over the base), or the inset if more. The network calls the
      lower walls of a tall stack background in the oblique views, and those points, at ground
      level inside the outline, took 10-13 % off the case study's three stacks of 0.7-0.8 m (with
      the shipped network; -3 to -6 % with this rule). The depth grows with the height because
      the smear does: a portable toilet's flat plastic roof (2.3 m) spreads up to half a metre
      wide of its walls in the stereo, and the ground under that margin is real (covered from
      the inset alone, the toilets came out 28-36 % large with true labels).
    """
    from scipy import ndimage

    grid, params = site.grid, site.params
    square = np.ones((3, 3), bool)
    base = np.full(grid.shape, -np.inf)
    min_cells = params.min_object_area_m2 / (grid.size * grid.size)
    pad = int(math.ceil((params.ring_gap_m + 4 * params.ring_width_m) / grid.size)) + 2
    inset = max(int(round(params.hidden_inset_m / grid.size)), 1)
    covered = np.zeros(grid.shape, dtype=bool)
    for debris in classes.debris:
        of_class = cls == debris.id
        occupied = np.zeros(grid.shape, dtype=bool)
        occupied.ravel()[grid.cell[of_class]] = True
        class_top = np.full(grid.ny * grid.nx, -np.inf)
        np.maximum.at(class_top, grid.cell[of_class], q[of_class, 2])
        class_top = class_top.reshape(grid.shape)
        labels, _ = ndimage.label(ndimage.binary_fill_holes(ndimage.binary_closing(occupied, square)), square)
        for k, sl in enumerate(ndimage.find_objects(labels), start=1):
            win = (slice(max(sl[0].start - pad, 0), min(sl[0].stop + pad, grid.ny)),
                   slice(max(sl[1].start - pad, 0), min(sl[1].stop + pad, grid.nx)))  # fmt: skip
            footprint = labels[win] == k
            if footprint.sum() < min_cells:
                continue
            frows, fcols = np.nonzero(footprint)
            fx, fy = grid.centres(frows + win[0].start, fcols + win[1].start)
            heights, _, kind = _local_base(site, win, footprint, fx, fy, debris.name, [])
            # Cells in from the outline (the window's edge counts as outside): more than n of them is what
            # n erosions with the 3 x 3 square keep, for both depths below.
            cells_in = ndimage.distance_transform_cdt(np.pad(footprint, 1), metric="chessboard")[1:-1, 1:-1]
            if kind == "local":
                inner = cells_in[frows, fcols] > inset
                window = base[win]
                window[frows[inner], fcols[inner]] = np.maximum(window[frows[inner], fcols[inner]], heights[inner])
            rise = class_top[win][frows, fcols] - heights
            rise = rise[np.isfinite(rise)]
            if len(rise):
                reach = min(params.covered_depth_per_height * np.percentile(rise, 95) / grid.size, max(footprint.shape))
                covered[win] |= cells_in > max(inset, int(round(reach)))
    ground = np.flatnonzero(cls == 0)
    hidden = np.zeros(len(q), dtype=bool)
    hidden[ground] = (q[ground, 2] < base.ravel()[grid.cell[ground]] - margin) | covered.ravel()[grid.cell[ground]]
    return hidden


def _strays_to_neighbours(grid: _Grid, cells: np.ndarray, top: np.ndarray, count: np.ndarray, rise: float,
                          max_points: int, radius: int = 2) -> np.ndarray:  # fmt: skip
    """Cell tops with the strays replaced by the median top of the neighbouring cells.

    The top of a sheet stack is flat. A cell whose top stands `rise` over the median of its
    (2 radius + 1)^2 - 1 neighbours' tops (cells of the same class), on a band of no more than
    `max_points` points, has a stray point for its top: on the case study's cloud, one point
    13-18 cm over the stack in 5-8 % of every stack's cells, which made one stack 16 % high.
    """
    tops = np.pad(grid.raster(cells, top), radius, constant_values=np.nan)
    rows, cols = cells // grid.nx + radius, cells % grid.nx + radius
    shifts = [(dr, dc) for dr in range(-radius, radius + 1) for dc in range(-radius, radius + 1) if dr or dc]
    around = np.stack([tops[rows + dr, cols + dc] for dr, dc in shifts], axis=1)
    some = np.isfinite(around).any(axis=1)
    median = np.full(len(cells), np.nan)
    median[some] = np.nanmedian(around[some], axis=1)
    stray = some & (count <= max_points) & (top > median + rise)
    return np.where(stray, median, top)


def may_extend_beyond_cloud(unsurveyed_share: float) -> bool:
    """Whether so much of an object's surroundings is unsurveyed that part of the object may be too."""
    return unsurveyed_share > MAX_UNSURVEYED_SHARE


def _unsurveyed_share(site: _Site, win: tuple[slice, slice], footprint: np.ndarray) -> float:
    """Share of the cells within UNSURVEYED_RING_M of the footprint that the cloud does not reach."""
    from scipy import ndimage

    r = _ring_pad(site.grid.size)
    # Beyond the grid is beyond the cloud: the padding counts as unsurveyed.
    padded = np.pad(footprint, r)
    near = ndimage.distance_transform_edt(~padded) * site.grid.size
    ring = (near > 0) & (near <= UNSURVEYED_RING_M)
    around = site.unsurveyed[win[0].start:win[0].stop + 2 * r, win[1].start:win[1].stop + 2 * r]
    return float(around[ring].mean()) if ring.any() else 0.0


def _ring_pad(gs: float) -> int:
    return int(math.ceil(UNSURVEYED_RING_M / gs)) + 1


def _measure_component(
    site: _Site,
    win: tuple[slice, slice],
    footprint: np.ndarray,
    cover: np.ndarray,
    top: np.ndarray,
    top_var: np.ndarray,
    name: str,
    warnings: list[str],
) -> dict | None:
    """Volume and its uncertainty of one object from its footprint in a window of the grid."""
    from scipy import ndimage

    gs = site.grid.size
    measured = footprint & np.isfinite(top)
    if not measured.any():
        return None
    filled = footprint & ~measured
    top_filled = top
    if filled.any():
        nearest = ndimage.distance_transform_edt(~measured, return_distances=False, return_indices=True)
        top_filled = top[nearest[0], nearest[1]]
    fr, fc = np.nonzero(footprint)
    fx, fy = site.grid.centres(fr + win[0].start, fc + win[1].start)
    base, s_base, base_kind = _local_base(site, win, footprint, fx, fy, name, warnings)
    open_share = _unsurveyed_share(site, win, footprint)
    if may_extend_beyond_cloud(open_share):
        warnings.append(f"{_object_near(site, name, fx, fy)}: {100 * open_share:.0f} % of the ground "
                        f"within {UNSURVEYED_RING_M:g} m of it holds no point (the edge of the survey, or a hole in "
                        "the cloud), so part of it may be missing: its volume may be too small")  # fmt: skip
    heights = np.maximum(top_filled[footprint] - base, 0.0)
    weights = cover[footprint]
    weighted = weights * heights
    volume = gs * gs * float(weighted.sum())
    area = gs * gs * float(weights.sum())
    h_mean = float(weighted.sum() / max(weights.sum(), 1e-12))
    filled_flat = filled[footprint]
    s_outline = math.hypot(gs / SUBSAMPLES / math.sqrt(12.0), site.outline_sigma)
    s_edge = s_outline * _perimeter_cells(footprint) * gs * h_mean
    s_top = gs * gs * math.sqrt(float(top_var[measured].sum()))
    s_fill = 0.5 * gs * gs * float(weighted[filled_flat].sum())
    s_scale = 3.0 * site.scale_sigma * volume  # volumes go with the scale cubed
    return {
        "volume": volume,
        "volume_err": math.sqrt(s_edge**2 + (area * s_base) ** 2 + s_top**2 + s_fill**2 + s_scale**2),
        "area": area,
        "height": float(heights.max()),
        # The plausibility check's height: a few stray points over a sparse cloud's object make its
        # highest cell (the tiny test site's 6 in pipe: 0.78 m), not its top.
        "top_height": float(np.percentile(heights, TOP_HEIGHT_PERCENTILE)),
        "base": base_kind,
        "filled_share": float(weights[filled_flat].sum() / max(weights.sum(), 1e-12)),
        "unsurveyed_share": open_share,
        "top_roughness": _top_roughness(footprint, measured, fr, fc, top[footprint] - base, gs),
        "method": "grid",
        "base_xyz": np.column_stack([fx, fy, base]),  # for a rod's section fit (core/rods.py)
        "base_sigma": s_base,
    }


def _top_roughness(footprint: np.ndarray, measured: np.ndarray, fr: np.ndarray, fc: np.ndarray,
                   height: np.ndarray, gs: float) -> float | None:
    """Robust spread (m) of an object's measured tops about the plane that fits them best, away from its
    outline: a stack of sheets or a box has a flat top, a rock or a bush does not. None: too few cells."""
    from scipy import ndimage

    inner = ndimage.binary_erosion(footprint, iterations=1)[fr, fc] & measured[fr, fc]
    if inner.sum() < 6:
        return None
    design = np.column_stack([fr[inner] * gs, fc[inner] * gs, np.ones(int(inner.sum()))])
    coef, *_ = np.linalg.lstsq(design, height[inner], rcond=None)
    residual = height[inner] - design @ coef
    return float(1.4826 * np.median(np.abs(residual - np.median(residual))))


def measure_cloud(
    cloud: PointCloud,
    classes: ClassTable,
    params: MeasureParams | None = None,
    where: str = "cloud",
    progress: bool = False,
) -> MeasureResult:
    """Find each debris object and measure it. `where` names the input in error messages."""
    from scipy import ndimage
    from tqdm import tqdm

    params = params or MeasureParams()
    validate_labelled(cloud, classes, where, params.grid_size)
    scale = cloud_scale_sigma(cloud, params, where)
    gs = params.grid_size
    xyz = cloud.xyz
    cls = np.asarray(cloud.points["class"]).astype(np.int64)
    # Work relative to a point of the cloud: georeferenced coordinates lose digits in products.
    shift = np.median(xyz[:: max(1, len(xyz) // 10000)], axis=0)
    local = xyz - shift
    plane = register_ground(local, cls, params, where)
    rot = plane.rotation_to_horizontal()
    q = (local - plane.point) @ rot.T
    _check_grid_fits(q, gs, where)
    grid = _Grid(q, gs)
    square = np.ones((3, 3), bool)

    is_ground = cls == 0
    noise = surface_noise(grid.cell[is_ground], q[is_ground, 2]) if is_ground.any() else 0.0
    wide_band = max(params.top_band_m, params.noise_band_sigmas * noise)
    g_cells, g_height, _, _ = _group_stats(grid.cell[is_ground], q[is_ground, 2], wide_band, False)
    occupied_debris = np.zeros(grid.shape, dtype=bool)
    occupied_debris.ravel()[np.unique(grid.cell[~is_ground])] = True
    spacing = debris_spacing(q, is_ground)
    ground_height = grid.raster(g_cells, g_height)
    reached = ndimage.binary_dilation(occupied_debris | np.isfinite(ground_height), structure=square,
                                      iterations=max(1, round(UNSURVEYED_GAP_M / gs)))  # fmt: skip
    site = _Site(
        grid=grid,
        params=params,
        plane=plane,
        ground_height=ground_height,
        debris_halo=ndimage.binary_dilation(occupied_debris, structure=square, iterations=2),
        unsurveyed=np.pad(~reached, _ring_pad(gs), constant_values=True),
        to_site=lambda p: p @ rot + plane.point + shift,
        outline_sigma=outline_sigma(spacing, params),
        scale_sigma=scale or 0.0,
    )
    hidden = _hidden_ground(q, cls, site, classes, max(params.hidden_margin_m, params.noise_band_sigmas * noise))
    candidates = ndimage.binary_dilation(occupied_debris, structure=square)
    plan = _plan_cover(q, cls, grid, classes, params, candidates, hidden)

    warnings: list[str] = []
    if spacing > 0 and gs < MIN_GRID_SPACINGS * spacing:
        # A cell farther than one cell from every point counts for nothing, so a grid about as fine as
        # the points leaves holes in every footprint. Measured on scenes/demo_labelled.ply (2.07 cm
        # apart), its 2.14 m3 stack: 2.14 at 5 cm (2.4 spacings), 2.09 at 1.33, 2.04 at 1.21, 1.94 at
        # 1.08, 1.77 at 0.96.
        finest = math.ceil(MIN_GRID_SPACINGS * spacing * 1000) / 1000
        warnings.append(f"the {gs:g} m grid is finer than {MIN_GRID_SPACINGS:g} times the debris points' spacing "
                        f"({100 * spacing:.1f} cm): cells between the points stay empty and the volumes come out low "
                        "(about 5 % at 1.2 spacings, 17 % at 1); "
                        f"use --grid-size {finest:g} or more")  # fmt: skip
    records: list[dict] = []
    point_record = np.full(len(cloud), -1, dtype=np.int64)  # index into records
    min_cells = params.min_object_area_m2 / (gs * gs) - 1e-9
    pad = int(math.ceil((params.ring_gap_m + 4 * params.ring_width_m) / gs)) + 2
    for debris in classes.debris:
        of_class = cls == debris.id
        if not of_class.any():
            continue
        # A round section's top is a crest, not a plane: a band as wide as the noise reaches down its
        # sides. A girder's top is its flat flange, and the narrow band's median rides on the noise.
        t_band = params.top_band_m if debris.shape == "rod" and debris.envelope_fill < 1.0 else wide_band
        t_cells, t_top, t_std, t_count = _group_stats(grid.cell[of_class], q[of_class, 2], t_band, True)
        if debris.shape == "sheet":
            t_top = _strays_to_neighbours(grid, t_cells, t_top, t_count, max(params.stray_rise_m, 2 * t_band),
                                          params.stray_max_points)  # fmt: skip
        top = grid.raster(t_cells, t_top)
        top_var = grid.raster(t_cells, t_std**2 / t_count, 0.0)
        occupied = np.zeros(grid.shape, dtype=bool)
        occupied.ravel()[grid.cell[plan.plan_points[cls[plan.plan_points] == debris.id]]] = True
        # Objects connect through any cell that holds their points, and closing bridges the one-cell
        # gaps of a sparse cloud; their area comes from the coverage, not from this mask.
        closed = ndimage.binary_closing((plan.centre_class == debris.id) | occupied, structure=square)
        mask = ndimage.binary_fill_holes(closed)
        labels, n_labels = ndimage.label(mask, structure=square)
        if n_labels == 0:
            continue
        cover = plan.coverage(debris.id)
        cover[mask & ~closed] = 1.0  # enclosed holes: unseen, but inside the object
        # Cells just outside a component that still hold part of the object join it, as do the
        # points of this class in them.
        spread = ndimage.grey_dilation(labels, size=(3, 3))
        labels_ext = np.where(labels > 0, labels, np.where(cover > 0, spread, 0))
        point_label = np.where(labels > 0, labels, spread).ravel()[grid.cell[of_class]]
        counts = np.bincount(point_label, minlength=n_labels + 1)
        areas = np.bincount(labels.ravel(), weights=cover.ravel(), minlength=n_labels + 1)
        remap = np.full(n_labels + 1, -1, dtype=np.int64)
        slices = ndimage.find_objects(labels)
        for k in tqdm(range(1, n_labels + 1), desc=f"measure {debris.name}", disable=None if progress else True,
                      leave=False):  # fmt: skip
            if areas[k] < min_cells or counts[k] < params.min_object_points:
                continue
            sl = slices[k - 1]
            win = (slice(max(sl[0].start - pad, 0), min(sl[0].stop + pad, grid.ny)),
                   slice(max(sl[1].start - pad, 0), min(sl[1].stop + pad, grid.nx)))  # fmt: skip
            record = _measure_component(site, win, labels_ext[win] == k, cover[win], top[win], top_var[win],
                                        debris.name, warnings)  # fmt: skip
            if record is not None:
                if debris.shape == "rod":  # by its section's shape where that fits (core/rods.py)
                    measure_rod(record, q[of_class][point_label == k], debris.envelope_fill < 1.0, noise,
                                site.outline_sigma, site.scale_sigma)  # fmt: skip
                record["class"] = debris
                remap[k] = len(records)
                records.append(record)
        point_record[of_class] = remap[point_label]
    result = _result(records, point_record, xyz, q, plane, params, warnings, site.outline_sigma, scale)
    check_plausibility(result, cloud, classes)
    return result


def check_plausibility(result: MeasureResult, cloud: PointCloud, classes: ClassTable) -> None:
    """Mark each object that is not physically of its class, or that the photos did not agree on, as
    unclassified (core/plausibility.py), with the reason."""
    has_votes = cloud.has("confidence") and cloud.has("n_views")
    confidence, views = per_object_evidence(
        result.instance, np.asarray(cloud.points["confidence"]) if has_votes else None,
        np.asarray(cloud.points["n_views"]) if has_votes else None, len(result.objects))  # fmt: skip
    for obj in result.objects:
        if confidence is not None and views is not None:
            obj.mean_confidence, obj.mean_views = float(confidence[obj.id]), float(views[obj.id])
        obj.unclassified_reason = assess(
            Measured(obj.class_name, obj.top_height_m if obj.top_height_m is not None else obj.height_m,
                     obj.length_m, obj.width_m,
                     may_extend_beyond_cloud(obj.unsurveyed_share), obj.mean_confidence, obj.mean_views,
                     obj.volume_m3 / obj.footprint_m2 if obj.footprint_m2 > 0 else None, obj.volume_m3,
                     obj.volume_err_m3, obj.top_roughness_m), classes)  # fmt: skip
    n_unclassified = sum(o.is_unclassified for o in result.objects)
    if n_unclassified:
        result.warnings.append(f"{n_unclassified} of {len(result.objects)} objects do not fit their class or were "
                               "not seen as it by the photos: listed as unclassified, not ranked")  # fmt: skip


def cloud_scale_sigma(cloud: PointCloud, params: MeasureParams, where: str) -> float | None:
    """One sigma of the cloud's scale (a fraction): `params.scale_sigma`, else what the reconstruction
    wrote in the cloud's metadata; None when neither says (an imported or older cloud)."""
    if params.scale_sigma is not None:
        return float(params.scale_sigma)
    value = cloud.meta.get("scale_sigma")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
        raise InputError(f"{where}: scale_sigma in the metadata must be a fraction from 0 to 1, got {value!r}")
    return float(value)


def outline_sigma(debris_spacing_m: float, params: MeasureParams) -> float:
    """One sigma of an outline's position (m): `outline_sigma_m`, else spacings of the debris points."""
    if params.outline_sigma_m is not None:
        return float(params.outline_sigma_m)
    return params.outline_sigma_spacings * debris_spacing_m


def debris_spacing(xyz: np.ndarray, is_ground: np.ndarray) -> float:
    """Median nearest-neighbour distance of the debris points (m); 0 with fewer than two distinct ones."""
    from ..stages.project import point_spacing

    try:
        # The debris surfaces are what is outlined; the ground's sampling can differ (trees, shadows).
        return point_spacing(xyz[~is_ground])
    except InputError:  # there is no outline to place
        return 0.0


def _result(
    records: list[dict],
    point_record: np.ndarray,
    xyz: np.ndarray,
    q: np.ndarray,
    plane: Plane,
    params: MeasureParams,
    warnings: list[str],
    outline_sigma_m: float,
    scale_sigma: float | None,
) -> MeasureResult:
    # Ids rank objects by volume, largest first, so the table reads top-down.
    order = sorted(range(len(records)), key=lambda i: -records[i]["volume"])
    final_id = np.full(len(records) + 1, -1, dtype=np.int64)
    final_id[np.array(order, dtype=np.int64)] = np.arange(1, len(order) + 1)
    instance = np.where(point_record >= 0, final_id[point_record], -1).astype(np.int32)
    on_object = instance > 0
    n_points = np.bincount(instance[on_object], minlength=len(records) + 1)
    sums = np.stack([np.bincount(instance[on_object], weights=xyz[on_object, a], minlength=len(records) + 1)
                     for a in range(3)], axis=1)  # fmt: skip
    by_instance = np.argsort(instance, kind="stable")
    bounds = np.searchsorted(instance[by_instance], np.arange(1, len(records) + 2))
    objects = []
    for new_id, rec_index in enumerate(order, start=1):
        rec = records[rec_index]
        length, width = _plan_extent(q[by_instance[bounds[new_id - 1] : bounds[new_id]], :2])
        centroid = sums[new_id] / max(n_points[new_id], 1)
        debris = rec["class"]
        objects.append(
            DebrisObject(
                id=new_id,
                class_id=debris.id,
                class_name=debris.name,
                n_points=int(n_points[new_id]),
                x=float(centroid[0]),
                y=float(centroid[1]),
                z=float(centroid[2]),
                footprint_m2=rec["area"],
                height_m=rec["height"],
                volume_m3=rec["volume"],
                volume_err_m3=rec["volume_err"],
                mass_kg=rec["volume"] * debris.bulk_density_kg_m3,
                base=rec["base"],
                filled_share=rec["filled_share"],
                length_m=length,
                width_m=width,
                unsurveyed_share=rec["unsurveyed_share"],
                top_roughness_m=rec["top_roughness"],
                top_height_m=rec["top_height"],
                volume_method=rec["method"],
            )
        )
    volume_lut = np.zeros(len(records) + 1, dtype=np.float64)
    for obj in objects:
        volume_lut[obj.id] = obj.volume_m3
    volume = np.where(on_object, volume_lut[np.maximum(instance, 0)], 0.0).astype(np.float32)
    return MeasureResult(objects, instance, volume, plane, params, warnings, outline_sigma_m, scale_sigma)
