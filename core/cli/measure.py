"""`debris-twin measure`: objects, volumes and masses from a labelled cloud (stages/measure.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..io.plyio import read_ply
from ..io.tables import load_classes
from ..io.units import SYSTEMS
from ..pipeline.runwatch import PLAN_MEMORY_SHARE
from ..pipeline.workdir import WorkDir
from ..stages.export import parse_output_crs
from ..stages.measure import (
    MEASURE_BYTES_PER_POINT,
    MeasureParams,
    measure_cloud,
    print_table,
    summary_line,
    write_outputs,
)
from .run import gigabytes


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "measure",
        help="find debris objects in a labelled cloud and measure their volumes",
        description="Find each debris object in a labelled cloud, register the ground and measure the "
        f"object's volume over it (V = GS^2 * sum of heights). Writes OUTDIR/{WorkDir.DEBRIS_TABLE} and "
        f"OUTDIR/{WorkDir.MEASURED}.",
    )
    p.add_argument("cloud", type=Path, help="labelled PLY with x, y, z and class per point")
    p.add_argument("-o", "--outdir", type=Path, required=True, help="output folder")
    p.add_argument("--grid-size", type=float, default=MeasureParams.grid_size, metavar="M",
                   help="grid cell size GS in metres (default %(default)s)")  # fmt: skip
    p.add_argument("--ground", choices=("global", "local"), default="local",
                   help="base under objects: one robust plane for the site, or a plane fitted to the ground "
                   "around each object (default %(default)s)")  # fmt: skip
    p.add_argument("--outline-sigma", type=float, default=None, metavar="M",
                   help="one sigma of where an object's outline is, for the stated volume errors (default: "
                   f"{MeasureParams.outline_sigma_spacings} x the debris points' spacing)")  # fmt: skip
    p.add_argument("--scale-sigma", type=float, default=None, metavar="FRACTION",
                   help="one sigma of the cloud's scale, e.g. 0.005 for 0.5 %%, for the stated volume errors "
                   "(default: the reconstruction's fit, from the cloud's metadata)")  # fmt: skip
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.add_argument("--crs", default=None, metavar="CRS",
                   help=f"projected CRS of {WorkDir.DEBRIS_TABLE}'s easting and northing, which risk and export then "
                   "follow: EPSG:6346, EPSG:2236, EPSG:6346+5703, WKT or a PROJ string (default: the cloud's own "
                   "projected CRS, else the UTM zone of the site)")  # fmt: skip
    p.add_argument("--units", choices=SYSTEMS, default="si",
                   help=f"units of the printed table: si (m, kg) or us (ft, lb); {WorkDir.DEBRIS_TABLE} stays SI "
                   "(default %(default)s)")  # fmt: skip
    p.add_argument("--memory", type=gigabytes, default=None, metavar="GB",
                   help="memory measure may take: it holds the whole cloud (about "
                   f"{MEASURE_BYTES_PER_POINT} bytes a point beside the cloud read), and a cloud that does not "
                   f"fit is refused before the work (default: {100 * PLAN_MEMORY_SHARE:.0f} %% of this "
                   "machine's)")  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    crs = parse_output_crs(args.crs) if args.crs is not None else None  # refused before the cloud is read
    classes = load_classes(args.classes)
    params = MeasureParams(grid_size=args.grid_size, ground=args.ground, outline_sigma_m=args.outline_sigma,
                           scale_sigma=args.scale_sigma)
    cloud = read_ply(args.cloud)
    result = measure_cloud(cloud, classes, params, where=str(args.cloud), progress=True, memory_gb=args.memory)
    # Everything is computed before anything is written: a bad input leaves OUTDIR as it was.
    work = write_outputs(args.outdir, cloud, result, crs)
    for warning in result.warnings:
        print(f"debris-twin measure: warning: {warning}", file=sys.stderr)
    print(summary_line(result, len(cloud)))
    print_table(result, units=args.units)
    print(f"wrote {work.debris_table} and {work.measured}")
    return 0
