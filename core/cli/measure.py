"""`debris-twin measure`: objects, volumes and masses from a labelled cloud."""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path
from typing import TextIO

import numpy as np

from ..io.debris_table import MEASURE_COLUMNS, MEASURE_DIGEST, UNCLASSIFIED, table_digest, write_table
from ..io.plyio import PointCloud, read_ply, write_ply
from ..io.tables import load_classes
from ..stages.measure import MeasureParams, MeasureResult, measure_cloud

# Per-object facts risk needs beyond debris.csv: a rod's length, and volume and mass unrounded.
OBJECT_EXTRAS = ("id", "class_id", "volume_m3", "mass_kg", "length_m", "width_m", "base", "filled_share",
                 "unsurveyed_share", "unclassified_reason", "mean_confidence", "mean_views", "top_roughness_m",
                 "top_height_m", "volume_method")
STALE_AFTER_MEASURE = ("risk.ply", "heatmap_cat*.png", "heatmap_ke.png")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "measure",
        help="find debris objects in a labelled cloud and measure their volumes",
        description="Find each debris object in a labelled cloud, register the ground and measure the "
        "object's volume over it (V = GS^2 * sum of heights). Writes OUTDIR/debris.csv and OUTDIR/measured.ply.",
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
    p.set_defaults(func=run)


def measured_cloud(cloud: PointCloud, result: MeasureResult, rows: list[dict]) -> PointCloud:
    """measure's cloud: the input with each point's object and volume, and the digest of `rows`, the
    table written after it."""
    out = cloud.with_fields(instance=result.instance, volume=result.volume)
    out.meta = {
        "stage": "measure",
        # debris.csv is written after this cloud: a reader can tell it belongs (core/debris_table.py)
        MEASURE_DIGEST: table_digest(MEASURE_COLUMNS, rows),
        **result.summary(),
        "objects": [
            {k: v for k, v in asdict(o).items() if k in OBJECT_EXTRAS} for o in result.objects
        ],
    }
    return out


def table_rows(result: MeasureResult) -> list[dict]:
    return [
        {
            "id": o.id, "class": UNCLASSIFIED if o.is_unclassified else o.class_name, "n_points": o.n_points,
            "x": o.x, "y": o.y, "z": o.z, "footprint_m2": o.footprint_m2, "height_m": o.height_m,
            "volume_m3": o.volume_m3, "volume_err_m3": o.volume_err_m3,
            "mass_kg": None if o.is_unclassified else o.mass_kg, "labelled_as": o.class_name,
            "unclassified_reason": o.unclassified_reason, "volume_method": o.volume_method,
        }  # fmt: skip
        for o in result.objects
    ]


def print_table(result: MeasureResult, stream: TextIO | None = None) -> None:
    stream = stream or sys.stdout
    print(f"{'id':>3} {'class':<16} {'volume m3':>10} {'+-':>7} {'mass kg':>9} {'footprint m2':>12} "
          f"{'height m':>8}  x, y (m)", file=stream)  # fmt: skip
    for o in result.objects:
        name = f"({o.class_name})" if o.is_unclassified else o.class_name
        mass = f"{'-':>9}" if o.is_unclassified else f"{o.mass_kg:>9.1f}"
        print(f"{o.id:>3} {name:<16} {o.volume_m3:>10.3f} {o.volume_err_m3:>7.3f} {mass} "
              f"{o.footprint_m2:>12.2f} {o.height_m:>8.2f}  {o.x:.1f}, {o.y:.1f}", file=stream)  # fmt: skip
    unclassified = [o for o in result.objects if o.is_unclassified]
    if unclassified:
        print(f"in brackets: {len(unclassified)} unclassified (not ranked), the first: #{unclassified[0].id} "
              f"{unclassified[0].unclassified_reason}", file=stream)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    classes = load_classes(args.classes)
    params = MeasureParams(grid_size=args.grid_size, ground=args.ground, outline_sigma_m=args.outline_sigma,
                           scale_sigma=args.scale_sigma)
    cloud = read_ply(args.cloud)
    result = measure_cloud(cloud, classes, params, where=str(args.cloud), progress=True)
    # Everything is computed before anything is written: a bad input leaves OUTDIR as it was.
    outdir: Path = args.outdir
    # What risk made of the previous table goes first: an interruption then leaves measure's old pair,
    # or its new cloud before its new table, which readers refuse as not belonging together.
    for pattern in STALE_AFTER_MEASURE:
        for stale in outdir.glob(pattern):
            stale.unlink()
    rows = table_rows(result)
    write_ply(outdir / "measured.ply", measured_cloud(cloud, result, rows))
    write_table(outdir / "debris.csv", list(MEASURE_COLUMNS), rows)
    for warning in result.warnings:
        print(f"debris-twin measure: warning: {warning}", file=sys.stderr)
    n_debris = int(np.count_nonzero(result.instance > 0))
    print(f"ground: slope {result.ground_plane.slope_deg:.2f} deg, fit rms {result.ground_plane.rms * 100:.1f} cm; "
          f"{len(result.objects)} objects from {n_debris} of {len(cloud)} points; base: {params.ground}")  # fmt: skip
    print_table(result)
    print(f"wrote {outdir / 'debris.csv'} and {outdir / 'measured.ply'}")
    return 0
