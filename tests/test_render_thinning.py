"""The render draws a cloud thinned to what its image needs; the add-on's own import keeps every point."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "render_heatmaps.py"
sys.path.insert(0, str(ROOT / "scripts"))
from blender_entry import PACKAGE, load_extension  # noqa: E402

load_extension()
cloudprep = importlib.import_module(f"{PACKAGE}.addon.io.cloudprep")
plyio = importlib.import_module(f"{PACKAGE}.core.io.plyio")


def site(ground_step: float = 0.02, seed: int = 0) -> plyio.PointCloud:
    """20 x 10 m: the west half at `ground_step`, the east half five times as sparse, and a 1 m
    pipe-like strip of debris (class 4) 10 cm wide on the dense half, at the same spacing."""
    rng = np.random.default_rng(seed)
    west = np.stack(np.meshgrid(np.arange(0, 10, ground_step), np.arange(0, 10, ground_step)), -1).reshape(-1, 2)
    step = 5 * ground_step
    east = np.stack(np.meshgrid(np.arange(10, 20, step), np.arange(0, 10, step)), -1).reshape(-1, 2)
    strip = np.stack(np.meshgrid(np.arange(4, 5, ground_step), np.arange(5, 5.1, ground_step)), -1).reshape(-1, 2)
    xy = np.concatenate([west, east, strip])
    z = np.concatenate([rng.normal(0, 0.005, len(west) + len(east)), np.full(len(strip), 0.1)])
    cls = np.concatenate([np.zeros(len(west) + len(east), np.uint8), np.full(len(strip), 4, np.uint8)])
    return plyio.PointCloud(plyio.make_points(np.column_stack([xy, z]), **{"class": cls,
                                              "volume": np.zeros(len(xy), np.float32)}))  # fmt: skip


def test_the_budget_is_two_points_per_pixel():
    assert cloudprep.render_point_budget((960, 600)) == 1_152_000  # what `run` renders at
    assert cloudprep.render_point_budget((1280, 720), per_pixel=1) == 921_600


def test_thinning_keeps_at_most_the_budget_evenly_and_the_cloud_whole_below_it():
    cloud = site()
    n = len(cloud)
    assert n > 250_000
    cloud = cloud.with_fields(row=np.arange(n))
    same, side = cloudprep.thin(cloud, n)
    assert same is cloud and side is None  # within the budget: untouched
    thinned, side = cloudprep.thin(cloud, 40_000)
    assert 30_000 <= len(thinned) <= 40_000
    # Every point drawn is one of the file's, with all its properties, in file order.
    rows = thinned.points["row"]
    assert np.all(np.diff(rows) > 0) and np.array_equal(cloud.points[rows], thinned.points)
    # Cubes, not every k-th point: the dense half (2 cm) is thinned to one point per cube, the sparse
    # half (10 cm apart, more than the side) keeps all it had; every 7th point would leave it 1/7.
    xy = thinned.xyz[:, :2]
    dense, sparse = (xy[:, 0] < 10).sum(), (xy[:, 0] >= 10).sum()
    assert 0.04 < side < 0.1
    assert dense == pytest.approx(100 / side**2, rel=0.15)
    assert sparse >= 0.95 * (cloud.xyz[:, 0] >= 10).sum()
    # The small object keeps points in proportion to its area: it stays drawn.
    strip = thinned.points["class"] == 4
    assert strip.sum() >= 0.5 * (1.0 * 0.1) / side**2


bpy = pytest.importorskip("bpy")


def test_the_interactive_import_keeps_every_point_unless_asked(tmp_path):
    cloudmod = importlib.import_module(f"{PACKAGE}.addon.cloud")
    cloud = site(ground_step=0.05)
    path = tmp_path / "risk.ply"
    plyio.write_ply(path, cloud)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    whole, _ = cloudmod.import_cloud(path)
    assert len(whole.data.vertices) == len(cloud) == whole["dt_points_in_file"] and "dt_thinned_to_m" not in whole
    thinned, _ = cloudmod.import_cloud(path, max_points=5_000)
    assert len(thinned.data.vertices) == thinned["dt_points"] <= 5_000
    assert thinned["dt_points_in_file"] == len(cloud)
    # The discs grow with the spacing, so that the thinned cloud still closes up.
    assert thinned["dt_spacing"] > 2 * whole["dt_spacing"]
    # Asked for in the import dialog.
    extension = load_extension()
    extension.register()
    try:
        assert bpy.ops.debris_twin.import_cloud(filepath=str(path), max_points=3_000, setup_view=False) == {"FINISHED"}
        assert 0 < bpy.context.view_layer.objects.active["dt_points"] <= 3_000
    finally:
        extension.unregister()


def test_the_render_script_draws_a_thinned_cloud_and_says_so(tmp_path):
    cloud = site(ground_step=0.05)
    path = tmp_path / "risk.ply"
    ke = {f"ke_cat{k}": np.where(cloud.points["class"] > 0, 100.0 * k, 0).astype(np.float32) for k in range(1, 6)}
    plyio.write_ply(path, cloud.with_fields(**ke))
    out = tmp_path / "renders"
    env = dict(os.environ, HOME=str(tmp_path))
    res = subprocess.run([sys.executable, str(SCRIPT), str(path), "-o", str(out), "--resolution", "64x48",
                          "--samples", "1", "--category", "3", "--view", "top"],
                         capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr
    budget = 2 * 64 * 48
    drawn = json.loads((out / "renders.json").read_text())["points"]
    assert drawn["in_file"] == len(cloud) and 0.6 * budget < drawn["drawn"] <= budget
    assert f"of the {len(cloud):,} points, one per" in res.stdout
    assert f"(at most {budget:,}: 2 per pixel of 64x48)" in res.stdout
    assert (out / "top_ke_cat3.png").is_file()
    res = subprocess.run([sys.executable, str(SCRIPT), str(path), "-o", str(out), "--resolution", "64x48",
                          "--samples", "1", "--category", "3", "--view", "top", "--max-points", "0"],
                         capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert json.loads((out / "renders.json").read_text())["points"]["drawn"] == len(cloud)
