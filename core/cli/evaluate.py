"""`debris-twin evaluate`: a run against a synthetic site's truth (synth/evaluate.py)."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    e = subparsers.add_parser(
        "evaluate",
        help="compare a run with a synthetic site's truth",
        description="Per-object volume error (objects matched by class and position), missed and false objects, "
        "3D label confusion and scale error of a run against SITEDIR's truth; writes WORKDIR/evaluation.json.",
    )
    e.add_argument("workdir", type=Path)
    e.add_argument("sitedir", type=Path)
    e.add_argument("--match", type=float, default=1.5, metavar="M", help="largest plan distance of a match")
    e.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..synth.evaluate import evaluate

    result = evaluate(args.workdir, args.sitedir, match_m=args.match)
    print(f"{'truth':<20} {'class':<16} {'true m3':>8} {'run m3':>8} {'error':>7}")
    for o in result["objects"]:
        print(f"{o['truth']:<20} {o['class']:<16} {o['true_volume_m3']:>8.3f} {o['volume_m3']:>8.3f} "
              f"{100 * o['volume_error']:>+6.1f}%")  # fmt: skip
    s = result["summary"]
    print(f"matched {s['matched']}, missed {s['missed']}, false {s['false']}, unclassified "
          f"{s.get('unclassified', 0)}; scale error "
          f"{100 * result.get('scale_error', float('nan')):+.2f} %; 3D label accuracy "
          f"{100 * result.get('label_accuracy', float('nan')):.1f} %, debris mean IoU "
          f"{_or_nan(result.get('debris_label_iou_mean')):.2f}")  # fmt: skip
    if stated := s.get("stated_error"):
        print(f"stated errors: {100 * stated['within_1_sigma']:.0f} % of the {stated['objects']} objects of "
              f"{stated['min_volume_m3']} m3 or more within one sigma, {100 * stated['within_2_sigma']:.0f} % "
              "within two (68 and 95 if honest)")  # fmt: skip
    print(f"wrote {args.workdir / 'evaluation.json'}")
    return 0


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else value
