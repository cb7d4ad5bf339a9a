"""Render debris-twin heatmaps without a screen: stills, category/class/orbit animations, MP4.

    python -m debris_twin_extension.addon.render_cli RISK.ply -o OUTDIR [options]   (bpy as a module)
    blender -b -P scripts/render_heatmaps.py -- RISK.ply -o OUTDIR [options]         (from a checkout)

`debris-twin run` runs it as its render stage: it is installed with the engine (`pip install .` puts
the extension beside it as `debris_twin_extension`), so a run renders without the source tree.

Without --animation it renders stills: the kinetic-energy heatmap of --category N (or of every
category, plus the class view, when neither --category nor --class is given), top-down and oblique.
Files: OUTDIR/<view>_<colouring>[_catN][_<class>].png, <animation>_<view>/*.png + .mp4, and
renders.json with the options, the time of every render and how many points were drawn. A cloud
of more than two points per pixel of --resolution is drawn thinned to that, one point per cube
of a grid (--max-points; the add-on's own import keeps every point). Bad input gives one line on
stderr naming the file and a non-zero exit code.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from ..core.errors import DebrisTwinError
from ..core.io.atomic import atomic_write
from ..core.pipeline.workdir import WorkDir

PROG = "render_heatmaps"


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    return w, h


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("ply", type=Path, help=f"{WorkDir.RISK} (or measured/labelled PLY with --color)")
    p.add_argument("-o", "--outdir", type=Path, required=True, help=f"folder for PNG, MP4 and {WorkDir.RENDERS_RECORD}")
    p.add_argument("--category", type=int, help="hurricane category 1..5 for kinetic-energy colours")
    p.add_argument("--class", dest="highlight", metavar="NAME", help="show this class in colour, grey the rest")
    p.add_argument("--animation", choices=("categories", "classes", "orbit"))
    p.add_argument("--color", choices=("class", "ke", "volume", "confidence"), help="colouring (default: see above)")
    p.add_argument("--view", choices=("top", "oblique", "both"),
                   help="camera (default: both for stills, oblique for animations)")  # fmt: skip
    p.add_argument("--engine", choices=("cycles", "eevee"), default="cycles")
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu", help="Cycles device (default cpu)")
    p.add_argument("--resolution", type=_resolution, default=(1280, 720), metavar="WxH")
    p.add_argument("--samples", type=int, default=16, help="samples per pixel (default 16)")
    p.add_argument("--max-points", type=int, default=None, metavar="N",
                   help="draw at most N points, one per cube of a grid (default: 2 per pixel of --resolution, "
                   "enough for the discs to close up; 0: every point)")  # fmt: skip
    p.add_argument("--fps", type=int, default=24)
    p.add_argument("--hold", type=float, default=1.5, help="seconds per category or class in the video")
    p.add_argument("--frames", type=int, default=72, help="frames of the orbit (default 72)")
    p.add_argument("--no-video", dest="video", action="store_false", help="PNG frames only")
    p.add_argument("--shape", choices=("disc", "sphere"), default="disc", help="how points are drawn")
    p.add_argument("--radius", type=float, default=0.0, help="point radius in m (default: from spacing)")
    p.add_argument("--classes", dest="classes_path", help="class table TOML (default built-in)")
    p.add_argument("--categories", dest="categories_path", help="Saffir-Simpson table TOML (default built-in)")
    p.add_argument("--save-blend", action="store_true", help="also save OUTDIR/scene.blend")
    return p


def run(args: argparse.Namespace) -> int:
    import bpy

    from . import cloud as cloudmod
    from . import gpu, render_job
    from .io import cloudprep

    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    if args.device == "gpu":
        gpu.use_gpu("--device gpu")
    budget = cloudprep.render_point_budget(args.resolution) if args.max_points is None else args.max_points
    obj, warnings = cloudmod.import_cloud(
        args.ply, shape=args.shape.upper(), radius=args.radius,
        classes_path=args.classes_path, categories_path=args.categories_path, max_points=budget,
    )  # fmt: skip
    for warning in warnings:
        print(f"{PROG}: warning: {args.ply}: {warning}", file=sys.stderr)
    if "dt_thinned_to_m" in obj:
        width, height = args.resolution
        why = (f"--max-points {budget:,}" if args.max_points is not None
               else f"{budget:,}: {cloudprep.RENDER_POINTS_PER_PIXEL:g} per pixel of {width}x{height}")  # fmt: skip
        print(f"{PROG}: drawing {obj['dt_points']:,} of the {obj['dt_points_in_file']:,} points, one per "
              f"{100 * obj['dt_thinned_to_m']:.1f} cm cube (at most {why})")  # fmt: skip
    animation = args.animation.upper() if args.animation else None
    view = args.view or ("oblique" if animation else "both")
    job = render_job.RenderJob(
        outdir=args.outdir,
        views=("TOP", "OBLIQUE") if view == "both" else (view.upper(),),
        animation=animation,
        color=args.color.upper() if args.color else None,
        category=args.category,
        highlight=args.highlight,
        engine=args.engine,
        resolution=args.resolution,
        samples=args.samples,
        fps=args.fps,
        hold=args.hold,
        frames=args.frames,
        video=args.video,
        device=args.device.upper(),
    )
    manifest = render_job.run(sc, obj, job)
    _record_points(manifest, obj)
    if args.save_blend:
        bpy.ops.wm.save_as_mainfile(filepath=str((args.outdir / "scene.blend").resolve()), check_existing=False)
    print(f"{PROG}: wrote {len(job.outputs)} files, listed in {manifest}")
    return 0


def _record_points(manifest: Path, obj: object) -> None:
    """renders.json says how many of the file's points were drawn."""
    import json

    record = json.loads(manifest.read_text())
    record["points"] = {"drawn": int(obj["dt_points"]), "in_file": int(obj["dt_points_in_file"]),
                        "thinned_to_m": obj.get("dt_thinned_to_m")}  # fmt: skip
    with atomic_write(manifest, "w") as handle:
        json.dump(record, handle, indent=2)


def main(argv: Sequence[str] | None = None) -> int:
    """`argv` without the program: under `blender -b -P`, what follows '--' (scripts/render_heatmaps.py)."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    try:
        return run(args)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except DebrisTwinError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except (OSError, RuntimeError) as exc:  # bpy's refusals are RuntimeErrors
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
