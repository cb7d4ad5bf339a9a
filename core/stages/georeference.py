"""reconstruct's georef step: the mapper's model moved into local east-north-up metres (the maths is in geo/).

    georef     similarity to local ENU metres            WORKDIR/sparse/       (+ geo_origin.json)

Control points when there are usable ones, else the cameras' GPS (geo.txt, else EXIF; levelled from
the photos, see geo/georef_fit), else a distance given with --scale-from, else the model unscaled.
import-reconstruction aligns a model from another tool the same way.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..geo.georef import (
    GcpObservation,
    LocalFrame,
    Similarity,
    is_collinear,
    ransac_similarity,
    read_gcp_file,
    scale_sigma,
    triangulate_rays,
    umeyama,
)
from ..geo.georef_fit import capture_order, fit_gps, fit_info, trust, untrusted_warning
from ..io.atomic import atomic_write
from ..io.images import ImageInfo
from ..pipeline.workdir import WorkDir
from ..stages.folders import fresh_dir, replace_dir

if TYPE_CHECKING:
    from ..stages.reconstruct import ReconstructOptions

def check_scale_from(values: tuple[float, ...]) -> float:
    """The model distance between the two points; InputError if the 7 numbers cannot give a scale."""
    if len(values) != 7 or not np.all(np.isfinite(values)):
        raise InputError("--scale-from takes 7 finite numbers: x1 y1 z1 x2 y2 z2 distance_m")
    d_model = float(np.linalg.norm(np.subtract(values[3:6], values[0:3])))
    if d_model <= 0 or values[6] <= 0:
        raise InputError("--scale-from: the two points must differ and the distance must be positive")
    return d_model


def _gcp_alignment(rec, observations: list[GcpObservation], threshold: float) -> tuple[Similarity, LocalFrame, dict]:  # noqa: ANN001
    from ..io.cameras import Camera

    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    points: dict[str, list[GcpObservation]] = {}
    for ob in observations:
        points.setdefault(ob.name, []).append(ob)
    tri, geo, names, skipped = [], [], [], {}
    for name, obs in points.items():
        usable = [o for o in obs if o.image in by_name]
        if len(usable) < 2:
            skipped[name] = f"seen in {len(usable)} registered image(s); needs 2"
            continue
        centers, dirs = [], []
        for o in usable:
            im = by_name[o.image]
            c = rec.cameras[im.camera_id]
            cam = Camera(c.model.name, int(c.width), int(c.height), tuple(c.params))
            m = np.asarray(im.cam_from_world().matrix(), np.float64)
            ray = cam.cam_from_img(np.array([[o.x, o.y]]))[0]
            centers.append(-m[:, :3].T @ m[:, 3])
            dirs.append(m[:, :3].T @ ray)
        point, angle = triangulate_rays(np.array(centers), np.array(dirs))
        if angle < 1.0:
            skipped[name] = f"rays meet at {angle:.2f} deg (too close to parallel)"
            continue
        tri.append(point)
        geo.append((usable[0].lat, usable[0].lon, usable[0].alt))
        names.append(name)
    if len(tri) < 3:
        raise InputError(
            f"control points: {len(tri)} usable, 3 needed ("
            + "; ".join(f"{k}: {v}" for k, v in skipped.items()) + ")"
        )
    geo_a = np.array(geo)
    frame = LocalFrame.around(geo_a[:, 0], geo_a[:, 1], geo_a[:, 2])
    enu = frame.enu_from_geodetic(geo_a[:, 0], geo_a[:, 1], geo_a[:, 2])
    tri_a = np.array(tri)
    if is_collinear(enu):
        raise InputError("control points are collinear: at least 3 not on one line are needed")
    sim, inliers = ransac_similarity(tri_a, enu, threshold)
    res = np.linalg.norm(sim.apply(tri_a) - enu, axis=1)
    info = {
        "source": "gcp",
        "points": {n: {"residual_m": round(float(r), 4), "inlier": bool(i)}
                   for n, r, i in zip(names, res, inliers, strict=True)},  # fmt: skip
        "skipped_points": skipped,
        "rms_m": round(float(np.sqrt(np.mean(res[inliers] ** 2))), 4),
        "scale_sigma": _rounded(scale_sigma(enu[inliers], res[inliers])),
    }
    return sim, frame, info


def _rounded(value: float | None, digits: int = 5) -> float | None:
    return None if value is None else round(value, digits)


def _nadir_fix(C: np.ndarray, enu: np.ndarray, view_dirs: np.ndarray) -> Similarity:
    """Similarity for camera centres along one line: the roll about the line comes from assuming that
    the cameras look straight down on average (a synthetic point below each end of the line)."""
    base = umeyama(C, enu)
    spread = float(np.linalg.norm(enu - enu.mean(0), axis=1).max()) or 1.0
    down_model = view_dirs.mean(0)
    down_model /= np.linalg.norm(down_model)
    src = np.vstack([C, C.mean(0) + down_model * spread / base.scale])
    dst = np.vstack([enu, enu.mean(0) + np.array([0.0, 0.0, -spread])])
    return umeyama(src, dst)


def georeference(sfm: Path, out: Path, images: dict[str, ImageInfo], geo_positions: dict,
                 options: ReconstructOptions, warnings: list[str]) -> dict:  # fmt: skip
    """The model in `sfm` in local ENU metres, written to `out` (with geo_origin.json): from the control points
    when there are (and they are usable), else from the cameras' GPS (`geo_positions` from a geo.txt, else the
    EXIF of `images`), else scaled by --scale-from, else unscaled. Returns the record for reconstruction.json."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sfm))
    reg = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    frame: LocalFrame | None = None
    sim = Similarity.identity()
    info: dict = {"source": "none"}
    gcp_error = None
    if options.gcp:
        try:
            sim, frame, info = _gcp_alignment(rec, read_gcp_file(options.gcp), options.gcp_threshold)
        except InputError as exc:
            gcp_error = str(exc)
            warnings.append(f"{options.gcp}: {exc}; falling back to GPS")
    if frame is None:
        sim, frame, info = _gps_alignment(rec, reg, images, geo_positions, options, warnings)
    unscaled = frame is None
    if unscaled and options.scale_from is not None:
        d_model = check_scale_from(options.scale_from)
        sim = Similarity(options.scale_from[6] / d_model, np.eye(3), np.zeros(3))
        info = {"source": "scale_from", "scale": sim.scale, "points": list(options.scale_from[:6]),
                "distance_m": options.scale_from[6]}  # fmt: skip
        unscaled = False
    elif not unscaled and options.scale_from is not None:
        warnings.append("--scale-from ignored: the reconstruction is already georeferenced")
    if gcp_error:
        info["gcp_error"] = gcp_error
    rec.transform(sim.to_pycolmap())
    tmp = fresh_dir(out.with_name(f".{out.name}.tmp"))
    rec.write_binary(str(tmp))
    geo = frame.geo_origin if frame is not None else None
    with atomic_write(tmp / WorkDir.GEO_ORIGIN, "w") as handle:
        json.dump({"geo": json.loads(geo.to_json()) if geo else None, "unscaled": unscaled, "frame": "ENU"
                   if geo else "model"}, handle)  # fmt: skip
    replace_dir(tmp, out)
    gsd = _ground_sample_distance(rec)
    return {
        **info,
        "unscaled": unscaled,
        "geo": json.loads(geo.to_json()) if geo else None,
        "similarity": sim.to_dict(),
        "gsd": gsd,
    }


def _gps_alignment(rec, reg: list, images: dict[str, ImageInfo], geo_positions: dict,  # noqa: ANN001 (pycolmap)
                   options: ReconstructOptions, warnings: list[str]) -> tuple[Similarity, LocalFrame | None, dict]:
    """The similarity to ENU from the registered cameras' GPS, its local frame (None: no scale from the GPS) and
    its record."""
    names, pos = [], []
    for im in reg:
        p = geo_positions.get(im.name)
        if p is None and im.name in images and images[im.name].has_gps and images[im.name].alt is not None:
            p = (images[im.name].lat, images[im.name].lon, images[im.name].alt)
        if p is not None and p[2] is not None:
            names.append(im.name)
            pos.append(p)
    sim, info = Similarity.identity(), {"source": "none"}
    if len(pos) < 3:
        if options.gcp is None:
            warnings.append(f"only {len(pos)} registered image(s) have GPS: the reconstruction is not metric")
        return sim, None, info
    tau, time_order = capture_order(names, [images[n].time if n in images else None for n in names])
    pos_a = np.array(pos, np.float64)
    frame: LocalFrame | None = LocalFrame.around(pos_a[:, 0], pos_a[:, 1], pos_a[:, 2])
    enu = frame.enu_from_geodetic(pos_a[:, 0], pos_a[:, 1], pos_a[:, 2])
    by = {im.name: im for im in reg}
    C = np.array([by[n].projection_center() for n in names])
    spread = float(np.linalg.norm(enu - enu.mean(0), axis=1).max())
    if spread < 3 * options.gps_threshold / 5:
        warnings.append(f"GPS positions spread over only {spread:.1f} m: too little for a scale; unscaled")
        return sim, None, info
    # The vertical from the photos, the rest from the horizontal GPS (see georef_fit); a 3D fit to the
    # GPS only where the photos give no vertical (no nadir group and no ground plane).
    fit = fit_gps(C, np.array([by[n].viewing_direction() for n in names]), enu, tau, options.gps_threshold,
                  np.array([pt.xyz for pt in rec.points3D.values()]).reshape(-1, 3), seed=options.seed)  # fmt: skip
    if fit is not None:
        info, fit_warnings = fit_info(fit, names, time_order, options.gps_threshold)
        info["source"] = "geo.txt" if geo_positions else "exif"
        warnings.extend(fit_warnings)
        return fit.similarity, frame, info
    if is_collinear(enu):
        dirs = np.array([by[n].viewing_direction() for n in names])
        sim = _nadir_fix(C, enu, dirs)
        inliers = np.ones(len(names), bool)
        warnings.append("GPS positions lie on one line: the roll about it assumes nadir views")
    else:
        sim, inliers = ransac_similarity(C, enu, options.gps_threshold, seed=options.seed)
        warnings.append("the photos give no vertical (no group of nadir photos, no ground plane): levelled "
                        "by the GPS altitudes")  # fmt: skip
    res = np.linalg.norm(sim.apply(C) - enu, axis=1)
    rejected_gps = [n for n, ok in zip(names, inliers, strict=True) if not ok]
    if rejected_gps:
        warnings.append(f"GPS of {len(rejected_gps)} image(s) disagrees with the reconstruction by more "
                        f"than {options.gps_threshold:g} m: {', '.join(rejected_gps[:5])}")  # fmt: skip
    info = {
        "source": "geo.txt" if geo_positions else "exif",
        "images_with_gps": len(names),
        "inliers": int(inliers.sum()),
        "rms_m": round(float(np.sqrt(np.mean(res[inliers] ** 2))), 4),
        "max_m": round(float(res[inliers].max()), 4),
        "scale_sigma": _rounded(scale_sigma(enu[inliers], res[inliers])),
        "residuals_m": {n: round(float(r), 4) for n, r in zip(names, res, strict=True)},
        "gps_outliers": rejected_gps,
        "fit": "3d similarity to GPS", "level_from": "gps altitude",
    }  # fmt: skip
    info["untrusted_reason"] = trust(len(names), info["inliers"], info["scale_sigma"])
    info["trusted"] = info["untrusted_reason"] is None
    if info["untrusted_reason"]:
        warnings.append(untrusted_warning(info["untrusted_reason"]))
    return sim, frame, info


def _ground_sample_distance(rec) -> dict:  # noqa: ANN001
    """Median over images of (median depth of the sparse points it sees) / focal length: model units per pixel."""
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    per_image = []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        pts = [xyz[p.point3D_id] for p in im.points2D if p.has_point3D()]
        if len(pts) < 10:
            continue
        m = np.asarray(im.cam_from_world().matrix(), np.float64)
        z = np.array(pts) @ m[2, :3] + m[2, 3]
        cam = rec.cameras[im.camera_id]
        per_image.append((float(np.median(z[z > 0])) / float(cam.mean_focal_length()), max(cam.width, cam.height)))
    if not per_image:
        return {"per_pixel": None, "image_size": None}
    a = np.array(per_image)
    return {"per_pixel": float(np.median(a[:, 0])), "image_size": int(a[:, 1].max())}


__all__ = ["check_scale_from", "georeference"]
