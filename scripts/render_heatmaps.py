"""Render debris-twin heatmaps from a checkout with Blender's own binary (the add-on's render_cli).

    blender -b -P scripts/render_heatmaps.py -- RISK.ply -o OUTDIR [options]
    python scripts/render_heatmaps.py RISK.ply -o OUTDIR [options]           (bpy as a module)

The options are render_cli's (`--help`). An installed engine runs the same code as
`python -m debris_twin_extension.addon.render_cli`.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from blender_entry import PACKAGE, load_extension, script_args  # noqa: E402

if __name__ == "__main__":
    load_extension()
    sys.exit(importlib.import_module(f"{PACKAGE}.addon.render_cli").main(script_args(sys.argv)))
