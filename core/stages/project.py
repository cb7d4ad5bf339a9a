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
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.cameras import Camera, View
from ..io.plyio import PointCloud
from ..io.tables import ClassTable, load_classes
from ..stages.mvs import colmap_array_header, default_workers

OCCLUSION_MODES = ("zbuffer", "depthmaps", "none")
DEFAULT_DEPTH_TOL = 0.01
SLOPE_FACTOR = 3.0
PATCH_FACTOR = 3.0
MAX_PATCH = 64
HARD_LABEL_P = 0.9
PROB_FLOOR = 1e-4
NEAR_M = 1e-3
TILE_POINTS = 4096  # points per column of the culling grid, on average
_MAX_LISTED = 10

Source = str | os.PathLike | Mapping[str, np.ndarray] | None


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


class _Source:
    """Per-view arrays from a directory (files keyed by image stem) or a mapping stem -> array."""

    def __init__(self, obj: Source, what: str, patterns: Sequence[str]) -> None:
        self.what = what
        self.patterns = patterns
        self.mapping: Mapping[str, np.ndarray] | None = None
        self.directory: Path | None = None
        if isinstance(obj, Mapping):
            self.mapping = obj
        elif obj is not None:
            self.directory = Path(obj)
            if not self.directory.is_dir():
                raise InputError(f"{self.directory}: no such {what} directory")

    def __bool__(self) -> bool:
        return self.mapping is not None or self.directory is not None

    @property
    def where(self) -> str:
        return str(self.directory) if self.directory is not None else f"the given {self.what}"

    def find(self, view: View) -> tuple[np.ndarray | Path, str] | None:
        if self.mapping is not None:
            value = self.mapping.get(view.stem)
            return None if value is None else (np.asarray(value), f"{self.what} for view {view.name}")
        assert self.directory is not None
        name = PurePosixPath(view.name)
        for pattern in self.patterns:
            # The image's relative path first (names may hold folders), then its bare stem.
            nested = pattern.format(stem=str(name.with_suffix("")), name=str(name))
            flat = pattern.format(stem=view.stem, name=name.name)
            for candidate in (nested, flat) if nested != flat else (flat,):
                path = self.directory / candidate
                if path.is_file():
                    return path, str(path)
        return None


def _read_label_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            mode = image.mode
            array = np.asarray(image)
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise InputError(f"{path}: unreadable label image ({exc})") from None
    # 'P' (palette) images store the index, which is the class id; colour images are not class ids.
    if mode not in ("L", "P") or array.ndim != 2 or array.dtype != np.uint8:
        raise InputError(f"{path}: label image must be single-channel 8-bit class ids, got mode {mode}")
    return array


def _read_probs(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            keys = list(npz.keys())
            ids = npz["class_ids"] if "class_ids" in keys else None
            arrays = [k for k in keys if k != "class_ids"]
            key = "probs" if "probs" in arrays else (arrays[0] if len(arrays) == 1 else None)
            if key is None:
                raise InputError(f"{path}: expected one probability array (or 'probs'), found {keys}")
            return npz[key], ids
    except InputError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: unreadable probability file ({exc})") from None


def read_depth_map(path: str | os.PathLike[str]) -> np.ndarray:
    """A depth map as float32 H x W: .npy, or COLMAP's binary format ('W&H&C&' then float32 rows)."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"{path}: unreadable depth map ({exc})") from None
        if depth.ndim != 2 or depth.dtype.kind not in "fiu":
            raise InputError(
                f"{path}: depth map must be a 2-D numeric array, got {depth.dtype} {depth.shape}"
            )
        return depth.astype(np.float32, copy=False)
    width, height, channels, offset = colmap_array_header(path)
    if channels != 1 or width <= 0 or height <= 0:
        raise InputError(
            f"{path}: COLMAP depth map must have 1 channel, header says {width}x{height}x{channels}"
        )
    expected = offset + 4 * width * height
    if path.stat().st_size != expected:
        raise InputError(
            f"{path}: {path.stat().st_size} bytes, a {width}x{height} depth map needs {expected}"
        )
    return np.fromfile(path, dtype="<f4", offset=offset).reshape(height, width)


def _check_view_array(array: np.ndarray, view: View, where: str, what: str) -> None:
    cam = view.camera
    if array.shape[-2:] != (cam.height, cam.width):
        h, w = array.shape[-2:] if array.ndim >= 2 else (0, 0)
        raise InputError(
            f"{where}: {what} is {w}x{h} but image {view.name} is {cam.width}x{cam.height} in the model"
        )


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

    def select(self, view: View) -> np.ndarray | None:
        """Sorted-order indices of the points in columns that may be in view; None for all points."""
        bounds = self._frustum(view.camera)
        if bounds is None or len(self.starts) == 0:
            return None
        x0, x1, y0, y1 = bounds
        c = self.corners @ view.R.T + (view.R @ self.origin + view.t)
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        out = (
            (z <= NEAR_M).all(axis=1) | (x > x1 * z).all(axis=1) | (x < x0 * z).all(axis=1)
            | (y > y1 * z).all(axis=1) | (y < y0 * z).all(axis=1)
        )  # fmt: skip
        if not out.any():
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
) -> Projection:
    """Fuse per-view labels (and probabilities) onto the (N, 3) points, each view counted where visible.

    `labels`, `probs` and `depthmaps` are directories with files keyed by image stem, or mappings
    stem -> array. See the module docstring for the visibility test, the fusion and the defaults.
    Views are read and projected in `workers` threads (default: one per core); the result does not
    depend on their number.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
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
    n = len(xyz)
    ids = table.ids
    n_classes = len(ids)
    column_of = np.full(256, -1, dtype=np.int64)
    column_of[ids] = np.arange(n_classes)
    valid_id = column_of >= 0
    log_mode = bool(prob_src)
    if log_mode:
        hard = np.full((n_classes, n_classes), np.log((1 - HARD_LABEL_P) / max(n_classes - 1, 1)), np.float32)
        np.fill_diagonal(hard, np.log(HARD_LABEL_P))
    evidence = np.zeros((n, n_classes), dtype=np.float32)
    seen = np.zeros(n, dtype=np.int32)

    cloud = _TiledCloud(xyz)  # evidence and counts below are in its sorted order
    needs_grid = occlusion == "zbuffer" or (occlusion == "none" and save_dir is not None)
    spacing = point_spacing(xyz) if needs_grid and patch is None else None
    result = Projection(np.zeros(n, np.uint8), np.zeros(n, np.float32), np.zeros(n, np.uint16))
    no_probs: list[str] = []
    t_proj = t_depth = t_read = t_fuse = 0.0

    def gather(view: View) -> tuple[View, tuple | None]:
        """Read and project one view; touches nothing shared, so views can run in threads."""
        t0 = time.perf_counter()
        lab_hit = label_src.find(view) if label_src else None
        prob_hit = prob_src.find(view) if prob_src else None
        depth_hit = depth_src.find(view) if occlusion == "depthmaps" else None
        if (lab_hit is None and prob_hit is None) or (occlusion == "depthmaps" and depth_hit is None):
            return view, None
        label_img = prob_img = prob_ids = None
        if prob_hit is not None:
            prob_img, prob_ids = (
                (prob_hit[0], None) if isinstance(prob_hit[0], np.ndarray) else _read_probs(prob_hit[0])
            )
            prob_img, columns = _check_probs(prob_img, prob_ids, view, prob_hit[1], table, column_of)
        else:
            label_img = lab_hit[0] if isinstance(lab_hit[0], np.ndarray) else _read_label_image(lab_hit[0])
            _check_labels(label_img, view, lab_hit[1], table, valid_id)
        depth_map = None
        if depth_hit is not None:
            depth_map = depth_hit[0] if isinstance(depth_hit[0], np.ndarray) else read_depth_map(depth_hit[0])
            if depth_map.ndim != 2:
                raise InputError(f"{depth_hit[1]}: depth map must be 2-D, got shape {depth_map.shape}")
            sx, sy = depth_map.shape[1] / view.camera.width, depth_map.shape[0] / view.camera.height
            if abs(sx - sy) > 0.02 * max(sx, sy):
                # A smaller map (COLMAP's max_image_size) keeps the aspect; another one is another image.
                raise InputError(
                    f"{depth_hit[1]}: depth map is {depth_map.shape[1]}x{depth_map.shape[0]}, not a scaled "
                    f"{view.camera.width}x{view.camera.height} like image {view.name}"
                )
            depth_map = depth_map.astype(np.float32, copy=False)
        t1 = time.perf_counter()

        idx, col, row, z = cloud.project(view)
        t_p = time.perf_counter() - t1
        cam = view.camera
        grid = None
        view_patch = 1
        if needs_grid:
            if patch is None:
                step = max(1, len(z) // 20000)
                depth_typ = float(np.median(z[::step])) if len(z) else 0.0
                view_patch = default_patch(cam.focal, spacing, depth_typ)
            else:
                view_patch = patch
            grid = _zbuffer(col, row, z, view, view_patch)
        if occlusion == "zbuffer":
            tol = depth_tol + SLOPE_FACTOR * view_patch / cam.focal
            nearest = grid[row // view_patch, col // view_patch]
            keep = np.flatnonzero(z <= nearest * np.float32(1 + tol))
        elif occlusion == "depthmaps":
            tol = depth_tol + SLOPE_FACTOR / cam.focal
            dh, dw = depth_map.shape
            if (dh, dw) == (cam.height, cam.width):
                d = depth_map[row, col]
            else:
                d = depth_map[(row * dh) // cam.height, (col * dw) // cam.width]
            keep = np.flatnonzero((d > 0) & (z <= d * np.float32(1 + tol)))
        else:
            keep = np.arange(len(idx))
        idx, col, row = idx[keep], col[keep], row[keep]
        if save_dir is not None:
            _save_depth(save_dir, view, depth_map if grid is None else _full_res(grid, view_patch, view))
        t2 = time.perf_counter()
        if prob_img is not None:
            p = prob_img[:, row, col].astype(np.float32).T  # (n_visible, C_file)
            # Classes without a channel in the file get the floor: the segmenter said they are not there.
            contribution = np.full((len(idx), n_classes), np.log(PROB_FLOOR), dtype=np.float32)
            contribution[:, columns] = np.log(np.maximum(p, PROB_FLOOR))
        elif log_mode:
            contribution = hard[column_of[label_img[row, col]]]
        else:
            contribution = column_of[label_img[row, col]]
        times = (t1 - t0, t_p, t2 - t1 - t_p, time.perf_counter() - t2)
        return view, (idx, contribution, prob_img is None, view_patch if needs_grid else None, times)

    workers = max(1, min(workers or default_workers(), len(views)))
    bar = tqdm(total=len(views), desc="project", unit="view", disable=None if progress else True, file=sys.stderr)
    with ThreadPoolExecutor(workers) as pool:
        # numpy releases the GIL in the heavy steps of `gather` (on the case study 205 s of work took
        # 106 s on 2 cores). A few views ahead keep the cores busy while this thread adds the finished
        # ones up in view order, so the sums (and the labels) do not depend on the number of threads.
        pending: deque = deque()
        queue = iter(views)
        for view in islice(queue, 2 * workers):
            pending.append(pool.submit(gather, view))
        while pending:
            view, got = pending.popleft().result()
            following = next(queue, None)
            if following is not None:
                pending.append(pool.submit(gather, following))
            bar.update()
            if got is None:
                result.skipped.append(view.name)
                continue
            idx, contribution, hard_labels, view_patch, times = got
            t2 = time.perf_counter()
            if view_patch is not None:
                result.patch_px[view.name] = view_patch
            if hard_labels and log_mode:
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

    t3 = time.perf_counter()
    best = np.argmax(evidence, axis=1)
    top = np.take_along_axis(evidence, best[:, None], axis=1)[:, 0]
    if log_mode:
        confidence = 1.0 / np.exp(evidence - top[:, None]).sum(axis=1)
    else:
        confidence = top / np.maximum(seen, 1)
    unseen = seen == 0
    result.labels[cloud.order] = np.where(unseen, 0, ids[best])
    result.confidence[cloud.order] = np.where(unseen, 0.0, np.clip(confidence, 0.0, 1.0))
    result.n_views[cloud.order] = np.minimum(seen, np.iinfo(np.uint16).max)
    t_fuse += time.perf_counter() - t3
    result.timings = {
        "read_s": t_read,
        "project_s": t_proj,
        "depth_s": t_depth,
        "fusion_s": t_fuse,
        "total_s": time.perf_counter() - t_start,
    }
    return result


def _check_labels(image: np.ndarray, view: View, where: str, table: ClassTable, valid_id: np.ndarray) -> None:
    if image.ndim != 2 or image.dtype != np.uint8:
        raise InputError(f"{where}: label image must be 2-D uint8 class ids, got {image.dtype} {image.shape}")
    _check_view_array(image, view, where, "label image")
    if image.size == 0 or valid_id[: int(image.max()) + 1].all():
        return  # the usual case, tables with ids 0..K, without the bincount over the whole image
    present = np.flatnonzero(np.bincount(image.ravel(), minlength=256))
    unknown = present[~valid_id[present]]
    if unknown.size:
        raise InputError(
            f"{where}: class ids {', '.join(map(str, unknown))} are not in the class table ({table.source})"
        )


def _check_probs(
    probs: np.ndarray,
    ids: np.ndarray | None,
    view: View,
    where: str,
    table: ClassTable,
    column_of: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The probability array and, per channel, the evidence column of its class."""
    if probs.ndim != 3 or probs.dtype.kind != "f":
        raise InputError(
            f"{where}: probabilities must be a float C x H x W array, got {probs.dtype} {probs.shape}"
        )
    _check_view_array(probs, view, where, "probability map")
    channels = probs.shape[0]
    if ids is None:
        # Without 'class_ids' the channels are the table's classes in id order.
        if channels != len(table.ids):
            raise InputError(
                f"{where}: {channels} probability channels but the class table ({table.source}) has "
                f"{len(table.ids)} classes (add 'class_ids' to say which class each channel is)"
            )
        return probs, np.arange(channels)
    ids = np.asarray(ids).astype(np.int64).ravel()
    if len(ids) != channels or len(set(ids.tolist())) != len(ids):
        raise InputError(
            f"{where}: 'class_ids' must name each of the {channels} channels once, got {ids.tolist()}"
        )
    bad = [int(i) for i in ids if not 0 <= i <= 255 or column_of[i] < 0]
    if bad:
        raise InputError(
            f"{where}: class ids {', '.join(map(str, bad))} are not in the class table ({table.source})"
        )
    return probs, column_of[ids]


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
