"""`debris-twin evaluate`: a run against a synthetic site's truth (synth/evaluate.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..pipeline.workdir import WorkDir


def register(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "evaluate",
        help="compare a run with a synthetic site's truth",
        description="Per-object volume error (objects matched by class and position), missed and false objects, "
        f"3D label confusion and scale error of a run against SITEDIR's truth; writes WORKDIR/{WorkDir.EVALUATION}.",
    )
    e.add_argument("workdir", type=Path)
    e.add_argument("sitedir", type=Path)
    e.add_argument("--match", type=float, default=1.5, metavar="M", help="largest plan distance of a match")
    e.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..synth.evaluate import evaluate, summary_lines

    result = evaluate(args.workdir, args.sitedir, match_m=args.match)
    for line in summary_lines(result):
        print(line)
    print(f"wrote {WorkDir(args.workdir).evaluation}")
    return 0
