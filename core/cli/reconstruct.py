"""`debris-twin reconstruct`: the digital twin's geometry (stages/reconstruct.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..pipeline.workdir import DenseWorkspace, WorkDir
from ..stages.mvs import MvsOptions
from ..stages.reconstruct import DENSE_MODES, MAPPERS, MATCHERS, ReconstructOptions
from .run import gigabytes


def scale_from_argument(parser: argparse.ArgumentParser) -> None:
    """--scale-from, which import-reconstruction takes too."""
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
        f"Writes WORKDIR/{WorkDir.SPARSE}/, WORKDIR/{WorkDir.DENSE}/{DenseWorkspace.FUSED}, "
        f"WORKDIR/{WorkDir.DENSE}/{DenseWorkspace.DEPTH_MAPS}/ and WORKDIR/{WorkDir.RECONSTRUCTION}; a rerun "
        "resumes, skipping stages whose inputs are unchanged.",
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
    p.add_argument("--memory", type=gigabytes, default=None, metavar="GB",
                   help="the memory the stage may plan for: fusion's share of it is --fusion-memory's default, as "
                   "run --memory gives it")  # fmt: skip
    p.add_argument("--target-grid", type=float, default=d.target_grid, metavar="M",
                   help="measurement grid the dense cloud is made for (default %(default)s m)")  # fmt: skip
    p.add_argument("--geo", type=str, default=None, metavar="GEO_TXT",
                   help="OpenDroneMap geo.txt with image positions (replaces EXIF GPS)")  # fmt: skip
    p.add_argument("--gcp", type=str, default=None, metavar="FILE",
                   help="OpenDroneMap gcp_list.txt with ground control points (see debris_twin.georef)")  # fmt: skip
    scale_from_argument(p)
    p.add_argument("--gps-threshold", type=float, default=d.gps_threshold, metavar="M",
                   help="camera centres farther than this from their GPS position are outliers (default %(default)s)")
    p.add_argument("--crs", default=None, metavar="CRS",
                   help="projected CRS of the outputs of the stages after (the debris table's easting and "
                   "northing, the LAS export, the GeoTIFF heatmaps): EPSG:6346, EPSG:2236, EPSG:6346+5703, WKT "
                   "or a PROJ string, kept in the cloud's metadata (default: the UTM zone of the site)")  # fmt: skip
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
    p.add_argument("--mvs-agree", type=int, default=MvsOptions.min_consistent, metavar="N",
                   help="sources whose depth must agree with a pixel's (default %(default)s)")  # fmt: skip
    p.add_argument("--mvs-edge-sources", type=int, default=MvsOptions.edge_sources, metavar="N",
                   help="more source views per depth map for what its main sources see too little of, "
                        "such as a white roof at a survey's edge (default %(default)s; 2 is measured in "
                        "docs/method.md)")  # fmt: skip
    p.add_argument("--workers", type=int, default=d.workers, metavar="N",
                   help="processes for the CPU stereo (default: one per core)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", help="show COLMAP's log")
    p.set_defaults(func=run_reconstruct)


def run_reconstruct(args: argparse.Namespace) -> int:
    from ..stages.reconstruct import reconstruct, summary, with_options

    options = with_options(
        ReconstructOptions(),
        max_image_size=args.max_image_size, max_features=args.max_features, matcher=args.matcher,
        mapper=args.mapper, dense=args.dense, dense_size=args.dense_size, target_grid=args.target_grid,
        geo=args.geo, gcp=args.gcp, scale_from=tuple(args.scale_from) if args.scale_from else None,
        gps_threshold=args.gps_threshold, camera_model=args.camera_model, refine_focal=args.refine_focal,
        allow_mixed_cameras=args.allow_mixed_cameras, seed=args.seed, workers=args.workers,
        mvs_max_sources=args.mvs_sources, mvs_min_consistent=args.mvs_agree, mvs_edge_sources=args.mvs_edge_sources,
        fusion_memory_gb=_fusion_memory(args), strict_georef=args.strict_georef,
        output_crs=args.crs,
    )  # fmt: skip
    result = reconstruct(args.images, args.workdir, options, progress=not args.no_progress, verbose=args.verbose)
    for warning in result.warnings:
        print(f"debris-twin reconstruct: warning: {warning}", file=sys.stderr)
    for line in summary(result):
        print(line)
    return 0


def _fusion_memory(args: argparse.Namespace) -> float | None:
    """--fusion-memory, else fusion's share of --memory (as run gives it), else None: its share of the machine's."""
    if args.fusion_memory is not None or args.memory is None:
        return args.fusion_memory
    from ..stages.fusion import FUSION_MEMORY_SHARE

    return round(FUSION_MEMORY_SHARE * args.memory, 2)
