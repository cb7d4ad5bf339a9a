"""`debris-twin` command line: one subcommand per stage, each in its own module of this package.

Every expected failure is a DebrisTwinError, printed as one line naming the file and the problem,
with a non-zero exit code; tracebacks are for bugs only. The system's refusals (a full disk, a
folder that cannot be written, a path through a file) are one line too, with exit code 3.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
from collections.abc import Sequence

from .. import __version__
from ..errors import DebrisTwinError

# Each module defines register(subparsers) adding one subcommand whose `func(args) -> int` runs it.
COMMAND_MODULES = ("run", "reconstruct", "import_reconstruction", "import_odm", "segment", "project", "measure",
                   "risk", "export", "report", "evaluate")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="debris-twin",
        description="Semantic digital twin of a jobsite: find wind-borne debris, measure it, rate its risk.",
    )
    parser.add_argument("--version", action="version", version=f"debris-twin {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f".{name}", __package__).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except DebrisTwinError as exc:
        print(f"debris-twin {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:
        reason = "disk full" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"debris-twin {args.command}: error: {where}{reason} (outputs written before are kept)", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"debris-twin {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
