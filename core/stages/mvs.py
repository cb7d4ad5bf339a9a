"""Multi-view stereo on the CPU: coarse-to-fine plane sweep with windowed NCC, in COLMAP's workspace.

Input is the undistorted workspace that `pycolmap.undistort_images` writes (pinhole cameras,
`images/`, `sparse/`); output is per view `stereo/depth_maps/<name>.geometric.bin` and
`stereo/normal_maps/<name>.geometric.bin` in COLMAP's array format, which
`pycolmap.stereo_fusion(..., input_type="geometric")` fuses into a cloud.

Method, per reference view (all numpy/OpenCV, vectorised over pixels):
1. Source views: the ones sharing the most sparse points with it at a useful triangulation angle
   (COLMAP's criterion, simplified), and optionally up to `edge_sources` more for the parts of the
   view that fewer than `cost_sources` of those see (stages/mvs_sources.py); depth range from the
   sparse points it sees.
2. Coarsest pyramid level: a sweep of fronto-parallel planes uniform in inverse depth, spaced so
   that neighbouring planes move the image in the sources by about one pixel; each plane warps every
   source with one homography. The matching cost is zero-mean NCC over a square window (box
   filters); per pixel the mean of the best two sources counts (`cost_sources`, at most half of
   them), so a source that is occluded there does not veto the match; an edge source counts only
   where fewer main sources see the pixel. Winner takes all, then a parabola through the
   neighbouring planes gives sub-plane precision. A portable toilet at the demo's corner is inside
   one source only in three of the five views that see its roof (-50 % with true labels; -16 % with 2
   edge sources); docs/method.md, "Stereo sources", has what was measured.
3. Each finer level (factor 2): the inverse depth is upsampled and refined by testing a few per-pixel
   hypotheses around it (a local sweep with per-pixel remaps), again with sub-step interpolation.
   This costs a full sweep only at the coarsest level, a few warps per source at full size.
   Two more hypotheses per pixel are the nearest and the farthest depth within `propagate_radius`
   pixels. A window at a depth edge matches the nearer surface best at the coarsest level, and local
   steps cannot walk from a roof down to the ground, so the roof's depth would spread over the
   ground beside it and stay there at every finer level: on the case study, points at roof height
   up to 20 cm outside each portable toilet, which made them 9-15 % large with true labels (0-11 %
   with these hypotheses; the median error of the objects of 0.5 m3 or more 5.2 -> 3.5 %).
4. Pixels with a low NCC or too little texture are dropped (photometric map).
5. Geometric consistency: a depth survives where at least `min_consistent` sources see the same
   surface (their depth reprojects within `max_reproj_px` and `max_rel_depth`), which removes
   mismatches that a single pair can support (stages/mvs_geometry.py). With 8 sources, one agreeing
   source is too easy to find: on Brighton Beach a tenth of the points were then over 1.5 m off
   OpenDroneMap's surface; with two, 0.27 m, as with 4 sources and one. Where the main sources fall
   short, `edge_agree` sources must agree.
6. Normals from the depth map's local plane (camera frame, towards the camera), as fusion needs.

Aerial nadir surveys see mostly near-horizontal surfaces roughly parallel to the image plane, which
is where fronto-parallel windows are exact; slanted surfaces (walls) lose some density, not accuracy,
since the NCC threshold rejects the windows that do not fit.
"""

from __future__ import annotations

import os
import sys
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DebrisTwinError, InputError
from ..io.atomic import atomic_write
from ..pipeline.workdir import DenseWorkspace
from ..stages.mvs_geometry import consistency_filter, normals_from_depth
from ..stages.mvs_sources import choose_sources, shared_point_scores


@dataclass(frozen=True)
class MvsOptions:
    max_sources: int = 4  # source views per reference view
    cost_sources: int = 2  # a pixel's cost: the mean NCC of its best this many sources (at most half of them)
    levels: int = 0  # pyramid levels (0: the coarsest, where the full sweep runs, about 200 px wide)
    window_radius: int = 2  # NCC window (2r+1)^2 at every level
    refine_steps: int = 2  # per-pixel hypotheses +-k steps at each finer level
    propagate_radius: int = 3  # ... and the nearest and farthest depth within this many pixels (0: none)
    max_planes: int = 192
    min_ncc: float = 0.25  # photometric: mean NCC of the best sources
    min_texture: float = 0.004  # grey-level std (0..1) in the window; flat patches give no depth
    min_consistent: int = 1  # geometric: sources that must agree (at most as many as the view has)
    edge_sources: int = 0  # more sources for what fewer than cost_sources main ones see (stages/mvs_sources.py)
    edge_agree: int = 3  # geometric, where the main sources fall short: sources that must agree
    max_reproj_px: float = 1.0
    max_rel_depth: float = 0.01
    min_tri_angle_deg: float = 2.0
    near_factor: float = 0.5  # the sweep starts this far in front of the nearest sparse points (trees, roofs)
    far_factor: float = 1.25

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class DenseView:
    name: str
    K: np.ndarray  # 3x3, COLMAP pixel convention (pixel (c, r) covers [c, c+1) x [r, r+1))
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    depth_min: float
    depth_max: float
    sources: list[int] = field(default_factory=list)
    n_main: int | None = None  # sources[:n_main] count everywhere, the rest where fewer main ones see (None: all)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


# --- COLMAP array files --------------------------------------------------------------------------


def write_colmap_array(path: str | os.PathLike[str], array: np.ndarray) -> None:
    """COLMAP's Mat<float> file: 'width&height&channels&' then float32, one whole plane per channel."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[:, :, None]
    h, w, c = a.shape
    with atomic_write(path, "wb") as handle:
        handle.write(f"{w}&{h}&{c}&".encode("ascii"))
        handle.write(np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())


def colmap_array_header(path: str | os.PathLike[str]) -> tuple[int, int, int, int]:
    """(width, height, channels, data offset) of a COLMAP Mat<float> file."""
    path = Path(path)
    with open(path, "rb") as handle:
        parts = handle.read(64).split(b"&", 3)
    try:
        w, h, c = (int(p) for p in parts[:3])
    except ValueError:
        raise InputError(f"{path}: not a COLMAP array file (header should be 'width&height&channels&')") from None
    return w, h, c, sum(len(p) + 1 for p in parts[:3])


def read_colmap_array(path: str | os.PathLike[str]) -> np.ndarray:
    """(H, W) or (H, W, C) float32 from COLMAP's Mat<float> file."""
    path = Path(path)
    w, h, c, offset = colmap_array_header(path)
    if path.stat().st_size != offset + 4 * w * h * c:
        raise InputError(f"{path}: size does not match its {w}x{h}x{c} header (truncated?)")
    data = np.fromfile(path, dtype="<f4", offset=offset).reshape(c, h, w).transpose(1, 2, 0)
    return data[:, :, 0] if c == 1 else data


# --- Workspace -------------------------------------------------------------------------------------


def load_views(dense_dir: str | os.PathLike[str], options: MvsOptions) -> list[DenseView]:
    """Pinhole views of the undistorted workspace with depth ranges and source views."""
    import pycolmap

    dense_dir = Path(dense_dir)
    rec = pycolmap.Reconstruction(str(DenseWorkspace(dense_dir).sparse))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise InputError(f"{dense_dir}: the undistorted model has no registered images")
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    views, observed = [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        if cam.model.name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise InputError(f"{dense_dir}: image {im.name} has a {cam.model.name} camera; undistort first")
        fx, fy, cx, cy = (cam.params[0], cam.params[0], cam.params[1], cam.params[2]) if cam.model.name == (
            "SIMPLE_PINHOLE"
        ) else tuple(cam.params)
        m = np.asarray(im.cam_from_world().matrix(), np.float64)
        pids = np.array([p.point3D_id for p in im.points2D if p.has_point3D()], dtype=np.int64)
        observed.append(pids)
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        views.append(DenseView(im.name, K, m[:, :3].copy(), m[:, 3].copy(), int(cam.width), int(cam.height), 0, 0))
    for v, pids in zip(views, observed, strict=True):
        if len(pids) < 10:
            v.depth_min = v.depth_max = 0.0
            continue
        pts = np.array([xyz[p] for p in pids])
        z = pts @ v.R[2] + v.t[2]
        z = z[z > 0]
        lo, hi = np.percentile(z, [0.5, 99.5]) if len(z) >= 10 else (0.0, 0.0)
        v.depth_min = float(lo * options.near_factor)
        v.depth_max = float(hi * options.far_factor)
    choose_sources(views, shared_point_scores(views, observed, xyz, options.min_tri_angle_deg), options)
    return views


def read_gray(path: Path) -> np.ndarray:
    import cv2

    # The stored pixels, as the cameras have them: never turned by an EXIF orientation tag.
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise InputError(f"{path}: unreadable undistorted image")
    return img.astype(np.float32) / 255.0


# --- Plane sweep -----------------------------------------------------------------------------------


def _box(img: np.ndarray, r: int) -> np.ndarray:
    import cv2

    return cv2.boxFilter(img, cv2.CV_32F, (2 * r + 1, 2 * r + 1), borderType=cv2.BORDER_REFLECT)


class _RefStats:
    """Windowed mean and std of the reference image at one level."""

    def __init__(self, img: np.ndarray, r: int) -> None:
        self.img = img
        self.mean = _box(img, r)
        var = _box(img * img, r) - self.mean * self.mean
        self.std = np.sqrt(np.maximum(var, 0.0))
        self.inv_std = 1.0 / np.maximum(self.std, 1e-3)


def _ncc(ref: _RefStats, warped: np.ndarray, inside: np.ndarray, r: int) -> np.ndarray:
    """Zero-mean NCC of the warped source against the reference; -1 where `inside` (whether the
    window is wholly inside the source) is False."""
    mw = _box(warped, r)
    mww = _box(warped * warped, r)
    mrw = _box(ref.img * warped, r)
    var_w = mww - mw * mw
    np.maximum(var_w, 1e-6, out=var_w)
    num = mrw - ref.mean * mw
    num *= ref.inv_std
    num /= np.sqrt(var_w)
    num[~inside] = -1.0
    return np.clip(num, -1.0, 1.0, out=num)


def _window_inside(weight: np.ndarray, r: int) -> np.ndarray:
    """Whether the whole (2r+1)^2 window samples the source: its bilinear in-image weight (1 inside,
    falling to 0 over the pixel beyond the edge) at least 0.999 everywhere in it."""
    import cv2

    ok = (weight >= 0.999).astype(np.uint8)
    return cv2.erode(ok, np.ones((2 * r + 1, 2 * r + 1), np.uint8), borderType=cv2.BORDER_REFLECT).view(bool)


class _TopK:
    """Running mean of the k largest of several per-pixel cost maps."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.top: list[np.ndarray] = []

    def add(self, c: np.ndarray) -> None:
        # An elementwise insertion: top[0] >= top[1] >= ... holds at every pixel.
        for j in range(len(self.top)):
            hi = np.maximum(self.top[j], c)
            c = np.minimum(self.top[j], c)
            self.top[j] = hi
        if len(self.top) < self.k:
            self.top.append(c)

    def mean(self) -> np.ndarray:
        out = self.top[0].copy()
        for a in self.top[1:]:
            out += a
        out /= len(self.top)
        return out


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    return np.diag([sx, sy, 1.0]) @ K


class _Level:
    """One pyramid level of a reference view and its sources."""

    def __init__(self, ref: DenseView, srcs: list[DenseView], ref_img: np.ndarray, src_imgs: list[np.ndarray],
                 r: int) -> None:  # fmt: skip
        self.h, self.w = ref_img.shape
        self.Kr = _scaled_K(ref.K, self.w / ref.width, self.h / ref.height)
        self.stats = _RefStats(ref_img, r)
        self.r = r
        self.src_imgs = src_imgs
        self.n_main = len(srcs) if ref.n_main is None else ref.n_main
        self._src_pairs: list[np.ndarray] | None = None
        kr_inv = np.linalg.inv(self.Kr)
        self.M, self.b, self.sizes = [], [], []
        for s, img in zip(srcs, src_imgs, strict=True):
            hs, ws = img.shape[:2]
            Ks = _scaled_K(s.K, ws / s.width, hs / s.height)
            R = s.R @ ref.R.T
            t = s.t - R @ ref.t
            self.M.append(Ks @ R @ kr_inv)  # x_src ~ M p + rho * Ks t   (rho = 1 / depth)
            self.b.append(Ks @ t)
            self.sizes.append((ws, hs))
        self._cols = np.arange(self.w, dtype=np.float32)[None, :] + np.float32(0.5)
        self._rows = np.arange(self.h, dtype=np.float32)[:, None] + np.float32(0.5)

    def _Mp(self, M: np.ndarray, row: int) -> np.ndarray:
        """Row `row` of M p for every pixel p (pixel centres), by broadcasting."""
        m = M[row].astype(np.float32)
        return m[0] * self._cols + (m[1] * self._rows + m[2])

    def epipolar_rate(self, rho: float) -> float:
        """Largest pixel motion in any source per unit inverse depth, at the image centre."""
        p = np.array([self.w / 2, self.h / 2, 1.0])
        rates = []
        for M, b in zip(self.M, self.b, strict=True):
            x0, x1 = M @ p + rho * b, M @ p + (rho * 1.001) * b
            d = np.linalg.norm(x1[:2] / x1[2] - x0[:2] / x0[2]) / (rho * 0.001)
            rates.append(d)
        return float(max(rates))

    def cost_plane(self, rho: float, k: int) -> np.ndarray:
        import cv2

        if self._src_pairs is None:
            # Channel 1 of each source is ones, so that one warp also says where the source image ends.
            self._src_pairs = [np.dstack([img, np.ones_like(img)]) for img in self.src_imgs]
        top = _TopK(k)
        shift_in = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
        shift_out = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])
        main_inside = self._main_inside()
        for n, (M, b, img) in enumerate(zip(self.M, self.b, self._src_pairs, strict=True)):
            H = M.copy()
            H[:, 2] += rho * b
            H = shift_out @ H @ shift_in
            warped = cv2.warpPerspective(img, H, (self.w, self.h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)  # fmt: skip
            inside = self._counted(n, _window_inside(np.ascontiguousarray(warped[..., 1]), self.r), main_inside, k)
            top.add(_ncc(self.stats, np.ascontiguousarray(warped[..., 0]), inside, self.r))
        return top.mean()

    def _main_inside(self) -> np.ndarray | None:
        """A per-pixel count of the main sources whose window is inside them, where edge sources need it."""
        return np.zeros((self.h, self.w), np.int16) if self.n_main < len(self.M) else None

    def _counted(self, n: int, inside: np.ndarray, main_inside: np.ndarray | None, k: int) -> np.ndarray:
        """Where source n counts: a main source (listed first) wherever its window is inside it, counted in
        `main_inside`; an edge source only where fewer than k main ones did."""
        if main_inside is None:  # no edge sources: nothing to count
            return inside
        if n < self.n_main:
            main_inside += inside
            return inside
        return inside & (main_inside < k)

    def cost_pixels(self, rho: np.ndarray, k: int) -> np.ndarray:
        import cv2

        top = _TopK(k)
        main_inside = self._main_inside()
        for n, (M, b, img, (ws, hs)) in enumerate(zip(self.M, self.b, self.src_imgs, self.sizes, strict=True)):
            z = rho * np.float32(b[2])
            z += self._Mp(M, 2)
            u = rho * np.float32(b[0])
            u += self._Mp(M, 0)
            u /= z
            u -= 0.5
            v = rho * np.float32(b[1])
            v += self._Mp(M, 1)
            v /= z
            v -= 0.5
            u[z <= 0] = -1e6
            warped = cv2.remap(img, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
            # The bilinear weight that falls inside the source, from the sample position: what a warped
            # plane of ones would give, without warping one.
            weight = np.minimum(1.0 + np.minimum(u, (ws - 1) - u), 1.0)
            np.minimum(weight, 1.0 + np.minimum(v, (hs - 1) - v), out=weight)
            top.add(_ncc(self.stats, warped, self._counted(n, _window_inside(weight, self.r), main_inside, k), self.r))
        return top.mean()


def _subpixel(c_m: np.ndarray, c_0: np.ndarray, c_p: np.ndarray) -> np.ndarray:
    den = c_m - 2.0 * c_0 + c_p
    with np.errstate(divide="ignore", invalid="ignore"):
        off = 0.5 * (c_m - c_p) / den
    off[~(den < 0)] = 0.0  # not a maximum: keep the sample
    return np.clip(off, -0.5, 0.5)


def _pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    import cv2

    out = [img]
    for _ in range(levels - 1):
        h, w = out[-1].shape
        out.append(cv2.resize(out[-1], (max(w // 2, 8), max(h // 2, 8)), interpolation=cv2.INTER_AREA))
    return out


def sweep_view(ref: DenseView, srcs: list[DenseView], ref_img: np.ndarray, src_imgs: list[np.ndarray],
               options: MvsOptions) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(depth, ncc) at the dense size of `ref`; depth 0 where no match was found."""
    import cv2

    if not srcs or ref.depth_max <= ref.depth_min or ref.depth_min <= 0:
        z = np.zeros((ref.height, ref.width), np.float32)
        return z, z.copy()
    k = max(1, min(options.cost_sources, (len(srcs) + 1) // 2))
    levels = options.levels or 1 + max(0, round(np.log2(max(ref.width, ref.height) / 200.0)))
    ref_pyr = _pyramid(ref_img, levels)
    src_pyr = [_pyramid(s, levels) for s in src_imgs]
    rho_min, rho_max = 1.0 / ref.depth_max, 1.0 / ref.depth_min
    rho = score = None
    step = 0.0
    for lev in range(levels - 1, -1, -1):
        level = _Level(ref, srcs, ref_pyr[lev], [p[lev] for p in src_pyr], options.window_radius)
        rate = level.epipolar_rate(0.5 * (rho_min + rho_max))
        if rho is None:
            n = int(np.clip(np.ceil((rho_max - rho_min) * rate), 8, options.max_planes))
            planes = np.linspace(rho_min, rho_max, n)
            step = float(planes[1] - planes[0])
            best = np.full((level.h, level.w), -2.0, np.float32)
            idx = np.zeros((level.h, level.w), np.int32)
            left = np.full_like(best, -1.0)
            right = np.full_like(best, -1.0)
            prev = None
            for i, p in enumerate(planes):
                c = level.cost_plane(float(p), k)
                if prev is not None:
                    at_prev = idx == i - 1
                    right[at_prev] = c[at_prev]
                new = c > best
                best[new] = c[new]
                idx[new] = i
                if prev is not None:
                    left[new] = prev[new]
                else:
                    left[new] = -1.0
                right[new] = -1.0
                prev = c
            off = _subpixel(left, best, right)
            rho = (rho_min + (idx + off) * step).astype(np.float32)
            score = best
        else:
            rho = cv2.resize(cv2.medianBlur(rho, 5), (level.w, level.h), interpolation=cv2.INTER_LINEAR)
            step = min(step, 1.0 / rate)  # about one pixel of epipolar motion at this level
            costs = [level.cost_pixels(rho + np.float32(j * step), k)
                     for j in range(-options.refine_steps, options.refine_steps + 1)]  # fmt: skip
            n_local = len(costs)
            jumps: list[np.ndarray] = []
            if options.propagate_radius > 0:
                kernel = np.ones((2 * options.propagate_radius + 1,) * 2, np.uint8)
                jumps = [cv2.erode(rho, kernel), cv2.dilate(rho, kernel)]  # farthest, nearest
                costs += [level.cost_pixels(h, k) for h in jumps]
            stack = np.stack(costs)
            j = np.argmax(stack, axis=0)
            take = np.take_along_axis
            c0 = take(stack, j[None], 0)[0]
            jumped = j >= n_local
            j_local = np.where(jumped, options.refine_steps, j)
            jj = np.clip(j_local, 1, n_local - 2)
            off = _subpixel(take(stack, (jj - 1)[None], 0)[0], take(stack, jj[None], 0)[0],
                            take(stack, (jj + 1)[None], 0)[0])  # fmt: skip
            off[(j_local == 0) | (j_local == n_local - 1)] = 0.0
            rho = rho + ((j_local - options.refine_steps) + off).astype(np.float32) * np.float32(step)
            if jumps:
                rho = np.where(jumped, np.where(j == n_local, jumps[0], jumps[1]), rho)
            score = c0
        np.clip(rho, rho_min * 0.5, rho_max * 2.0, out=rho)
    assert rho is not None and score is not None
    level_stats = level.stats
    ok = (score >= options.min_ncc) & (level_stats.std >= options.min_texture) & (rho > 0)
    depth = np.where(ok, 1.0 / np.maximum(rho, 1e-12), 0.0).astype(np.float32)
    if depth.shape != (ref.height, ref.width):
        raise AssertionError("pyramid level 0 must be the dense size")
    return depth, score.astype(np.float32)


# --- Driver ----------------------------------------------------------------------------------------


def depth_map_path(dense_dir: Path, name: str, kind: str) -> Path:
    return DenseWorkspace(dense_dir).depth_maps / f"{name}.{kind}.bin"


def normal_map_path(dense_dir: Path, name: str, kind: str) -> Path:
    return DenseWorkspace(dense_dir).normal_maps / f"{name}.{kind}.bin"


def _map_shape(path: Path) -> tuple[int, int] | None:
    """(height, width) of a whole COLMAP array file; None when it is missing, not one, or truncated."""
    try:
        w, h, c, offset = colmap_array_header(path)
        complete = path.stat().st_size == offset + 4 * w * h * c
    except (OSError, InputError):
        return None
    return (h, w) if complete else None


class _Workspace:
    """What one process needs to compute any view: the views, the options and a small image cache."""

    def __init__(self, dense_dir: Path, views: list[DenseView], options: MvsOptions) -> None:
        self.dense_dir, self.views, self.options = dense_dir, views, options
        self.cache: dict[int, np.ndarray] = {}

    def gray(self, j: int) -> np.ndarray:
        if j not in self.cache:
            if len(self.cache) > 2 * (self.options.max_sources + self.options.edge_sources) + 4:
                self.cache.pop(next(iter(self.cache)))
            self.cache[j] = read_gray(DenseWorkspace(self.dense_dir).images / self.views[j].name)
        return self.cache[j]

    def photometric(self, i: int) -> int:
        v = self.views[i]
        depth, _ = sweep_view(v, [self.views[j] for j in v.sources], self.gray(i),
                              [self.gray(j) for j in v.sources], self.options)  # fmt: skip
        write_colmap_array(depth_map_path(self.dense_dir, v.name, "photometric"), depth)
        return i

    def geometric(self, i: int) -> tuple[str, dict]:
        v = self.views[i]
        maps = {j: read_colmap_array(depth_map_path(self.dense_dir, self.views[j].name, "photometric"))
                for j in [i, *v.sources]}  # fmt: skip
        depth = consistency_filter(i, self.views, maps, self.options)
        write_colmap_array(normal_map_path(self.dense_dir, v.name, "geometric"), normals_from_depth(depth, v.K))
        write_colmap_array(depth_map_path(self.dense_dir, v.name, "geometric"), depth)
        return v.name, {
            "sources": [self.views[j].name for j in v.sources],
            "depth_range": [round(v.depth_min, 3), round(v.depth_max, 3)],
            "photometric_valid": round(float((maps[i] > 0).mean()), 4),
            "geometric_valid": round(float((depth > 0).mean()), 4),
        }


_WORKER: _Workspace | None = None


def _worker_init(dense_dir: Path, views: list[DenseView], options: MvsOptions) -> None:
    import cv2

    global _WORKER
    # One OpenCV thread per process: the processes already fill the cores, and OpenCV's own threads
    # leave most of a view's time (the numpy NCC arithmetic) on one core.
    cv2.setNumThreads(1)
    _WORKER = _Workspace(dense_dir, views, options)


def _worker_photometric(i: int) -> int:
    assert _WORKER is not None
    return _WORKER.photometric(i)


def _worker_geometric(i: int) -> tuple[str, dict]:
    assert _WORKER is not None
    return _WORKER.geometric(i)


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


# One worker's peak: the interpreter with numpy, OpenCV and the views, then per pixel of the dense size its
# cache of grey images (4 bytes each, up to 2 x sources + 5 of them) and a view's sweep (pyramids, warps, NCC
# and cost maps). Measured peaks of one worker over 12 views: 214 MB at 0.48 M pixels (the demo), 625 MB at
# 2.49 M (the 12 MP survey), 668 MB there with 2 edge sources; this estimate gives 231, 658 and 697 MB.
STEREO_WORKER_BASE_BYTES = 130 * 2**20
STEREO_SWEEP_BYTES_PER_PIXEL = 160


def stereo_worker_bytes(pixels: int, options: MvsOptions) -> float:
    """Peak bytes of one stereo worker for views of `pixels` pixels (see STEREO_SWEEP_BYTES_PER_PIXEL)."""
    cached = 2 * (options.max_sources + options.edge_sources) + 5
    return float(STEREO_WORKER_BASE_BYTES + pixels * (4 * cached + STEREO_SWEEP_BYTES_PER_PIXEL))


def plan_workers(requested: int, pixels: int, options: MvsOptions, budget_bytes: float | None) -> tuple[int, str]:
    """How many stereo workers fit the memory budget (at least one), and a line saying why when that is fewer
    than `requested` (else '')."""
    if budget_bytes is None:
        return requested, ""
    each = stereo_worker_bytes(pixels, options)
    fits = max(1, int(budget_bytes // each))
    if fits >= requested:
        return requested, ""
    return fits, (f"stereo on {fits} worker(s), not {requested}: each needs about {each / 2**30:.2f} GB at "
                  f"{pixels / 1e6:.1f} M pixels a view, and the budget is {budget_bytes / 2**30:.1f} GB")  # fmt: skip


def run_mvs(dense_dir: str | os.PathLike[str], options: MvsOptions, progress: bool = False,
            workers: int | None = None, memory_bytes: float | None = None) -> dict:  # fmt: skip
    """Depth and normal maps for every view of the workspace; resumes on existing photometric maps.

    Views are independent, so `workers` processes (default: one per core, as many as `memory_bytes`
    holds: plan_workers) take them in turn; the maps are the same for any number of workers. Returns
    per-view statistics (valid pixel fractions, sources).
    """
    import multiprocessing

    from tqdm import tqdm

    dense_dir = Path(dense_dir)
    views = load_views(dense_dir, options)
    todo = [i for i, v in enumerate(views)
            if _map_shape(depth_map_path(dense_dir, v.name, "photometric")) != (v.height, v.width)]  # fmt: skip
    workers = max(1, min(workers or default_workers(), len(views)))
    workers, why = plan_workers(workers, max(v.width * v.height for v in views), options, memory_bytes)
    if why:
        print(f"debris-twin reconstruct: {why}", file=sys.stderr)
    hide = None if progress else True
    if workers == 1:
        work = _Workspace(dense_dir, views, options)
        for i in tqdm(todo, desc="stereo", unit="view", disable=hide, leave=False):
            work.photometric(i)
        pairs = [work.geometric(i) for i in tqdm(range(len(views)), desc="consistency", unit="view",
                                                  disable=hide, leave=False)]  # fmt: skip
        return dict(pairs)
    # Spawned, not forked: the parent may hold OpenCV's or COLMAP's threads, which a fork would copy
    # in whatever state they are. Chunks of neighbouring views keep each worker's image cache useful.
    # A process pool from concurrent.futures, not multiprocessing.Pool: when a worker dies (killed for
    # memory, or unable to start) the latter starts another one for ever and the run hangs; this one
    # says so, and the views already written are kept for the rerun.
    context = multiprocessing.get_context("spawn")
    try:
        with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init,
                                 initargs=(dense_dir, views, options)) as pool:  # fmt: skip
            done = pool.map(_worker_photometric, todo, chunksize=4)
            for _ in tqdm(done, total=len(todo), desc="stereo", unit="view", disable=hide, leave=False):
                pass
            done = pool.map(_worker_geometric, range(len(views)), chunksize=4)
            pairs = list(tqdm(done, total=len(views), desc="consistency", unit="view", disable=hide, leave=False))
    except BrokenProcessPool:
        raise DebrisTwinError(
            f"{dense_dir}: a stereo worker process stopped (killed for memory, or it could not start: a script "
            "that calls reconstruct must do so under `if __name__ == '__main__':`); the finished views are "
            "kept, rerun to resume, with fewer --workers if memory is short"
        ) from None
    by_name = dict(pairs)
    return {v.name: by_name[v.name] for v in views}
