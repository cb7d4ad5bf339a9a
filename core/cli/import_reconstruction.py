"""`debris-twin import-reconstruction`: a COLMAP model (and dense cloud) from another tool (stages/importer.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..cli.reconstruct import scale_from_argument
from ..pipeline.workdir import DenseWorkspace, WorkDir


def register(subparsers: argparse._SubParsersAction) -> None:
    q = subparsers.add_parser(
        "import-reconstruction",
        help="use a COLMAP model (and dense cloud) from another tool",
        description="Bring a site processed in OpenDroneMap, Metashape or COLMAP into WORKDIR as if "
        f"`reconstruct` had made it: WORKDIR/{WorkDir.SPARSE}/, WORKDIR/{WorkDir.DENSE}/{DenseWorkspace.FUSED}, "
        f"WORKDIR/{WorkDir.RECONSTRUCTION}.",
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
    scale_from_argument(q)
    q.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    from ..stages.importer import import_reconstruction, summary

    report = import_reconstruction(
        args.model, args.workdir, cloud=args.cloud, images=args.images, geo=args.geo, gcp=args.gcp,
        epsg=args.epsg, scale_from=tuple(args.scale_from) if args.scale_from else None,
        trust_cloud_frame=args.trust_cloud_frame,
    )  # fmt: skip
    for warning in report["warnings"]:
        print(f"debris-twin import-reconstruction: warning: {warning}", file=sys.stderr)
    for line in summary(report, args.workdir):
        print(line)
    return 0
