"""Drone images to a metric, georeferenced, dense point cloud (the digital twin's geometry).

Stages, each written atomically into WORKDIR and skipped on a rerun when its inputs (image
checksums, options, the stage before) are unchanged, so an interrupted run resumes where it stopped:

    features   SIFT with pycolmap                       WORKDIR/database.db
    matches    exhaustive, spatial (GPS) or sequential   WORKDIR/database.db
    mapping    incremental or global SfM                 WORKDIR/sfm/          (model frame)
    georef     similarity to local ENU metres            WORKDIR/sparse/       (+ geo_origin.json)
    undistort  pinhole images at the dense size          WORKDIR/dense/images, dense/sparse
    stereo     depth and normal maps (CPU plane sweep,   WORKDIR/dense/stereo/{depth,normal}_maps/
               or COLMAP's CUDA PatchMatch)              WORKDIR/dense/depth_maps -> stereo/depth_maps
    fusion     pycolmap.stereo_fusion (in plan tiles     WORKDIR/dense/fused.ply
               when it would not fit memory)

dense/ is in the georeferenced frame, like sparse/ (depths in metres), but undistortion and stereo
depend on the SfM model alone: when only the georeference changes (control points added after a
GPS-only run, another geo.txt, --scale-from), dense/sparse, the depth maps and the fused cloud are
moved into the new frame (each records the frame it is in, FRAME_FILE or the cloud's metadata) in
seconds, instead of stereo and fusion running again. Every stereo and fusion criterion is in pixels,
angles or depth ratios, so a fresh run in the new frame gives the same: on the demo site (GPS after
control points) its depth maps differ from the moved ones by 6e-8 of the depth (median), and 0.003 %
of the pixels differ in whether they have one. Its fusion does not give the same points:
pycolmap fuses in single precision, and any change of frame, a shift of 5 m included, changes about
1 % of the points (all of them equally good), as does a second run with several threads.

WORKDIR/reconstruction.json is rewritten after every stage with the options, versions, per-stage
time and peak memory, the registered images and the rejected ones with why.

SfM settings for aerial sets (measured on Brighton Beach, 18 images of 1600 x 900, 2 cores):
SIFT without the upsampled octave (`first_octave = 0`) and at most 4,096 features per image gives
the same 18/18 registration as the defaults at about a fifth of the extraction and matching time
(11 s and 8 s against 58 s and 35 s); drone images are sharp and the upsampled octave only adds
small, unstable features. One shared RADIAL camera (k1, k2) per camera model: a drone flies one
camera, and sharing the intrinsics over all images is what makes a small set calibrate itself; the
focal length is held at its EXIF value when there is one (see `focal_prior` for why).

Dense size: the ground sample distance (GSD) at full size is measured from the sparse points; the
dense images are reduced only where that GSD is finer than half the target grid (2.5 cm for the
5 cm grid), since a finer sampling than that costs time without helping a 5 cm measurement.
Brighton Beach (4.5 cm GSD at 1600 px) therefore runs at full size; a 1 cm survey would run at 40 %.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import DebrisTwinError, InputError
from ..geo.georef import (
    GcpObservation,
    LocalFrame,
    Similarity,
    is_collinear,
    ransac_similarity,
    read_gcp_file,
    read_geo_txt,
    scale_sigma,
    triangulate_rays,
    umeyama,
)
from ..geo.georef_fit import capture_order, fit_gps, fit_info, trust, untrusted_warning
from ..io.atomic import atomic_write
from ..io.images import ImageInfo, Rejected, camera_groups, scan_images
from ..io.plyio import GeoOrigin, PointCloud, make_points, write_ply
from ..stages import density
from ..stages.mvs import MvsOptions

MATCHERS = ("auto", "exhaustive", "spatial", "sequential")
MAPPERS = ("incremental", "global")
DENSE_MODES = ("auto", "cpu", "cuda", "off")
EXHAUSTIVE_UP_TO = 60  # images; beyond, pairs grow quadratically and GPS neighbours are enough
# pycolmap's fusion holds the depth, normal, colour and mask of every view it fuses at once: 11.4 GB for the
# case study's 186 views of 1592 x 1194 (32 bytes a pixel). Beyond the budget it runs in tiles of the site.
FUSION_BYTES_PER_PIXEL = 32
FUSION_MEMORY_SHARE = 0.6  # of the machine's memory, when --fusion-memory is not given
MAX_FUSION_TILES = 64
MIN_TILE_SHARE = 0.005  # of a view's depths: fewer in a tile (and not among its main sources), and the tile does
# without the view
DENSE_SIZE_KEPT = 0.05  # a dense size within this share of the one the workspace has is kept (see reconstruct)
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

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mvs"] = self.mvs.to_dict()
        return d


def check_scale_from(values: tuple[float, ...]) -> float:
    """The model distance between the two points; InputError if the 7 numbers cannot give a scale."""
    if len(values) != 7 or not np.all(np.isfinite(values)):
        raise InputError("--scale-from takes 7 finite numbers: x1 y1 z1 x2 y2 z2 distance_m")
    d_model = float(np.linalg.norm(np.subtract(values[3:6], values[0:3])))
    if d_model <= 0 or values[6] <= 0:
        raise InputError("--scale-from: the two points must differ and the distance must be positive")
    return d_model


# --- Bookkeeping: stage keys, timings, memory ----------------------------------------------------


def _hash(obj: object) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def file_sha1(path: str | os.PathLike[str] | None) -> str | None:
    if path is None:
        return None
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    return hashlib.sha1(p.read_bytes()).hexdigest()


class PeakMemory:
    """Peak resident memory of this process while a block runs (sampled; Linux /proc, else ru_maxrss)."""

    def __init__(self, interval: float = 0.05) -> None:
        self.interval = interval
        self.peak = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def rss() -> int:
        try:
            with open("/proc/self/statm") as handle:
                return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            import resource

            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, self.rss())

    def __enter__(self) -> PeakMemory:
        self.peak = self.rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.peak = max(self.peak, self.rss())


class Stages:
    """Runs named stages once per set of inputs; a stage's stamp is written only after its outputs."""

    def __init__(self, workdir: Path, report: dict, on_change: Callable[[], None], progress: bool = False,
                 total: int = 7) -> None:  # fmt: skip
        from tqdm import tqdm

        self.workdir = workdir
        self.report = report
        self.on_change = on_change
        (workdir / ".stages").mkdir(parents=True, exist_ok=True)
        # One bar over the stages (pycolmap's own stages report no progress of their own).
        self.bar = tqdm(total=total, desc="reconstruct", unit="stage", disable=None if progress else True)

    def close(self) -> None:
        self.bar.close()

    def _stamp(self, name: str) -> dict:
        try:
            return json.loads((self.workdir / ".stages" / f"{name}.json").read_text())
        except (OSError, ValueError):
            return {}

    def last_result(self, name: str) -> dict:
        """The result of the last finished run of stage `name`, whatever its inputs were ({} if none)."""
        return dict(self._stamp(name).get("result", {}))

    def is_current(self, name: str, key: dict) -> bool:
        """Whether stage `name` last finished with `key` (its outputs may since have been removed)."""
        return self._stamp(name).get("key") == _hash(key)

    def run(self, name: str, key: dict, outputs: list[Path], fn: Callable[[], dict]) -> tuple[str, dict]:
        """Run `fn` unless this stage's stamp says it ran with `key`; returns (the key later stages chain
        on, its result).

        The returned key also names the run that made the outputs. A stage run again with the same
        inputs (its stamp lost, or an output removed) makes new outputs, and everything after it must
        run again: undistorting again replaces `dense/` with empty `stereo/` folders, and a stereo
        stage that went by its inputs alone would be skipped and leave fusion nothing to fuse.
        """
        digest = _hash(key)
        self.bar.set_postfix_str(name)
        self.bar.update(0)
        stamp_path = self.workdir / ".stages" / f"{name}.json"
        if stamp_path.is_file() and all(p.exists() for p in outputs):
            stamp = self._stamp(name)
            if stamp.get("key") == digest:
                self.report["stages"][name] = {**stamp.get("timing", {}), "skipped": True}
                self.on_change()
                self.bar.update(1)
                # Stamps from before run ids chain on the key alone, so that old work folders resume.
                chained = _hash({"key": digest, "run": stamp["run"]}) if "run" in stamp else digest
                return chained, stamp.get("result", {})
        stamp_path.unlink(missing_ok=True)
        start = time.perf_counter()
        with PeakMemory() as mem:
            result = fn()
        timing = {"seconds": round(time.perf_counter() - start, 2), "peak_rss_mb": round(mem.peak / 2**20, 1)}
        run_id = uuid.uuid4().hex
        with atomic_write(stamp_path, "w") as handle:
            json.dump({"key": digest, "run": run_id, "timing": timing, "result": result}, handle, default=str)
        self.report["stages"][name] = {**timing, "skipped": False}
        self.on_change()
        self.bar.update(1)
        return _hash({"key": digest, "run": run_id}), result


def _replace_dir(tmp: Path, final: Path) -> None:
    """Put a finished temporary folder in place of `final` (the old one goes only when the new one is complete)."""
    old = final.with_name(f".{final.name}.old")
    if old.exists():
        shutil.rmtree(old)
    if final.is_symlink() or final.is_file():
        final.unlink()
    elif final.exists():
        final.rename(old)
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)


def _fresh_dir(path: Path) -> Path:
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


# The dense workspace is made in the frame of one georeference. Its parts record which (the similarity
# from sfm/ to their coordinates), so that a new georeference of the same SfM model moves them instead
# of running stereo and fusion again (see the module docstring). Each part moves atomically on its own,
# so an interruption leaves every part in a frame it names.
FRAME_FILE = "frame.json"


def _read_frame(directory: Path) -> Similarity | None:
    try:
        return Similarity.from_dict(json.loads((directory / FRAME_FILE).read_text())["similarity"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write_frame(directory: Path, frame: Similarity) -> None:
    with atomic_write(directory / FRAME_FILE, "w") as handle:
        json.dump({"similarity": frame.to_dict(), "of": "sfm/"}, handle)


def _reframe_model(model_dir: Path, frame: Similarity) -> bool:
    """Move the COLMAP model in `model_dir` into `frame`; False when its own frame is not recorded."""
    import pycolmap

    current = _read_frame(model_dir)
    if current is None:
        return False
    if current.close_to(frame):
        return True
    rec = pycolmap.Reconstruction(str(model_dir))
    rec.transform(current.inverse().then(frame).to_pycolmap())
    tmp = _fresh_dir(model_dir.with_name(f".{model_dir.name}.reframe"))
    rec.write_binary(str(tmp))
    _write_frame(tmp, frame)
    _replace_dir(tmp, model_dir)
    return True


def _reframe_stereo(stereo: Path, key: str, frame: Similarity) -> None:
    """Move the finished (or partial) depth maps of the stereo run `key` into `frame`: depths along the
    optical axis scale with it; normals, in the camera frame, do not. Maps of another run are left for
    `_stereo` to clear."""
    from ..stages.mvs import read_colmap_array, write_colmap_array

    key_file = stereo / ".stereo_key"
    current = _read_frame(stereo)
    if current is None or current.close_to(frame) or not (key_file.is_file() and key_file.read_text() == key):
        return
    factor = np.float32(frame.scale / current.scale)
    tmp = _fresh_dir(stereo.with_name(f".{stereo.name}.reframe"))
    for path in sorted(stereo.rglob("*")):
        target = tmp / path.relative_to(stereo)
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        elif path.name == FRAME_FILE and path.parent == stereo:
            continue
        elif path.parent.name == "depth_maps" and path.suffix == ".bin":
            write_colmap_array(target, read_colmap_array(path) * factor)
        else:
            try:
                os.link(path, target)  # same disk: no copy of the normal maps
            except OSError:
                shutil.copy2(path, target)
    _write_frame(tmp, frame)
    _replace_dir(tmp, stereo)


def _quiet_pycolmap(verbose: bool) -> None:
    import pycolmap

    try:
        # Not verbose: only FATAL, since every failure the user can act on gets a message of our own.
        pycolmap.logging.minloglevel = 0 if verbose else 3
    except AttributeError:  # older bindings
        pass


# --- Stages ----------------------------------------------------------------------------------------


def focal_prior(images: list[ImageInfo]) -> float | None:
    """Focal length in pixels from EXIF's 35 mm equivalent (f35 / 36 mm x longest side, as OpenSfM does).

    Why it matters: over flat ground seen straight down, focal length and flying height trade off
    almost freely, and a self-calibrated focal length drifts. On Brighton Beach it went from 889 to
    1,115 px, which put the ground 8 m too deep under GPS-placed cameras and would stretch every
    height, so every volume, by about 20 %. Held at the EXIF value, the ground agrees with the
    OpenDroneMap reference to a few decimetres.
    """
    return focal_prior_source(images)[0]


def focal_prior_source(images: list[ImageInfo]) -> tuple[float | None, str]:
    """focal_prior and where it came from: the 35 mm equivalent when every image has one and they agree,
    else FocalLength with FocalPlaneXResolution (compact cameras write no 35 mm value), else none."""
    values = {round(im.focal_35mm / 36.0 * max(im.width, im.height), 3) for im in images if im.focal_35mm}
    if len(values) == 1 and all(im.focal_35mm for im in images):
        return values.pop(), "EXIF 35 mm equivalent"
    # The focal plane resolution is in pixels along the image's x axis; scaled to the longest side like f35.
    values = {round(im.focal_px * max(im.width, im.height) / im.width, 3) for im in images if im.focal_px}
    if len(values) == 1 and all(im.focal_px for im in images):
        return values.pop(), "EXIF focal length and focal plane resolution"
    return None, "COLMAP default (no EXIF 35 mm focal length or focal plane resolution)"


def _camera_params(model: str, f: float, width: int, height: int) -> str:
    extra = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4, "FULL_OPENCV": 8}
    if model not in extra:
        raise InputError(f"camera model {model} is not supported for SfM (use one of {', '.join(extra)})")
    focal = [f] if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else [f, f]
    return ",".join(str(v) for v in [*focal, width / 2.0, height / 2.0] + [0.0] * extra[model])


def _extract(db: Path, image_dir: Path, images: list[ImageInfo], options: ReconstructOptions,
             positions: dict[str, tuple[float, float, float]], mixed: bool, focal: float | None) -> dict:  # fmt: skip
    import pycolmap

    tmp = db.with_name(db.name + ".tmp")
    tmp.unlink(missing_ok=True)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    if focal is not None and not mixed:
        reader.camera_params = _camera_params(options.camera_model, focal, images[0].width, images[0].height)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.sift.max_num_features = options.max_features
    extraction.sift.first_octave = 0
    mode = pycolmap.CameraMode.AUTO if mixed else pycolmap.CameraMode.SINGLE
    pycolmap.extract_features(tmp, image_dir, image_names=[im.name for im in images], camera_mode=mode,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)  # fmt: skip
    database = pycolmap.Database.open(str(tmp))
    try:
        # Priors from EXIF are written by the extractor; a geo.txt replaces them for the spatial matcher.
        if positions:
            database.clear_pose_priors()
            for im in database.read_all_images():
                if im.name in positions:
                    prior = pycolmap.PosePrior(
                        corr_data_id=pycolmap.data_t(
                            sensor_id=pycolmap.sensor_t(type=pycolmap.SensorType.CAMERA, id=im.camera_id),
                            id=im.image_id,
                        ),
                        position=np.asarray(positions[im.name], np.float64),
                        coordinate_system=pycolmap.PosePriorCoordinateSystem.WGS84,
                    )
                    database.write_pose_prior(prior)
        keypoints = {im.name: int(database.num_keypoints_for_image(im.image_id)) for im in database.read_all_images()}
        n_priors = int(database.num_pose_priors())
        n_cameras = int(database.num_cameras())
    finally:
        database.close()
    os.replace(tmp, db)
    return {"keypoints": keypoints, "pose_priors": n_priors, "cameras": n_cameras}


def _resolve_matcher(options: ReconstructOptions, n_images: int, n_priors: int) -> str:
    if options.matcher != "auto":
        if options.matcher == "spatial" and n_priors < 3:
            raise InputError("--matcher spatial needs GPS positions (EXIF or --geo) for at least 3 images")
        return options.matcher
    if n_images <= EXHAUSTIVE_UP_TO:
        return "exhaustive"
    if n_priors >= 0.8 * n_images:
        return "spatial"
    return "exhaustive"


def _match(db: Path, matcher: str, n_images: int) -> dict:
    import pycolmap

    tmp = db.with_name(db.name + ".tmp")
    shutil.copyfile(db, tmp)
    matching = pycolmap.FeatureMatchingOptions()
    device = pycolmap.Device.cpu
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(tmp, matching_options=matching, device=device)
    elif matcher == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.max_num_neighbors = int(min(max(n_images - 1, 1), 30))
        pairing.max_distance = 150.0  # m; a survey's neighbours within one footprint or two
        pycolmap.match_spatial(tmp, matching_options=matching, pairing_options=pairing, device=device)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 15
        pycolmap.match_sequential(tmp, matching_options=matching, pairing_options=pairing, device=device)
    database = pycolmap.Database.open(str(tmp))
    try:
        names = {im.image_id: im.name for im in database.read_all_images()}
        pair_ids, inliers = database.read_two_view_geometry_num_inliers()
    finally:
        database.close()
    verified: dict[str, int] = dict.fromkeys(names.values(), 0)
    n_pairs = 0
    for pid, n in zip(pair_ids, inliers, strict=True):
        if n >= 15:
            a, b = pycolmap.pair_id_to_image_pair(pid)
            verified[names[a]] += 1
            verified[names[b]] += 1
            n_pairs += 1
    os.replace(tmp, db)
    return {"matcher": matcher, "verified_pairs": n_pairs, "pairs_per_image": verified,
            "best_pair_inliers": int(max(inliers, default=0))}  # fmt: skip


# COLMAP's incremental mapper starts from a pair with this many verified matches (init_min_num_inliers;
# it tries half as many, and a smaller angle, when nothing comes of that).
MAPPER_INIT_MIN_INLIERS = 100


def _map(db: Path, image_dir: Path, out: Path, mapper: str, seed: int, refine_focal: bool) -> dict:
    import pycolmap

    tmp = _fresh_dir(out.with_name(f".{out.name}.tmp"))
    pycolmap.set_random_seed(seed)
    work = tmp / "models"
    work.mkdir()
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.random_seed = seed
        opts.min_model_size = 3
        opts.ba_refine_focal_length = refine_focal
        opts.mapper.abs_pose_refine_focal_length = refine_focal
        models = pycolmap.incremental_mapping(db, image_dir, work, options=opts)
    else:
        opts = pycolmap.GlobalPipelineOptions()
        opts.random_seed = seed
        opts.mapper.bundle_adjustment.refine_focal_length = refine_focal
        models = pycolmap.global_mapping(db, image_dir, work, options=opts)
    models = [m for m in models.values() if m.num_reg_images() > 0]
    models.sort(key=lambda m: -m.num_reg_images())
    if not models:
        shutil.rmtree(tmp)
        return {"models": [], "registered": [], "other_models": {}}
    best = models[0]
    best.write_binary(str(tmp))
    shutil.rmtree(work)
    registered = sorted(im.name for im in best.images.values() if im.has_pose)
    cameras = {
        str(k): {"model": c.model.name, "size": [int(c.width), int(c.height)], "params": [float(v) for v in c.params]}
        for k, c in best.cameras.items()
    }
    others = {}
    for k, m in enumerate(models[1:], start=2):
        for im in m.images.values():
            if im.has_pose and im.name not in registered:
                others[im.name] = k
    _replace_dir(tmp, out)
    return {
        "models": [int(m.num_reg_images()) for m in models],
        "registered": registered,
        "other_models": others,
        "points": int(best.num_points3D()),
        "mean_reprojection_error_px": round(float(best.compute_mean_reprojection_error()), 3),
        "mean_track_length": round(float(best.compute_mean_track_length()), 2),
        "cameras": cameras,
    }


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


def _georeference(sfm: Path, out: Path, images: dict[str, ImageInfo], geo_positions: dict, options: ReconstructOptions,
                  warnings: list[str]) -> dict:  # fmt: skip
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
        names, pos = [], []
        for im in reg:
            p = geo_positions.get(im.name)
            if p is None and im.name in images and images[im.name].has_gps and images[im.name].alt is not None:
                p = (images[im.name].lat, images[im.name].lon, images[im.name].alt)
            if p is not None and p[2] is not None:
                names.append(im.name)
                pos.append(p)
        if len(pos) >= 3:
            tau, time_order = capture_order(names, [images[n].time if n in images else None for n in names])
            pos_a = np.array(pos, np.float64)
            frame = LocalFrame.around(pos_a[:, 0], pos_a[:, 1], pos_a[:, 2])
            enu = frame.enu_from_geodetic(pos_a[:, 0], pos_a[:, 1], pos_a[:, 2])
            by = {im.name: im for im in reg}
            C = np.array([by[n].projection_center() for n in names])
            spread = float(np.linalg.norm(enu - enu.mean(0), axis=1).max())
            if spread < 3 * options.gps_threshold / 5:
                warnings.append(f"GPS positions spread over only {spread:.1f} m: too little for a scale; unscaled")
                frame = None
            # The vertical from the photos, the rest from the horizontal GPS (see georef_fit); a 3D fit to the
            # GPS only where the photos give no vertical (no nadir group and no ground plane).
            fit = None if frame is None else fit_gps(
                C, np.array([by[n].viewing_direction() for n in names]), enu, tau, options.gps_threshold,
                np.array([pt.xyz for pt in rec.points3D.values()]).reshape(-1, 3), seed=options.seed)  # fmt: skip
            if fit is not None:
                sim = fit.similarity
                info, fit_warnings = fit_info(fit, names, time_order, options.gps_threshold)
                info["source"] = "geo.txt" if geo_positions else "exif"
                warnings.extend(fit_warnings)
            elif frame is not None and is_collinear(enu):
                dirs = np.array([by[n].viewing_direction() for n in names])
                sim = _nadir_fix(C, enu, dirs)
                inliers = np.ones(len(names), bool)
                warnings.append("GPS positions lie on one line: the roll about it assumes nadir views")
            elif frame is not None:
                sim, inliers = ransac_similarity(C, enu, options.gps_threshold, seed=options.seed)
                warnings.append("the photos give no vertical (no group of nadir photos, no ground plane): levelled "
                                "by the GPS altitudes")  # fmt: skip
            if frame is not None and fit is None:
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
                }
                info["untrusted_reason"] = trust(len(names), info["inliers"], info["scale_sigma"])
                info["trusted"] = info["untrusted_reason"] is None
                if info["untrusted_reason"]:
                    warnings.append(untrusted_warning(info["untrusted_reason"]))
        elif options.gcp is None:
            warnings.append(f"only {len(pos)} registered image(s) have GPS: the reconstruction is not metric")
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
    tmp = _fresh_dir(out.with_name(f".{out.name}.tmp"))
    rec.write_binary(str(tmp))
    geo = frame.geo_origin if frame is not None else None
    with atomic_write(tmp / "geo_origin.json", "w") as handle:
        json.dump({"geo": json.loads(geo.to_json()) if geo else None, "unscaled": unscaled, "frame": "ENU"
                   if geo else "model"}, handle)  # fmt: skip
    _replace_dir(tmp, out)
    gsd = _ground_sample_distance(rec)
    return {
        **info,
        "unscaled": unscaled,
        "geo": json.loads(geo.to_json()) if geo else None,
        "similarity": sim.to_dict(),
        "gsd": gsd,
    }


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


def _undistort(sparse: Path, image_dir: Path, dense: Path, size: int, frame: Similarity, mapping_key: str) -> dict:
    import pycolmap

    tmp = _fresh_dir(dense.with_name(f".{dense.name}.tmp"))
    opts = pycolmap.UndistortCameraOptions()
    opts.max_image_size = size
    pycolmap.undistort_images(str(tmp), str(sparse), str(image_dir), undistort_options=opts)
    rec = pycolmap.Reconstruction(str(tmp / "sparse"))
    cam = next(iter(rec.cameras.values()))
    _write_frame(tmp / "sparse", frame)
    _replace_dir(tmp, dense)
    return {"dense_size": size, "camera": [int(cam.width), int(cam.height)], "images": int(rec.num_reg_images()),
            "mapping": mapping_key}  # fmt: skip


def _stereo(dense: Path, mode: str, options: ReconstructOptions, key: str, frame: Similarity, progress: bool) -> dict:
    stereo = dense / "stereo"
    key_file = stereo / ".stereo_key"
    if not (key_file.is_file() and key_file.read_text() == key and _read_frame(stereo) is not None):
        # Maps from other settings must not be mistaken for finished views of this run.
        for sub in ("depth_maps", "normal_maps"):
            _fresh_dir(stereo / sub)
        _write_frame(stereo, frame)
        with atomic_write(key_file, "w") as handle:
            handle.write(key)
    if mode == "cuda":
        import pycolmap

        pm = pycolmap.PatchMatchOptions()
        pm.geom_consistency = True
        pycolmap.patch_match_stereo(str(dense), options=pm)
        stats = {"method": "colmap patch_match_stereo (CUDA)"}
    else:
        from ..stages.mvs import run_mvs

        per_view = run_mvs(dense, options.mvs, progress=progress, workers=options.workers or None)
        stats = {
            "method": "plane sweep (CPU)",
            "views": per_view,
            "mean_valid": round(float(np.mean([v["geometric_valid"] for v in per_view.values()])), 4),
        }
    link = dense / "depth_maps"
    if link.is_symlink() or link.is_file():
        link.unlink()
    elif link.exists():
        shutil.rmtree(link)
    link.symlink_to(Path("stereo") / "depth_maps", target_is_directory=True)
    return stats


def _fuse(dense: Path, options: ReconstructOptions, geo: GeoOrigin | None, meta: dict, frame: Similarity,
          fused_from: str, progress: bool = False) -> dict:  # fmt: skip
    """dense/fused.ply in `frame`: the cloud already there moved into it when it was fused from the same
    maps with the same settings (`fused_from`), else pycolmap's fusion, in tiles when it would not fit memory."""
    import pycolmap
    from plyfile import PlyData
    from tqdm import tqdm

    meta = {**meta, "fused_from": fused_from, "sfm_frame": frame.to_dict()}
    old = _fused_from(dense / "fused.ply", fused_from)
    if old is not None:
        cloud, old_frame = old
        xyz = old_frame.inverse().then(frame).apply(cloud.xyz)
        points = make_points(xyz, red=cloud.points["red"], green=cloud.points["green"], blue=cloud.points["blue"])
        write_ply(dense / "fused.ply", PointCloud(points, geo, meta))
        return {"points": int(len(xyz)), "moved_from_earlier_georef": True}
    budget = (options.fusion_memory_gb * 2**30 if options.fusion_memory_gb is not None
              else FUSION_MEMORY_SHARE * physical_memory_bytes())  # fmt: skip
    estimate = sum(f.pixels for f in _view_footprints(dense, extents=False)) * FUSION_BYTES_PER_PIXEL
    plan = None
    if estimate > budget:
        plan = plan_fusion_tiles(_view_footprints(dense, extents=True), budget)
    tiles = plan.tiles if plan else None
    parts = []
    for tile in tqdm(tiles or [None], desc="fusion", unit="tile", disable=None if progress and tiles else True,
                     leave=False):  # fmt: skip
        opts = pycolmap.StereoFusionOptions()
        opts.min_num_pixels = options.fusion_min_pixels
        opts.max_reproj_error = options.fusion_max_reproj_error
        opts.max_depth_error = options.fusion_max_depth_error
        opts.max_normal_error = options.fusion_max_normal_error
        workspace = dense
        if tile is not None:
            # A pixel whose point falls outside the box is dropped before it joins any cluster, so each
            # tile's points are its own; the tile loads only the views that see into it.
            opts.bounding_box = (tile.low.astype(np.float32), tile.high.astype(np.float32))
            workspace = _tile_workspace(dense, tile.images)
        raw = dense / ".fused_colmap.ply"
        pycolmap.stereo_fusion(str(raw), str(workspace), workspace_format="COLMAP", input_type="geometric",
                               options=opts, output_type="PLY")  # fmt: skip
        with open(raw, "rb") as handle:
            parts.append(PlyData.read(handle)["vertex"].data[["x", "y", "z", "red", "green", "blue"]])
        raw.unlink()
        for extra in dense.glob(".fused_colmap.ply*"):
            extra.unlink()
    if tiles:
        shutil.rmtree(dense / ".fusion_tile", ignore_errors=True)
    v = np.concatenate(parts)
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    if len(xyz) == 0:
        raise DebrisTwinError(f"{dense / 'stereo' / 'depth_maps'}: stereo fusion found no point that "
                              f"{options.fusion_min_pixels} views agree on; the depth maps are empty or disagree "
                              "(reconstruction.json: dense.stereo)")  # fmt: skip
    points = make_points(xyz, red=np.asarray(v["red"], np.uint8), green=np.asarray(v["green"], np.uint8),
                         blue=np.asarray(v["blue"], np.uint8))  # fmt: skip
    write_ply(dense / "fused.ply", PointCloud(points, geo, meta))
    return {"points": int(len(xyz)), "tiles": len(tiles) if tiles else 1,
            "dropped_share": round(plan.dropped_share, 5) if plan else 0.0,
            "largest_tile_gb": round((plan.largest_bytes if plan else estimate) / 2**30, 2),
            "memory_estimate_gb": round(estimate / 2**30, 2),
            "memory_budget_gb": round(budget / 2**30, 2)}  # fmt: skip


def physical_memory_bytes() -> int:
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


def _view_footprints(dense: Path, extents: bool, stride: int = 8) -> list[ViewFootprint]:
    """Each view's depth-map size and, with `extents`, where every `stride`-th of its depths lies in plan."""
    import pycolmap

    from ..stages.mvs import _pixel_rays, colmap_array_header, depth_map_path, read_colmap_array

    rec = pycolmap.Reconstruction(str(dense / "sparse"))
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
        xr, yr = _pixel_rays(K, *depth.shape)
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
    ws = _fresh_dir(dense / ".fusion_tile")
    (ws / "stereo").mkdir()
    for rel in ("images", "sparse", "stereo/depth_maps", "stereo/normal_maps"):
        (ws / rel).symlink_to((dense / rel).resolve(), target_is_directory=True)
    (ws / "stereo" / "fusion.cfg").write_text("".join(f"{name}\n" for name in images))
    return ws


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


# --- Driver ----------------------------------------------------------------------------------------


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


def _versions() -> dict:
    import cv2
    import pycolmap

    from .. import __version__

    return {
        "debris_twin": __version__, "pycolmap": pycolmap.__version__,
        "colmap": getattr(pycolmap, "COLMAP_version", None),
        "opencv": cv2.__version__, "numpy": np.__version__, "pycolmap_cuda": bool(pycolmap.has_cuda),
    }  # fmt: skip


def _resolve_dense(mode: str) -> str:
    import pycolmap

    if mode == "cuda" and not pycolmap.has_cuda:
        raise InputError(
            "--dense cuda needs pycolmap built with CUDA (pycolmap.has_cuda is False here); use --dense cpu"
        )
    if mode == "auto":
        return "cuda" if pycolmap.has_cuda else "cpu"
    return mode


def reconstruct(images_dir: str | os.PathLike[str], workdir: str | os.PathLike[str],
                options: ReconstructOptions | None = None, progress: bool = False,
                verbose: bool = False) -> ReconstructionResult:  # fmt: skip
    """Run (or resume) the whole reconstruction; see the module docstring for the stages and files."""
    options = options or ReconstructOptions()
    options.validate()
    image_dir, workdir = Path(images_dir), Path(workdir)
    dense_mode = _resolve_dense(options.dense)
    _quiet_pycolmap(verbose)
    geo_positions: dict[str, tuple[float, float, float | None]] = {}
    if options.geo:
        geo_positions = {k: (p.lat, p.lon, p.alt) for k, p in read_geo_txt(options.geo).items()}
    if options.gcp:
        read_gcp_file(options.gcp)  # a malformed file fails now, not after SfM
    images, rejected_scan = scan_images(image_dir, progress=progress)
    rejected: dict[str, str] = {r.name: r.reason for r in rejected_scan}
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
    workdir.mkdir(parents=True, exist_ok=True)
    report: dict = {
        "images_dir": str(image_dir.resolve()),
        "options": options.to_dict(),
        "versions": _versions(),
        "images": {"found": len(images) + len(rejected_scan), "usable": len(images)},
        "stages": {},
        "warnings": warnings,
    }

    def save() -> None:
        with atomic_write(workdir / "reconstruction.json", "w") as handle:
            json.dump(report, handle, indent=1, default=str)

    stages = Stages(workdir, report, save, progress=progress, total=7 if dense_mode != "off" else 4)
    try:
        by_name = {im.name: im for im in images}
        db = workdir / "database.db"
        prior_pos = {k: v for k, v in geo_positions.items() if v[2] is not None and k in by_name}
        mixed_default = (None, "COLMAP default (mixed cameras)")
        focal, focal_source = focal_prior_source(images) if len(groups) == 1 else mixed_default
        refine_focal = focal is None if options.refine_focal is None else options.refine_focal
        report["camera"] = {"focal_prior_px": focal, "focal_source": focal_source, "refine_focal": refine_focal}
        if focal is None:
            warnings.append("no EXIF 35 mm focal length or focal plane resolution: the focal length is "
                            "self-calibrated, which over flat ground seen straight down leaves the vertical scale "
                            "uncertain (use GCPs or oblique views)")  # fmt: skip
        k_feat, feat = stages.run(
            "features",
            {"images": [(im.name, im.sha1) for im in images], "size": options.max_image_size,
             "features": options.max_features, "camera": options.camera_model, "priors": prior_pos,
             "mixed": len(groups) > 1, "focal": focal},
            [db],
            lambda: _extract(db, image_dir, images, options, prior_pos, len(groups) > 1, focal),
        )  # fmt: skip
        matcher = _resolve_matcher(options, len(images), int(feat.get("pose_priors", 0)))
        k_match, match = stages.run("matches", {"up": k_feat, "matcher": matcher}, [db],
                                    lambda: _match(db, matcher, len(images)))  # fmt: skip
        if match["verified_pairs"] == 0:
            raise InputError(f"{image_dir}: the {len(images)} images do not overlap: no pair has enough verified "
                             "feature matches (is this one survey?)")  # fmt: skip
        sfm = workdir / "sfm"
        k_map, mapping = stages.run(
            "mapping", {"up": k_match, "mapper": options.mapper, "seed": options.seed, "refine_focal": refine_focal},
            [sfm], lambda: _map(db, image_dir, sfm, options.mapper, options.seed, refine_focal),
        )  # fmt: skip
        registered = list(mapping.get("registered", []))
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
        report["registered"] = registered
        report["rejected"] = dict(sorted(rejected.items()))
        report["sfm"] = {k: v for k, v in mapping.items() if k not in ("registered", "other_models")}
        save()
        if not registered:
            why = ""
            best, needed = match.get("best_pair_inliers"), MAPPER_INIT_MIN_INLIERS
            if best is not None and best < needed:
                # The mapper starts from one well-matched pair; say how far the best one is from it.
                why = (f"; the best-matched pair of photos shares only {best} verified matches, under the {needed} "
                       "COLMAP's mapper starts from: the photos overlap too little or show too little texture "
                       "(water, grass); more overlap, or larger photos, give more")  # fmt: skip
            raise InputError(f"{image_dir}: nothing registered: 0 of {len(images)} usable images "
                             f"({len(rejected_scan)} unreadable, {match['verified_pairs']} verified pairs){why}")
        sparse = workdir / "sparse"
        georef_key = {"up": k_map, "geo": file_sha1(options.geo), "gcp": file_sha1(options.gcp),
                      "gps": {n: (by_name[n].lat, by_name[n].lon, by_name[n].alt) for n in registered},
                      "scale_from": options.scale_from, "thr": (options.gps_threshold, options.gcp_threshold),
                      "times": {n: by_name[n].time for n in registered}, "fit": 2}  # 2: level from the photos
        georef_warnings: list[str] = []
        k_geo, georef = stages.run("georef", georef_key, [sparse],
                                   lambda: {**_georeference(sfm, sparse, by_name, geo_positions, options,
                                                            georef_warnings), "warnings": georef_warnings})  # fmt: skip
        warnings.extend(georef.get("warnings", []))
        unscaled = bool(georef["unscaled"])
        geo = GeoOrigin.from_json(json.dumps(georef["geo"]), str(sparse)) if georef.get("geo") else None
        report["georef"] = {k: v for k, v in georef.items() if k != "warnings"}
        report["unscaled"] = unscaled
        save()
        if options.strict_georef and georef.get("untrusted_reason"):
            raise InputError(f"{untrusted_warning(georef['untrusted_reason'])} (refused: --strict-georef)")
        result = ReconstructionResult(workdir, report, registered, dict(sorted(rejected.items())), unscaled, geo, None,
                                      warnings)  # fmt: skip
        if dense_mode == "off":
            return result
        if len(registered) < 2:
            raise InputError(
                f"{image_dir}: dense reconstruction needs 2 or more registered images, got {len(registered)}"
            )
        dense = workdir / "dense"
        frame = Similarity.from_dict(georef["similarity"])
        chosen, size_record = density.dense_size(options.dense_size, georef.get("gsd", {}), unscaled,
                                                 options.target_grid, options.max_image_size)  # fmt: skip
        size = kept_dense_size(chosen, options, stages.last_result("undistort"), k_map)
        # Undistortion and stereo depend on the SfM model, not on its georeference: the workspace moves
        # into a new one (FRAME_FILE), and a model it cannot move (no record of its frame) is made again.
        und_key = {"up": k_map, "size": size, "frames": 1}  # (workspaces from before frames were recorded: redone)
        if stages.is_current("undistort", und_key) and not _reframe_model(dense / "sparse", frame):
            shutil.rmtree(dense / "sparse", ignore_errors=True)
        k_und, und = stages.run("undistort", und_key, [dense / "sparse", dense / "images"],
                                lambda: _undistort(sparse, image_dir, dense, size, frame, k_map))  # fmt: skip
        report["dense"] = {"size": und["camera"], "mode": dense_mode, "size_chosen": density.kept(size_record, size)}
        stereo_key = {"up": k_und, "mode": dense_mode, "mvs": options.mvs.to_dict() if dense_mode == "cpu" else None}
        _reframe_stereo(dense / "stereo", _hash(stereo_key), frame)
        k_st, stereo = stages.run("stereo", stereo_key, [dense / "stereo" / "depth_maps"],
                                  lambda: _stereo(dense, dense_mode, options, _hash(stereo_key), frame,
                                                  progress))  # fmt: skip
        report["dense"]["stereo"] = {k: v for k, v in stereo.items() if k != "views"}
        # The scale's sigma travels with the cloud so that measure can state each volume's error in full.
        meta = {"stage": "reconstruct", "unscaled": unscaled, "georef": georef.get("source"),
                "registered": len(registered), "scale_sigma": georef.get("scale_sigma")}  # fmt: skip
        fusion_opts = [options.fusion_min_pixels, options.fusion_max_reproj_error, options.fusion_max_depth_error,
                       options.fusion_max_normal_error]  # fmt: skip
        fused_from = _hash({"up": k_st, "opts": fusion_opts})
        fusion_key = {"up": k_st, "geo": georef.get("geo"), "meta": meta, "frame": georef["similarity"],
                      "opts": fusion_opts}  # fmt: skip
        _, fused = stages.run("fusion", fusion_key, [dense / "fused.ply"],
                              lambda: _fuse(dense, options, geo, meta, frame, fused_from, progress))  # fmt: skip
        report["dense"]["points"] = fused["points"]
        report["dense"]["fusion_tiles"] = fused.get("tiles", 1)
        report["dense"]["fusion_dropped_share"] = fused.get("dropped_share", 0.0)
        if fused.get("largest_tile_gb", 0) > fused.get("memory_budget_gb", math.inf):
            warnings.append(f"fusion needs about {fused['largest_tile_gb']:g} GB even in {fused['tiles']} tile(s), "
                            f"over the {fused['memory_budget_gb']:g} GB allowed: its views overlap too much to "
                            "split further")  # fmt: skip
        save()
        result.fused = dense / "fused.ply"
        return result

    finally:
        stages.close()


def with_options(options: ReconstructOptions, **changes: object) -> ReconstructOptions:
    """A copy with some fields changed (MVS ones under `mvs_<name>`)."""
    mvs = {k[4:]: v for k, v in changes.items() if k.startswith("mvs_")}
    rest = {k: v for k, v in changes.items() if not k.startswith("mvs_")}
    return replace(options, mvs=replace(options.mvs, **mvs), **rest)


__all__ = ["ReconstructOptions", "ReconstructionResult", "Rejected", "reconstruct", "choose_dense_size",
           "kept_dense_size"]
