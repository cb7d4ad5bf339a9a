"""`debris-twin reconstruct` and `debris-twin import-reconstruction`: the digital twin's geometry."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..stages.mvs import MvsOptions
from ..stages.reconstruct import DENSE_MODES, MAPPERS, MATCHERS, ReconstructOptions


def _scale_from(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scale-from", nargs=7, type=float, default=None,
                        metavar=("X1", "Y1", "Z1", "X2", "Y2", "Z2", "DIST"),
                        help="without GPS or control points: two points of the unscaled result and their true "
                        "distance in metres; the result is scaled and no longer marked unscaled")  # fmt: skip


def register(subparsers: argparse._SubParsersAction) -> None:
    d = ReconstructOptions()
    p = subparsers.add_parser(
        "reconstruct",
        help="drone images to a metric, georeferenced, dense point cloud",
        description="Structure from motion (pycolmap SIFT, matching, mapping), georeferencing to local "
        "east-north-up metres from EXIF GPS, geo.txt or control points, CPU multi-view stereo and fusion. "
        "Writes WORKDIR/sparse/, WORKDIR/dense/fused.ply, WORKDIR/dense/depth_maps/ and "
        "WORKDIR/reconstruction.json; a rerun resumes, skipping stages whose inputs are unchanged.",
    )
    p.add_argument("images", type=Path, help="folder of survey images (JPEG, PNG or TIFF)")
    p.add_argument("-o", "--workdir", type=Path, required=True, help="work folder")
    p.add_argument("--max-image-size", type=int, default=d.max_image_size, metavar="PX",
                   help="longest image side for feature extraction (default %(default)s)")  # fmt: skip
    p.add_argument("--max-features", type=int, default=d.max_features, metavar="N",
                   help="SIFT keypoints per image before orientation assignment (default %(default)s)")  # fmt: skip
    p.add_argument("--matcher", choices=MATCHERS, default=d.matcher,
                   help="auto: exhaustive up to 60 images, then spatial from GPS (default %(default)s)")  # fmt: skip
    p.add_argument("--mapper", choices=MAPPERS, default=d.mapper, help="SfM mapper (default %(default)s)")
    p.add_argument("--dense", choices=DENSE_MODES, default=d.dense,
                   help="auto: CUDA PatchMatch when pycolmap has CUDA, else the CPU plane sweep; off: sparse only "
                   "(default %(default)s)")  # fmt: skip
    p.add_argument("--dense-size", type=int, default=None, metavar="PX",
                   help="longest side of the dense images (default: a ground sample distance of half --target-grid)")
    p.add_argument("--fusion-memory", type=float, default=None, metavar="GB",
                   help="memory fusion may take; beyond it the site is fused in tiles, each with the views that see "
                   "into it (default: 60 %% of this machine's)")  # fmt: skip
    p.add_argument("--target-grid", type=float, default=d.target_grid, metavar="M",
                   help="measurement grid the dense cloud is made for (default %(default)s m)")  # fmt: skip
    p.add_argument("--geo", type=str, default=None, metavar="GEO_TXT",
                   help="OpenDroneMap geo.txt with image positions (replaces EXIF GPS)")  # fmt: skip
    p.add_argument("--gcp", type=str, default=None, metavar="FILE",
                   help="OpenDroneMap gcp_list.txt with ground control points (see debris_twin.georef)")  # fmt: skip
    _scale_from(p)
    p.add_argument("--gps-threshold", type=float, default=d.gps_threshold, metavar="M",
                   help="camera centres farther than this from their GPS position are outliers (default %(default)s)")
    p.add_argument("--strict-georef", action="store_true",
                   help="refuse a GPS georeference that cannot be trusted (under half the cameras agree with it, or "
                   "a scale uncertain by over 3 %%) instead of warning")  # fmt: skip
    p.add_argument("--camera-model", default=d.camera_model, choices=("SIMPLE_RADIAL", "RADIAL", "OPENCV"),
                   help="camera model shared by all images (default %(default)s)")  # fmt: skip
    p.add_argument("--refine-focal", action=argparse.BooleanOptionalAction, default=None,
                   help="refine the focal length in bundle adjustment (default: only without an EXIF focal length)")
    p.add_argument("--allow-mixed-cameras", action="store_true",
                   help="accept images from several cameras, each with its own intrinsics")  # fmt: skip
    p.add_argument("--mvs-sources", type=int, default=MvsOptions.max_sources, metavar="N",
                   help="source views per depth map (default %(default)s)")  # fmt: skip
    p.add_argument("--workers", type=int, default=d.workers, metavar="N",
                   help="processes for the CPU stereo (default: one per core)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", help="show COLMAP's log")
    p.set_defaults(func=run_reconstruct)

    q = subparsers.add_parser(
        "import-reconstruction",
        help="use a COLMAP model (and dense cloud) from another tool",
        description="Bring a site processed in OpenDroneMap, Metashape or COLMAP into WORKDIR as if "
        "`reconstruct` had made it: WORKDIR/sparse/, WORKDIR/dense/fused.ply, WORKDIR/reconstruction.json.",
    )
    q.add_argument("model", type=Path, help="COLMAP model folder (binary or text; or its parent with one model)")
    q.add_argument("--cloud", type=Path, default=None, metavar="DENSE", help="dense cloud: .ply, .las or .laz")
    q.add_argument("-o", "--workdir", type=Path, required=True, help="work folder")
    q.add_argument("--images", type=Path, default=None, help="the survey images, for GPS from EXIF")
    q.add_argument("--geo", type=str, default=None, metavar="GEO_TXT", help="OpenDroneMap geo.txt")
    q.add_argument("--gcp", type=str, default=None, metavar="FILE", help="OpenDroneMap gcp_list.txt")
    q.add_argument("--epsg", type=int, default=None,
                   help="model and cloud are already in this projected CRS (e.g. 32615 for UTM 15N)")  # fmt: skip
    q.add_argument("--trust-cloud-frame", action="store_true",
                   help="skip the check that the cloud lies on the model's points (for a cloud cropped to a small "
                   "part of the model, or coloured by something other than the photos)")  # fmt: skip
    _scale_from(q)
    q.set_defaults(func=run_import)


def run_reconstruct(args: argparse.Namespace) -> int:
    from ..stages.reconstruct import reconstruct, with_options

    options = with_options(
        ReconstructOptions(),
        max_image_size=args.max_image_size, max_features=args.max_features, matcher=args.matcher,
        mapper=args.mapper, dense=args.dense, dense_size=args.dense_size, target_grid=args.target_grid,
        geo=args.geo, gcp=args.gcp, scale_from=tuple(args.scale_from) if args.scale_from else None,
        gps_threshold=args.gps_threshold, camera_model=args.camera_model, refine_focal=args.refine_focal,
        allow_mixed_cameras=args.allow_mixed_cameras, seed=args.seed, workers=args.workers,
        mvs_max_sources=args.mvs_sources, fusion_memory_gb=args.fusion_memory, strict_georef=args.strict_georef,
    )  # fmt: skip
    result = reconstruct(args.images, args.workdir, options, progress=not args.no_progress, verbose=args.verbose)
    for warning in result.warnings:
        print(f"debris-twin reconstruct: warning: {warning}", file=sys.stderr)
    n_found = result.report["images"]["found"]
    print(f"registered {len(result.registered)} of {n_found} images; rejected {len(result.rejected)}")
    for name, why in result.rejected.items():
        print(f"  rejected {name}: {why}")
    g = result.report.get("georef", {})
    if result.unscaled:
        print("not metric: no GPS or control points (measure and risk will refuse it; see --scale-from)")
    elif g.get("source") in ("exif", "geo.txt", "gcp"):
        origin = result.geo.to_json() if result.geo else "none"
        print(f"georeferenced from {g['source']}: rms {g.get('rms_m', float('nan')):.2f} m; origin {origin}")
        if g.get("horizontal_rms_m") is not None:
            sigma = g.get("scale_sigma")
            print(f"  {g['cameras_used']} of {g['images_with_gps']} cameras fitted, {g['inliers']} within "
                  f"{result.report['options']['gps_threshold']:g} m; level from {g['level_from']}; residuals "
                  f"{g['horizontal_rms_m']:.2f} m horizontal, "
                  + (f"{g['vertical_rms_m']:.2f} m vertical" if g.get("vertical_rms_m") is not None else "no heights")
                  + f"; altitude drift {g['altitude_drift_m']:+.1f} m ({g['time_order']} order); scale "
                  + (f"+/- {100 * sigma:.1f} %" if sigma is not None else "sigma unknown"))  # fmt: skip
    for name, st in result.report["stages"].items():
        print(f"  {name:<10} {st.get('seconds', 0):8.1f} s  {st.get('peak_rss_mb', 0):7.0f} MB"
              + ("  (unchanged, skipped)" if st.get("skipped") else ""))  # fmt: skip
    if result.fused is not None:
        print(f"wrote {result.fused} ({result.report['dense']['points']} points)")
    print(f"wrote {args.workdir / 'reconstruction.json'}")
    return 0


def run_import(args: argparse.Namespace) -> int:
    from ..stages.importer import import_reconstruction

    report = import_reconstruction(
        args.model, args.workdir, cloud=args.cloud, images=args.images, geo=args.geo, gcp=args.gcp,
        epsg=args.epsg, scale_from=tuple(args.scale_from) if args.scale_from else None,
        trust_cloud_frame=args.trust_cloud_frame,
    )  # fmt: skip
    for warning in report["warnings"]:
        print(f"debris-twin import-reconstruction: warning: {warning}", file=sys.stderr)
    print(f"imported {len(report['registered'])} registered images; frame: {report['georef'].get('source')}"
          + ("; not metric" if report["unscaled"] else ""))  # fmt: skip
    if report["dense"]["points"] is not None:
        print(f"wrote {args.workdir / 'dense' / 'fused.ply'} ({report['dense']['points']} points)")
    print(f"wrote {args.workdir / 'sparse'} and {args.workdir / 'reconstruction.json'}")
    return 0
