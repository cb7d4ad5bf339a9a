"""`debris-twin export` and `debris-twin report`: files for GIS and point-cloud tools, and the HTML report."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ..io.debris_table import read_table_for
from ..io.plyio import read_ply
from ..io.tables import load_classes
from ..pipeline.runwatch import renders_missing
from ..stages.export import write_geojson, write_las
from ..stages.report import write_report


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="LAS/LAZ and GeoJSON of a measured or risk work dir",
        description="Write OUTDIR/site.laz (LAS 1.4 in the site's UTM zone, ASPRS classes, extra bytes) and "
        "OUTDIR/objects.geojson (one WGS84 footprint per debris object) from a work dir after measure/risk.",
    )
    p.add_argument("outdir", type=Path, help="folder written by `debris-twin measure` (and `risk`)")
    p.add_argument("--las", type=Path, default=None, help="LAS or LAZ path (default OUTDIR/site.laz)")
    p.add_argument("--geojson", type=Path, default=None, help="GeoJSON path (default OUTDIR/objects.geojson)")
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.set_defaults(func=run_export)
    r = subparsers.add_parser(
        "report",
        help="the self-contained HTML report of a work dir",
        description="Write OUTDIR/report.html: ranked action list, per-class totals, heatmaps, method and limits.",
    )
    r.add_argument("outdir", type=Path, help="folder written by `debris-twin risk`")
    r.add_argument("-o", "--output", type=Path, default=None, help="HTML path (default OUTDIR/report.html)")
    r.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    r.set_defaults(func=run_report)


def run_export(args: argparse.Namespace) -> int:
    classes = load_classes(args.classes)
    source = args.outdir / "risk.ply"
    if not source.is_file():
        source = args.outdir / "measured.ply"
    if not source.is_file():
        raise InputError(f"{args.outdir}: no risk.ply or measured.ply (run `debris-twin measure` first)")
    cloud = read_ply(source)
    rows = read_table_for(args.outdir / "debris.csv", cloud.meta, source)  # before anything is written
    las_path = args.las or args.outdir / "site.laz"
    summary = write_las(las_path, cloud, classes, str(source))
    n = write_geojson(args.geojson or args.outdir / "objects.geojson", rows, cloud, str(source))
    print(f"wrote {las_path} ({summary['points']:,} points, EPSG:{summary['epsg']}) and "
          f"{args.geojson or args.outdir / 'objects.geojson'} ({n} objects)")  # fmt: skip
    if missing := renders_missing(args.outdir):
        print(f"note: no renders in {args.outdir / 'renders'}: {missing} (the exports do not need them)")
    return 0


def run_report(args: argparse.Namespace) -> int:
    path = write_report(args.outdir, args.output, load_classes(args.classes))
    print(f"wrote {path}")
    if missing := renders_missing(args.outdir):
        print(f"note: the report has no renders: {missing}")
    return 0
