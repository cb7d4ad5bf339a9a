"""Issue #26: project and measure plan their memory. Each stage's estimate (project_memory_estimate,
measure_memory_estimate) is checked against the measured peak (tracemalloc: numpy's allocations) at two cloud
sizes, so the model cannot drift; a small --memory makes project work on fewer views at once with the same
labels, and a budget even the floor does not fit is refused in one line naming --memory."""

from __future__ import annotations

import gc
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from debris_twin.errors import InputError
from debris_twin.io.cameras import Camera, View
from debris_twin.io.tables import load_classes
from debris_twin.pipeline.runwatch import GB
from debris_twin.stages.measure import MeasureParams, measure_cloud, measure_memory_estimate
from debris_twin.stages.project import project_labels, project_memory_estimate
from debris_twin.synth.synthetic import GroundPlane, SyntheticSite, sample_site

sys.path.insert(0, str(Path(__file__).parent))
from sites import standard_objects  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo"
LOW, HIGH = 0.5, 1.5  # the measured peak over the estimate, at every size
SPACINGS = (0.04, 0.028)  # about 0.16 M and 0.34 M points
CAMERA = Camera("SIMPLE_PINHOLE", 640, 480, (500.0, 320.0, 240.0))


def _site():
    return SyntheticSite((-6.0, 6.0, -5.5, 5.5), [GroundPlane(0.0, 30.0)], standard_objects(1))


@pytest.fixture(scope="module")
def clouds():
    return {spacing: sample_site(_site(), spacing=spacing, noise=0.01, seed=1) for spacing in SPACINGS}


@pytest.fixture(scope="module")
def views():
    """3 x 3 views straight down from 7 m, each seeing part of the site, with random label images."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    out = [View(f"v{i}{j}.jpg", CAMERA, R, -R @ np.array([x, y, 7.0]))
           for i, x in enumerate((-3.0, 0.0, 3.0)) for j, y in enumerate((-3.0, 0.0, 3.0))]  # fmt: skip
    rng = np.random.default_rng(0)
    labels = {v.stem: rng.integers(0, 6, size=(CAMERA.height, CAMERA.width), dtype=np.uint8) for v in out}
    # Once first: imports and caches are no part of a stage's peak.
    project_labels(sample_site(_site(), spacing=0.1, seed=1).xyz, out, labels, workers=1)
    return out, labels


def _peak(call):  # noqa: ANN001, ANN202
    gc.collect()
    tracemalloc.start()
    try:
        value = call()
        return value, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("spacing", SPACINGS)
@pytest.mark.parametrize("workers", [1, 2])
def test_project_peak_is_near_its_estimate(clouds, views, spacing, workers):
    xyz = clouds[spacing].xyz
    projection, peak = _peak(lambda: project_labels(xyz, *views, workers=workers))
    estimate = projection.memory["estimate_gb"] * GB
    assert projection.memory["workers"] == workers and projection.memory["views_in_flight"] == 2 * workers
    assert LOW <= peak / estimate <= HIGH, (len(xyz), peak, estimate)


def test_a_small_memory_projects_fewer_views_at_once_with_the_same_labels(clouds, views):
    xyz = clouds[SPACINGS[-1]].xyz
    ample = project_labels(xyz, *views, workers=2)
    n = len(xyz)
    from debris_twin.stages.project import project_plan
    from debris_twin.stages.project_geometry import _TiledCloud

    cloud = _TiledCloud(np.asarray(xyz, np.float64))
    one = project_plan(cloud, views[0], 6, 1, float("inf"))
    one_at_a_time = project_memory_estimate(n, 6, max(cloud.selected_count(v) for v in views[0]),
                                            CAMERA.width * CAMERA.height, 1, 1)  # fmt: skip
    assert one_at_a_time < ample.memory["estimate_gb"] * GB and one["workers"] == 1
    budget_gb = one_at_a_time * 1.02 / GB
    tight, peak = _peak(lambda: project_labels(xyz, *views, workers=2, memory_gb=budget_gb))
    assert (tight.memory["workers"], tight.memory["views_in_flight"]) == (1, 1)
    assert np.array_equal(tight.labels, ample.labels) and np.array_equal(tight.confidence, ample.confidence)
    assert np.array_equal(tight.n_views, ample.n_views)
    assert peak <= HIGH * budget_gb * GB


def test_a_cloud_that_does_not_fit_one_view_at_a_time_is_refused_naming_memory(clouds, views):
    with pytest.raises(InputError, match=r"project needs about .* --memory GB"):
        project_labels(clouds[SPACINGS[0]].xyz, *views, memory_gb=0.001)


@pytest.mark.parametrize("spacing", SPACINGS)
def test_measure_peak_is_near_its_estimate(clouds, spacing):
    cloud = clouds[spacing]
    classes = load_classes()
    measure_cloud(sample_site(_site(), spacing=0.1, seed=1), classes)  # imports and caches first
    params = MeasureParams()
    _, peak = _peak(lambda: measure_cloud(cloud, classes, params))
    cells = np.prod(np.floor(np.ptp(cloud.xyz[:, :2], axis=0) / params.grid_size) + 1)
    estimate = measure_memory_estimate(len(cloud), cells)  # the cloud itself was there before the peak's count
    assert LOW <= peak / estimate <= HIGH, (len(cloud), peak, estimate)


def test_measure_refuses_a_cloud_over_its_memory_in_one_line(clouds):
    with pytest.raises(InputError, match=r"measure needs about .* --memory 0.001; give more with --memory"):
        measure_cloud(clouds[SPACINGS[0]], load_classes(), memory_gb=0.001)


@pytest.mark.parametrize("extra", [["--memory", "16"], []])
def test_run_passes_its_memory_to_project_and_measure_only_when_given(tmp_path, monkeypatch, extra):
    import debris_twin.cli.main as cli

    calls = []
    monkeypatch.setattr(cli, "main", lambda argv: calls.append(list(argv)) or 0)
    args = cli.build_parser().parse_args(["run", str(DEMO / "images"), "-o", str(tmp_path / "w"), "--truth-labels",
                                          str(DEMO / "truth" / "labels"), "--no-render", *extra])  # fmt: skip
    assert args.func(args) == 0
    by_stage = {c[0]: c for c in calls}
    for stage in ("project", "measure"):
        command = by_stage[stage]
        assert (command[command.index("--memory") + 1] if "--memory" in command else None) == (
            "16.0" if extra else None)


def test_reconstruct_memory_sets_fusions_share_unless_fusion_memory_is_given(tmp_path):
    from debris_twin.cli.main import build_parser
    from debris_twin.cli.reconstruct import _fusion_memory

    base = ["reconstruct", str(tmp_path), "-o", str(tmp_path / "w")]
    assert _fusion_memory(build_parser().parse_args(base + ["--memory", "16"])) == 9.6
    assert _fusion_memory(build_parser().parse_args(base + ["--memory", "16", "--fusion-memory", "4"])) == 4.0
    assert _fusion_memory(build_parser().parse_args(base)) is None
