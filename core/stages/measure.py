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

Memory: measure holds the whole cloud and per point its coordinates, class and cell (no streaming), about
MEASURE_BYTES_PER_POINT bytes a point beside the cloud as read, and MEASURE_BYTES_PER_CELL a grid cell
(measure_memory_estimate); over the budget (--memory GB, else the default share of the machine's) it is
refused in one line naming --memory before the work on the grid, instead of being killed.

Here: the objects, their records and measure's outputs; the steps' parts are by role in
measure_ground.py (the grid, the ground and the surfaces over it: steps 1, 2 and 4, and what the cloud
does not reach), measure_footprint.py (step 3) and measure_uncertainty.py (the stated errors).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..geo.ground import Plane
from ..io.plyio import PointCloud, check_coordinate_precision
from ..io.tables import ClassTable, DebrisClass
from .boxes import measure_box
from .measure_footprint import _perimeter_cells, _plan_cover, _plan_extent, _PlanCover
from .measure_ground import (
    UNSURVEYED_GAP_M,
    UNSURVEYED_RING_M,
    _check_grid_fits,
    _Grid,
    _group_stats,
    _hidden_ground,
    _local_base,
    _object_near,
    _ring_pad,
    _Site,
    _strays_to_neighbours,
    _unsurveyed_share,
    may_extend_beyond_cloud,
    register_ground,
    surface_noise,
)

# What the stage writes and prints, importable from here as before.
from .measure_outputs import (  # noqa: F401
    OBJECT_EXTRAS,
    measured_cloud,
    object_locations,
    print_table,
    summary_line,
    table_rows,
    write_outputs,
)
from .measure_uncertainty import OUTLINE_SIGMA_SPACINGS, cloud_scale_sigma, debris_spacing, outline_sigma, volume_error
from .plausibility import Measured, assess, per_object_evidence
from .rods import measure_rod

if TYPE_CHECKING:
    pass

TOP_HEIGHT_PERCENTILE = 90  # of an object's cell heights: its height for the plausibility check
MIN_GRID_SPACINGS = 1.25  # the finest grid that still measures, in debris-point spacings (see measure_cloud)
# Memory (measure_memory_estimate): measure holds the whole cloud and per point its local, levelled and
# grid coordinates, class and cell (the floor, no streaming), and per cell the site's rasters. Fitted to
# tracemalloc's peaks of measure_cloud at 0.16 M and 0.66 M points (tests/test_memory_plan.py,
# scripts/bench_memory.py); the cloud as read (its PLY record per point) comes on top.
MEASURE_BYTES_PER_POINT = 172
MEASURE_BYTES_PER_CELL = 100
MEASURE_BYTES_FIXED = 8 * 2**20  # the objects' windows and k-d tree queries of a small site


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
    # stages/plausibility.py: "" when the object fits its class and the photos agree on it, else why not
    unclassified_reason: str = ""
    mean_confidence: float | None = None  # of its points' labels (None: the cloud has no confidence)
    mean_views: float | None = None  # photos that see each of its points, on average
    top_roughness_m: float | None = None  # spread of its top about a plane, inside its outline
    top_height_m: float | None = None  # TOP_HEIGHT_PERCENTILE of its cells' heights
    volume_method: str = "grid"  # or a rod's section fit: "cylinder", "rectangle", "outline" (stages/rods.py),
    # or a compact unit's "box" (stages/boxes.py)
    # The volume before a box raised its low inner cells: the plausibility check's fill judges what the cloud
    # shows, not what the box assumes of a thing of its class.
    unraised_volume_m3: float | None = None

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


def measure_memory_estimate(n_points: int, n_cells: float, cloud_bytes: float = 0.0) -> float:
    """Peak bytes of measure for `n_points` points on a grid of `n_cells` cells, with the cloud as read
    (`cloud_bytes`, its record per point) held beside it: MEASURE_BYTES_PER_POINT a point +
    MEASURE_BYTES_PER_CELL a cell + MEASURE_BYTES_FIXED. It is the floor too: measure does not stream."""
    return float(cloud_bytes + MEASURE_BYTES_PER_POINT * n_points + MEASURE_BYTES_PER_CELL * n_cells
                 + MEASURE_BYTES_FIXED)  # fmt: skip


def check_memory(n_points: int, n_cells: float, cloud_bytes: float, memory_gb: float | None, where: str) -> float:
    """The estimate (measure_memory_estimate), or a one-line InputError naming --memory where it does not fit the
    budget (`memory_gb`, else the default share of this machine's memory), instead of being killed later."""
    from ..pipeline.runwatch import GB, memory_budget

    budget = memory_budget(memory_gb)
    estimate = measure_memory_estimate(n_points, n_cells, cloud_bytes)
    if estimate > budget:
        given = f"--memory {memory_gb:g}" if memory_gb is not None else "the default share of this machine's memory"
        raise InputError(f"{where}: measure needs about {estimate / GB:.2f} GB for {n_points} points and "
                         f"{n_cells / 1e6:.1f} M grid cells ({MEASURE_BYTES_PER_POINT} bytes a point, the cloud "
                         f"held whole), more than the {budget / GB:.2f} GB of {given}; give more with --memory GB, "
                         "thin the cloud or use a coarser --grid-size")  # fmt: skip
    return estimate


def coarsest_grid(classes: ClassTable) -> float | None:
    """The coarsest grid that still spans the thinnest unit of the table's debris classes (m)."""
    sections = [min(c.unit_width_m, c.unit_height_m) for c in classes.debris
                if c.unit_width_m > 0 and c.unit_height_m > 0 and c.shape != "sheet"]  # fmt: skip
    return min(sections) if sections else None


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
    return {
        "volume": volume,
        "volume_err": volume_error(gs, _perimeter_cells(footprint), h_mean, area, s_base,
                                   float(top_var[measured].sum()), float(weighted[filled_flat].sum()), volume,
                                   site.outline_sigma, site.scale_sigma),  # fmt: skip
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
        "base_xyz": np.column_stack([fx, fy, base]),  # for a rod's section fit (stages/rods.py)
        # For a box's fit (stages/boxes.py): each footprint cell's height, weight, and whether it holds points
        # and is inside the outline.
        "cell_heights": heights,
        "cell_weights": weights,
        "cell_measured": measured[footprint],
        "cell_interior": ndimage.binary_erosion(footprint)[footprint],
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
    memory_gb: float | None = None,
) -> MeasureResult:
    """Find each debris object and measure it. `where` names the input in error messages. Refused in one line
    before the work when measure_memory_estimate is over the budget (`memory_gb`, else the default share of
    this machine's memory, pipeline/runwatch.memory_budget)."""
    from scipy import ndimage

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
    # Before the work on the grid: its cells as _Grid will make them.
    check_memory(len(q), float(np.prod(np.floor(np.ptp(q[:, :2], axis=0) / gs) + 2)), cloud.points.nbytes, memory_gb,
                 where)  # fmt: skip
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
    for debris in classes.debris:
        of_class = cls == debris.id
        if not of_class.any():
            continue
        index = _measure_class(site, debris, q, cls, plan, noise, wide_band, records, warnings, progress)
        if index is not None:
            point_record[of_class] = index
    result = _result(records, point_record, xyz, q, plane, params, warnings, site.outline_sigma, scale)
    check_plausibility(result, cloud, classes)
    return result


def _measure_class(site: _Site, debris: DebrisClass, q: np.ndarray, cls: np.ndarray, plan: _PlanCover,
                   noise: float, wide_band: float, records: list[dict], warnings: list[str],
                   progress: bool) -> np.ndarray | None:  # fmt: skip
    """The objects of one debris class (steps 2, 3 and 5 of the module docstring, and each object's base and
    volume): their records appended to `records`, and for each point of the class the index of its object's
    record (-1: none); None where the class makes no object."""
    from scipy import ndimage
    from tqdm import tqdm

    grid, params = site.grid, site.params
    gs = grid.size
    square = np.ones((3, 3), bool)
    min_cells = params.min_object_area_m2 / (gs * gs) - 1e-9
    pad = int(math.ceil((params.ring_gap_m + 4 * params.ring_width_m) / gs)) + 2
    of_class = cls == debris.id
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
        return None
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
            if debris.shape == "rod":  # by its section's shape where that fits (stages/rods.py)
                measure_rod(record, q[of_class][point_label == k], debris.envelope_fill < 1.0, noise,
                            site.outline_sigma, site.scale_sigma)  # fmt: skip
            elif debris.shape == "compact" and debris.envelope_fill >= 1.0:  # a box (stages/boxes.py)
                measure_box(record, gs)
            record["class"] = debris
            remap[k] = len(records)
            records.append(record)
    return remap[point_label]


def _unraised(obj: DebrisObject) -> float:
    return obj.volume_m3 if obj.unraised_volume_m3 is None else obj.unraised_volume_m3


def check_plausibility(result: MeasureResult, cloud: PointCloud, classes: ClassTable) -> None:
    """Mark each object that is not physically of its class, or that the photos did not agree on, as
    unclassified (stages/plausibility.py), with the reason."""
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
                     _unraised(obj) / obj.footprint_m2 if obj.footprint_m2 > 0 else None, obj.volume_m3,
                     obj.volume_err_m3, obj.top_roughness_m, obj.n_points), classes)  # fmt: skip
    n_unclassified = sum(o.is_unclassified for o in result.objects)
    if n_unclassified:
        result.warnings.append(f"{n_unclassified} of {len(result.objects)} objects do not fit their class or were "
                               "not seen as it by the photos: listed as unclassified, not ranked")  # fmt: skip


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
                unraised_volume_m3=rec["volume"] - rec.get("box_raised", 0.0),
            )
        )
    volume_lut = np.zeros(len(records) + 1, dtype=np.float64)
    for obj in objects:
        volume_lut[obj.id] = obj.volume_m3
    volume = np.where(on_object, volume_lut[np.maximum(instance, 0)], 0.0).astype(np.float32)
    return MeasureResult(objects, instance, volume, plane, params, warnings, outline_sigma_m, scale_sigma)

