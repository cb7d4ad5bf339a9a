"""`debris-twin run`: drone images to the ranked debris list, heatmaps, exports and report (pipeline/runner.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..io.units import SYSTEMS
from ..pipeline import runner


def gigabytes(text: str) -> float:
    """--memory: a positive number of GB."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < 1e6:  # also refuses nan
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number of GB")
    return value


def segment_size(text: str) -> int | str:
    """--segment-size: a number of pixels, auto or model."""
    if text in ("auto", "model"):
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of pixels, auto or model") from None


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="the whole chain: images to debris list, heatmaps, exports and report",
        description="Reconstruct, segment, project, measure, risk, render, export and report, in WORKDIR, "
        "resumably. See the stage commands for each stage's files.",
    )
    p.add_argument("images", type=Path, help="folder of drone images with GPS EXIF")
    p.add_argument("-o", "--workdir", type=Path, required=True)
    p.add_argument("--model", type=Path, default=None, help="segmentation model (default: the shipped one)")
    p.add_argument("--truth-labels", type=Path, default=None, metavar="DIR",
                   help="use these label images (a synthetic site's truth/labels) instead of the network")  # fmt: skip
    p.add_argument("--wind", default=None, help="one category or speed (default: every category)")
    p.add_argument("--risk-model", choices=("paper", "flight"), default="paper")
    p.add_argument("--render", action=argparse.BooleanOptionalAction, default=True,
                   help="render class and energy views with Blender (default on)")  # fmt: skip
    p.add_argument("--geo", type=Path, default=None, help="OpenDroneMap geo.txt, passed to reconstruct")
    p.add_argument("--gcp", type=Path, default=None, help="ground control points, passed to reconstruct")
    p.add_argument("--strict-georef", action="store_true",
                   help="passed to reconstruct: stop when the GPS georeference cannot be trusted")  # fmt: skip
    p.add_argument("--max-image-size", type=int, default=None, help="passed to reconstruct")
    p.add_argument("--dense-size", type=int, default=None, metavar="PX",
                   help="passed to reconstruct: longest side of the dense images (default: from the GSD)")  # fmt: skip
    p.add_argument("--fusion-memory", type=float, default=None, metavar="GB",
                   help="passed to reconstruct: memory fusion may take before it works in tiles of the site "
                   "(default: 60 %% of this machine's)")  # fmt: skip
    p.add_argument("--memory", type=gigabytes, default=None, metavar="GB",
                   help="the memory the run may plan for, when the machine's is more than it may take (shared "
                   "with other work): fusion's share of it is --fusion-memory's default; passed to project and "
                   "measure, which plan for all of it")  # fmt: skip
    p.add_argument("--mapper", choices=("incremental", "global"), default=None, help="passed to reconstruct")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="passed to reconstruct: processes for the CPU stereo (default: one per core)")  # fmt: skip
    p.add_argument("--mvs-sources", type=int, default=None, metavar="N",
                   help="passed to reconstruct: source views per depth map")  # fmt: skip
    p.add_argument("--mvs-agree", type=int, default=None, metavar="N",
                   help="passed to reconstruct: sources whose depth must agree with a pixel's")  # fmt: skip
    p.add_argument("--mvs-edge-sources", type=int, default=None, metavar="N",
                   help="passed to reconstruct: more source views for the edges of each depth map, such as a "
                   "white roof at the survey's edge")  # fmt: skip
    p.add_argument("--segment-size", type=segment_size, default="auto", metavar="PX|auto|model",
                   help="the network's long side, passed to segment as --size; auto (default): the one at which "
                   "a network pixel covers the ground the model's volume calibration was fitted at, from the "
                   "reconstruction's ground sample; model: the model's own input size")  # fmt: skip
    p.add_argument("--crs", default=None, metavar="CRS",
                   help="projected CRS of the outputs (debris table's easting and northing, LAS, GeoTIFF "
                   "heatmaps), passed to measure and export: EPSG:6346, EPSG:2236, EPSG:6346+5703, WKT or a "
                   "PROJ string (default: the UTM zone of the site)")  # fmt: skip
    p.add_argument("--units", choices=SYSTEMS, default="si",
                   help="units of the report: si (m, kg, m/s, J) or us (ft, lb, mph, ft-lbf); every file stays "
                   "SI (default %(default)s)")  # fmt: skip
    p.set_defaults(func=runner.run)
