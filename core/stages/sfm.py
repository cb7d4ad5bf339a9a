"""Structure from motion with pycolmap: features, matches and the mapper's model (reconstruct's first steps).

    features   SIFT                                      WORKDIR/database.db
    matches    exhaustive, spatial (GPS) or sequential   WORKDIR/database.db
    mapping    incremental or global SfM                 WORKDIR/sfm/          (model frame)

Settings for aerial sets (measured on Brighton Beach, 18 images of 1600 x 900, 2 cores):
SIFT without the upsampled octave (`first_octave = 0`) and at most 4,096 features per image gives
the same 18/18 registration as the defaults at about a fifth of the extraction and matching time
(11 s and 8 s against 58 s and 35 s); drone images are sharp and the upsampled octave only adds
small, unstable features. One shared RADIAL camera (k1, k2) per camera model: a drone flies one
camera, and sharing the intrinsics over all images is what makes a small set calibrate itself; the
focal length is held at its EXIF value when there is one (see `focal_prior` for why).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.images import ImageInfo
from ..stages.folders import fresh_dir, replace_dir
from .sfm_ids import number_by_name

if TYPE_CHECKING:
    from ..stages.reconstruct import ReconstructOptions

EXHAUSTIVE_UP_TO = 60  # images; beyond, pairs grow quadratically and GPS neighbours are enough


def quiet_pycolmap(verbose: bool) -> None:
    """pycolmap's log: all of it when `verbose`, else only FATAL."""
    import pycolmap

    try:
        # Not verbose: only FATAL, since every failure the user can act on gets a message of our own.
        pycolmap.logging.minloglevel = 0 if verbose else 3
    except AttributeError:  # older bindings
        pass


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


def extract_features(db: Path, image_dir: Path, images: list[ImageInfo], options: ReconstructOptions,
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
    number_by_name(tmp)  # in the threads' finishing order otherwise, and the mapper visits images by id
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


def resolve_matcher(options: ReconstructOptions, n_images: int, n_priors: int) -> str:
    if options.matcher != "auto":
        if options.matcher == "spatial" and n_priors < 3:
            raise InputError("--matcher spatial needs GPS positions (EXIF or --geo) for at least 3 images")
        return options.matcher
    if n_images <= EXHAUSTIVE_UP_TO:
        return "exhaustive"
    if n_priors >= 0.8 * n_images:
        return "spatial"
    return "exhaustive"


def match_features(db: Path, matcher: str, n_images: int, seed: int = 0) -> dict:
    import pycolmap

    tmp = db.with_name(db.name + ".tmp")
    shutil.copyfile(db, tmp)
    matching = pycolmap.FeatureMatchingOptions()
    # On several threads the matcher gave 6 of the 12 MP survey's 1770 pairs other matches on a second
    # run (2 of the demo's 435), and the mapper then another model; one thread: 11 s against 8 for the demo.
    matching.num_threads = 1
    # Unseeded, each matcher thread's RANSAC draws from its own generator, and a third of the demo's
    # pairs came out with other inliers on a second run; seeded, every pair is the same.
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    device = pycolmap.Device.cpu
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(tmp, matching_options=matching, verification_options=verification, device=device)
    elif matcher == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.max_num_neighbors = int(min(max(n_images - 1, 1), 30))
        pairing.max_distance = 150.0  # m; a survey's neighbours within one footprint or two
        pycolmap.match_spatial(tmp, matching_options=matching, pairing_options=pairing,
                              verification_options=verification, device=device)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = 15
        pycolmap.match_sequential(tmp, matching_options=matching, pairing_options=pairing,
                                 verification_options=verification, device=device)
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


def map_model(db: Path, image_dir: Path, out: Path, mapper: str, seed: int, refine_focal: bool) -> dict:
    import pycolmap

    tmp = fresh_dir(out.with_name(f".{out.name}.tmp"))
    pycolmap.set_random_seed(seed)
    work = tmp / "models"
    work.mkdir()
    if mapper == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.random_seed = seed
        # On several threads, two runs of one database gave other models: the demo's cameras 2e-4 of
        # the site apart, the 12 MP survey's scale 1.1 % apart (even with the bundle adjustments alone
        # on one thread). One thread gives the same model every run, in 97-102 s against 93 s on two
        # threads for that survey's 60 photos.
        opts.num_threads = 1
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
    replace_dir(tmp, out)
    return {
        "models": [int(m.num_reg_images()) for m in models],
        "registered": registered,
        "other_models": others,
        "points": int(best.num_points3D()),
        "mean_reprojection_error_px": round(float(best.compute_mean_reprojection_error()), 3),
        "mean_track_length": round(float(best.compute_mean_track_length()), 2),
        "cameras": cameras,
    }


__all__ = ["EXHAUSTIVE_UP_TO", "MAPPER_INIT_MIN_INLIERS", "extract_features", "focal_prior", "focal_prior_source",
           "map_model", "match_features", "quiet_pycolmap", "resolve_matcher"]
