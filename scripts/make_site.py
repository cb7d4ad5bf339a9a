"""Build and render a synthetic jobsite from a scene spec, headless.

    python scripts/make_site.py SPEC.toml -o SITEDIR [--limit N] [--overwrite] [--quiet]
    blender -b -P scripts/make_site.py -- SPEC.toml -o SITEDIR [...]

Writes SITEDIR/images/NNNN.jpg (GPS and focal-length EXIF), geo.txt, truth/ (labels, instances,
depth, COLMAP cameras, objects.json, cloud.ply, site.json) and scene.blend. An interrupted run
started again with the same spec resumes at the first view not on disk. A bad spec stops with one
line naming the file and the key, exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from blender_entry import PACKAGE, load_extension, script_args  # noqa: E402

PROG = "make_site"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("spec", type=Path, help="scene spec (TOML), e.g. scenes/demo.toml")
    p.add_argument("-o", "--output", type=Path, required=True, help="SITEDIR to write (resumed if it exists)")
    p.add_argument("--limit", type=int, help="render at most N more views, then stop (resume later)")
    p.add_argument("--overwrite", action="store_true", help="replace a SITEDIR made from another spec")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(script_args(sys.argv if argv is None else argv))
    load_extension()
    errors = importlib.import_module(f"{PACKAGE}.core.errors")
    sitedir = importlib.import_module(f"{PACKAGE}.addon.site.sitedir")
    try:
        record = sitedir.make_site(args.spec, args.output, overwrite=args.overwrite, limit=args.limit,
                                    progress=not args.quiet)  # fmt: skip
    except errors.DebrisTwinError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    timing = record["timing"]
    state = "complete" if record["complete"] else "partial: run again to resume"
    per_image = timing["seconds_per_image"]
    rate = f", {per_image:.1f} s per image" if per_image else ""
    print(f"{PROG}: {args.output}: {record['images']} views ({state}); rendered {timing['rendered_now']} now"
          f"{rate}; total {timing['total_s']:.0f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    code = main()
    if code:
        # Inside Blender, sys.exit from a -P script ends Blender with that code, as a CLI should.
        sys.exit(code)
