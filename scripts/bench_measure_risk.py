"""Benchmark: measure and risk on a 1,000,000-point site with 50 objects (target: under 10 s, 2 cores).

    python scripts/bench_measure_risk.py [--points 1000000] [--objects 50] [--keep DIR]

Runs `debris-twin measure` and `debris-twin risk` as the user would (PLY in, CSV, PLY and five
heatmaps out) in child processes, and reports wall time and peak memory of each, and the volume
error against the generated truth per class.
"""

from __future__ import annotations

import argparse
import math
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from debris_twin.io.debris_table import read_table
from debris_twin.io.plyio import read_ply, write_ply
from debris_twin.pipeline.workdir import WorkDir
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site

FT = 0.3048


def bench_site(n_objects: int, n_points: int, seed: int = 11) -> SyntheticSite:
    """Objects of every class on a jittered grid, sized so nadir + oblique passes give n_points."""
    rng = np.random.default_rng(seed)
    columns = math.ceil(math.sqrt(n_objects * 1.4))
    rows = math.ceil(n_objects / columns)
    pitch = 3.6
    kinds = [
        lambda x, y, yaw: SiteObject("box", 4, x, y, 8 * FT, 4 * FT, int(rng.integers(2, 40)) * 0.018, yaw_deg=yaw),
        lambda x, y, yaw: SiteObject("box", 2, x, y, 1.22, 1.12, 2.29, yaw_deg=yaw),
        lambda x, y, yaw: SiteObject("pipe", 3, x, y, 2.8, 0.1143, 0.1143, yaw_deg=yaw),
        lambda x, y, yaw: SiteObject("pipe", 5, x, y, 2.8, 0.1683, 0.1683, yaw_deg=yaw),
        lambda x, y, yaw: SiteObject("ibeam", 1, x, y, 2.8, 0.165, 0.31, yaw_deg=yaw, flange_thickness=0.011,
                                     web_thickness=0.0066),
    ]  # fmt: skip
    objects = []
    for index in range(n_objects):
        r, c = divmod(index, columns)
        x = (c - (columns - 1) / 2) * pitch + rng.uniform(-0.3, 0.3)
        y = (r - (rows - 1) / 2) * pitch + rng.uniform(-0.3, 0.3)
        objects.append(kinds[index % len(kinds)](x, y, float(rng.uniform(0, 180))))
    half_x, half_y = columns * pitch / 2 + 1, rows * pitch / 2 + 1
    site = SyntheticSite((-half_x, half_x, -half_y, half_y), [GroundPlane(3.0, 40.0)], objects)
    if site.overlapping_pairs(margin=0.2):
        raise SystemExit("benchmark layout overlaps; change the seed")
    return site


def run_timed(command: list[str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
    elapsed = time.perf_counter() - start
    peak_kib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return elapsed, max(peak_kib, before) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--objects", type=int, default=50)
    parser.add_argument("--keep", type=Path, default=None, help="keep the site and outputs here")
    args = parser.parse_args()
    site = bench_site(args.objects, args.points)
    xmin, xmax, ymin, ymax = site.extent
    spacing = math.sqrt(2 * (xmax - xmin) * (ymax - ymin) / args.points)  # nadir + 4 oblique at 2x spacing
    cloud = sample_site(site, spacing=spacing, noise=0.01, seed=1)
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_measure_"))
    labelled, out = work / WorkDir.LABELLED, WorkDir(work / "out")
    write_ply(labelled, cloud)
    print(f"site {xmax - xmin:.0f} x {ymax - ymin:.0f} m, {len(cloud):,} points at {spacing * 100:.1f} cm, "
          f"{len(site.objects)} objects")  # fmt: skip
    cli = [sys.executable, "-m", "debris_twin.cli.main"]
    t_measure, mem_measure = run_timed([*cli, "measure", str(labelled), "-o", str(out.root)])
    t_risk, mem_risk = run_timed([*cli, "risk", str(out.root)])
    print(f"measure: {t_measure:.2f} s, peak {mem_measure:.0f} MiB")
    print(f"risk (5 categories, 5 heatmaps): {t_risk:.2f} s, peak {mem_risk:.0f} MiB")
    print(f"total: {t_measure + t_risk:.2f} s (target < 10 s)")

    rows = read_table(out.debris_table)
    measured = read_ply(out.measured)
    truth_of_point = cloud.points["true_instance"]
    errors: dict[str, list[float]] = {}
    for row in rows:
        members = truth_of_point[measured.points["instance"] == row["id"]]
        truth = site.objects[int(np.bincount(members + 1).argmax()) - 1]
        errors.setdefault(row["class"], []).append(row["volume_m3"] / truth.envelope_volume - 1)
    print(f"objects found: {len(rows)} of {len(site.objects)}")
    for name, values in sorted(errors.items()):
        v = np.array(values) * 100
        worst = v[np.argmax(np.abs(v))]
        print(f"  {name:<16} n={len(v):>2}  volume error mean {v.mean():+.2f} %, worst {worst:+.2f} %")


if __name__ == "__main__":
    main()
