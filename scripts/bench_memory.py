"""Benchmark: each stage's memory estimate against its measured peak, at larger clouds.

    python scripts/bench_memory.py [--points 2000000 10000000] [--workers 2]

Per size: a synthetic site (the standard objects, a regular ground; sample_site) of about that many
points, 3 x 3 label views straight down from 7 m (640 x 480); project_labels and measure_cloud are run in a
child process each, and the table gives the estimate (project_memory_estimate, measure_memory_estimate) and
the measured peaks: tracemalloc's (numpy's allocations, what the models are fitted to) and the process's
resident growth (VmHWM over the resident size before the call: with the interpreter's own allocations).
tests/test_memory_plan.py checks the same at small sizes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import gc, json, sys, tracemalloc
from pathlib import Path
import numpy as np
sys.path.insert(0, "tests")
from sites import standard_objects
from debris_twin.io.cameras import Camera, View
from debris_twin.io.tables import load_classes
from debris_twin.pipeline.runwatch import GB
from debris_twin.stages.measure import MeasureParams, measure_cloud, measure_memory_estimate
from debris_twin.stages.project import project_labels
from debris_twin.synth.synthetic import GroundPlane, SyntheticSite, sample_site

stage, points, workers = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
site = SyntheticSite((-6.0, 6.0, -5.5, 5.5), [GroundPlane(0.0, 30.0)], standard_objects(1))
spacing = 0.02 * (660000 / points) ** 0.5  # the standard site gives 0.66 M points at 2 cm
cloud = sample_site(site, spacing=spacing, noise=0.01, seed=1)
cam = Camera("SIMPLE_PINHOLE", 640, 480, (500.0, 320.0, 240.0))
R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
views = [View(f"v{i}{j}.jpg", cam, R, -R @ np.array([x, y, 7.0]))
         for i, x in enumerate((-3.0, 0.0, 3.0)) for j, y in enumerate((-3.0, 0.0, 3.0))]
rng = np.random.default_rng(0)
labels = {v.stem: rng.integers(0, 6, size=(480, 640), dtype=np.uint8) for v in views}
small = sample_site(site, spacing=0.1, seed=1)
classes = load_classes()
if stage == "project":  # imports and caches first
    project_labels(small.xyz, views, labels, workers=1)
    xyz = cloud.xyz
else:
    measure_cloud(small, classes)
gc.collect()

def rss():
    return int(Path("/proc/self/statm").read_text().split()[1]) * 4096

before = rss()
Path("/proc/self/clear_refs").write_text("5")
tracemalloc.start()
if stage == "project":
    out = project_labels(xyz, views, labels, workers=workers)
    estimate = out.memory["estimate_gb"] * GB
else:
    params = MeasureParams()
    measure_cloud(cloud, classes, params)
    cells = float(np.prod(np.floor(np.ptp(cloud.xyz[:, :2], axis=0) / params.grid_size) + 1))
    estimate = measure_memory_estimate(len(cloud), cells)
peak = tracemalloc.get_traced_memory()[1]
tracemalloc.stop()
status = Path("/proc/self/status").read_text().splitlines()
hwm = next(int(l.split()[1]) * 1024 for l in status if l.startswith("VmHWM"))
print(json.dumps({"points": len(cloud), "estimate": estimate, "traced": peak, "rss": hwm - before}))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[2_000_000, 10_000_000])
    parser.add_argument("--workers", type=int, default=2, help="project's threads (default %(default)s)")
    args = parser.parse_args()
    print(f"{'stage':<8} {'points':>10} {'estimate MB':>12} {'traced MB':>10} {'ratio':>6} {'RSS growth MB':>14}")
    for points in args.points:
        for stage in ("project", "measure"):
            done = subprocess.run([sys.executable, "-c", CHILD, stage, str(points), str(args.workers)],
                                  capture_output=True, text=True, check=True)  # fmt: skip
            r = json.loads(done.stdout.strip().splitlines()[-1])
            print(f"{stage:<8} {r['points']:>10} {r['estimate'] / 2**20:>12.1f} {r['traced'] / 2**20:>10.1f} "
                  f"{r['traced'] / r['estimate']:>6.2f} {r['rss'] / 2**20:>14.1f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
