"""`debris-twin risk`: kinetic energy per object and per point, per hurricane category, and heatmaps
(stages/risk.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.tables import load_categories, load_classes
from ..io.units import SYSTEMS
from ..pipeline.workdir import WorkDir
from ..stages.export import parse_output_crs
from ..stages.risk import DEFAULT_FLIGHT_DISTANCE_M, MODELS, ranking_lines, rate_workdir, wind_cases


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "risk",
        help="kinetic energy of each debris object per hurricane category, and heatmaps",
        description="Kinetic energy KE = 1/2 m U^2 of each object measured in OUTDIR, per Saffir-Simpson category "
        f"(or one wind speed). Adds KE columns to OUTDIR/{WorkDir.DEBRIS_TABLE}, writes OUTDIR/{WorkDir.RISK}, "
        f"heatmap PNGs and OUTDIR/{WorkDir.HEATMAP_GEOTIFF} (the heatmaps' energies, georeferenced).",
    )
    p.add_argument("outdir", type=Path, help="folder written by `debris-twin measure`")
    p.add_argument("--model", choices=MODELS, default="paper",
                   help="paper: whole object at the full wind speed (Eq. 3); flight: one unit, only once it "
                   "can fly, at its missile speed (default %(default)s)")  # fmt: skip
    p.add_argument("--wind", default=None, metavar="CAT|SPEED",
                   help="one category 1..5 or a speed such as 45m/s, 100mph, 160kmh, 90kt (default: all categories)")
    p.add_argument("--flight-distance", type=float, default=DEFAULT_FLIGHT_DISTANCE_M, metavar="M",
                   help="flight model: distance a missile travels before impact (default %(default)s m)")
    p.add_argument("--crs", default=None, metavar="CRS",
                   help=f"projected CRS of {WorkDir.HEATMAP_GEOTIFF}: EPSG:6346, EPSG:2236, WKT or a PROJ string "
                   f"(default: the one {WorkDir.DEBRIS_TABLE}'s easting and northing are in)")  # fmt: skip
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.add_argument("--units", choices=SYSTEMS, default="si",
                   help=f"units of the printed ranking: si (kg, m/s, kJ) or us (lb, mph, ft-lbf); "
                   f"{WorkDir.DEBRIS_TABLE} stays SI (default %(default)s)")  # fmt: skip
    p.add_argument("--no-heatmaps", action="store_true",
                   help=f"skip the heatmaps (the PNGs and {WorkDir.HEATMAP_GEOTIFF})")  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    classes = load_classes(args.classes)
    categories = load_categories()
    cases = wind_cases(args.wind, categories)
    crs = parse_output_crs(args.crs) if args.crs is not None else None  # refused before anything is read
    rows = rate_workdir(args.outdir, classes, categories, cases, args.model, args.flight_distance,
                        heatmaps=not args.no_heatmaps, crs=crs)  # fmt: skip
    for line in ranking_lines(rows, cases, args.model, units=args.units):
        print(line)
    work = WorkDir(args.outdir)
    if args.no_heatmaps:
        heatmaps = ""
    elif work.heatmap_geotiff.is_file():
        heatmaps = f", heatmaps and {work.heatmap_geotiff}"
    else:
        heatmaps = " and heatmaps (no GeoTIFF: the cloud has no georeference)"
    print(f"wrote {work.debris_table}, {work.risk}{heatmaps}")
    return 0
