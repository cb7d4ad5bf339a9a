"""Benchmark `debris-twin project` at the seed paper's case-study size (run on purpose, not a test).

831,682 points and 186 views of 1600 x 1200 (the paper: 9 min for depth maps and 16 min for the
projection on a GTX 1080 Ti; the target here is both under 60 s on two CPU cores).

    .venv/bin/python scripts/bench_project.py [--workdir DIR] [--occlusion zbuffer] [--rebuild]

The synthetic site (a 100 x 100 m yard with containers, canopies, tanks and debris of every class,
from tests/test_project_scene.py) is built once into the work dir: cloud.ply (with the true class as
`truth_class`), a COLMAP binary model and one label PNG per view, rendered by ray casting on a 4 x 4
pixel grid to keep the set-up short. The projection then runs as the real command in a child process,
so its wall time and peak resident memory are the command's alone.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

from debris_twin.pipeline.workdir import WorkDir

ROOT = Path(__file__).resolve().parent.parent
N_POINTS = 831_682
WIDTH, HEIGHT = 1600, 1200


def _scene_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("project_scene", ROOT / "tests" / "test_project_scene.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["project_scene"] = module  # dataclasses look their module up while it is created
    spec.loader.exec_module(module)
    return module


def build_site(sc: ModuleType, seed: int = 7) -> object:
    """About 150 objects on 100 x 100 m: the tall ones hide debris from some of the views."""
    rng = np.random.default_rng(seed)
    objects = []

    def spot(margin: float = 4.0) -> tuple[float, float]:
        return tuple(rng.uniform(-50 + margin, 50 - margin, 2))

    for _ in range(12):  # containers and their neighbours
        x, y = spot()
        objects.append(sc.Box((x, y, 1.3), (6.0, 2.4, 2.6), 0, yaw_deg=rng.uniform(0, 180)))
    for _ in range(6):  # canopies over stored material
        x, y = spot()
        objects.append(sc.Box((x, y, 2.55), (4.0, 4.0, 0.1), 0, on_ground=False))
        objects.append(sc.Box((x, y, 0.3), (2.4, 1.2, 0.6), 4, yaw_deg=rng.uniform(0, 180)))
    for _ in range(8):
        x, y = spot()
        objects.append(sc.Cylinder((x, y, 1.5), (0, 0, 1), 0.8, 3.0, 0))
    for _ in range(25):
        x, y = spot()
        objects.append(sc.Box((x, y, 1.15), (1.2, 1.2, 2.3), 2, yaw_deg=rng.uniform(0, 90)))
    for _ in range(30):
        x, y = spot()
        objects.append(sc.Box((x, y, 0.15), (2.4, 1.2, 0.3), 4, yaw_deg=rng.uniform(0, 180)))
    for _ in range(25):
        x, y = spot()
        objects.append(sc.Box((x, y, 0.16), (rng.uniform(4, 9), 0.17, 0.31), 1, yaw_deg=rng.uniform(0, 180)))
    for cls, radius in ((3, 0.057), (5, 0.057)):
        for _ in range(22):
            x, y = spot()
            a = rng.uniform(0, np.pi)
            objects.append(sc.Cylinder((x, y, radius), (np.cos(a), np.sin(a), 0), radius, rng.uniform(3, 6), cls))
    return sc.Scene(half=50.0, objects=tuple(objects))


def build_views(camera: object) -> list:
    """132 nadir views at 40 m (12 x 11 grid) and 54 oblique ones on a ring, 186 in all."""
    from debris_twin.io.cameras import View, look_at

    views = []
    for x in np.linspace(-44, 44, 12):
        for y in np.linspace(-44, 44, 11):
            R, t = look_at((x, y, 40.0), (x, y, 0.0), up=(0.0, 1.0, 0.0))
            views.append(View(f"{len(views):04d}.jpg", camera, R, t))
    for k in range(54):
        a = 2 * np.pi * k / 54
        c = np.array([55 * np.cos(a), 55 * np.sin(a), 35.0])
        R, t = look_at(c, (0.35 * c[0], 0.35 * c[1], 0.0))
        views.append(View(f"{len(views):04d}.jpg", camera, R, t))
    return views


def prepare(workdir: Path, rebuild: bool) -> None:
    from PIL import Image
    from tqdm import tqdm

    from debris_twin.io.cameras import Camera, write_model
    from debris_twin.io.plyio import PointCloud, make_points, write_ply

    stamp = workdir / "site.json"
    if stamp.is_file() and not rebuild:
        return
    sc = _scene_module()
    t0 = time.perf_counter()
    scene = build_site(sc)
    camera = Camera("SIMPLE_RADIAL", WIDTH, HEIGHT, (1300.0, 800.0, 600.0, -0.02))
    views = build_views(camera)
    xyz, cls = scene.sample(N_POINTS, seed=1)
    rng = np.random.default_rng(2)
    grey = rng.integers(60, 200, len(xyz)).astype(np.uint8)
    points = make_points(xyz, red=grey, green=grey, blue=grey, truth_class=cls)
    write_ply(workdir / "cloud.ply", PointCloud(points))
    write_model(views, WorkDir(workdir).sparse)
    labels = workdir / "labels"
    labels.mkdir(parents=True, exist_ok=True)
    for view in tqdm(views, desc="render labels", unit="view"):
        image, _ = scene.render(view, step=4)
        Image.fromarray(image).save(labels / f"{view.stem}.png", compress_level=1)
    stamp.write_text(json.dumps({"points": len(xyz), "views": len(views), "build_s": time.perf_counter() - t0}))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/debris_twin_bench_project"))
    parser.add_argument("--occlusion", default="zbuffer", choices=("zbuffer", "none"))
    parser.add_argument("--rebuild", action="store_true", help="build the site again")
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    prepare(args.workdir, args.rebuild)
    out = args.workdir / f"labelled_{args.occlusion}.ply"
    command = [
        sys.executable, "-m", "debris_twin.cli.main", "project", str(args.workdir / "cloud.ply"),
        "--model", str(WorkDir(args.workdir).sparse), "--labels", str(args.workdir / "labels"),
        "-o", str(out), "--occlusion", args.occlusion,
    ]  # fmt: skip
    t0 = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # KiB on Linux
    if done.returncode:
        print(done.stderr, file=sys.stderr)
        return done.returncode
    from debris_twin.io.plyio import read_ply

    cloud = read_ply(out)
    right = cloud.points["class"] == cloud.points["truth_class"]
    debris = cloud.points["truth_class"] > 0
    print(done.stdout.strip())
    print(
        f"bench_project: {len(cloud)} points, occlusion {args.occlusion}: wall {wall:.1f} s (child process, "
        f"Python start and PLY I/O included), peak RSS {peak_mib:.0f} MiB; "
        f"{100 * right.mean():.2f}% of points and {100 * right[debris].mean():.2f}% of debris points right"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
