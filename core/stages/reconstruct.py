"""Drone images to a metric, georeferenced, dense point cloud (the digital twin's geometry).

Steps, each written atomically into WORKDIR and skipped on a rerun when its inputs (image
checksums, options, the step before) are unchanged (pipeline/provenance.py; records in
WORKDIR/.stages/), so an interrupted run resumes where it stopped:

    features   SIFT with pycolmap                       WORKDIR/database.db            stages/sfm.py
    matches    exhaustive, spatial (GPS) or sequential  WORKDIR/database.db            stages/sfm.py
    mapping    incremental or global SfM                WORKDIR/sfm/                   stages/sfm.py
    georef     similarity to local ENU metres           WORKDIR/sparse/                stages/georeference.py
    undistort  pinhole images at the dense size         WORKDIR/dense/images, sparse/  stages/dense.py
    stereo     depth and normal maps                    WORKDIR/dense/stereo/          stages/dense.py, mvs.py
    fusion     pycolmap's, in tiles where it must       WORKDIR/dense/fused.ply        stages/fusion.py

A new georeference of the same SfM model moves the dense workspace into it instead of running
stereo and fusion again (stages/dense.py says how, and how close that is to a fresh run).

WORKDIR/reconstruction.json is rewritten after every step with the options, versions, per-step
time and peak memory (of this process and the workers it starts), the registered images and the
rejected ones with why.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.georef import Similarity, read_gcp_file, read_geo_txt
from ..geo.georef_fit import untrusted_warning
from ..io.atomic import atomic_write
from ..io.images import ImageInfo, Rejected, camera_groups, scan_images
from ..io.plyio import GeoOrigin
from ..pipeline.provenance import FolderRecords, Steps, chain_key, digest, file_digest
from ..pipeline.runwatch import MemoryWatch
from ..pipeline.workdir import WorkDir
from ..stages import density
from ..stages.dense import (
    choose_dense_size,
    kept_dense_size,
    reframe_model,
    reframe_stereo,
    resolve_dense,
    stereo,
    undistort,
)
from ..stages.fusion import fuse
from ..stages.georeference import check_scale_from, georeference
from ..stages.mvs import MvsOptions
from ..stages.sfm import (
    MAPPER_INIT_MIN_INLIERS,
    extract_features,
    focal_prior,
    focal_prior_source,
    map_model,
    match_features,
    quiet_pycolmap,
    resolve_matcher,
)

MATCHERS = ("auto", "exhaustive", "spatial", "sequential")
MAPPERS = ("incremental", "global")
DENSE_MODES = ("auto", "cpu", "cuda", "off")
MIN_IMAGES = 3


@dataclass(frozen=True)
class ReconstructOptions:
    max_image_size: int = 1600  # SfM: SIFT runs on images no larger than this (longest side, px)
    max_features: int = 2048  # SIFT keypoints before orientations (about 1.6x that are kept); see README
    camera_model: str = "RADIAL"
    refine_focal: bool | None = None  # None: only when EXIF gives no focal length (see focal_prior)
    matcher: str = "auto"
    mapper: str = "incremental"
    dense: str = "auto"
    dense_size: int | None = None  # longest side of the dense images; None: from the ground sample distance
    target_grid: float = 0.05  # m; the dense GSD aims at half of it (so every grid cell gets several points)
    geo: str | None = None  # ODM geo.txt; overrides EXIF GPS
    gcp: str | None = None  # ODM gcp_list.txt; overrides GPS for the alignment
    scale_from: tuple[float, ...] | None = None  # x1 y1 z1 x2 y2 z2 distance, in the unscaled output frame
    gps_threshold: float = 5.0  # m: RANSAC inlier distance between camera centre and GPS position
    gcp_threshold: float = 1.0  # m: same for control points
    strict_georef: bool = False  # refuse a GPS georeference that cannot be trusted (see georef_fit.trust)
    # The CRS the later stages' outputs use (measure's easting and northing, export, risk's GeoTIFF), carried
    # in the cloud's metadata; the cloud itself stays in local metres. None: the site's UTM zone.
    output_crs: str | None = None
    allow_mixed_cameras: bool = False
    fusion_min_pixels: int = 2
    fusion_max_reproj_error: float = 2.0
    fusion_max_depth_error: float = 0.01
    fusion_max_normal_error: float = 30.0
    fusion_memory_gb: float | None = None  # fusion in tiles beyond this; None: FUSION_MEMORY_SHARE of the machine's
    seed: int = 0
    workers: int = 0  # stereo processes; 0: one per core. The maps do not depend on it.
    mvs: MvsOptions = field(default_factory=MvsOptions)

    def validate(self) -> None:
        if self.output_crs is not None:
            from .export import parse_output_crs

            parse_output_crs(self.output_crs)  # before the first photo is read
        if self.matcher not in MATCHERS:
            raise InputError(f"matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if self.mapper not in MAPPERS:
            raise InputError(f"mapper must be one of {', '.join(MAPPERS)}, got {self.mapper!r}")
        if self.dense not in DENSE_MODES:
            raise InputError(f"dense must be one of {', '.join(DENSE_MODES)}, got {self.dense!r}")
        if self.max_image_size < 200:
            raise InputError(f"max image size must be at least 200 px, got {self.max_image_size}")
        if self.dense_size is not None and self.dense_size < 100:
            raise InputError(f"dense size must be at least 100 px, got {self.dense_size}")
        if self.workers < 0:
            raise InputError(f"workers must be 0 (one per core) or more, got {self.workers}")
        if self.max_features < 100:
            raise InputError(f"max features must be at least 100 per image, got {self.max_features}")
        if not (0 < self.target_grid < 10 and math.isfinite(self.target_grid)):
            raise InputError(f"target grid must be a positive number of metres (under 10), got {self.target_grid}")
        if self.fusion_memory_gb is not None and not (0 < self.fusion_memory_gb < 1e6):
            raise InputError(f"fusion memory must be a positive number of GB, got {self.fusion_memory_gb}")
        if self.scale_from is not None:
            check_scale_from(self.scale_from)
        if self.mvs.max_sources < 1 or self.mvs.min_consistent < 1 or self.mvs.edge_sources < 0:
            raise InputError("--mvs-sources and --mvs-agree must be 1 or more and --mvs-edge-sources 0 or more, "
                             f"got {self.mvs.max_sources}, {self.mvs.min_consistent} and "
                             f"{self.mvs.edge_sources}")  # fmt: skip

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mvs"] = self.mvs.to_dict()
        return d


def with_options(options: ReconstructOptions, **changes: object) -> ReconstructOptions:
    """A copy with some fields changed (MVS ones under `mvs_<name>`)."""
    mvs = {k[4:]: v for k, v in changes.items() if k.startswith("mvs_")}
    rest = {k: v for k, v in changes.items() if not k.startswith("mvs_")}
    return replace(options, mvs=replace(options.mvs, **mvs), **rest)


@dataclass
class ReconstructionResult:
    workdir: Path
    report: dict
    registered: list[str]
    rejected: dict[str, str]
    unscaled: bool
    geo: GeoOrigin | None
    fused: Path | None
    warnings: list[str]


def versions() -> dict:
    """The versions of what made a reconstruction, for its record."""
    import cv2
    import pycolmap

    from .. import __version__

    return {
        "debris_twin": __version__, "pycolmap": pycolmap.__version__,
        "colmap": getattr(pycolmap, "COLMAP_version", None),
        "opencv": cv2.__version__, "numpy": np.__version__, "pycolmap_cuda": bool(pycolmap.has_cuda),
    }  # fmt: skip


# --- Steps: the rerun rule of pipeline/provenance, with times, memory and a progress bar ----------


class Stages:
    """reconstruct's steps, each run once per set of inputs (pipeline/provenance.py, records in WORKDIR/.stages/);
    each one's time and peak memory go into the report, and it is one step of the progress bar."""

    def __init__(self, workdir: Path, report: dict, on_change: Callable[[], None], progress: bool = False,
                 total: int = 7) -> None:  # fmt: skip
        from tqdm import tqdm

        self.report = report
        self.on_change = on_change
        self.steps = Steps(FolderRecords(WorkDir(workdir).step_records))
        # One bar over the steps (pycolmap's own steps report no progress of their own).
        self.bar = tqdm(total=total, desc="reconstruct", unit="stage", disable=None if progress else True)

    def close(self) -> None:
        self.bar.close()

    def last_result(self, name: str) -> dict:
        """The result of the last finished run of step `name`, whatever its inputs were ({} if none)."""
        return dict(self.steps.last(name).get("result", {}))

    def is_current(self, name: str, key: dict) -> bool:
        """Whether step `name` last finished with `key` (its outputs may since have been removed)."""
        return self.steps.current(name, digest(key)) is not None

    def run(self, name: str, key: dict, outputs: list[Path], fn: Callable[[], dict]) -> tuple[str, dict]:
        """Run `fn` unless step `name` is current with `key`; returns (the key later steps chain on, its result).

        The returned key also names the run that made the outputs (provenance.chain_key). A step run again
        with the same inputs (its record lost, or an output removed) makes new outputs, and everything after
        it must run again: undistorting again replaces `dense/` with empty `stereo/` folders, and a stereo
        step that went by its inputs alone would be skipped and leave fusion nothing to fuse.
        """
        self.bar.set_postfix_str(name)
        self.bar.update(0)

        def timed() -> dict:
            start = time.perf_counter()
            with MemoryWatch(interval=0.1) as watch:  # inside run's watch of the whole stage, if any
                result = fn()
            timing = {"seconds": round(time.perf_counter() - start, 2),
                      "peak_rss_mb": round((watch.stage_peak or 0.0) / 2**20, 1)}  # fmt: skip
            return {"timing": timing, "result": result}

        record, ran = self.steps.run(name, digest(key), outputs, timed)
        self.report["stages"][name] = {**record.get("timing", {}), "skipped": not ran}
        self.on_change()
        self.bar.update(1)
        return chain_key(record), record.get("result", {})


def _input_digest(path: str | os.PathLike[str] | None) -> str | None:
    """The content digest of an optional input file (geo.txt, gcp_list.txt) for a step's key."""
    if path is None:
        return None
    if not Path(path).is_file():
        raise InputError(f"{path}: no such file")
    return file_digest(path)


# --- The reconstruction, step by step -------------------------------------------------------------


@dataclass
class _Run:
    """What the steps of one reconstruction share."""

    image_dir: Path
    work: WorkDir
    options: ReconstructOptions
    images: list[ImageInfo]
    rejected_scan: list[Rejected]
    mixed: bool  # images of several cameras
    geo_positions: dict[str, tuple[float, float, float | None]]
    warnings: list[str]
    report: dict = field(default_factory=dict)

    def save(self) -> None:
        with atomic_write(self.work.reconstruction, "w") as handle:
            json.dump(self.report, handle, indent=1, default=str)


def _survey(image_dir: Path, workdir: Path, options: ReconstructOptions, progress: bool) -> _Run:
    """The usable images and the positions given for them; refusals of a survey no reconstruction can come of."""
    geo_positions: dict[str, tuple[float, float, float | None]] = {}
    if options.geo:
        geo_positions = {k: (p.lat, p.lon, p.alt) for k, p in read_geo_txt(options.geo).items()}
    if options.gcp:
        read_gcp_file(options.gcp)  # a malformed file fails now, not after SfM
    images, rejected_scan = scan_images(image_dir, progress=progress)
    if len(images) < MIN_IMAGES:
        listing = "; ".join(f"{r.name}: {r.reason}" for r in rejected_scan[:5])
        raise InputError(f"{image_dir}: {len(images)} usable image(s), at least {MIN_IMAGES} needed"
                         + (f" ({len(rejected_scan)} rejected: {listing})" if rejected_scan else ""))  # fmt: skip
    groups = camera_groups(images)
    if len(groups) > 1 and not options.allow_mixed_cameras:
        listing = ", ".join(f"{n} x {label}" for label, n in groups)
        raise InputError(f"{image_dir}: images from {len(groups)} different cameras ({listing}); "
                         "fly one camera per survey, or pass --allow-mixed-cameras to calibrate each "
                         "separately")  # fmt: skip
    warnings: list[str] = []
    if geo_positions:
        missing = [im.name for im in images if im.name not in geo_positions]
        if missing:
            warnings.append(f"{options.geo}: no position for {len(missing)} image(s), e.g. {missing[0]}")
    return _Run(image_dir, WorkDir(workdir), options, images, rejected_scan, len(groups) > 1, geo_positions, warnings)


def _structure(run: _Run, stages: Stages) -> tuple[str, list[str]]:
    """features, matches and mapping; (the key later steps chain on, the registered images)."""
    options, images, db = run.options, run.images, run.work.database
    by_name = {im.name: im for im in images}
    prior_pos = {k: v for k, v in run.geo_positions.items() if v[2] is not None and k in by_name}
    focal, focal_source = (None, "COLMAP default (mixed cameras)") if run.mixed else focal_prior_source(images)
    refine_focal = focal is None if options.refine_focal is None else options.refine_focal
    run.report["camera"] = {"focal_prior_px": focal, "focal_source": focal_source, "refine_focal": refine_focal}
    if focal is None:
        run.warnings.append("no EXIF 35 mm focal length or focal plane resolution: the focal length is "
                            "self-calibrated, which over flat ground seen straight down leaves the vertical scale "
                            "uncertain (use GCPs or oblique views)")  # fmt: skip
    k_feat, feat = stages.run(
        "features",
        {"images": [(im.name, im.digest) for im in images], "size": options.max_image_size,
         "features": options.max_features, "camera": options.camera_model, "priors": prior_pos,
         "mixed": run.mixed, "focal": focal},
        [db],
        lambda: extract_features(db, run.image_dir, images, options, prior_pos, run.mixed, focal),
    )  # fmt: skip
    matcher = resolve_matcher(options, len(images), int(feat.get("pose_priors", 0)))
    k_match, match = stages.run("matches", {"up": k_feat, "matcher": matcher, "seed": options.seed}, [db],
                                lambda: match_features(db, matcher, len(images), options.seed))  # fmt: skip
    if match["verified_pairs"] == 0:
        raise InputError(f"{run.image_dir}: the {len(images)} images do not overlap: no pair has enough verified "
                         "feature matches (is this one survey?)")  # fmt: skip
    sfm = run.work.sfm
    k_map, mapping = stages.run(
        "mapping", {"up": k_match, "mapper": options.mapper, "seed": options.seed, "refine_focal": refine_focal},
        [sfm], lambda: map_model(db, run.image_dir, sfm, options.mapper, options.seed, refine_focal),
    )  # fmt: skip
    registered = list(mapping.get("registered", []))
    rejected = {r.name: r.reason for r in run.rejected_scan} | _not_registered(images, registered, feat, match,
                                                                               mapping)  # fmt: skip
    run.report["registered"] = registered
    run.report["rejected"] = dict(sorted(rejected.items()))
    run.report["sfm"] = {k: v for k, v in mapping.items() if k not in ("registered", "other_models")}
    run.save()
    if not registered:
        why = ""
        best, needed = match.get("best_pair_inliers"), MAPPER_INIT_MIN_INLIERS
        if best is not None and best < needed:
            # The mapper starts from one well-matched pair; say how far the best one is from it.
            why = (f"; the best-matched pair of photos shares only {best} verified matches, under the {needed} "
                   "COLMAP's mapper starts from: the photos overlap too little or show too little texture "
                   "(water, grass); more overlap, or larger photos, give more")  # fmt: skip
        raise InputError(f"{run.image_dir}: nothing registered: 0 of {len(images)} usable images "
                         f"({len(run.rejected_scan)} unreadable, {match['verified_pairs']} verified pairs){why}")
    return k_map, registered


def _not_registered(images: list[ImageInfo], registered: list[str], feat: dict, match: dict,
                    mapping: dict) -> dict[str, str]:  # fmt: skip
    """Why each usable image that the mapper left out is not in the model."""
    rejected = {}
    for im in images:
        if im.name in registered:
            continue
        n_kp = feat["keypoints"].get(im.name, 0)
        n_pairs = match["pairs_per_image"].get(im.name, 0)
        if n_kp < 20:
            rejected[im.name] = f"only {n_kp} features (blank, blurred or overexposed?)"
        elif n_pairs == 0:
            rejected[im.name] = "no verified matches with any other image (no overlap)"
        elif im.name in mapping.get("other_models", {}):
            rejected[im.name] = (f"registered only in a separate model {mapping['other_models'][im.name]} "
                                 "that does not overlap the main one")  # fmt: skip
        else:
            rejected[im.name] = f"matched {n_pairs} image(s) but the mapper could not register it"
    return rejected


def _georef(run: _Run, stages: Stages, k_map: str, registered: list[str]) -> dict:
    """The georef step; its record, also in the report."""
    options, sparse = run.options, run.work.sparse
    by_name = {im.name: im for im in run.images}
    georef_key = {"up": k_map, "geo": _input_digest(options.geo), "gcp": _input_digest(options.gcp),
                  "gps": {n: (by_name[n].lat, by_name[n].lon, by_name[n].alt) for n in registered},
                  "scale_from": options.scale_from, "thr": (options.gps_threshold, options.gcp_threshold),
                  "times": {n: by_name[n].time for n in registered}, "fit": 2}  # 2: level from the photos
    georef_warnings: list[str] = []
    _, georef = stages.run("georef", georef_key, [sparse],
                           lambda: {**georeference(run.work.sfm, sparse, by_name, run.geo_positions, options,
                                                   georef_warnings), "warnings": georef_warnings})  # fmt: skip
    run.warnings.extend(georef.get("warnings", []))
    run.report["georef"] = {k: v for k, v in georef.items() if k != "warnings"}
    run.report["unscaled"] = bool(georef["unscaled"])
    # When the survey was flown, for the report, also once the photos have moved (EXIF, camera clock).
    times = sorted(t for t in (by_name[n].time for n in registered) if t)
    run.report["capture_times"] = {"first": times[0], "last": times[-1]} if times else None
    run.save()
    if options.strict_georef and georef.get("untrusted_reason"):
        raise InputError(f"{untrusted_warning(georef['untrusted_reason'])} (refused: --strict-georef)")
    return georef


def _dense(run: _Run, stages: Stages, dense_mode: str, k_map: str, georef: dict, registered: list[str],
           geo: GeoOrigin | None, progress: bool) -> Path:  # fmt: skip
    """undistort, stereo and fusion; the fused cloud."""
    options, report, dense = run.options, run.report, run.work.dense
    unscaled = bool(georef["unscaled"])
    frame = Similarity.from_dict(georef["similarity"])
    chosen, size_record = density.dense_size(options.dense_size, georef.get("gsd", {}), unscaled,
                                             options.target_grid, options.max_image_size)  # fmt: skip
    size = kept_dense_size(chosen, options, stages.last_result("undistort"), k_map)
    # Undistortion and stereo depend on the SfM model, not on its georeference: the workspace moves
    # into a new one (DenseWorkspace.FRAME), and a model it cannot move (no record of its frame) is made again.
    und_key = {"up": k_map, "size": size, "frames": 1}  # (workspaces from before frames were recorded: redone)
    if stages.is_current("undistort", und_key) and not reframe_model(dense.sparse, frame):
        shutil.rmtree(dense.sparse, ignore_errors=True)
    k_und, und = stages.run("undistort", und_key, [dense.sparse, dense.images],
                            lambda: undistort(run.work.sparse, run.image_dir, dense.root, size, frame, k_map))
    report["dense"] = {"size": und["camera"], "mode": dense_mode, "size_chosen": density.kept(size_record, size)}
    stereo_key = {"up": k_und, "mode": dense_mode, "mvs": options.mvs.to_dict() if dense_mode == "cpu" else None}
    reframe_stereo(dense.stereo, digest(stereo_key), frame)
    k_st, stereo_result = stages.run("stereo", stereo_key, [dense.depth_maps],
                                     lambda: stereo(dense.root, dense_mode, options, digest(stereo_key), frame,
                                                    progress))  # fmt: skip
    report["dense"]["stereo"] = {k: v for k, v in stereo_result.items() if k != "views"}
    # The scale's sigma travels with the cloud so that measure can state each volume's error in full.
    meta = {"stage": "reconstruct", "unscaled": unscaled, "georef": georef.get("source"),
            "registered": len(registered), "scale_sigma": georef.get("scale_sigma")}  # fmt: skip
    if options.output_crs is not None:
        meta["output_crs"] = options.output_crs
    fusion_opts = [options.fusion_min_pixels, options.fusion_max_reproj_error, options.fusion_max_depth_error,
                   options.fusion_max_normal_error]  # fmt: skip
    fused_from = digest({"up": k_st, "opts": fusion_opts})
    fusion_key = {"up": k_st, "geo": georef.get("geo"), "meta": meta, "frame": georef["similarity"],
                  "opts": fusion_opts}  # fmt: skip
    _, fused = stages.run("fusion", fusion_key, [dense.fused],
                          lambda: fuse(dense.root, options, geo, meta, frame, fused_from, progress))  # fmt: skip
    report["dense"]["points"] = fused["points"]
    report["dense"]["fusion_tiles"] = fused.get("tiles", 1)
    report["dense"]["fusion_dropped_share"] = fused.get("dropped_share", 0.0)
    if fused.get("largest_tile_gb", 0) > fused.get("memory_budget_gb", math.inf):
        run.warnings.append(f"fusion needs about {fused['largest_tile_gb']:g} GB even in {fused['tiles']} tile(s), "
                            f"over the {fused['memory_budget_gb']:g} GB allowed: its views overlap too much to "
                            "split further")  # fmt: skip
    run.save()
    return dense.fused


def reconstruct(images_dir: str | os.PathLike[str], workdir: str | os.PathLike[str],
                options: ReconstructOptions | None = None, progress: bool = False,
                verbose: bool = False) -> ReconstructionResult:  # fmt: skip
    """Run (or resume) the whole reconstruction; see the module docstring for the steps and files."""
    options = options or ReconstructOptions()
    options.validate()
    image_dir = Path(images_dir)
    dense_mode = resolve_dense(options.dense)
    quiet_pycolmap(verbose)
    run = _survey(image_dir, Path(workdir), options, progress)
    run.work.root.mkdir(parents=True, exist_ok=True)
    run.report = {
        "images_dir": str(image_dir.resolve()),
        "options": options.to_dict(),
        "versions": versions(),
        "images": {"found": len(run.images) + len(run.rejected_scan), "usable": len(run.images)},
        "stages": {},
        "warnings": run.warnings,
    }
    stages = Stages(run.work.root, run.report, run.save, progress=progress, total=7 if dense_mode != "off" else 4)
    try:
        k_map, registered = _structure(run, stages)
        georef = _georef(run, stages, k_map, registered)
        unscaled = bool(georef["unscaled"])
        geo = GeoOrigin.from_json(json.dumps(georef["geo"]), str(run.work.sparse)) if georef.get("geo") else None
        result = ReconstructionResult(run.work.root, run.report, registered, dict(run.report["rejected"]), unscaled,
                                      geo, None, run.warnings)  # fmt: skip
        if dense_mode == "off":
            return result
        if len(registered) < 2:
            raise InputError(
                f"{image_dir}: dense reconstruction needs 2 or more registered images, got {len(registered)}"
            )
        result.fused = _dense(run, stages, dense_mode, k_map, georef, registered, geo, progress)
        return result
    finally:
        stages.close()


def summary(result: ReconstructionResult) -> list[str]:
    """What `debris-twin reconstruct` says of a reconstruction (its warnings aside): what registered, the
    georeference, each step's time and memory, and the files written."""
    report, lines = result.report, []
    lines.append(f"registered {len(result.registered)} of {report['images']['found']} images; rejected "
                 f"{len(result.rejected)}")  # fmt: skip
    lines += [f"  rejected {name}: {why}" for name, why in result.rejected.items()]
    g = report.get("georef", {})
    if result.unscaled:
        lines.append("not metric: no GPS or control points (measure and risk will refuse it; see --scale-from)")
    elif g.get("source") in ("exif", "geo.txt", "gcp"):
        origin = result.geo.to_json() if result.geo else "none"
        lines.append(f"georeferenced from {g['source']}: rms {g.get('rms_m', float('nan')):.2f} m; origin {origin}")
        if g.get("horizontal_rms_m") is not None:
            sigma = g.get("scale_sigma")
            lines.append(f"  {g['cameras_used']} of {g['images_with_gps']} cameras fitted, {g['inliers']} within "
                         f"{report['options']['gps_threshold']:g} m; level from {g['level_from']}; residuals "
                         f"{g['horizontal_rms_m']:.2f} m horizontal, "
                         + (f"{g['vertical_rms_m']:.2f} m vertical" if g.get("vertical_rms_m") is not None
                            else "no heights")
                         + f"; altitude drift {g['altitude_drift_m']:+.1f} m ({g['time_order']} order); scale "
                         + (f"+/- {100 * sigma:.1f} %" if sigma is not None else "sigma unknown"))  # fmt: skip
    for name, st in report["stages"].items():
        lines.append(f"  {name:<10} {st.get('seconds', 0):8.1f} s  {st.get('peak_rss_mb', 0):7.0f} MB"
                     + ("  (unchanged, skipped)" if st.get("skipped") else ""))  # fmt: skip
    if result.fused is not None:
        lines.append(f"wrote {result.fused} ({report['dense']['points']} points)")
    lines.append(f"wrote {WorkDir(result.workdir).reconstruction}")
    return lines


__all__ = ["DENSE_MODES", "MAPPERS", "MATCHERS", "ReconstructOptions", "ReconstructionResult", "Rejected", "Stages",
           "check_scale_from", "choose_dense_size", "focal_prior", "focal_prior_source", "kept_dense_size",
           "reconstruct", "summary", "versions", "with_options"]
