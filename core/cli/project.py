"""`debris-twin project`: depth-aware projection of 2D class labels onto the point cloud (stages/project.py)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..errors import InputError
from ..pipeline.runwatch import PLAN_MEMORY_SHARE
from ..stages.project import DEFAULT_DEPTH_TOL, OCCLUSION_MODES, project_files, summary_line
from .run import gigabytes

HELP = "give every point the class the images see at it, counting only views where it is visible"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "project",
        help=HELP,
        description=HELP + ". Writes class (uchar), confidence (float) and n_views (ushort) per point.",
    )
    parser.add_argument("cloud", metavar="CLOUD.ply", help="point cloud (PLY, local metres)")
    parser.add_argument("--model", required=True, metavar="SPARSE_DIR", help="COLMAP model (binary or text)")
    parser.add_argument(
        "--labels", required=True, metavar="LABELDIR", help="LABELDIR/<image stem>.png, uint8 class id per pixel"
    )
    parser.add_argument("-o", "--output", required=True, metavar="LABELLED.ply", help="labelled cloud to write")
    parser.add_argument(
        "--probs", metavar="PROBDIR", help="PROBDIR/<image stem>.npz, float16 C x H x W class probabilities"
    )
    parser.add_argument(
        "--occlusion",
        choices=OCCLUSION_MODES,
        help="visibility test: zbuffer (depth maps from the cloud, the default), depthmaps (from --depthmaps), "
        "none (plain projection); default depthmaps when --depthmaps is given, else zbuffer",
    )
    parser.add_argument(
        "--depthmaps", metavar="DIR", help="dense depth maps: <stem>.npy (metres along the axis) or COLMAP .bin"
    )
    parser.add_argument("--save-depth", metavar="DIR", help="write the per-view depth maps as DIR/<stem>.npy")
    parser.add_argument("--classes", metavar="FILE", help="class table (TOML); default the built-in one")
    parser.add_argument(
        "--patch", type=int, metavar="PIXELS", help="z-buffer patch side; default from the cloud's point spacing"
    )
    parser.add_argument(
        "--depth-tol",
        type=float,
        default=DEFAULT_DEPTH_TOL,
        metavar="FRACTION",
        help=f"relative depth tolerance of the visibility test, before the slope term (default {DEFAULT_DEPTH_TOL})",
    )
    parser.add_argument("--memory", type=gigabytes, default=None, metavar="GB",
                        help="memory the projection may take; beyond it fewer views are worked on at once, and a "
                        "cloud that does not fit one view at a time is refused (default: "
                        f"{100 * PLAN_MEMORY_SHARE:.0f} %% of this machine's)")  # fmt: skip
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..io.tables import load_classes

    started = time.perf_counter()
    occlusion = args.occlusion or ("depthmaps" if args.depthmaps else "zbuffer")
    if args.depthmaps and occlusion != "depthmaps":
        raise InputError(f"--depthmaps {args.depthmaps} is only used with --occlusion depthmaps")
    if occlusion == "depthmaps" and not args.depthmaps:
        raise InputError("--occlusion depthmaps needs --depthmaps DIR")
    output = Path(args.output)
    table = load_classes(args.classes)
    projection, n_points, n_views = project_files(
        args.cloud,
        args.model,
        args.labels,
        output,
        table,
        probs=args.probs,
        occlusion=occlusion,
        depthmaps=args.depthmaps,
        patch=args.patch,
        depth_tol=args.depth_tol,
        save_depth=args.save_depth,
        progress=True,
        memory_gb=args.memory,
    )
    print(summary_line(projection, n_points, n_views, occlusion, time.perf_counter() - started, output))
    return 0
