"""Depth-aware projection of 2D class labels onto the point cloud (step 3 of the seed paper's method).

Each point takes the class the images see at it, counted only in the views where it is the visible
surface. Plain projection (C_i = K [R|T] C_w) also labels points hidden behind other surfaces with
whatever covers them: the paper's "shadows of projection". Visibility per view is one of:

zbuffer (default, the paper's way)
    Project every point; on a grid of square pixel patches keep the nearest depth of each patch.
    A point is visible when  z <= z_patch * (1 + tol),  tol = depth_tol + SLOPE_FACTOR * patch / f.
    depth_tol (default 0.01) absorbs noise in the cloud; the second term is the depth spread, across
    one patch, of a surface inclined up to 72 deg (tan = 3) to the line of sight, so the far part of
    an oblique surface is not taken for a hidden one.
    Default patch size, per view: round(PATCH_FACTOR * f * s / z_med) pixels, clipped to 1..64, with s
    the median nearest-neighbour spacing of the cloud and z_med the view's median depth. With three
    spacings per patch most patches of a surface facing the camera hold one of its points (about
    four in five for randomly strewn points, more for the regular sampling of MVS clouds), so points
    behind it do not show through the gaps; larger patches close more gaps but hide more of the
    visible surface along the edges of nearer objects.
depthmaps
    Dense depth maps (metres along the optical axis) from the reconstruction, one per view:
    <stem>.npy (float32 H x W) or COLMAP's <name>.geometric.bin / .photometric.bin. A point is visible
    when z <= d * (1 + tol), tol = depth_tol + SLOPE_FACTOR / f; points falling on pixels without
    depth (0 or NaN) are not counted for that view. Maps of another size than the camera (COLMAP's
    max_image_size) are sampled at the scaled pixel.
none
    Plain projection: every point in the image counts (the naive baseline).

Saved depth maps (save_depth) are, per view, the depth the test used at image resolution: the
z-buffer's patch depths repeated over their pixels (also built for `none`) or the given dense map;
float32 metres along the optical axis, 0 where no point fell. They feed `depthmaps` as they are.

Fusion: without probabilities each view gives one vote for the class at the point's pixel; the
label is the class with most votes (ties go to the lower id) and confidence = its share of the votes.
With probabilities (<stem>.npz, float16 C x H x W) the evidence is the sum of log-probabilities
(naive Bayes, floored at PROB_FLOOR); a view without a probability file counts its label image as
p = HARD_LABEL_P on its class and the rest spread over the others (Kimera-Semantics' model);
confidence = the fused posterior of the label. Points seen by no view get class 0, confidence 0.
A probability file holds one array (or one named 'probs') of the image's size; its channels are the
class table's classes in id order, unless an array 'class_ids' names the class of each channel.

Memory: project_memory_estimate models the peak (the cloud sorted into columns, its evidence, and per view
being worked on the points its frustum holds); project_plan keeps the default threads and read-ahead where
they fit the budget (--memory GB, else PLAN_MEMORY_SHARE of the machine's), else fewer threads, else one
view at a time, which changes no label; where even that does not fit it refuses in one line naming --memory.
Points are not cut into tiles of their own: OpenBLAS's float32 products differ in the last bit at the
edges of the pieces, so tiled labels would not be the untiled ones bit for bit.

Here: the visibility test and the fusion; project_inputs.py finds and checks what each view brings,
project_geometry.py projects the cloud into a view and builds its z-buffer.
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.cameras import View
from ..io.plyio import PointCloud
from ..io.tables import ClassTable, load_classes
from ..pipeline.runwatch import GB as GIB
from ..pipeline.runwatch import memory_budget
from .mvs import default_workers
from .project_geometry import _full_res, _save_depth, _TiledCloud, _zbuffer
from .project_inputs import Source, _check_labels, _check_probs, _read_label_image, _read_probs, _Source, _view_depth
from .project_inputs import read_depth_map as read_depth_map  # where tests and reconstruct have found it

OCCLUSION_MODES = ("zbuffer", "depthmaps", "none")
DEFAULT_DEPTH_TOL = 0.01
SLOPE_FACTOR = 3.0
PATCH_FACTOR = 3.0
MAX_PATCH = 64
HARD_LABEL_P = 0.9
PROB_FLOOR = 1e-4
_MAX_LISTED = 10

# Memory model (project_memory_estimate), bytes; fitted to tracemalloc's peaks of project_labels (numpy's
# allocations) at 0.16 M and 0.66 M points, checked by tests/test_memory_plan.py and scripts/bench_memory.py.
SORT_BYTES_PER_POINT = 70  # sorting the cloud into columns (_TiledCloud), the first peak
HELD_BYTES_PER_POINT = 31  # then held to the end: the sorted float32 copy and order, view counts, the results
FUSE_BYTES_PER_POINT = 45  # the last peak, each point's class from its evidence (+ 8 a class for probabilities)
VIEW_BYTES_PER_POINT = 30  # one view being projected, per point its frustum's columns hold (select)
RESULT_BYTES_PER_POINT = 16  # a projected view waiting to be added: index and class per point (label images)
PIXEL_BYTES = 2  # a label image, read and decoded


@dataclass
class Projection:
    """Per-point results and what happened per view."""

    labels: np.ndarray  # uint8 class id
    confidence: np.ndarray  # float32 0..1
    n_views: np.ndarray  # uint16, views in which the point was visible
    views_used: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # views without labels (or without a depth map)
    warnings: list[str] = field(default_factory=list)  # one line each
    patch_px: dict[str, int] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    memory: dict = field(default_factory=dict)  # the plan: estimate, budget, views in flight (see project_plan)


def point_spacing(xyz: np.ndarray, sample: int = 20000, seed: int = 0, tree=None) -> float:  # noqa: ANN001
    """Median distance from a point to its nearest neighbour (metres), from a random sample of points.
    `tree`: a scipy cKDTree the caller already built over these (finite) points, to use instead of a new one."""
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, dtype=np.float64)
    if tree is None:
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if len(xyz) < 2:
        raise InputError("the cloud needs at least two finite points to estimate its spacing")
    tree = tree if tree is not None else cKDTree(xyz)
    rng = np.random.default_rng(seed)
    probe = xyz[rng.choice(len(xyz), size=min(sample, len(xyz)), replace=False)]
    dist, _ = tree.query(probe, k=2)
    d = dist[:, 1]
    d = d[d > 0]  # duplicated points say nothing about the surface sampling
    if d.size == 0:
        raise InputError("all points of the cloud coincide; cannot estimate its spacing")
    return float(np.median(d))


def default_patch(focal_px: float, spacing_m: float, depth_m: float) -> int:
    """Patch side in pixels: PATCH_FACTOR point spacings at the view's typical depth, 1..MAX_PATCH."""
    if not (depth_m > 0 and np.isfinite(depth_m)):
        return 1
    return int(np.clip(round(PATCH_FACTOR * focal_px * spacing_m / depth_m), 1, MAX_PATCH))


def project_memory_estimate(n_points: int, n_classes: int, view_points: int, view_pixels: int, workers: int,
                            in_flight: int, log_mode: bool = False, prob_channels: int = 0,
                            depth_maps: bool = False, save_depth: bool = False) -> float:  # fmt: skip
    """Peak bytes of project_labels (beyond the points it is given, float64) for `n_points` points (N) and
    `n_classes` classes (C), `workers` views projected at once out of `in_flight` read ahead, the largest
    view's frustum holding `view_points` points (S) and its image `view_pixels` pixels (P). The largest of

        sorting the cloud       SORT N
        fusing the evidence     (HELD + 4 C + FUSE [+ 8 C with probabilities]) N
        adding the views        (HELD + 4 C) N + workers (VIEW S + pixel P) + (in_flight + 1 - workers) R S

    (the *_BYTES_PER_POINT constants; R = RESULT_BYTES_PER_POINT, 8 + 4 C with probabilities; pixel =
    PIXEL_BYTES, + 2 a probability channel, + 4 with a depth map, + 12 to save one). With workers 0 it is
    the floor of the views' phase: the cloud and its evidence alone."""
    held = (HELD_BYTES_PER_POINT + 4 * n_classes) * n_points
    fuse = held + (FUSE_BYTES_PER_POINT + (8 * n_classes if log_mode else 0)) * n_points
    pixel = PIXEL_BYTES + 2 * prob_channels + (4 if depth_maps else 0) + (12 if save_depth else 0)
    result = 8 + 4 * n_classes if log_mode else RESULT_BYTES_PER_POINT
    adding = held
    if workers > 0:
        adding += workers * (VIEW_BYTES_PER_POINT * view_points + pixel * view_pixels)
        adding += (in_flight + 1 - workers) * result * view_points
    return float(max(SORT_BYTES_PER_POINT * n_points, fuse, adding))


def project_plan(cloud: _TiledCloud, views: Sequence[View], n_classes: int, workers: int, budget: float,
                 **kinds: bool | int) -> dict:  # fmt: skip
    """How many views project works on at once: `workers` threads with twice as many views read ahead (the
    default), else fewer threads, else one view at a time, the first that fits `budget` bytes by
    project_memory_estimate (`kinds`: its log_mode, prob_channels, depth_maps and save_depth). The labels do
    not depend on it. Returns workers, in_flight and estimate_bytes (over the budget: even one view does not
    fit)."""
    view_points = max((cloud.selected_count(v) for v in views), default=0)
    view_pixels = max((v.camera.width * v.camera.height for v in views), default=0)
    options = [(w, 2 * w) for w in range(workers, 0, -1)] + [(1, 1)]
    for w, in_flight in options:
        estimate = project_memory_estimate(len(cloud.order), n_classes, view_points, view_pixels, w, in_flight,
                                           **kinds)  # type: ignore[arg-type]  # fmt: skip
        if estimate <= budget:
            break
    return {"workers": w, "in_flight": in_flight, "estimate_bytes": estimate}


def _refuse(n_points: int, estimate: float, budget: float, memory_gb: float | None) -> None:
    given = f"--memory {memory_gb:g}" if memory_gb is not None else "the default share of this machine's memory"
    raise InputError(f"project needs about {estimate / GIB:.2f} GB for {n_points} points even one view at a time, "
                     f"more than the {budget / GIB:.2f} GB of {given}; give more with --memory GB, or thin the "
                     "cloud")  # fmt: skip


def _listing(names: Sequence[str]) -> str:
    shown = ", ".join(names[:_MAX_LISTED])
    return shown + (f" and {len(names) - _MAX_LISTED} more" if len(names) > _MAX_LISTED else "")


def project_labels(
    xyz: np.ndarray,
    views: Sequence[View],
    labels: Source,
    *,
    table: ClassTable | None = None,
    probs: Source = None,
    occlusion: str = "zbuffer",
    depthmaps: Source = None,
    patch: int | None = None,
    depth_tol: float = DEFAULT_DEPTH_TOL,
    save_depth: str | os.PathLike[str] | None = None,
    progress: bool = False,
    workers: int | None = None,
    memory_gb: float | None = None,
) -> Projection:
    """Fuse per-view labels (and probabilities) onto the (N, 3) points, each view counted where visible.

    `labels`, `probs` and `depthmaps` are directories with files keyed by image stem, or mappings
    stem -> array. See the module docstring for the visibility test, the fusion and the defaults.
    Views are read and projected in `workers` threads (default: one per core); the result does not
    depend on their number. `memory_gb`: what the projection may take (default PROJECT_MEMORY_SHARE of the
    machine's); fewer views are worked on at once where the default number would not fit (project_plan).
    """
    t_start = time.perf_counter()
    table = table if table is not None else load_classes()
    budget = memory_budget(memory_gb)
    n_classes = len(table.ids)
    log_mode = probs is not None
    floor = project_memory_estimate(len(xyz), n_classes, 0, 0, 0, 0, log_mode=log_mode)
    if floor > budget:  # refused before the cloud is sorted, not killed half way
        _refuse(len(xyz), floor, budget, memory_gb)
    setup, xyz = _setup(xyz, views, labels, table, probs, occlusion, depthmaps, patch, depth_tol, save_depth)
    n = len(xyz)
    workers = max(1, min(workers or default_workers(), len(views)))
    plan = project_plan(setup.cloud, views, setup.n_classes, workers, budget, log_mode=setup.log_mode,
                        prob_channels=setup.n_classes if setup.prob_src else 0,
                        depth_maps=setup.occlusion == "depthmaps", save_depth=setup.save_dir is not None)  # fmt: skip
    if plan["estimate_bytes"] > budget:
        _refuse(n, plan["estimate_bytes"], budget, memory_gb)
    evidence = np.zeros((n, setup.n_classes), dtype=np.float32)
    seen = np.zeros(n, dtype=np.int32)
    result = Projection(np.zeros(n, np.uint8), np.zeros(n, np.float32), np.zeros(n, np.uint16))
    result.memory = {"estimate_gb": round(plan["estimate_bytes"] / GIB, 3), "budget_gb": round(budget / GIB, 3),
                     "workers": plan["workers"], "views_in_flight": plan["in_flight"]}  # fmt: skip
    no_probs, (t_read, t_proj, t_depth, t_fuse) = _add_views(setup, views, plan["workers"], progress, evidence, seen,
                                                             result, plan["in_flight"])  # fmt: skip
    _check_views_used(setup, views, result, no_probs)
    t3 = time.perf_counter()
    _fuse(setup, evidence, seen, result)
    t_fuse += time.perf_counter() - t3
    result.timings = {
        "read_s": t_read,
        "project_s": t_proj,
        "depth_s": t_depth,
        "fusion_s": t_fuse,
        "total_s": time.perf_counter() - t_start,
    }
    return result


@dataclass(frozen=True)
class _Setup:
    """What the reading and projection of every view shares: read only, so that views run in threads."""

    label_src: _Source
    prob_src: _Source
    depth_src: _Source
    occlusion: str
    table: ClassTable
    n_classes: int
    column_of: np.ndarray  # evidence column of each class id (256), -1 where the table has none
    valid_id: np.ndarray  # column_of >= 0
    log_mode: bool  # with probabilities: the evidence is a sum of log-probabilities
    hard: np.ndarray | None  # log_mode: a label image's log-probabilities per labelled class
    cloud: _TiledCloud  # evidence and counts are in its sorted order
    needs_grid: bool
    patch: int | None
    spacing: float | None
    depth_tol: float
    save_dir: Path | None


def _setup(xyz: np.ndarray, views: Sequence[View], labels: Source, table: ClassTable | None, probs: Source,
           occlusion: str, depthmaps: Source, patch: int | None, depth_tol: float,
           save_depth: str | os.PathLike[str] | None) -> tuple[_Setup, np.ndarray]:  # fmt: skip
    """project_labels' options checked, and what every view needs from them; and the points as float64."""
    table = table if table is not None else load_classes()
    if occlusion not in OCCLUSION_MODES:
        raise InputError(f"occlusion must be one of {', '.join(OCCLUSION_MODES)}, got {occlusion!r}")
    if not views:
        raise InputError("no views to project from")
    if patch is not None and not 1 <= patch <= 1024:
        raise InputError(f"patch must be 1..1024 pixels, got {patch}")
    if not (depth_tol >= 0 and np.isfinite(depth_tol)):
        raise InputError(f"depth tolerance must be a finite fraction >= 0, got {depth_tol}")
    label_src = _Source(labels, "labels", ("{stem}.png",))
    prob_src = _Source(probs, "probabilities", ("{stem}.npz",))
    depth_src = _Source(
        depthmaps, "depth maps",
        ("{stem}.npy", "{name}.geometric.bin", "{stem}.geometric.bin", "{name}.photometric.bin",
         "{stem}.photometric.bin", "{stem}.bin"),
    )  # fmt: skip
    if not label_src and not prob_src:
        raise InputError("give label images (and/or probabilities) to project")
    if occlusion == "depthmaps" and not depth_src:
        raise InputError("occlusion 'depthmaps' needs depth maps (--depthmaps DIR)")
    save_dir = Path(save_depth) if save_depth is not None else None

    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise InputError(f"points must be an (N, 3) array, got shape {xyz.shape}")
    ids = table.ids
    n_classes = len(ids)
    column_of = np.full(256, -1, dtype=np.int64)
    column_of[ids] = np.arange(n_classes)
    log_mode = bool(prob_src)
    hard = None
    if log_mode:
        hard = np.full((n_classes, n_classes), np.log((1 - HARD_LABEL_P) / max(n_classes - 1, 1)), np.float32)
        np.fill_diagonal(hard, np.log(HARD_LABEL_P))
    cloud = _TiledCloud(xyz)
    needs_grid = occlusion == "zbuffer" or (occlusion == "none" and save_dir is not None)
    spacing = point_spacing(xyz) if needs_grid and patch is None else None
    setup = _Setup(label_src, prob_src, depth_src, occlusion, table, n_classes, column_of, column_of >= 0, log_mode,
                   hard, cloud, needs_grid, patch, spacing, depth_tol, save_dir)  # fmt: skip
    return setup, xyz


def _add_views(setup: _Setup, views: Sequence[View], workers: int | None, progress: bool, evidence: np.ndarray,
               seen: np.ndarray, result: Projection,
               in_flight: int | None = None) -> tuple[list[str], tuple[float, ...]]:  # fmt: skip
    """Every view's evidence added to `evidence` and `seen`, in view order; the views used, skipped and their
    patches in `result`. Returns the views without probabilities (log_mode) and the summed times of reading,
    projection, depth and fusion."""
    from tqdm import tqdm

    no_probs: list[str] = []
    t_proj = t_depth = t_read = t_fuse = 0.0
    workers = max(1, min(workers or default_workers(), len(views)))
    bar = tqdm(total=len(views), desc="project", unit="view", disable=None if progress else True, file=sys.stderr)
    with ThreadPoolExecutor(workers) as pool:
        # numpy releases the GIL in the heavy steps of `_gather` (on the case study 205 s of work took
        # 106 s on 2 cores). A few views ahead keep the cores busy while this thread adds the finished
        # ones up in view order, so the sums (and the labels) do not depend on the number of threads.
        pending: deque = deque()
        queue = iter(views)
        for view in islice(queue, in_flight or 2 * workers):  # views read, projected or waiting to be added
            pending.append(pool.submit(_gather, setup, view))
        while pending:
            view, got = pending.popleft().result()
            following = next(queue, None)
            if following is not None:
                pending.append(pool.submit(_gather, setup, following))
            bar.update()
            if got is None:
                result.skipped.append(view.name)
                continue
            idx, contribution, hard_labels, view_patch, times = got
            t2 = time.perf_counter()
            if view_patch is not None:
                result.patch_px[view.name] = view_patch
            if hard_labels and setup.log_mode:
                no_probs.append(view.name)
            if contribution.ndim == 2:
                evidence[idx] += contribution
            else:
                # Each point appears once per view, so plain fancy-index += does not lose repeats.
                evidence[idx, contribution] += 1.0
            seen[idx] += 1
            result.views_used.append(view.name)
            t_read += times[0]
            t_proj += times[1]
            t_depth += times[2]
            t_fuse += times[3] + time.perf_counter() - t2
    bar.close()
    return no_probs, (t_read, t_proj, t_depth, t_fuse)


def _gather(setup: _Setup, view: View) -> tuple[View, tuple | None]:
    """Read and project one view; touches nothing shared, so views can run in threads."""
    t0 = time.perf_counter()
    read = _read_view(setup, view)
    if read is None:
        return view, None
    label_img, prob_img, columns, depth_map = read
    t1 = time.perf_counter()

    idx, col, row, z = setup.cloud.project(view)
    t_p = time.perf_counter() - t1
    keep, grid, view_patch = _visible(setup, view, col, row, z, depth_map)
    idx, col, row = idx[keep], col[keep], row[keep]
    if setup.save_dir is not None:
        _save_depth(setup.save_dir, view, depth_map if grid is None else _full_res(grid, view_patch, view))
    t2 = time.perf_counter()
    if prob_img is not None:
        p = prob_img[:, row, col].astype(np.float32).T  # (n_visible, C_file)
        # Classes without a channel in the file get the floor: the segmenter said they are not there.
        contribution = np.full((len(idx), setup.n_classes), np.log(PROB_FLOOR), dtype=np.float32)
        contribution[:, columns] = np.log(np.maximum(p, PROB_FLOOR))
    elif setup.log_mode:
        contribution = setup.hard[setup.column_of[label_img[row, col]]]
    else:
        contribution = setup.column_of[label_img[row, col]]
    times = (t1 - t0, t_p, t2 - t1 - t_p, time.perf_counter() - t2)
    return view, (idx, contribution, prob_img is None, view_patch if setup.needs_grid else None, times)


def _read_view(setup: _Setup, view: View) -> tuple | None:
    """(label image, probabilities, their evidence columns, depth map) of a view, those it does not have None;
    None when it has no labels (or no depth map where the visibility test needs one)."""
    lab_hit = setup.label_src.find(view) if setup.label_src else None
    prob_hit = setup.prob_src.find(view) if setup.prob_src else None
    depth_hit = setup.depth_src.find(view) if setup.occlusion == "depthmaps" else None
    if (lab_hit is None and prob_hit is None) or (setup.occlusion == "depthmaps" and depth_hit is None):
        return None
    label_img = prob_img = columns = None
    if prob_hit is not None:
        hit = prob_hit[0]
        prob_img, prob_ids = (hit, None) if isinstance(hit, np.ndarray) else _read_probs(hit)
        prob_img, columns = _check_probs(prob_img, prob_ids, view, prob_hit[1], setup.table, setup.column_of)
    else:
        label_img = lab_hit[0] if isinstance(lab_hit[0], np.ndarray) else _read_label_image(lab_hit[0])
        _check_labels(label_img, view, lab_hit[1], setup.table, setup.valid_id)
    depth_map = _view_depth(view, depth_hit) if depth_hit is not None else None
    return label_img, prob_img, columns, depth_map


def _visible(setup: _Setup, view: View, col: np.ndarray, row: np.ndarray, z: np.ndarray,
             depth_map: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, int]:  # fmt: skip
    """Which of a view's projected points it sees (indices into them), its z-buffer (None without one) and
    the z-buffer's patch side."""
    cam = view.camera
    grid = None
    view_patch = 1
    if setup.needs_grid:
        if setup.patch is None:
            step = max(1, len(z) // 20000)
            depth_typ = float(np.median(z[::step])) if len(z) else 0.0
            view_patch = default_patch(cam.focal, setup.spacing, depth_typ)
        else:
            view_patch = setup.patch
        grid = _zbuffer(col, row, z, view, view_patch)
    if setup.occlusion == "zbuffer":
        tol = setup.depth_tol + SLOPE_FACTOR * view_patch / cam.focal
        nearest = grid[row // view_patch, col // view_patch]
        keep = np.flatnonzero(z <= nearest * np.float32(1 + tol))
    elif setup.occlusion == "depthmaps":
        tol = setup.depth_tol + SLOPE_FACTOR / cam.focal
        dh, dw = depth_map.shape
        if (dh, dw) == (cam.height, cam.width):
            d = depth_map[row, col]
        else:
            d = depth_map[(row * dh) // cam.height, (col * dw) // cam.width]
        keep = np.flatnonzero((d > 0) & (z <= d * np.float32(1 + tol)))
    else:
        keep = np.arange(len(z))
    return keep, grid, view_patch


def _check_views_used(setup: _Setup, views: Sequence[View], result: Projection, no_probs: list[str]) -> None:
    """Refuse a projection that no view labelled; warn of the views skipped and of those without probabilities."""
    label_src, prob_src, depth_src, occlusion = setup.label_src, setup.prob_src, setup.depth_src, setup.occlusion
    if not result.views_used:
        raise InputError(
            f"none of the {len(views)} views has a label image in {label_src.where}"
            + (f" and a depth map in {depth_src.where}" if occlusion == "depthmaps" else "")
        )
    if result.skipped:
        need = f"label image in {label_src.where if label_src else prob_src.where}"
        if occlusion == "depthmaps":
            need += f" or no depth map in {depth_src.where}"
        result.warnings.append(
            f"{len(result.skipped)} of {len(views)} views have no {need} and were skipped: "
            + _listing(result.skipped)
        )
    if no_probs:
        result.warnings.append(
            f"{len(no_probs)} views have no probabilities in {prob_src.where}; their label images count as "
            f"p={HARD_LABEL_P} on the labelled class: {_listing(no_probs)}"
        )


def _fuse(setup: _Setup, evidence: np.ndarray, seen: np.ndarray, result: Projection) -> None:
    """Each point's class, confidence and view count from its evidence, into `result` in the input's order."""
    best = np.argmax(evidence, axis=1)
    top = np.take_along_axis(evidence, best[:, None], axis=1)[:, 0]
    if setup.log_mode:
        confidence = 1.0 / np.exp(evidence - top[:, None]).sum(axis=1)
    else:
        confidence = top / np.maximum(seen, 1)
    unseen = seen == 0
    order = setup.cloud.order
    result.labels[order] = np.where(unseen, 0, setup.table.ids[best])
    result.confidence[order] = np.where(unseen, 0.0, np.clip(confidence, 0.0, 1.0))
    result.n_views[order] = np.minimum(seen, np.iinfo(np.uint16).max)


def project_cloud(
    cloud: PointCloud, views: Sequence[View], labels: Source, **options: object
) -> tuple[PointCloud, Projection]:
    """The cloud with `class`, `confidence` and `n_views` added (all input properties kept)."""
    projection = project_labels(cloud.xyz, views, labels, **options)  # type: ignore[arg-type]
    out = cloud.with_fields(
        **{"class": projection.labels, "confidence": projection.confidence, "n_views": projection.n_views}
    )
    out.meta["stage"] = "project"
    out.meta["project"] = {
        "occlusion": options.get("occlusion", "zbuffer"),
        "depth_tol": options.get("depth_tol", DEFAULT_DEPTH_TOL),
        "patch_px": sorted(set(projection.patch_px.values())),
        "views": len(projection.views_used),
        "skipped": projection.skipped,
    }
    return out, projection


def project_files(cloud_path: str | os.PathLike[str], model_dir: str | os.PathLike[str], labels: Source,
                  output: str | os.PathLike[str], table: ClassTable,
                  **options: object) -> tuple[Projection, int, int]:  # fmt: skip
    """project's stage on files: the cloud (PLY) and the COLMAP model read, the cloud labelled (project_cloud's
    options) and written to `output`, after its warnings. Returns the projection and the numbers of points
    and of views."""
    from ..io.cameras import read_model
    from ..io.plyio import read_ply, write_ply

    views = read_model(model_dir)
    cloud = read_ply(cloud_path)
    labelled, projection = project_cloud(cloud, views, labels, table=table, **options)
    for warning in projection.warnings:
        print(f"debris-twin project: warning: {warning}", file=sys.stderr)
    write_ply(output, labelled)
    return projection, len(cloud), len(views)


def summary_line(projection: Projection, n_points: int, n_views: int, occlusion: str, total_s: float,
                 output: str | os.PathLike[str]) -> str:  # fmt: skip
    """The line project prints once it has written its cloud: how much was seen, and where the time went."""
    seen = int((projection.n_views > 0).sum())
    t = projection.timings
    return (
        f"project: {n_points} points, {len(projection.views_used)} of {n_views} views, "
        f"{100.0 * seen / max(n_points, 1):.1f}% of points seen; occlusion {occlusion}; "
        f"label reading {t['read_s']:.1f} s, projection {t['project_s']:.1f} s, depth maps and visibility "
        f"{t['depth_s']:.1f} s, fusion {t['fusion_s']:.1f} s (summed over the threads), "
        f"total {total_s:.1f} s; wrote {output}"
    )
