"""Rods (pipes and girders) measured by the shape of their section, not only by the grid.

A pipe two or three 5 cm cells wide is mostly outline: the grid's cells along its flanks take the
highest points' band for their top and count by the share of their area inside, and a cloud that
samples the flanks densely (a drone sees the upper three quarters of a lying pipe) came out 9-18 %
over the envelope that way (18-23 % on a cloud made apart from the project). A rod is long and its
section is the same all along it, so every point of it speaks for one section: fitted to all of them
at once, the section is known to a millimetre. Figures and the command that made them: docs/rods.md.

For each rod object, in the ground-registered frame (heights over the object's local base, the plane
`measure` fitted to the ground ring around it):
1. Axis: principal axis of its points in plan. Length: the 0.5-99.5 percentile extent along it plus
   the share those percentiles leave out at the density of the middle half (for points spread evenly
   along a rod, that is its length), on the points on the fitted section's surface (the end caps'
   points, crowded at the ends, are not).
2. Section, on the points more than `END_TRIM_M` (or three noise sigmas) in from the ends (the end
   caps project inside the section):
   - `cylinder` (round classes, envelope_fill < 1): a geometric least-squares circle across the axis,
     iterated with 3-sigma rejection. When its centre is over the base by less than its radius plus
     three sigmas of that difference (or two noise sigmas), the pipe rests on the ground and the circle
     is refitted with its centre at its radius. The radius is corrected for a geometric fit's noise bias,
     sigma^2 / (2 r). Envelope (synth/synthetic.py): L (2 r h_c + pi/2 r^2), (2 + pi/2) r^2 L resting.
   - `rectangle` (girders: an I-beam on a flange, or a rectangular section): the top is the flange,
     the re-centred median of the highest points; the width is sqrt(12) standard deviations across of
     the points within the noise band of it, less the noise's variance (they lie evenly across the
     flange); envelope b d L.
   - `outline` (a bundle, or a rod neither fits): the upper outline of the section across the axis
     times the length, the 2.5D envelope of the bundle. Per `BIN_M` bin the re-centred median of the
     highest points; the bins are cut into runs (one pipe's visible arc each) at steps, hollows and
     upward bends, and each run that a circle of the bundle's one radius fits takes the circle's column
     (the bins alone carry every step's top out over its lower side by the noise); see `_outline`.
3. The fit is poor, and the grid's volume stands (`grid`), when the section's residuals (robust sigma)
   exceed `POOR_FIT_NOISES` times the cloud's surface noise (or `POOR_FIT_FLOOR_M`), when more than
   `MAX_OUTLIER_SHARE` of the section's points are off it by more than three sigmas, when fewer than
   `MIN_POINTS` points or `MIN_LENGTHS` section widths of length are there, when the noise swamps the
   section (`MAX_NOISE_SHARE`), or when the fitted volume and the grid's differ by more than
   `MAX_GRID_RATIO` times (a fit that found something else).

Uncertainty of a fitted volume (one sigma, independent terms in quadrature, then the scale term that
`measure` adds to every volume): the section's parameters from the fit's covariance (residual variance
times (J^T J)^-1), for a circle plus half its noise-bias correction; the base (the ring fit's standard
error times the plan width times the length); the ends (each end is where an outline is: `outline_sigma`
of `measure` per end, times the section's area); for a rectangle its width (`outline_sigma` per edge);
for the outline method each bin's top (its standard error times the bin width times the length) and the
outer edges (`outline_sigma` times the edge's height times the length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

END_TRIM_M = 0.05  # section fits leave out the points this near (or three noise sigmas) the rod's ends
BIN_M = 0.01  # the outline method's bin across the axis
MIN_POINTS = 60
MIN_LENGTHS = 3.0  # a rod is at least this many section widths long, else its section is not one shape
POOR_FIT_NOISES = 2.0
POOR_FIT_FLOOR_M = 0.005
MAX_OUTLIER_SHARE = 0.15
# The fit corrects the grid's outline bias (up to +20 % on the test clouds) but does not overrule it by
# more: on the 16-photo tiny test site's stereo cloud a 6 in pipe fitted 1.44 times the grid (+68 %
# against the truth) and a bundle of 4 in pipes 0.66 times it (-30 %), where the grid was +18 and +5 %.
MAX_GRID_RATIO = 1.3
MAX_NOISE_SHARE = 0.5  # noise at most this share of a pipe's radius, or of a flange's sigma across, or ...
METHODS = ("grid", "cylinder", "rectangle", "outline")


@dataclass(frozen=True)
class RodFit:
    method: str  # one of METHODS but "grid"
    volume: float  # m3, the 2.5D envelope of the fitted section times the length
    volume_err: float  # m3, one sigma, without the scale term
    length: float  # m
    residual: float  # m, robust sigma of the points about the fitted section


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else 0.0


def _base_heights(points: np.ndarray, base_xyz: np.ndarray) -> np.ndarray:
    """Heights of the points over the object's base: the plane through its base cells (a plane: measure's
    local base is one, the global one is z = 0)."""
    design = np.column_stack([base_xyz[:, 0], base_xyz[:, 1], np.ones(len(base_xyz))])
    coef, *_ = np.linalg.lstsq(design, base_xyz[:, 2], rcond=None)
    return points[:, 2] - (coef[0] * points[:, 0] + coef[1] * points[:, 1] + coef[2])


def _rod_length(along: np.ndarray) -> tuple[float, float, float]:
    """(length, start, end) along the axis: the 0.5-99.5 percentile extent plus the 1 % it leaves out at
    the density of the middle half (a few stray points beyond an end do not lengthen the rod)."""
    lo, q1, q3, hi = np.percentile(along, [0.5, 25.0, 75.0, 99.5])
    extra = 0.01 * (q3 - q1) / 0.5
    return float(hi - lo + extra), float(lo - extra / 2), float(hi + extra / 2)


def _top_band_median(h: np.ndarray, band: float, start: float) -> float:
    """Median of the heights within `band` of `start`, re-centred on it three times (as measure's cell tops)."""
    top = start
    for _ in range(3):
        near = np.abs(h - top) <= band
        if not near.any():
            break
        top = float(np.median(h[near]))
    return top


def _circle_fit(a: np.ndarray, h: np.ndarray, resting: bool, noise: float, guess: tuple[float, float, float],
                fixed_r: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Geometric circle fit across the axis: (params c, h_c, r; their covariance; inlier mask).

    `resting`: the centre is held at r over the base (two parameters, c and r); `fixed_r`: the radius is
    the guess's (c and h_c). Gauss-Newton with 3-sigma rejection; the robust sigma, floored at the noise,
    sets the rejection and the covariance.
    """
    c, hc, r = guess
    keep = np.ones(len(a), dtype=bool)
    cov = np.full((3, 3), np.inf)
    for _ in range(12):
        hc_now = r if resting else hc
        da, dh = a - c, h - hc_now
        dist = np.maximum(np.hypot(da, dh), 1e-9)
        res = dist - r
        sigma = max(_robust_sigma(res[keep]), 0.5 * noise, 1e-4)
        keep = np.abs(res - np.median(res[keep])) <= 3.0 * sigma
        # d res / d (c, h_c, r); resting: h_c = r, so d/dr picks up d/dh_c.
        jc, jh = -da / dist, -dh / dist
        if fixed_r:
            jac = np.column_stack([jc, jh])
        elif resting:
            jac = np.column_stack([jc, jh - 1.0])
        else:
            jac = np.column_stack([jc, jh, -np.ones(len(a))])
        jk = jac[keep]
        normal = jk.T @ jk
        try:
            step = np.linalg.solve(normal, -jk.T @ res[keep])
        except np.linalg.LinAlgError:
            break
        if fixed_r:
            c, hc = c + step[0], hc + step[1]
        elif resting:
            c, r = c + step[0], max(r + step[1], 1e-3)
            hc = r
        else:
            c, hc, r = c + step[0], hc + step[1], max(r + step[2], 1e-3)
        if np.abs(step).max() < 1e-6:
            break
    res = np.hypot(a - c, h - (r if resting else hc)) - r
    sigma2 = float(np.mean(res[keep] ** 2)) if keep.any() else np.inf
    try:
        inv = np.linalg.inv(normal) * sigma2
    except (np.linalg.LinAlgError, UnboundLocalError):
        return np.array([c, hc, r]), cov, keep
    if fixed_r:
        cov = np.zeros((3, 3))
        cov[:2, :2] = inv
    elif resting:
        # h_c = r: its variance and covariance are those of r.
        cov = np.array([[inv[0, 0], inv[0, 1], inv[0, 1]], [inv[0, 1], inv[1, 1], inv[1, 1]],
                        [inv[0, 1], inv[1, 1], inv[1, 1]]])  # fmt: skip
    else:
        cov = inv
    return np.array([c, hc, r]), cov, keep


def _cylinder(a: np.ndarray, h: np.ndarray, noise: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The circle of a single pipe: free, then resting on the base if its centre is not clearly higher."""
    if len(a) < MIN_POINTS:
        return None
    top = float(np.percentile(h, 99))
    guess = (float(np.median(a)), top / 2, top / 2)
    params, cov, keep = _circle_fit(a, h, False, noise, guess)
    lift = params[1] - params[2]
    s_lift = math.sqrt(max(cov[1, 1] + cov[2, 2] - 2 * cov[1, 2], 0.0)) if np.isfinite(cov).all() else math.inf
    # A pipe on dunnage stands some centimetres clear; a small pipe's free fit scatters by more than its
    # sigma says (a 5 cm pipe's centre came out 1.3 cm over its radius, and the radius 14 % small).
    if lift <= max(3.0 * s_lift, 2.0 * noise):
        params, cov, keep = _circle_fit(a, h, True, noise, (params[0], params[2], params[2]))
    return params, cov, keep


def _fit_quality(residual: np.ndarray, keep: np.ndarray, noise: float) -> tuple[float, bool]:
    """Robust sigma of the residuals of the points kept, and whether the fit is good enough to use."""
    sigma = _robust_sigma(residual[keep]) if keep.any() else math.inf
    outliers = 1.0 - float(keep.mean()) if len(keep) else 1.0
    good = sigma <= max(POOR_FIT_NOISES * noise, POOR_FIT_FLOOR_M) and outliers <= MAX_OUTLIER_SHARE
    return sigma, good


def _bin_profile(a: np.ndarray, h: np.ndarray, band: float, min_count: int = 3
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:  # fmt: skip
    """Upper outline of the section on `BIN_M` bins across: (bin centres, tops, the tops' standard errors).

    The bins hold the points of the whole length, so each bin's top is the re-centred median of its highest
    points (as measure's cell tops); the bins from the first to the last with `min_count` points are the
    section, and an empty bin inside it takes its neighbours' top.
    """
    lo = float(a.min())
    index = np.floor((a - lo) / BIN_M).astype(np.int64)
    n_bins = int(index.max()) + 1
    order = np.lexsort((-h, index))
    si, sh = index[order], h[order]
    counts = np.bincount(si, minlength=n_bins)
    occupied = np.flatnonzero(counts >= min_count)
    if len(occupied) < 3:
        return None
    top = np.full(n_bins, np.nan)
    top[counts > 0] = sh[np.r_[0, np.cumsum(counts)[:-1]][counts > 0]]  # each bin's highest point
    for _ in range(3):  # the band hangs from the highest point: re-centre it on its median
        near = np.abs(sh - top[si]) <= band
        n_near = np.bincount(si[near], minlength=n_bins)
        # Median per bin of the points in its band: the band's points are contiguous in the sorted order.
        first = np.r_[0, np.cumsum(counts)[:-1]] + np.bincount(si[~near & (sh > top[si])], minlength=n_bins)
        ok = n_near > 0
        mid_lo, mid_hi = first + (n_near - 1) // 2, first + n_near // 2
        top[ok] = 0.5 * (sh[mid_lo[ok]] + sh[mid_hi[ok]])
    near = np.abs(sh - top[si]) <= band
    n_near = np.maximum(np.bincount(si[near], minlength=n_bins), 1)
    mean = np.bincount(si[near], weights=sh[near], minlength=n_bins) / n_near
    var = np.bincount(si[near], weights=sh[near] ** 2, minlength=n_bins) / n_near - mean**2
    err = 1.2533 * np.sqrt(np.maximum(var, 0.0) / n_near)  # standard error of a median
    span = np.arange(occupied[0], occupied[-1] + 1)
    good = np.isfinite(top[span]) & (counts[span] >= min_count)
    tops = np.maximum(np.interp(span, span[good], top[span][good]), 0.0)
    return lo + (span + 0.5) * BIN_M, tops, err[span]


def _kasa(a: np.ndarray, h: np.ndarray) -> tuple[float, float, float]:
    """Algebraic circle through points (a start for the geometric fit)."""
    design = np.column_stack([a, h, np.ones(len(a))])
    (d, e, f), *_ = np.linalg.lstsq(design, -(a * a + h * h), rcond=None)
    c, hc = -d / 2, -e / 2
    return float(c), float(hc), float(math.sqrt(max(c * c + hc * hc - f, 1e-8)))


def _segments(tops: np.ndarray, jump: float, bend: np.ndarray) -> list[tuple[int, int]]:
    """Runs of bins between steps (neighbours more than `jump` apart), hollows (local minima) and corners
    (the outline bends up by more than `bend`, per bin, from bin to bin): each run is the visible arc of one pipe of a
    bundle, or one flat top. An arc bends down everywhere; where the arcs of two pipes meet the outline bends
    up, and the noise blurs a step between them over two or three bins, so its jumps alone miss it."""
    cuts = set(np.flatnonzero(np.abs(np.diff(tops)) > jump) + 1)
    smooth = np.convolve(np.pad(tops, 1, mode="edge"), np.ones(3) / 3, mode="valid")
    minima = np.flatnonzero((smooth[1:-1] < smooth[:-2]) & (smooth[1:-1] <= smooth[2:])) + 1
    cuts |= set(minima.tolist())
    d2 = np.r_[0.0, tops[:-2] - 2 * tops[1:-1] + tops[2:], 0.0]
    corners = np.flatnonzero((d2 > bend) & (d2 >= np.r_[0.0, d2[:-1]]) & (d2 >= np.r_[d2[1:], 0.0]))
    cuts |= set(corners.tolist())
    bounds = [0, *sorted(c for c in cuts if 0 < c < len(tops)), len(tops)]
    return [(i, j) for i, j in zip(bounds[:-1], bounds[1:], strict=True) if j > i]


def _arcs(runs: list, a: np.ndarray, h: np.ndarray, noise: float, radius: float, centres: np.ndarray,
          tops: np.ndarray) -> tuple[list[tuple[float, float, float]], list[tuple[int, int]], float]:  # fmt: skip
    """Circles of `radius` fitted to the runs' arcs: (the circles that fit, the runs none fits, the sum of
    the squared residuals clipped at three noise sigmas, over all runs: how well the radius suits)."""
    radius = float(radius)
    reach = 2.5 * noise
    span = (centres[0] - BIN_M / 2 - reach, centres[-1] + BIN_M / 2 + reach)
    circles, bare, misfit = [], [], 0.0
    for i, j, pick, guess in runs:
        circle, best, run_misfit = None, math.inf, math.inf
        if guess is not None:
            ap, hp = a[pick], h[pick]
            # A short steep arc fits a circle of the radius on either side of it: start from the centre under
            # it, and under-left and under-right of it, and keep the one the points lie on the top of.
            for k in (-0.7, 0.0, 0.7):
                start = (float(ap.mean()) + k * radius, float(hp.mean()) - math.sqrt(1 - k * k) * radius, radius)
                params, cov, keep = _circle_fit(ap, hp, False, noise, start, fixed_r=True)
                c, hc, r = params
                residual = np.hypot(ap - c, hp - hc) - r
                sigma, good = _fit_quality(residual, keep, noise)
                run_misfit = min(run_misfit, float(np.minimum(residual**2, (3 * noise) ** 2).sum()))
                # A pipe of the bundle: not sunk into the ground, seen from above (its points on its upper
                # part), its column covering its run's points (beyond them is the noise's smear), and its
                # height known (a short steep arc slides up and down its circle: seen 2-3 cm high).
                first, last = np.percentile(ap, [5.0, 95.0])
                covers = c - r <= first + reach and c + r >= last - reach
                # The bins' tops are the outline or over it (the noise only lifts them): a circle over them
                # anywhere, or beyond the section, is the arc's mirror image (seen: a bundle 21 % large).
                under = np.abs(centres - c) <= r
                over = (hc + np.sqrt(np.maximum(r * r - (centres[under] - c) ** 2, 0.0)) - tops[under])
                inside = span[0] <= c - r and c + r <= span[1] and (len(over) == 0 or over.max() <= 3 * noise)
                covers = covers and inside
                if good and sigma < best and hc > r - 3 * noise and np.median(hp - hc) > -0.25 * r and covers \
                        and math.sqrt(max(cov[1, 1], 0.0)) <= 0.1 * noise:  # fmt: skip
                    circle, best = (c, hc, r), sigma
            misfit += run_misfit
        if circle is None:
            bare.append((i, j))
        else:
            circles.append(circle)
    return circles, bare, misfit


def _outline(a: np.ndarray, h: np.ndarray, band: float, noise: float
             ) -> tuple[float, float, float, float, tuple[np.ndarray, np.ndarray]] | None:  # fmt: skip
    """Area under a bundle's upper outline across the axis: (area, its one sigma from the bins' tops, the edge
    heights left and right, (places across, the outline's height there)).

    The bins' tops are right where the outline is smooth, but noise across the axis carries the top of
    every step (where a pipe's side drops to the one beside and under it, and at the outer edges) a
    couple of noise sigmas out over the lower side: a [3, 2, 1] bundle of 4 in pipes came out 17 % high
    on the bins alone. So each run of bins between steps and hollows that a circle fits (a pipe's visible
    arc) takes the circle's column instead: the upper outline of the fitted circles, each as wide as its
    diameter. Runs no circle fits (a flat top, a girder's flange) keep their bins.
    """
    profile = _bin_profile(a, h, band)
    if profile is None:
        return None
    centres, tops, errs = profile
    fine = np.arange(centres[0] - BIN_M / 2, centres[-1] + BIN_M / 2, BIN_M / 10) + BIN_M / 20
    outline = np.zeros(len(fine))
    bin_of_fine = np.clip(np.floor((fine - centres[0] + BIN_M / 2) / BIN_M).astype(np.int64), 0, len(tops) - 1)
    top_at_point = np.interp(a, centres, tops)
    surface = np.abs(h - top_at_point) <= 2 * band  # wide: a band cut at the noise flattens the arcs
    margin = 1.5 * noise
    width = centres[-1] - centres[0] + BIN_M
    runs = []
    # The bend that marks a corner: well over what the second difference of three bins' tops scatters by.
    spread = np.sqrt(np.r_[errs[1:], 0.0] ** 2 + 4 * errs**2 + np.r_[0.0, errs[:-1]] ** 2)
    bend = np.maximum(0.003, 2.5 * spread)
    for i, j in _segments(tops, max(4.0 * noise, 0.02), bend):
        lo, hi = centres[i] - BIN_M / 2, centres[j - 1] + BIN_M / 2
        pick = surface & (a > lo + margin) & (a < hi - margin)
        guess = None
        if j - i >= 3 and pick.sum() >= MIN_POINTS // 2:
            guess = _kasa(a[pick], h[pick])
        runs.append((i, j, pick, guess))
    # The pipes of a bundle are of one size: the radius is the one of the widest arc a circle fits (the crest
    # of a pipe on top), and each arc's circle is fitted with it (the short arcs beside steps alone fit
    # circles of any size).
    radius = None
    for _, _, pick, guess in sorted(runs, key=lambda run: run[0] - run[1]):  # widest first
        if guess is None or not 0.005 < guess[2] < width:
            continue
        params, _, keep = _circle_fit(a[pick], h[pick], False, noise, guess)
        _, good = _fit_quality(np.hypot(a[pick] - params[0], h[pick] - params[1]) - params[2], keep, noise)
        if good and 0.005 < params[2] <= 0.5 * width + 2 * noise:
            radius = float(params[2])
            break
    if radius is None:
        circles, bare = [], [(i, j) for i, j, *_ in runs]
    else:
        # The widest arc's radius is a few per cent off (a crest between two hollows is a short arc): the
        # radius is the one that suits all the arcs best, within 15 % of it.
        trials = [radius * f for f in np.linspace(0.85, 1.15, 13)]
        misfits = [_arcs(runs, a, h, noise, r, centres, tops)[2] for r in trials]
        circles, bare, _ = _arcs(runs, a, h, noise, trials[int(np.argmin(misfits))], centres, tops)
    for c, hc, r in circles:
        inside = np.abs(fine - c) <= r
        outline[inside] = np.maximum(outline[inside], hc + np.sqrt(np.maximum(r * r - (fine[inside] - c) ** 2, 0.0)))
    # The bins just beyond a fitted pipe's side hold its points that the noise carried there, and take their
    # top from them. Such a bin takes the top of the first bin beyond that reach (none: the section's edge,
    # nothing). The bins then count in the runs no circle fits (a flat top, a short arc) and in any gap the
    # circles leave inside the section.
    reach = 2.5 * noise
    corrected = tops.copy()
    for c, _, r in circles:
        for side in (-1.0, 1.0):
            edge = c + side * r
            beyond = side * (centres - edge)
            near = (beyond > 0) & (beyond <= reach)
            if not near.any():
                continue
            further = np.flatnonzero(beyond > reach)
            clear = 0.0 if len(further) == 0 else tops[further[np.argmin(beyond[further])]]
            corrected[near] = np.minimum(corrected[near], clear)
    in_bare = np.zeros(len(tops), dtype=bool)
    for i, j in bare:
        in_bare[i:j] = True
    drawn = fine[outline > 0]
    inner_gap = (outline == 0) & (fine > drawn.min(initial=np.inf)) & (fine < drawn.max(initial=-np.inf))
    use_bins = in_bare[bin_of_fine] | inner_gap
    outline[use_bins] = np.maximum(outline[use_bins], corrected[bin_of_fine[use_bins]])
    area = float(outline.sum() * BIN_M / 10)
    s_area = float(BIN_M * math.sqrt(float((errs**2).sum())))
    covered = np.flatnonzero(outline > 0)
    if len(covered) == 0:
        return None
    return area, s_area, float(outline[covered[0]]), float(outline[covered[-1]]), (fine, outline)


def _surface_length(along: np.ndarray, on_surface: np.ndarray, fallback: float) -> float:
    """The length from the points on the fitted section's surface: the end caps' points (seen by oblique views,
    crowded at the ends) are not on it, and made a 0.3 m pipe 1 % long."""
    return _rod_length(along[on_surface])[0] if on_surface.sum() >= MIN_POINTS else fallback


def fit_rod(points: np.ndarray, base_xyz: np.ndarray, round_section: bool, noise: float, outline_sigma: float,
            base_sigma: float, grid_volume: float) -> RodFit | None:  # fmt: skip
    """The volume of one rod object from the shape of its section, or None where the fit is poor.

    points: (N, 3) the object's points in the ground-registered frame; base_xyz: (M, 3) its footprint's
    cell centres and base heights; noise: the cloud's surface noise (m); outline_sigma, base_sigma: one
    sigma of where an outline is and of the base (m), as the grid's uncertainty takes them.
    """
    if len(points) < MIN_POINTS or len(base_xyz) < 3:
        return None
    h = _base_heights(points, base_xyz)
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    _, _, vt = np.linalg.svd(xy, full_matrices=False)
    along, across = xy @ vt[0], xy @ vt[1]
    length, start, end = _rod_length(along)
    trim = max(END_TRIM_M, 3.0 * noise)
    inner = (along > start + trim) & (along < end - trim)
    a, hh = across[inner], h[inner]
    if len(a) < MIN_POINTS:
        return None
    width = float(np.percentile(a, 99.5) - np.percentile(a, 0.5))
    if length < MIN_LENGTHS * width:
        return None
    s_ends = math.sqrt(2.0) * outline_sigma  # each end is an outline
    band = max(0.03, 2.5 * noise)
    sigma_floor = max(noise, POOR_FIT_FLOOR_M)
    fit: RodFit | None = None
    if round_section:
        found = _cylinder(a, hh, noise)
        if found is not None:
            (c, hc, r), cov, keep = found
            residual, good = _fit_quality(np.hypot(a - c, hh - hc) - r, keep, noise)
            # A single pipe's points lie within its circle's width across (a bundle's do not); noise of more
            # than half its radius leaves the circle to the noise.
            good = good and width <= 2 * r + 6 * sigma_floor and noise <= MAX_NOISE_SHARE * r
            if good and np.isfinite(cov).all():
                # Noise across the section carries points out of a circle more than into it: a geometric fit's
                # radius is sigma^2 / (2 r) large (0.05 m pipes came out 10-14 % over without this).
                resting = hc == r
                bias = residual**2 / (2 * r)
                r = r - bias
                hc = r if resting else hc
                section = 2 * r * hc + math.pi / 2 * r * r
                d_r = (4 * r + math.pi * r) if resting else (2 * hc + math.pi * r)  # d section / d r
                grad = np.array([0.0, 2 * r, 2 * hc + math.pi * r])  # d section / d (c, h_c, r)
                s_section = math.sqrt(max(float(grad @ cov @ grad), 0.0))
                s_bias = d_r * bias / 2  # half the correction, one sigma
                s_volume = math.sqrt((length * s_section) ** 2 + (length * s_bias) ** 2 + (section * s_ends) ** 2
                                     + (2 * r * length * base_sigma) ** 2)  # fmt: skip
                length = _surface_length(along, np.abs(np.hypot(across - c, h - hc) - r) <= 3 * sigma_floor, length)
                fit = RodFit("cylinder", section * length, s_volume, length, residual)
    else:
        top = _top_band_median(hh, band, float(np.percentile(hh, 99)))
        flange = np.abs(hh - top) <= band
        if flange.sum() >= MIN_POINTS and top > 0:
            # Points lie evenly across the flange: its width is sqrt(12) standard deviations of them, once
            # the noise's variance is taken out (the extreme points are the noise's, and would widen it).
            b = math.sqrt(max(12.0 * (float(np.var(a[flange])) - noise**2), 0.0))
            keep = np.ones(int(flange.sum()), dtype=bool)
            residual, good = _fit_quality(hh[flange] - top, keep, noise)
            # The flange spans the rod: a girder's points are no wider than it. Where the noise is a large
            # part of the points' spread across, the width is mostly the noise's (5 cm of noise on a 0.2 m
            # flange made a girder 10 % large; the grid's 3 %).
            good = good and width <= b + 6 * sigma_floor and noise <= MAX_NOISE_SHARE * b / math.sqrt(12.0)
            if good:
                s_top = 1.2533 * residual / math.sqrt(int(flange.sum()))
                s_b = math.hypot(2 * outline_sigma, noise) / math.sqrt(2.0)  # two edges, each an outline
                s_volume = math.sqrt((b * length * s_top) ** 2 + (top * length * s_b) ** 2
                                     + (b * top * s_ends) ** 2 + (b * length * base_sigma) ** 2)  # fmt: skip
                length = _surface_length(along, np.abs(h - top) <= band, length)
                fit = RodFit("rectangle", b * top * length, s_volume, length, residual)
    if fit is None and noise <= MAX_NOISE_SHARE * width / 4:
        profile = _outline(a, hh, band, noise)
        if profile is not None:
            area, s_area, left, right, (places, heights) = profile
            length = _surface_length(along, np.abs(h - np.interp(across, places, heights)) <= band, length)
            s_edges = outline_sigma * math.hypot(left, right)
            span = width
            s_volume = math.sqrt((length * s_area) ** 2 + (length * s_edges) ** 2 + (area * s_ends) ** 2
                                 + (span * length * base_sigma) ** 2)  # fmt: skip
            fit = RodFit("outline", area * length, s_volume, length, math.nan)
    if fit is None or not (grid_volume / MAX_GRID_RATIO <= fit.volume <= grid_volume * MAX_GRID_RATIO):
        return None
    return fit


def measure_rod(record: dict, points: np.ndarray, round_section: bool, noise: float, outline_sigma: float,
                scale_sigma: float) -> None:  # fmt: skip
    """Replace a rod's grid volume in measure's record by its section fit's where the fit is good; say which."""
    fit = fit_rod(points, record["base_xyz"], round_section, noise, outline_sigma, record["base_sigma"],
                  record["volume"])  # fmt: skip
    if fit is None:
        record["method"] = "grid"
        return
    record["method"] = fit.method
    record["volume"] = fit.volume
    record["volume_err"] = math.hypot(fit.volume_err, 3.0 * scale_sigma * fit.volume)  # as measure's scale term
