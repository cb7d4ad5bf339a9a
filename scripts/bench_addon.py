"""Time the add-on on a synthetic risk cloud: PLY import, first evaluation, one render per engine.

    .venv/bin/python scripts/bench_addon.py [--points 1000000] [--resolution 1280x720] [--samples 16]
                                            [--shape disc|sphere] [--eevee] [--keep DIR]

Targets from the add-on issue: import of 1,000,000 points under 5 s, one Cycles frame at
1280 x 720 with the default samples under 30 s. Prints one line per measurement.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _script():
    spec = importlib.util.spec_from_file_location("render_heatmaps_script", HERE / "render_heatmaps.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def synthetic_risk(path: Path, n: int, seed: int = 0) -> None:
    """A flat site with ~5 % of its points on 200 debris boxes, with per-category energies."""
    from debris_twin.io import plyio

    rng = np.random.default_rng(seed)
    side = np.sqrt(n) * 0.08  # 8 cm spacing, a typical dense drone cloud
    n_obj = 200
    per = max(1, int(0.05 * n) // n_obj)
    n_ground = n - n_obj * per
    xyz = np.empty((n, 3))
    xyz[:n_ground, :2] = rng.uniform(0, side, (n_ground, 2))
    xyz[:n_ground, 2] = rng.normal(0, 0.02, n_ground)
    cls = np.zeros(n, np.uint8)
    inst = np.full(n, -1, np.int32)
    vol = np.zeros(n, np.float32)
    ke = np.zeros((n, 5), np.float32)
    speeds = np.array([33.1, 42.9, 49.6, 58.1, 70.2])
    for k in range(n_obj):
        sl = slice(n_ground + k * per, n_ground + (k + 1) * per)
        centre = rng.uniform(0.05 * side, 0.95 * side, 2)
        size = rng.uniform(0.5, 3.0, 3)
        xyz[sl] = np.column_stack([centre + rng.uniform(-0.5, 0.5, (per, 2)) * size[:2], rng.uniform(0, size[2], per)])
        cls[sl] = 1 + k % 5
        inst[sl] = k
        vol[sl] = np.prod(size)
        ke[sl] = 0.5 * rng.uniform(30, 900) * vol[sl][0] * speeds**2
    fields = {"class": cls, "confidence": rng.uniform(0.4, 1.0, n).astype(np.float32), "instance": inst, "volume": vol}
    fields.update({f"ke_cat{k + 1}": ke[:, k] for k in range(5)})
    plyio.write_ply(path, plyio.PointCloud(plyio.make_points(xyz, **fields), plyio.GeoOrigin(lat=25.76, lon=-80.19)))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--points", type=int, default=1_000_000)
    p.add_argument("--resolution", default="1280x720")
    p.add_argument("--samples", type=int, default=16, help="render_heatmaps.py's default")
    p.add_argument("--shape", choices=("disc", "sphere"), default="disc")
    p.add_argument("--eevee", action="store_true", help="also time one EEVEE frame (slow via software GL)")
    p.add_argument("--keep", type=Path, help="keep the PLY and renders here")
    args = p.parse_args()
    width, height = (int(v) for v in args.resolution.split("x"))

    import bpy

    script = _script()
    script.load_extension()
    pkg = script.PACKAGE
    cloudmod = importlib.import_module(f"{pkg}.addon.cloud")
    scene = importlib.import_module(f"{pkg}.addon.scene")
    render_output = importlib.import_module(f"{pkg}.addon.render_output")
    nodes = importlib.import_module(f"{pkg}.addon.nodes")

    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_addon_"))
    work.mkdir(parents=True, exist_ok=True)
    ply = work / "bench_risk.ply"
    t = time.perf_counter()
    synthetic_risk(ply, args.points)
    print(f"wrote {args.points:,} points ({ply.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t:.1f} s")

    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    t = time.perf_counter()
    obj, _ = cloudmod.import_cloud(ply, shape=args.shape.upper())
    t_import = time.perf_counter() - t
    print(f"import (read PLY, mesh, {len(obj.data.attributes)} attributes, node setup): {t_import:.2f} s")
    t = time.perf_counter()
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    tris = sum(len(p.vertices) - 2 for p in evaluated.data.polygons) if args.points <= 200_000 else None
    t_eval = time.perf_counter() - t
    print(f"first evaluation (geometry nodes, realised {args.shape}s): {t_eval:.2f} s"
          + (f", {tris:,} triangles" if tris else ""))  # fmt: skip
    print(f"import + first evaluation: {t_import + t_eval:.2f} s (target < 5 s for 1,000,000 points)")

    render_output.configure(sc, engine="cycles", samples=args.samples, resolution=(width, height))
    cam = scene.frame_view(sc, obj, "OBLIQUE")
    scene.build_hud(sc, cam, [scene.hud_state(obj, cloudmod.mode_of(obj), category=cloudmod.category_of(obj))])
    for label, category in (("first frame", 3), ("next frame, other category", 5)):
        cloudmod.set_category(obj, category)
        scene.build_hud(sc, cam, [scene.hud_state(obj, "KE", category=category)])
        seconds = render_output.render_still(sc, work / f"cycles_cat{category}.png")
        print(f"Cycles {width}x{height}, {args.samples} samples, {label}: {seconds:.1f} s (target < 30 s)")
    if args.eevee:
        render_output.configure(sc, engine="eevee", samples=args.samples, resolution=(width, height))
        seconds = render_output.render_still(sc, work / "eevee.png")
        print(f"EEVEE {width}x{height}, {args.samples} samples: {seconds:.1f} s")
    print(f"radius input {nodes.get_input(obj, 'Point radius')} (0 = by local spacing); files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
