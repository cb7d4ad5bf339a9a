"""measure's grid, the ground and the surfaces over it (steps 1, 2 and 4 of stages/measure.py), and what
the cloud does not reach around an object."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..geo.ground import Plane, fit_height_plane_robust, fit_plane_ransac
from ..io.tables import ClassTable

if TYPE_CHECKING:
    from .measure import MeasureParams


# An object whose surroundings the cloud does not reach may reach past the cloud itself: a portable
# toilet at the demo's corner, seen by few photos and those at their edges, is half outside it and
# measured 59 % small even with its true labels. Cells with no point within the gap are unsurveyed;
# 16 % of the ring around that toilet is, under 1 % around every other object of the demo, of the
# case study and of calibration site a.
UNSURVEYED_GAP_M = 0.25
UNSURVEYED_RING_M = 1.0
MAX_UNSURVEYED_SHARE = 0.10
# The whole-site rasters take about 100 bytes a cell: 150 M cells is some 15 GB.
MAX_GRID_CELLS = 150_000_000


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
