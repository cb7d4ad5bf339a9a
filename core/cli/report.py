"""`debris-twin report`: the self-contained HTML report of a work dir (stages/report.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.tables import load_classes
from ..io.units import SYSTEMS
from ..pipeline.runwatch import renders_missing
from ..pipeline.workdir import WorkDir
from ..stages.report import write_report


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report",
        help="the self-contained HTML report of a work dir",
        description=f"Write OUTDIR/{WorkDir.REPORT}: ranked action list, per-class totals, heatmaps, method and "
        "limits, with the survey's date and coordinate system. Its numbers in SI or US units (--units); "
        f"{WorkDir.DEBRIS_TABLE} and the other files stay SI.",
    )
    p.add_argument("outdir", type=Path, help="folder written by `debris-twin risk`")
    p.add_argument("-o", "--output", type=Path, default=None, help=f"HTML path (default OUTDIR/{WorkDir.REPORT})")
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.add_argument("--units", choices=SYSTEMS, default="si",
                   help="si: m, kg, m/s, J; us: ft, lb, mph, ft-lbf (default %(default)s)")  # fmt: skip
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    path = write_report(args.outdir, args.output, load_classes(args.classes), units=args.units)
    print(f"wrote {path}")
    if missing := renders_missing(args.outdir):
        print(f"note: the report has no renders: {missing}")
    return 0
