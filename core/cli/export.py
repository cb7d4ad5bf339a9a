"""`debris-twin export`: files for GIS and point-cloud tools from a measured or risk work dir (stages/export.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.tables import load_classes
from ..pipeline.runwatch import renders_missing
from ..pipeline.workdir import WorkDir
from ..stages.export import export_workdir, parse_output_crs


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        help="LAS/LAZ and GeoJSON of a measured or risk work dir",
        description=f"Write OUTDIR/{WorkDir.SITE_CLOUD} (LAS 1.4 in the output CRS and its units, ASPRS classes, "
        f"extra bytes) and OUTDIR/{WorkDir.OBJECTS_GEOJSON} (one WGS84 footprint per debris object) from a work "
        "dir after measure/risk.",
    )
    p.add_argument("outdir", type=Path, help="folder written by `debris-twin measure` (and `risk`)")
    p.add_argument("--las", type=Path, default=None, help=f"LAS or LAZ path (default OUTDIR/{WorkDir.SITE_CLOUD})")
    p.add_argument("--geojson", type=Path, default=None,
                   help=f"GeoJSON path (default OUTDIR/{WorkDir.OBJECTS_GEOJSON})")  # fmt: skip
    p.add_argument("--crs", default=None, metavar="CRS",
                   help="projected CRS of the LAS: EPSG:6346, EPSG:2236 (US survey feet), EPSG:6346+5703, WKT or "
                   f"a PROJ string (default: the one {WorkDir.DEBRIS_TABLE}'s easting and northing are in, the "
                   "site's UTM zone unless measure was given another); the GeoJSON stays WGS84")  # fmt: skip
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    crs = parse_output_crs(args.crs) if args.crs is not None else None  # refused before anything is read
    done = export_workdir(args.outdir, load_classes(args.classes), args.las, args.geojson, crs)
    code = f" ({done.crs})" if done.crs.startswith("EPSG:") else ""  # not a WKT of a few hundred characters
    print(f"wrote {done.las} ({done.points:,} points, {done.crs_title}{code}, in {done.unit}) and "
          f"{done.geojson} ({done.objects} objects, WGS84)")  # fmt: skip
    if missing := renders_missing(args.outdir):
        print(f"note: no renders in {WorkDir(args.outdir).renders}: {missing} (the exports do not need them)")
    return 0
