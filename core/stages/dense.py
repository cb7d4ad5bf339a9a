"""reconstruct's dense steps before fusion: the undistorted workspace and its depth and normal maps.

    undistort  pinhole images at the dense size          WORKDIR/dense/images, dense/sparse
    stereo     depth and normal maps (CPU plane sweep,   WORKDIR/dense/stereo/{depth,normal}_maps/
               or COLMAP's CUDA PatchMatch)              WORKDIR/dense/depth_maps -> stereo/depth_maps

dense/ is in the georeferenced frame, like sparse/ (depths in metres), but undistortion and stereo
depend on the SfM model alone: when only the georeference changes (control points added after a
GPS-only run, another geo.txt, --scale-from), dense/sparse, the depth maps and the fused cloud are
moved into the new frame (each records the frame it is in, DenseWorkspace.FRAME or the cloud's
metadata) in seconds, instead of stereo and fusion running again. Every stereo and fusion criterion
is in pixels, angles or depth ratios, so a fresh run in the new frame gives the same: on the demo
site (GPS after control points) its depth maps differ from the moved ones by 6e-8 of the depth
(median), and 0.003 % of the pixels differ in whether they have one. Its fusion does not give the
same points: pycolmap fuses in single precision, and any change of frame, a shift of 5 m included,
changes about 1 % of the points (all of them equally good), as does a second run with several threads.

Dense size: the ground sample distance (GSD) at full size is measured from the sparse points; the
dense images are reduced only where that GSD is finer than half the target grid (2.5 cm for the
5 cm grid), since a finer sampling than that costs time without helping a 5 cm measurement.
Brighton Beach (4.5 cm GSD at 1600 px) therefore runs at full size; a 1 cm survey would run at 40 %
(stages/density.py).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..geo.georef import Similarity
from ..io.atomic import atomic_write
from ..pipeline.workdir import DenseWorkspace, WorkDir
from ..stages import density
from ..stages.folders import fresh_dir, replace_dir

if TYPE_CHECKING:
    from ..stages.reconstruct import ReconstructOptions

DENSE_SIZE_KEPT = 0.05  # a dense size within this share of the one the workspace has is kept (kept_dense_size)


def resolve_dense(mode: str) -> str:
    """The stereo that --dense `mode` means here: cuda, cpu or off."""
    import pycolmap

    if mode == "cuda" and not pycolmap.has_cuda:
        raise InputError(
            "--dense cuda needs pycolmap built with CUDA (pycolmap.has_cuda is False here); use --dense cpu"
        )
    if mode == "auto":
        return "cuda" if pycolmap.has_cuda else "cpu"
    return mode


# --- The frame of the workspace's parts ------------------------------------------------------------
# The dense workspace is made in the frame of one georeference. Its parts record which (the similarity
# from sfm/ to their coordinates), so that a new georeference of the same SfM model moves them instead
# of running stereo and fusion again (see the module docstring). Each part moves atomically on its own,
# so an interruption leaves every part in a frame it names.


def read_frame(directory: Path) -> Similarity | None:
    try:
        return Similarity.from_dict(json.loads((directory / DenseWorkspace.FRAME).read_text())["similarity"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def write_frame(directory: Path, frame: Similarity) -> None:
    with atomic_write(directory / DenseWorkspace.FRAME, "w") as handle:
        json.dump({"similarity": frame.to_dict(), "of": f"{WorkDir.SFM}/"}, handle)


def reframe_model(model_dir: Path, frame: Similarity) -> bool:
    """Move the COLMAP model in `model_dir` into `frame`; False when its own frame is not recorded."""
    import pycolmap

    current = read_frame(model_dir)
    if current is None:
        return False
    if current.close_to(frame):
        return True
    rec = pycolmap.Reconstruction(str(model_dir))
    rec.transform(current.inverse().then(frame).to_pycolmap())
    tmp = fresh_dir(model_dir.with_name(f".{model_dir.name}.reframe"))
    rec.write_binary(str(tmp))
    write_frame(tmp, frame)
    replace_dir(tmp, model_dir)
    return True


def reframe_stereo(stereo: Path, key: str, frame: Similarity) -> None:
    """Move the finished (or partial) depth maps of the stereo run `key` into `frame`: depths along the
    optical axis scale with it; normals, in the camera frame, do not. Maps of another run are left for
    `stereo` to clear."""
    from ..stages.mvs import read_colmap_array, write_colmap_array

    key_file = stereo / DenseWorkspace.STEREO_KEY
    current = read_frame(stereo)
    if current is None or current.close_to(frame) or not (key_file.is_file() and key_file.read_text() == key):
        return
    factor = np.float32(frame.scale / current.scale)
    tmp = fresh_dir(stereo.with_name(f".{stereo.name}.reframe"))
    for path in sorted(stereo.rglob("*")):
        target = tmp / path.relative_to(stereo)
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        elif path.name == DenseWorkspace.FRAME and path.parent == stereo:
            continue
        elif path.parent.name == DenseWorkspace.DEPTH_MAPS and path.suffix == ".bin":
            write_colmap_array(target, read_colmap_array(path) * factor)
        else:
            try:
                os.link(path, target)  # same disk: no copy of the normal maps
            except OSError:
                shutil.copy2(path, target)
    write_frame(tmp, frame)
    replace_dir(tmp, stereo)


# --- Steps -----------------------------------------------------------------------------------------


def choose_dense_size(options: ReconstructOptions, gsd: dict, unscaled: bool) -> int:
    """Longest side of the dense images: sized for the measuring grid, never above the originals (core/density.py)."""
    return density.dense_size(options.dense_size, gsd, unscaled, options.target_grid, options.max_image_size)[0]


def kept_dense_size(size: int, options: ReconstructOptions, earlier: dict, mapping_key: str) -> int:
    """The dense size the workspace already has when it was made from the same SfM model and `size` is within
    DENSE_SIZE_KEPT of it: a new georeference moves the GSD by a percent or so, and a new size would mean a
    new stereo. An explicit --dense-size is taken as it is."""
    before = int(earlier.get("dense_size") or 0)
    same_model = options.dense_size is None and earlier.get("mapping") == mapping_key
    if same_model and abs(before - size) <= DENSE_SIZE_KEPT * size:
        return before
    return size


def undistort(sparse: Path, image_dir: Path, dense: Path, size: int, frame: Similarity, mapping_key: str) -> dict:
    """The undistorted workspace `dense` (images and model) at `size`, its model recorded as in `frame`."""
    import pycolmap

    tmp = fresh_dir(dense.with_name(f".{dense.name}.tmp"))
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = size
    pycolmap.undistort_images(str(tmp), str(sparse), str(image_dir), undistort_options=opts)
    rec = pycolmap.Reconstruction(str(DenseWorkspace(tmp).sparse))
    cam = next(iter(rec.cameras.values()))
    write_frame(DenseWorkspace(tmp).sparse, frame)
    replace_dir(tmp, dense)
    return {"dense_size": size, "camera": [int(cam.width), int(cam.height)], "images": int(rec.num_reg_images()),
            "mapping": mapping_key}  # fmt: skip


def stereo(dense: Path, mode: str, options: ReconstructOptions, key: str, frame: Similarity, progress: bool) -> dict:
    """Depth and normal maps of every view of `dense` (the stereo run `key`, in `frame`); resumes on the maps
    of the same run, clears those of any other."""
    ws = DenseWorkspace(dense)
    key_file = ws.stereo / DenseWorkspace.STEREO_KEY
    if not (key_file.is_file() and key_file.read_text() == key and read_frame(ws.stereo) is not None):
        # Maps from other settings must not be mistaken for finished views of this run.
        for maps in (ws.depth_maps, ws.normal_maps):
            fresh_dir(maps)
        write_frame(ws.stereo, frame)
        with atomic_write(key_file, "w") as handle:
            handle.write(key)
    if mode == "cuda":
        import pycolmap

        pm = pycolmap.PatchMatchOptions()
        pm.geom_consistency = True
        pycolmap.patch_match_stereo(str(dense), options=pm)
        stats = {"method": "colmap patch_match_stereo (CUDA)"}
    else:
        from ..stages.fusion import fusion_budget_bytes
        from ..stages.mvs import run_mvs

        # The stereo's workers share the budget fusion has after them.
        per_view = run_mvs(dense, options.mvs, progress=progress, workers=options.workers or None,
                           memory_bytes=fusion_budget_bytes(options.fusion_memory_gb))  # fmt: skip
        stats = {
            "method": "plane sweep (CPU)",
            "views": per_view,
            "mean_valid": round(float(np.mean([v["geometric_valid"] for v in per_view.values()])), 4),
        }
    link = ws.root / DenseWorkspace.DEPTH_MAPS  # where readers of a COLMAP workspace look for the maps too
    if link.is_symlink() or link.is_file():
        link.unlink()
    elif link.exists():
        shutil.rmtree(link)
    link.symlink_to(ws.depth_maps.relative_to(ws.root), target_is_directory=True)
    return stats


__all__ = ["DENSE_SIZE_KEPT", "choose_dense_size", "kept_dense_size", "read_frame", "reframe_model", "reframe_stereo",
           "resolve_dense", "stereo", "undistort", "write_frame"]
