"""`debris-twin segment`: a class id per pixel of every image, with the shipped or a user's ONNX model
(stages/segment.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import InputError
from ..io.tables import load_classes
from ..stages.segment import DEFAULT_MODEL, segment_with_model


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "segment",
        help="label every pixel of every image with a debris class (ONNX Runtime)",
        description="Segment every image of IMAGES_DIR (and of its subfolders, as reconstruct) into the classes of "
        "the class table. Writes MASKDIR/<stem>.png (uint8 class ids) and, with --probs, MASKDIR/<stem>.npz (float16 "
        "C x H x W); a photo in a subfolder gets its mask in the same subfolder of MASKDIR. "
        "Images already done with the same model and options are skipped, so an interrupted run resumes.",
    )
    p.add_argument("images", type=Path, help="folder of images (subfolders included)")
    p.add_argument("-o", "--outdir", type=Path, required=True, help="mask folder")
    p.add_argument("--model", type=Path, default=None, help=f"ONNX model (default: the shipped {DEFAULT_MODEL.name})")
    p.add_argument("--probs", action="store_true", help="also write class probabilities")
    p.add_argument("--size", type=int, default=None, metavar="PX",
                   help="long side the network sees (default: the model's training size)")  # fmt: skip
    p.add_argument("--ground-sample", type=float, default=None, metavar="M",
                   help="ground per photo pixel (m, the reconstruction's GSD): without --size, the network "
                   "sees each photo at the scale its volume calibration was fitted at")  # fmt: skip
    p.add_argument("--tile", type=int, default=None, metavar="PX",
                   help="run on overlapping tiles of this size instead of the whole resized image")  # fmt: skip
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    for option in ("size", "tile", "threads"):
        value = getattr(args, option)
        if value is not None and value < (32 if option != "threads" else 1):
            raise InputError(f"--{option} {value}: too small")
    if args.ground_sample is not None and not 0 < args.ground_sample < 10:
        raise InputError(f"--ground-sample {args.ground_sample}: not a ground sample in metres per pixel")
    summary = segment_with_model(args.images, args.outdir, args.model, load_classes(args.classes), args.threads,
                                 probs=args.probs, size=args.size, tile=args.tile,
                                 ground_sample=args.ground_sample)  # fmt: skip
    print(f"segmented {summary['segmented']} images, reused {summary['reused']}, "
          f"unreadable {len(summary['unreadable'])}; masks in {args.outdir}")  # fmt: skip
    return 0
