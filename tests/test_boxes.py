"""Portable toilets measured as boxes where the stereo loses their white roofs (stages/boxes.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from debris_twin.io.plyio import PointCloud, make_points
from debris_twin.io.tables import load_classes
from debris_twin.stages import boxes
from debris_twin.stages.measure import measure_cloud
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site

CLASSES = load_classes()
TOILET = 2
L, W, H = 1.22, 1.12, 2.29  # the class table's unit


def _toilet_site(slope: float) -> tuple[SyntheticSite, SiteObject]:
    toilet = SiteObject("box", TOILET, 0.0, 0.0, L, W, H, yaw_deg=25.0)
    return SyntheticSite((-3.0, 3.0, -3.0, 3.0), [GroundPlane(slope, 40.0)], [toilet]), toilet


def _blank_roof(cloud: PointCloud, site: SyntheticSite, toilet: SiteObject, share: float, seed: int) -> PointCloud:
    """The cloud with `share` of the roof (a band across it) seen as the stereo sees a blank white roof: its
    points gone, and the toilet's label on mismatched depths at wall heights in their place."""
    rng = np.random.default_rng(seed)
    pts = cloud.points
    xyz = np.column_stack([pts["x"], pts["y"], pts["z"]])
    origin, rot = site.object_frame(toilet)
    local = (xyz - origin) @ rot
    roof = (pts["class"] == TOILET) & (local[:, 2] > H - 0.05)
    band = roof & (local[:, 0] > L / 2 - share * L)
    keep = ~band
    n = int(band.sum())
    wrong = local[band].copy()
    wrong[:, 2] = rng.uniform(0.3, 1.5, n)  # mismatches at the height of the walls seen from the side
    moved = make_points(origin + wrong @ rot.T, **{"class": np.full(n, TOILET, np.uint8),
                                                   "true_instance": np.zeros(n, np.int32)})  # fmt: skip
    kept = pts[keep][list(moved.dtype.names)]
    return PointCloud(np.concatenate([kept, moved]), None, {"synthetic": True})


@pytest.mark.parametrize("slope", [0.0, 10.0])
def test_a_toilet_whose_roof_the_stereo_half_missed_is_measured_as_its_box(slope):
    site, toilet = _toilet_site(slope)
    cloud = _blank_roof(sample_site(site, spacing=0.02, noise=0.01, seed=4), site, toilet, 0.5, seed=5)
    truth = L * W * H
    (obj,) = [o for o in measure_cloud(cloud, CLASSES).objects if o.class_name == "portable_toilet"]
    assert obj.volume_method == "box"
    assert abs(obj.volume_m3 / truth - 1) <= 0.10, obj.volume_m3 / truth - 1
    assert abs(obj.volume_m3 - truth) <= 2 * obj.volume_err_m3  # its stated error covers it

    # The grid alone, on the same cloud, counts the mismatched half low.
    original = boxes.fit_box
    try:
        boxes.fit_box = lambda *args, **kwargs: None
        (grid,) = [o for o in measure_cloud(cloud, CLASSES).objects if o.class_name == "portable_toilet"]
    finally:
        boxes.fit_box = original
    assert grid.volume_method == "grid"
    assert grid.volume_m3 / truth - 1 < -0.15, grid.volume_m3 / truth - 1


def test_a_compact_thing_that_is_not_a_box_keeps_the_grid():
    # A cone 2.2 m tall labelled portable toilet: its top is a point, not a roof, so no box is fitted.
    rng = np.random.default_rng(6)
    g = np.arange(-3.0, 3.0, 0.02)
    gx, gy = np.meshgrid(g, g)
    x, y = gx.ravel() + rng.uniform(0, 0.02, gx.size), gy.ravel() + rng.uniform(0, 0.02, gy.size)
    r = np.hypot(x, y)
    radius, height = 1.0, 2.2
    on = r < radius
    z = np.where(on, height * (1 - r / radius), 0.0) + rng.normal(0, 0.01, x.size)
    labels = {"class": np.where(on, TOILET, 0).astype(np.uint8), "true_instance": np.where(on, 0, -1).astype(np.int32)}
    pts = make_points(np.column_stack([x, y, z]), **labels)
    result = measure_cloud(PointCloud(pts, None, {"synthetic": True}), CLASSES)
    (obj,) = [o for o in result.objects if o.class_name == "portable_toilet"]
    assert obj.volume_method == "grid"
    assert obj.volume_m3 == pytest.approx(math.pi * radius**2 * height / 3, rel=0.10)


def test_fit_box_needs_the_top_over_a_quarter_of_the_footprint():
    weights = np.ones(100)
    heights = np.full(100, 1.0)
    heights[:30] = 2.3
    measured = np.ones(100, bool)
    interior = np.ones(100, bool)
    interior[90:] = False  # the outline's cells stay as the grid has them
    top, spread, share, raised = boxes.fit_box(heights, weights, measured, interior)
    assert top == pytest.approx(2.3) and spread == pytest.approx(0.0) and share == pytest.approx(0.30)
    assert raised == pytest.approx(60 * 1.3)
    measured[20:30] = False  # cells without points count in the footprint, not on the top
    assert boxes.fit_box(heights, weights, measured, interior) is None


def test_the_plausibility_check_judges_the_fill_the_cloud_shows_not_the_box():
    # A tall narrow block and a low slab beside it, both labelled toilet (one object): the box would raise
    # the slab to the block's top, but a thing three quarters low is no toilet, and stays unclassified for it.
    site = SyntheticSite((-3.0, 3.0, -3.0, 3.0), [GroundPlane(0.0, 40.0)], [
        SiteObject("box", TOILET, -0.95, 0.0, 0.7, 1.2, 2.3),
        SiteObject("box", TOILET, 0.35, 0.0, 1.9, 1.2, 0.15),
    ])  # fmt: skip
    (obj,) = [o for o in measure_cloud(sample_site(site, spacing=0.02, noise=0.01, seed=7), CLASSES).objects
              if o.class_name == "portable_toilet"]  # fmt: skip
    assert obj.volume_method == "box"
    assert obj.is_unclassified and "top" in obj.unclassified_reason, obj.unclassified_reason
