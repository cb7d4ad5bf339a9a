"""`debris-twin import-odm`: an OpenDroneMap / WebODM project's reconstruction and cloud (stages/import_odm.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..pipeline.workdir import DenseWorkspace, WorkDir
from ..stages.import_odm import OdmProject


def register(subparsers: argparse._SubParsersAction) -> None:
    q = subparsers.add_parser(
        "import-odm",
        help="use an OpenDroneMap / WebODM project's reconstruction and point cloud",
        description="Bring a site processed in OpenDroneMap or WebODM into WORKDIR as import-reconstruction "
        f"would: its OpenSfM reconstruction ({OdmProject.OPENSFM}/) becomes WORKDIR/{WorkDir.SPARSE}/ and its "
        f"georeferenced cloud ({OdmProject.GEOREFERENCING}/{OdmProject.CLOUD}) WORKDIR/{WorkDir.DENSE}/"
        f"{DenseWorkspace.FUSED}, both in east-north-up metres at the reconstruction's reference (OpenSfM's "
        "topocentric frame); `run IMAGES -o WORKDIR` then starts at segment.",
    )
    q.add_argument("project", type=Path, help=f"the ODM project folder (holding {OdmProject.OPENSFM}/ and "
                   f"{OdmProject.GEOREFERENCING}/)")  # fmt: skip
    q.add_argument("-o", "--workdir", type=Path, required=True, help="work folder")
    q.add_argument("--images", type=Path, default=None,
                   help=f"the photos ODM was run on (default: PROJECT/{OdmProject.IMAGES})")  # fmt: skip
    q.add_argument("--cloud", type=Path, default=None, metavar="DENSE",
                   help=f"dense cloud, .las, .laz or .ply (default: PROJECT/{OdmProject.GEOREFERENCING}/"
                   f"{OdmProject.CLOUD}); one that names no CRS is taken to be in the reconstruction's frame")
    # fmt: skip
    q.add_argument("--trust-cloud-frame", action="store_true",
                   help="skip the checks that the cloud lies where the cameras and the reconstruction's points are")
    # fmt: skip
    q.set_defaults(func=run_import)


def run_import(args: argparse.Namespace) -> int:
    from ..stages.import_odm import import_odm, summary

    report = import_odm(args.project, args.workdir, images=args.images, cloud=args.cloud,
                        trust_cloud_frame=args.trust_cloud_frame)  # fmt: skip
    for warning in report["warnings"]:
        print(f"debris-twin import-odm: warning: {warning}", file=sys.stderr)
    for line in summary(report, args.workdir):
        print(line)
    return 0
