"""What the headless scripts share: loading the extension from the checkout, and their arguments.

Each script runs as `blender -b -P scripts/X.py -- ARGS` and as `python scripts/X.py ARGS` (the bpy
module); both put this folder first on sys.path only in the second case, so the scripts add it.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent  # the extension's root (manifest + __init__.py)
PACKAGE = "debris_twin_extension"  # import name of the extension when loaded from ROOT


def load_extension() -> object:
    """Import the extension package from ROOT, so its relative imports (..core) resolve.

    Inside Blender's own Python the extension's pure-Python wheels (plyfile) are not installed
    unless the extension is: a wheel is a zip archive, so it is put on sys.path as it is.
    """
    try:
        import plyfile  # noqa: F401
    except ImportError:
        sys.path.extend(str(p) for p in sorted((ROOT / "wheels").glob("*.whl")))
    if PACKAGE not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            PACKAGE, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)]
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules[PACKAGE] = module
        spec.loader.exec_module(module)
    return sys.modules[PACKAGE]


def script_args(argv: Sequence[str]) -> list[str]:
    """Blender passes its own arguments first; the script's come after '--'."""
    argv = list(argv)
    return argv[argv.index("--") + 1 :] if "--" in argv else argv[1:]
