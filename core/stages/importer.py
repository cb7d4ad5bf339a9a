"""`import-reconstruction`: bring a COLMAP model (and its dense cloud) from another tool into WORKDIR.

What it writes is what `reconstruct` writes, so the next stages cannot tell the difference:
WORKDIR/sparse/ (binary COLMAP model, + geo_origin.json), WORKDIR/dense/fused.ply (x y z double,
red green blue uchar when the input has colour, geographic origin) and WORKDIR/reconstruction.json.

The frame, in order of precedence:
1. `--gcp`, `--geo`, or `--images` whose EXIF has GPS: the model (and cloud, in the model's frame, as
   COLMAP's fused.ply is) is aligned to local ENU metres like a fresh reconstruction;
2. `--epsg N`, or a LAS/LAZ cloud that names its CRS: model and cloud are already in that projected
   CRS (an OpenDroneMap or Metashape export); they are shifted by a round offset, kept in the origin;
3. a PLY cloud with a debris_twin_geo origin: kept as it is;
4. nothing: the result is marked unscaled, unless `--scale-from` gives a distance.
In every case the cloud must lie on the model's sparse points (`check_cloud_on_model`): one in another
frame stops the import with a message, instead of being labelled through cameras that do not see it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.georef import Similarity
from ..io.atomic import atomic_write
from ..io.plyio import GeoOrigin, PointCloud, make_points, read_ply, write_ply
from ..pipeline.workdir import DenseWorkspace, WorkDir
from ..stages.folders import fresh_dir, replace_dir
from ..stages.georeference import check_scale_from, georeference
from ..stages.reconstruct import ReconstructOptions, versions
from ..stages.sfm import quiet_pycolmap


def find_model_dir(path: Path) -> Path:
    """The folder holding cameras/images files: `path` itself or its only model subfolder (sparse/0)."""
    if not path.is_dir():
        raise InputError(f"{path}: no such COLMAP model directory")

    def is_model(p: Path) -> bool:
        return all((p / f"{n}.bin").is_file() or (p / f"{n}.txt").is_file() for n in ("cameras", "images"))

    if is_model(path):
        return path
    subs = [p for p in sorted(path.iterdir()) if p.is_dir() and is_model(p)]
    if len(subs) == 1:
        return subs[0]
    if len(subs) > 1:
        raise InputError(f"{path}: holds {len(subs)} models ({', '.join(p.name for p in subs)}); give one of them")
    raise InputError(f"{path}: not a COLMAP model (cameras.bin/.txt and images.bin/.txt are missing)")


def _read_cloud(path: Path, epsg: int | None) -> PointCloud:
    cloud = _read_any_cloud(path, epsg)
    bad = ~np.isfinite(cloud.xyz).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} points have non-finite coordinates (first at index "
                         f"{int(np.argmax(bad))}); remove them before importing")  # fmt: skip
    return cloud


def _read_any_cloud(path: Path, epsg: int | None) -> PointCloud:
    if path.suffix.lower() in (".las", ".laz"):
        from ..io.lasio import las_to_cloud

        return las_to_cloud(path, epsg)
    if path.suffix.lower() != ".ply":
        raise InputError(f"{path}: the dense cloud must be .ply, .las or .laz")
    cloud = read_ply(path)
    p = cloud.points
    fields = {c: np.asarray(p[c]) for c in ("red", "green", "blue") if c in cloud.names}
    if fields and any(a.dtype != np.uint8 for a in fields.values()):
        top = max(int(a.max()) for a in fields.values()) if len(p) else 0
        fields = {c: (a.astype(np.float64) / (257.0 if top > 255 else 1.0)).clip(0, 255).astype(np.uint8)
                  for c, a in fields.items()}  # fmt: skip
    return PointCloud(make_points(cloud.xyz, **fields), cloud.geo, dict(cloud.meta))


# The model's sparse points must lie on the cloud. On the demo they are a median 3.2 cm from our own
# cloud, 0.9 of its point spacing; more than this many spacings (or this share of the model's extent,
# for the noise of a large model's points) means the two are in different frames.
MAX_SPARSE_OFF_SPACINGS = 5.0
MAX_SPARSE_OFF_EXTENT = 0.001
# A flat site's ground hides a shift, turn or scale within its plane from the distances, not from the
# colours: the grey levels of the model's points against those of the cloud's nearest points correlate
# 0.94 on the demo in place, 0.88 shifted 10 cm, 0.73 at 20 cm, 0.54 at 50 cm, 0.69 turned 2 deg, 0.79
# scaled 1.02, 0.61 scaled 1.05.
MIN_COLOUR_CORRELATION = 0.75
MIN_SHARE_OVER_CLOUD = 0.05  # of the model's points over the cloud in plan, or it is elsewhere


def check_cloud_on_model(rec, cloud_xyz: np.ndarray, where: Path,  # noqa: ANN001 (pycolmap)
                         cloud_grey: np.ndarray | None = None) -> None:  # fmt: skip
    """One-line InputError when the cloud does not lie where the model's sparse points are.

    The stages after this one see the cloud through the model's cameras, so a cloud in another frame
    (an OpenDroneMap LAZ in UTM beside a model in its local frame) would be labelled wrongly without a
    word. Models without 3D points cannot be checked.
    """
    from scipy.spatial import cKDTree

    from ..stages.project import point_spacing

    points = list(rec.points3D.values())
    if len(points) < 10:
        return
    if len(points) > 20000:
        points = [points[i] for i in np.random.default_rng(0).choice(len(points), 20000, replace=False)]
    sparse = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    lo, hi = np.percentile(sparse, [5, 95], axis=0)
    extent = float(np.linalg.norm(hi - lo))
    # Only the model's points over the cloud count: a cloud cropped to the jobsite is in the model's
    # frame all the same. Over it means in a plan cell (2 % of the model's extent) the cloud occupies.
    cell = max(0.02 * extent, 1e-9)
    cloud_cells = np.floor(cloud_xyz[:, :2] / cell).astype(np.int64)
    sparse_cells = np.floor(sparse[:, :2] / cell).astype(np.int64)
    low = np.minimum(cloud_cells.min(axis=0), sparse_cells.min(axis=0))
    rows = int(max(cloud_cells[:, 1].max(), sparse_cells[:, 1].max()) - low[1]) + 1

    def key(cells: np.ndarray) -> np.ndarray:  # one integer per plan cell
        return (cells[:, 0] - low[0]) * rows + (cells[:, 1] - low[1])

    over = np.isin(key(sparse_cells), key(cloud_cells))
    if over.sum() < max(10, MIN_SHARE_OVER_CLOUD * len(sparse)):
        raise InputError(f"{where}: the cloud is not where the model is: {int(over.sum())} of the model's "
                         f"{len(sparse)} points lie over it in plan; it is in another frame, or cropped to a "
                         "small part of the model (--trust-cloud-frame if you know it is in the model's "
                         "frame)")  # fmt: skip
    points = [p for p, keep in zip(points, over, strict=True) if keep]
    sparse = sparse[over]
    tree = cKDTree(cloud_xyz)
    distance, nearest = tree.query(sparse, workers=-1)
    off = float(np.median(distance))
    spacing = point_spacing(cloud_xyz, tree=tree)
    allowed = max(MAX_SPARSE_OFF_SPACINGS * spacing, MAX_SPARSE_OFF_EXTENT * extent)
    if off > allowed:
        raise InputError(f"{where}: the cloud is not in the model's frame: the model's sparse points lie a median "
                         f"{off:.3g} units from it, against {allowed:.3g} for a cloud in that frame ({spacing:.3g} "
                         "between its points); export the cloud in the model's coordinates (as COLMAP's "
                         f"{DenseWorkspace.FUSED} is), or model and cloud in one projected CRS (then --epsg N); "
                         "--trust-cloud-frame to skip this check")  # fmt: skip
    if cloud_grey is None:
        return
    near = distance <= allowed  # where the two meet: a cloud cropped smaller than the model says nothing beyond
    ours = np.array([p.color for p in points], dtype=np.float64).mean(axis=1)[near]
    theirs = np.asarray(cloud_grey, dtype=np.float64)[nearest[near]]
    if near.sum() < 50 or ours.std() == 0 or theirs.std() == 0:
        return  # no colour to compare (a grey cloud, a model without point colours)
    correlation = float(np.corrcoef(ours, theirs)[0, 1])
    if correlation < MIN_COLOUR_CORRELATION:
        raise InputError(f"{where}: the cloud does not line up with the model: the colours of the model's points "
                         f"and of the cloud's nearest points correlate {correlation:.2f} (a cloud in the model's frame "
                         f"gives about 0.9; under {MIN_COLOUR_CORRELATION} it is shifted, turned or scaled against "
                         "it); export the cloud in the model's coordinates, or both in one projected CRS (--epsg N); "
                         "--trust-cloud-frame if its colours are not the photos' (intensity, another camera)")
        # fmt: skip


def _frame_without_gps(rec, dense: PointCloud | None, epsg: int | None,  # noqa: ANN001 (pycolmap)
                       scale_from: tuple[float, ...] | None, staged_sparse: Path,
                       warnings: list[str]) -> tuple[Similarity, GeoOrigin | None, bool, dict, PointCloud | None]:
    """Without GPS or control points: the model (and cloud) kept in the frame they are in, a projected CRS
    (--epsg, or the LAS cloud's) or the cloud's own origin; else scaled by --scale-from; else unscaled. The
    model is written to `staged_sparse` in it. Returns (the similarity still to apply to the cloud, the
    origin, unscaled, the record, the cloud, shifted by the CRS's round offset where it was not yet)."""
    code = epsg if epsg is not None else (dense.geo.epsg if dense is not None and dense.geo else None)
    if code is not None:
        # Model (and a PLY cloud) are in the projected CRS; a LAS cloud was already shifted when read.
        centres = np.array([rec.images[i].projection_center() for i in rec.reg_image_ids()])
        if dense is not None and dense.geo is not None and dense.geo.offset is not None:
            offset = np.array(dense.geo.offset)
        else:
            offset = np.round(centres.mean(axis=0))
        named = dense.geo.crs_text if epsg is None and dense is not None and dense.geo is not None else None
        origin = GeoOrigin.of_crs(named or f"EPSG:{code}", tuple(float(v) for v in offset))
        # Model (and a PLY cloud) are in the CRS's own units; local coordinates are metres.
        metres, vertical = origin.units_m()
        if not math.isclose(metres, vertical, rel_tol=1e-12):
            raise InputError(f"{staged_sparse.parent}: the model is in {origin.pyproj_crs().name}, whose horizontal "
                             f"unit ({metres:g} m) and height unit ({vertical:g} m) differ: one similarity cannot "
                             "bring it to metres; export the model and cloud in a CRS of one unit")  # fmt: skip
        sim = Similarity(metres, np.eye(3), -metres * offset)
        unscaled = False
        if dense is not None and dense.geo is None:
            dense = PointCloud(dense.points, None, dense.meta)
            for axis, name in enumerate("xyz"):
                dense.points[name] = (dense.points[name] - offset[axis]) * metres
        info = {"source": origin.crs_text}
    elif dense is not None and dense.geo is not None:
        sim, origin, unscaled = Similarity.identity(), dense.geo, bool(dense.meta.get("unscaled", False))
        # The cloud keeps its placement, and with it what its maker knew of its scale.
        info = {"source": "cloud geo origin", "scale_sigma": dense.meta.get("scale_sigma")}
    elif scale_from is not None:
        s = scale_from[6] / check_scale_from(scale_from)
        sim, origin, unscaled = Similarity(s, np.eye(3), np.zeros(3)), None, False
        info = {"source": "scale_from", "scale": s}
    else:
        sim, origin, unscaled = Similarity.identity(), None, True
        info = {"source": "none"}
        warnings.append("no GPS, control points or CRS: the imported reconstruction is not metric")
    rec.transform(sim.to_pycolmap())
    fresh_dir(staged_sparse)
    rec.write_binary(str(staged_sparse))
    with atomic_write(staged_sparse / WorkDir.GEO_ORIGIN, "w") as handle:
        json.dump({"geo": json.loads(origin.to_json()) if origin else None, "unscaled": unscaled}, handle)
    if dense is not None and code is not None:
        sim = Similarity.identity()  # already shifted above
    return sim, origin, unscaled, info, dense


def import_reconstruction(
    colmap_dir: str | os.PathLike[str],
    workdir: str | os.PathLike[str],
    cloud: str | os.PathLike[str] | None = None,
    images: str | os.PathLike[str] | None = None,
    geo: str | None = None,
    gcp: str | None = None,
    epsg: int | None = None,
    scale_from: tuple[float, ...] | None = None,
    trust_cloud_frame: bool = False,
) -> dict:
    """Import a model (and cloud) into WORKDIR; returns the report written to reconstruction.json.
    `trust_cloud_frame` skips the check that the cloud lies on the model (`check_cloud_on_model`)."""

    from ..geo.georef import read_geo_txt
    from ..io.cameras import open_reconstruction
    from ..io.images import scan_images

    quiet_pycolmap(False)
    model_dir = find_model_dir(Path(colmap_dir))
    workdir = Path(workdir)
    if scale_from is not None:
        check_scale_from(scale_from)
    rec = open_reconstruction(model_dir)
    registered = sorted(im.name for im in rec.images.values() if im.has_pose)
    if not registered:
        raise InputError(f"{model_dir}: the model has no registered images (no image with a pose)")
    dense = _read_cloud(Path(cloud), epsg) if cloud is not None else None
    if dense is not None and len(dense) == 0:
        raise InputError(f"{cloud}: the cloud has no points")
    if dense is not None:
        # A LAS cloud was read around a round offset; in the file it is where the model should be too.
        in_file = dense.geo.to_crs(dense.xyz) if dense.geo and dense.geo.offset and dense.geo.crs_text else dense.xyz
        grey = (np.mean([dense.points[c].astype(np.float64) for c in ("red", "green", "blue")], axis=0)
                if all(dense.has(c) for c in ("red", "green", "blue")) else None)  # fmt: skip
        if not trust_cloud_frame:
            check_cloud_on_model(rec, in_file, Path(cloud), grey)
    infos = {}
    if images is not None:
        good, _ = scan_images(images)
        infos = {im.name: im for im in good}
    positions = {k: (p.lat, p.lon, p.alt) for k, p in read_geo_txt(geo).items()} if geo else {}
    has_gps = sum(1 for n in registered if (n in infos and infos[n].has_gps) or n in positions) >= 3
    warnings: list[str] = []
    workdir.mkdir(parents=True, exist_ok=True)
    work = WorkDir(workdir)
    # Model and cloud are written beside the old ones and put in place together at the end, so that
    # a failure on the way (a full disk while writing the cloud) leaves the previous import whole.
    staged_sparse = work.root / f".{WorkDir.SPARSE}.import"
    info: dict
    if gcp or has_gps:
        options = ReconstructOptions(geo=geo, gcp=gcp, scale_from=scale_from)
        info = georeference(model_dir, staged_sparse, infos, positions, options, warnings)
        sim = Similarity(info["similarity"]["scale"], np.array(info["similarity"]["rotation"]),
                         np.array(info["similarity"]["translation"]))  # fmt: skip
        origin = GeoOrigin(**info["geo"]) if info.get("geo") else None
        unscaled = bool(info["unscaled"])
        if dense is not None and dense.geo is not None:
            warnings.append(f"{cloud}: its own geographic origin is replaced by the new alignment")
    else:
        sim, origin, unscaled, info, dense = _frame_without_gps(rec, dense, epsg, scale_from, staged_sparse, warnings)
    n_points = None
    fused = work.fused
    staged_cloud = fused.with_name(DenseWorkspace.IMPORTED_FUSED)
    if dense is not None:
        if gcp or has_gps:
            xyz = sim.apply(in_file)  # the model's similarity, so the cloud in the model's frame as it was
        else:
            xyz = sim.apply(dense.xyz) if info.get("source") != "cloud geo origin" else dense.xyz
        fields = {c: dense.points[c] for c in ("red", "green", "blue") if dense.has(c)}
        meta = {"stage": "import-reconstruction", "unscaled": unscaled, "georef": info.get("source"),
                "scale_sigma": info.get("scale_sigma")}  # fmt: skip
        write_ply(staged_cloud, PointCloud(make_points(xyz, **fields), origin, meta))
        n_points = len(xyz)
    replace_dir(staged_sparse, work.sparse)
    if dense is not None:
        os.replace(staged_cloud, fused)
    report = {
        "imported": {"model": str(model_dir.resolve()), "cloud": str(Path(cloud).resolve()) if cloud else None},
        "versions": versions(),
        "registered": registered,
        "rejected": {},
        "georef": {**info, "geo": json.loads(origin.to_json()) if origin else None},
        "unscaled": unscaled,
        "dense": {"points": n_points},
        "warnings": warnings,
    }
    with atomic_write(work.reconstruction, "w") as handle:
        json.dump(report, handle, indent=1, default=str)
    stale = work.step_records
    if stale.exists():
        shutil.rmtree(stale)  # a later `reconstruct` in this folder must not take these files for its own
    return report


def summary(report: dict, workdir: str | os.PathLike[str]) -> list[str]:
    """What `debris-twin import-reconstruction` says of an import (its warnings aside)."""
    work = WorkDir(workdir)
    lines = [f"imported {len(report['registered'])} registered images; frame: {report['georef'].get('source')}"
             + ("; not metric" if report["unscaled"] else "")]  # fmt: skip
    if report["dense"]["points"] is not None:
        lines.append(f"wrote {work.fused} ({report['dense']['points']} points)")
    lines.append(f"wrote {work.sparse} and {work.reconstruction}")
    return lines
