"""reconstruct's last step: the depth maps fused into the dense cloud, in tiles of the site when needed.

    fusion     pycolmap.stereo_fusion (in plan tiles     WORKDIR/dense/fused.ply
               when it would not fit memory)

pycolmap's fusion holds the depth, normal, colour and mask of every view it fuses at once: 11.4 GB
for the case study's 186 views of 1592 x 1194 (32 bytes a pixel). Beyond the budget (--fusion-memory,
else FUSION_MEMORY_SHARE of the machine's) it runs in tiles of the site (`plan_fusion_tiles`), each
loading only the views that see into it. A cloud fused from the same maps with the same settings is
moved into a new georeference instead of being fused again (see stages/dense.py).
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import DebrisTwinError
from ..geo.georef import Similarity
from ..io.plyio import GeoOrigin, PointCloud, make_points, write_ply
from ..pipeline.workdir import DenseWorkspace, WorkDir
from ..stages.folders import fresh_dir

if TYPE_CHECKING:
    from ..stages.reconstruct import ReconstructOptions

FUSION_BYTES_PER_PIXEL = 32
FUSION_MEMORY_SHARE = 0.6  # of the machine's memory, when --fusion-memory is not given
MAX_FUSION_TILES = 64
MIN_TILE_SHARE = 0.005  # of a view's depths: fewer in a tile (and not among its main sources), and the tile does
# without the view


def fuse(dense: Path, options: ReconstructOptions, geo: GeoOrigin | None, meta: dict, frame: Similarity,
         fused_from: str, progress: bool = False) -> dict:  # fmt: skip
    """dense/fused.ply in `frame`: the cloud already there moved into it when it was fused from the same
    maps with the same settings (`fused_from`), else pycolmap's fusion, in tiles when it would not fit memory."""
    import pycolmap
    from plyfile import PlyData
    from tqdm import tqdm

    ws = DenseWorkspace(dense)
    meta = {**meta, "fused_from": fused_from, "sfm_frame": frame.to_dict()}
    old = _fused_from(ws.fused, fused_from)
    if old is not None:
        cloud, old_frame = old
        xyz = old_frame.inverse().then(frame).apply(cloud.xyz)
        points = make_points(xyz, red=cloud.points["red"], green=cloud.points["green"], blue=cloud.points["blue"])
        write_ply(ws.fused, PointCloud(points, geo, meta))
        return {"points": int(len(xyz)), "moved_from_earlier_georef": True}
    budget = fusion_budget_bytes(options.fusion_memory_gb)
    estimate = sum(f.pixels for f in view_footprints(dense, extents=False)) * FUSION_BYTES_PER_PIXEL
    plan = None
    if estimate > budget:
        plan = plan_fusion_tiles(view_footprints(dense, extents=True), budget)
    tiles = plan.tiles if plan else None
    parts = []
    for tile in tqdm(tiles or [None], desc="fusion", unit="tile", disable=None if progress and tiles else True,
                     leave=False):  # fmt: skip
        opts = pycolmap.StereoFusionOptions()
        opts.min_num_pixels = options.fusion_min_pixels
        # One thread: on several, the same depth maps fuse to other points each time (demo 628,877 and
        # 628,934 points; the 12 MP survey's volumes up to 3.6 % apart), one gives the same cloud (630,590
        # twice) at about 1.3 times the time.
        opts.num_threads = 1
        opts.max_reproj_error = options.fusion_max_reproj_error
        opts.max_depth_error = options.fusion_max_depth_error
        opts.max_normal_error = options.fusion_max_normal_error
        workspace = dense
        if tile is not None:
            # A pixel whose point falls outside the box is dropped before it joins any cluster, so each
            # tile's points are its own; the tile loads only the views that see into it.
            opts.bounding_box = (tile.low.astype(np.float32), tile.high.astype(np.float32))
            workspace = _tile_workspace(dense, tile.images)
        raw = ws.root / DenseWorkspace.COLMAP_FUSED
        pycolmap.stereo_fusion(str(raw), str(workspace), workspace_format="COLMAP", input_type="geometric",
                               options=opts, output_type="PLY")  # fmt: skip
        with open(raw, "rb") as handle:
            parts.append(PlyData.read(handle)["vertex"].data[["x", "y", "z", "red", "green", "blue"]])
        raw.unlink()
        for extra in ws.root.glob(f"{DenseWorkspace.COLMAP_FUSED}*"):
            extra.unlink()
    if tiles:
        shutil.rmtree(ws.root / DenseWorkspace.FUSION_TILE, ignore_errors=True)
    v = np.concatenate(parts)
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    if len(xyz) == 0:
        raise DebrisTwinError(f"{ws.depth_maps}: stereo fusion found no point that {options.fusion_min_pixels} "
                              "views agree on; the depth maps are empty or disagree "
                              f"({WorkDir.RECONSTRUCTION}: dense.stereo)")  # fmt: skip
    points = make_points(xyz, red=np.asarray(v["red"], np.uint8), green=np.asarray(v["green"], np.uint8),
                         blue=np.asarray(v["blue"], np.uint8))  # fmt: skip
    write_ply(ws.fused, PointCloud(points, geo, meta))
    return {"points": int(len(xyz)), "tiles": len(tiles) if tiles else 1,
            "dropped_share": round(plan.dropped_share, 5) if plan else 0.0,
            "largest_tile_gb": round((plan.largest_bytes if plan else estimate) / 2**30, 2),
            "memory_estimate_gb": round(estimate / 2**30, 2),
            "memory_budget_gb": round(budget / 2**30, 2)}  # fmt: skip


def fusion_budget_bytes(fusion_memory_gb: float | None) -> float:
    """The bytes fusion may plan for: --fusion-memory, else FUSION_MEMORY_SHARE of the machine's."""
    return fusion_memory_gb * 2**30 if fusion_memory_gb is not None else FUSION_MEMORY_SHARE * physical_memory_bytes()


def physical_memory_bytes() -> int:
    """This machine's memory."""
    return int(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


@dataclass(frozen=True)
class ViewFootprint:
    name: str
    pixels: int  # of its depth map
    xy: np.ndarray  # (k, 2) plan positions of a sample of its depths; empty without extents or depths


@dataclass(frozen=True)
class FusionTile:
    low: np.ndarray  # (3,) corner of the box whose points are this tile's
    high: np.ndarray
    images: list[str]


@dataclass(frozen=True)
class FusionPlan:
    tiles: list[FusionTile]
    dropped_share: float  # of all depths: those of views in a tile they barely see into, left out there
    largest_bytes: float  # the estimate for the tile that loads the most


def view_footprints(dense: Path, extents: bool, stride: int = 8) -> list[ViewFootprint]:
    """Each view's depth-map size and, with `extents`, where every `stride`-th of its depths lies in plan."""
    import pycolmap

    from ..stages.mvs import colmap_array_header, depth_map_path, read_colmap_array
    from ..stages.mvs_geometry import pixel_rays

    rec = pycolmap.Reconstruction(str(DenseWorkspace(dense).sparse))
    out = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        path = depth_map_path(dense, image.name, "geometric")
        if not path.is_file():
            continue
        if not extents:
            w, h, _, _ = colmap_array_header(path)
            out.append(ViewFootprint(image.name, w * h, np.empty((0, 2))))
            continue
        depth = read_colmap_array(path)
        cam = rec.cameras[image.camera_id]
        sub = depth[::stride, ::stride]
        rows, cols = np.nonzero(sub > 0)
        d = sub[rows, cols].astype(np.float64)
        # The map may be smaller than the camera (COLMAP's max_image_size): its own K.
        K = np.diag([depth.shape[1] / cam.width, depth.shape[0] / cam.height, 1.0]) @ cam.calibration_matrix()
        xr, yr = pixel_rays(K, *depth.shape)
        local = np.column_stack([xr[0, ::stride][cols] * d, yr[::stride, 0][rows] * d, d])
        pose = image.cam_from_world()
        world = (local - np.asarray(pose.translation)) @ pose.rotation.matrix()  # R^T (x - t), row-wise
        out.append(ViewFootprint(image.name, int(depth.shape[0] * depth.shape[1]), world[:, :2]))
    return out


def plan_fusion_tiles(footprints: list[ViewFootprint], budget_bytes: float,
                      min_share: float = MIN_TILE_SHARE) -> FusionPlan | None:  # fmt: skip
    """None when one fusion of every view fits `budget_bytes`. Else a grid of plan tiles, each with the views
    that have at least `min_share` of their depths in it or are among its main sources (see below): the
    coarsest grid whose largest tile fits, or, when
    none of up to MAX_FUSION_TILES does, the one with the smallest largest tile; None again when no grid
    saves memory. A view's depths in a tile it is left out of are lost (`dropped_share`): far depths of
    oblique views, which reach across the whole site, a few of them in every tile."""
    total = sum(f.pixels for f in footprints) * FUSION_BYTES_PER_PIXEL
    seen = [f for f in footprints if len(f.xy)]
    if total <= budget_bytes or not seen:
        return None
    xy = np.concatenate([f.xy for f in seen])
    owner = np.repeat(np.arange(len(seen)), [len(f.xy) for f in seen])
    n_samples = np.array([len(f.xy) for f in seen], np.float64)
    cost = np.array([f.pixels for f in seen], np.float64) * FUSION_BYTES_PER_PIXEL
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    size = np.maximum(hi - lo, 1e-6)
    best: tuple[float, FusionPlan] | None = None
    for n in range(2, MAX_FUSION_TILES + 1):
        nx = max(1, min(n, round(math.sqrt(n * size[0] / size[1]))))
        ny = math.ceil(n / nx)
        ix = np.clip(((xy[:, 0] - lo[0]) / size[0] * nx).astype(np.int64), 0, nx - 1)
        iy = np.clip(((xy[:, 1] - lo[1]) / size[1] * ny).astype(np.int64), 0, ny - 1)
        counts = np.bincount(owner * (nx * ny) + ix * ny + iy, minlength=len(seen) * nx * ny)
        counts = counts.reshape(len(seen), nx * ny)
        share = counts / n_samples[:, None]
        # A view is in a tile that holds `min_share` of its depths, and in any tile whose own depths it is
        # among the main sources of (the views that give a tile 99 % of its depths, largest first), so that
        # the edge of the survey, where every view has few depths, is not left without any.
        order = np.argsort(-counts, axis=0, kind="stable")
        ranked = np.take_along_axis(counts, order, axis=0)
        before = np.cumsum(ranked, axis=0) - ranked
        main = np.zeros_like(counts, dtype=bool)
        np.put_along_axis(main, order, (ranked > 0) & (before < 0.99 * ranked.sum(axis=0)), axis=0)
        member = (share >= min_share) | main
        largest = float((cost @ member).max())
        dropped = float((share * ~member * cost[:, None]).sum() / cost.sum())
        if best is None or largest < best[0]:
            xs, ys = lo[0] + size[0] * np.arange(nx + 1) / nx, lo[1] + size[1] * np.arange(ny + 1) / ny
            tiles = []
            for cell in np.flatnonzero(member.any(axis=0)):
                i, j = divmod(int(cell), ny)
                # The outer tiles reach to infinity, so no point is lost beyond the sampled extents.
                low = np.array([xs[i] if i else -np.inf, ys[j] if j else -np.inf, -np.inf])
                high = np.array([xs[i + 1] if i < nx - 1 else np.inf, ys[j + 1] if j < ny - 1 else np.inf, np.inf])
                tiles.append(FusionTile(low, high, [seen[k].name for k in np.flatnonzero(member[:, cell])]))
            best = (largest, FusionPlan(tiles, dropped, largest))
        if largest <= budget_bytes:
            break
    assert best is not None
    return best[1] if best[0] < cost.sum() else None


def _tile_workspace(dense: Path, images: list[str]) -> Path:
    """A COLMAP workspace that is `dense` with a fusion.cfg of `images` alone (links, no copies)."""
    whole = DenseWorkspace(dense)
    tile = DenseWorkspace(fresh_dir(whole.root / DenseWorkspace.FUSION_TILE))
    tile.stereo.mkdir()
    for link, part in ((tile.images, whole.images), (tile.sparse, whole.sparse), (tile.depth_maps, whole.depth_maps),
                       (tile.normal_maps, whole.normal_maps)):  # fmt: skip
        link.symlink_to(part.resolve(), target_is_directory=True)
    (tile.stereo / DenseWorkspace.FUSION_CONFIG).write_text("".join(f"{name}\n" for name in images))
    return tile.root


def _fused_from(path: Path, fused_from: str) -> tuple[PointCloud, Similarity] | None:
    """The cloud at `path` and the frame it is in, if it was fused from `fused_from`."""
    from ..io.plyio import read_ply, read_ply_meta

    try:
        if not path.is_file() or read_ply_meta(path).get("fused_from") != fused_from:
            return None
        cloud = read_ply(path)
        return cloud, Similarity.from_dict(cloud.meta["sfm_frame"])
    except (DebrisTwinError, KeyError, TypeError, ValueError):
        return None  # unreadable: fuse it again


__all__ = ["FUSION_BYTES_PER_PIXEL", "FUSION_MEMORY_SHARE", "FusionPlan", "FusionTile", "ViewFootprint", "fuse",
           "fusion_budget_bytes",
           "physical_memory_bytes", "plan_fusion_tiles", "view_footprints"]
