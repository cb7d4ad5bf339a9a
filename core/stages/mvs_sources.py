"""Step 1 of the CPU stereo (stages/mvs.py): the source views each view's depths are matched against.

Main sources: the `max_sources` views sharing the most sparse points with the view at a useful
triangulation angle (COLMAP's criterion, simplified). They are its near neighbours, which is what thin
things want: a pipe seen from two nearby photos looks the same in both.

Edge sources: a pixel's cost is the mean NCC of its best `cost_sources` sources, so a pixel that fewer
main sources see has no depth. That is the view's edge, and whatever stands there: the demo's toilet at
the survey's corner is inside only one of the four main sources of three of the five views that see its
roof, and came out -50 % with true labels. Up to `edge_sources` more views (none unless asked: on the 12 MP
survey they cost the girders what they gave the demo's toilet) are chosen to see what the main ones
leave short: a grid of the view's pixels is placed at the middle of its sparse depths, and each pick is
the view that sees the most samples still seen by fewer than `cost_sources`. An edge source counts only
at pixels that fewer than `cost_sources` main sources see, so the rest of the view is matched exactly as
without them, and a depth there needs `edge_agree` sources to agree (one pair alone at the edge of two
views supports mismatches: with two agreeing, a tenth of Brighton Beach's points were 0.4 m or more off
OpenDroneMap's surface; with three, as few as without edge sources).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .mvs import DenseView, MvsOptions

MIN_SHARED_SCORE = 5.0  # a source shares at least this much (points at a useful angle) with the view
SAMPLES = (24, 18)  # the grid of a view's pixels that edge sources are chosen to cover


def shared_point_scores(views: list[DenseView], observed: list[np.ndarray], xyz: dict[int, np.ndarray],
                        min_tri_angle_deg: float) -> np.ndarray:  # fmt: skip
    """(n, n): per pair of views, their shared sparse points, each down-weighted below the angle."""
    point_views: dict[int, list[int]] = {}
    for i, pids in enumerate(observed):
        for p in pids.tolist():
            point_views.setdefault(p, []).append(i)
    n = len(views)
    score = np.zeros((n, n))
    centers = np.array([v.center for v in views])
    min_angle = np.radians(min_tri_angle_deg)
    for p, vs in point_views.items():
        if len(vs) < 2:
            continue
        vs_a = np.array(vs)
        rays = centers[vs_a] - xyz[p]
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        ang = np.arccos(np.clip(rays @ rays.T, -1, 1))
        w = np.minimum(ang / min_angle, 1.0) ** 2  # COLMAP-like: down-weight small baselines
        score[np.ix_(vs_a, vs_a)] += w
    np.fill_diagonal(score, 0)
    return score


def view_samples(view: DenseView, options: MvsOptions) -> np.ndarray:
    """(S, 3) world points: a grid of the view's pixels at the middle of its sparse depths."""
    gx, gy = np.meshgrid((np.arange(SAMPLES[0]) + 0.5) / SAMPLES[0] * view.width,
                         (np.arange(SAMPLES[1]) + 0.5) / SAMPLES[1] * view.height)  # fmt: skip
    pixels = np.c_[gx.ravel(), gy.ravel(), np.ones(gx.size)]
    # load_views widened the sparse range by near/far factors; the middle of the sparse depths is the ground
    depth = 0.5 * (view.depth_min / options.near_factor + view.depth_max / options.far_factor)
    return (pixels @ np.linalg.inv(view.K).T * depth - view.t) @ view.R


def seen_by(views: list[DenseView], js: list[int], points: np.ndarray) -> np.ndarray:
    """(len(js), S) bool: which of the world points each view j images."""
    out = np.zeros((len(js), len(points)), bool)
    for row, j in enumerate(js):
        s = views[j]
        u = (points @ s.R.T + s.t) @ s.K.T
        z = u[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = u[:, 0] / z, u[:, 1] / z
        out[row] = (z > 0) & (x >= 0) & (x < s.width) & (y >= 0) & (y < s.height)
    return out


def edge_sources(views: list[DenseView], i: int, main: list[int], candidates: list[int],
                 options: MvsOptions) -> list[int]:  # fmt: skip
    """Up to `options.edge_sources` of the candidates, greedily, each seeing the most of view i's samples
    that fewer than `options.cost_sources` of the sources chosen so far see."""
    view = views[i]
    if options.edge_sources <= 0 or not candidates or view.depth_max <= 0:
        return []
    points = view_samples(view, options)
    cover = seen_by(views, main, points).sum(axis=0)
    sees = seen_by(views, candidates, points).astype(np.int64)
    chosen: list[int] = []
    for _ in range(options.edge_sources):
        gain = sees @ (cover < options.cost_sources).astype(np.int64)
        gain[chosen] = -1
        best = int(np.argmax(gain))
        if gain[best] <= 0:
            break
        chosen.append(best)
        cover = cover + sees[best]
    return [candidates[k] for k in chosen]


def choose_sources(views: list[DenseView], score: np.ndarray, options: MvsOptions) -> None:
    """Set each view's `sources` (main ones first) and `n_main`."""
    for i, view in enumerate(views):
        order = [int(j) for j in np.argsort(-score[i]) if score[i, j] > MIN_SHARED_SCORE]
        main = order[: options.max_sources]
        edge = edge_sources(views, i, main, order[options.max_sources :], options)
        view.sources = main + edge
        view.n_main = len(main)


__all__ = ["choose_sources", "edge_sources", "seen_by", "shared_point_scores", "view_samples"]
