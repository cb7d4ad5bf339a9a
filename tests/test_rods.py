"""Rods measured by the fit of their section (core/rods.py): lying pipes of 0.05-0.30 m alone and in
bundles of 3-20, and girders 0.1-0.6 m deep, at 2 cm spacing and 1 cm noise with only the visible
surfaces, on flat and 10 degree ground: each within 10 % of its 2.5D envelope.

`.venv/bin/python tests/test_rods.py` prints the figures of docs/rods.md: each case's error with the grid
alone and with the fit.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from debris_twin.io.debris_table import MEASURE_COLUMNS
from debris_twin.io.plyio import PointCloud, make_points
from debris_twin.io.tables import load_classes
from debris_twin.stages import rods
from debris_twin.stages.measure import measure_cloud, table_rows
from debris_twin.synth.synthetic import (
    GroundPlane,
    SiteObject,
    SyntheticSite,
    bundle_envelope_volume,
    pipe_bundle,
    sample_site,
)

CLASSES = load_classes()
SLOPES = (0.0, 10.0)
PIPE_DIAMETERS = (0.05, 0.08, 0.1143, 0.1683, 0.30)
# (depth, flange width, flange thickness, web thickness): W4x13 to W24x55-like sections
GIRDERS = ((0.10, 0.10, 0.008, 0.005), (0.20, 0.13, 0.009, 0.006), (0.31, 0.165, 0.011, 0.0066),
           (0.45, 0.19, 0.016, 0.009), (0.60, 0.23, 0.020, 0.011))  # fmt: skip
# (pipe diameter, pipes per layer from the ground up): bundles of 3, 5, 6, 10 and 20
BUNDLES = ((0.05, [2, 1]), (0.08, [5]), (0.1143, [3, 2, 1]), (0.1683, [4, 3, 2, 1]), (0.1143, [6, 5, 4, 3, 2]),
           (0.30, [2, 1]))  # fmt: skip


def _pipe_class(diameter: float) -> int:
    return 3 if diameter < 0.15 else 5  # PVC to 6 in, steel above: both round


def _row(slope: float, kind: str) -> tuple[SyntheticSite, list[list[SiteObject]]]:
    """A site with one case per group of objects, 2.2 m apart across their axes, at varied yaws."""
    ground = GroundPlane(slope, 30.0)
    groups: list[list[SiteObject]] = []
    if kind == "pipes":
        for i, d in enumerate(PIPE_DIAMETERS):
            groups.append([SiteObject("pipe", _pipe_class(d), 2.2 * i, 0.0, 3.0, d, d, yaw_deg=80 + 23 * i)])
    elif kind == "girders":
        for i, (depth, flange, tf, tw) in enumerate(GIRDERS):
            groups.append([SiteObject("ibeam", 1, 2.2 * i, 0.0, 4.0, flange, depth, yaw_deg=75 + 17 * i,
                                      flange_thickness=tf, web_thickness=tw)])  # fmt: skip
    else:
        for i, (d, layers) in enumerate(BUNDLES):
            groups.append(pipe_bundle(_pipe_class(d), 2.6 * i, 0.0, 3.0, d, layers, yaw_deg=70 + 19 * i, ground=ground))
    objects = [o for g in groups for o in g]
    xs = [o.x for o in objects]
    site = SyntheticSite((min(xs) - 2.5, max(xs) + 2.5, -3.0, 3.0), [ground], objects)
    return site, groups


def _upper_three_quarters(site: SyntheticSite, spacing: float, noise: float, seed: int) -> PointCloud:
    """A lying pipe as a drone survey's cloud holds it: points evenly `spacing` apart over the upper three
    quarters of its surface (to 45 degrees under its sides) and over the ground that is not under it.
    Made independently of the ray casting of sample_site: the flanks are as dense as the top, as in the
    cloud that issue #29 measured 18-23 % high with the grid."""
    rng = np.random.default_rng(seed)
    points, cls, inst = [], [], []
    xmin, xmax, ymin, ymax = site.extent
    gx, gy = np.meshgrid(np.arange(xmin, xmax, spacing), np.arange(ymin, ymax, spacing))
    plan = np.column_stack([gx.ravel(), gy.ravel()]) + rng.uniform(0, spacing, (gx.size, 2))
    ground = np.column_stack([plan, site.ground_height(plan[:, 0], plan[:, 1])])
    seen = np.ones(len(ground), dtype=bool)
    for index, obj in enumerate(site.objects):
        origin, rot = site.object_frame(obj)
        r = obj.width / 2
        local = (ground - origin) @ rot
        seen &= ~((np.abs(local[:, 0]) <= obj.length / 2) & (np.abs(local[:, 1]) <= r))
        arc = 1.5 * math.pi * r
        u, s = np.meshgrid(np.arange(0, obj.length, spacing), np.arange(0, arc, spacing))
        u = u.ravel() + rng.uniform(0, spacing, u.size) - obj.length / 2
        theta = (s.ravel() + rng.uniform(0, spacing, s.size)) / r - 0.75 * math.pi  # from the top
        keep = (np.abs(u) <= obj.length / 2) & (np.abs(theta) <= 0.75 * math.pi)
        on_pipe = np.column_stack([u, r * np.sin(theta), r + r * np.cos(theta)])[keep]
        points.append(origin + on_pipe @ rot.T)
        cls.append(np.full(len(on_pipe), obj.class_id, dtype=np.uint8))
        inst.append(np.full(len(on_pipe), index, dtype=np.int32))
    points.append(ground[seen])
    cls.append(np.zeros(int(seen.sum()), dtype=np.uint8))
    inst.append(np.full(int(seen.sum()), -1, dtype=np.int32))
    xyz = np.concatenate(points) + rng.normal(0.0, noise, (sum(len(p) for p in points), 3))
    pts = make_points(xyz, **{"class": np.concatenate(cls), "true_instance": np.concatenate(inst)})
    return PointCloud(pts, None, {"synthetic": True})


@functools.lru_cache(maxsize=16)
def _cases(kind: str, slope: float, view: str = "rays", fit: bool = True) -> tuple[tuple[str, float, object], ...]:
    """(case, true envelope volume, measured object) per case of a site; `fit` False: the grid alone."""
    site, groups = _row(slope, kind)
    if view == "rays":
        cloud = sample_site(site, spacing=0.02, noise=0.01, seed=int(7 + slope))
    else:
        cloud = _upper_three_quarters(site, spacing=0.02, noise=0.01, seed=int(11 + slope))
    original = rods.fit_rod
    try:
        if not fit:
            rods.fit_rod = lambda *args, **kwargs: None
        result = measure_cloud(cloud, CLASSES)
    finally:
        rods.fit_rod = original
    out = []
    for group in groups:
        centre = np.mean([[o.x, o.y] for o in group], axis=0)
        obj = min(result.objects, key=lambda o: math.hypot(o.x - centre[0], o.y - centre[1]))
        assert math.hypot(obj.x - centre[0], obj.y - centre[1]) < 0.5, "a case was not found"
        first = group[0]
        if len(group) > 1:
            name, truth = f"bundle of {len(group)} x {first.width:.3f} m", bundle_envelope_volume(site, group)
        elif first.kind == "pipe":
            name, truth = f"pipe {first.width:.3f} m", first.envelope_volume
        else:
            name, truth = f"girder {first.height:.2f} x {first.width:.3f} m", first.envelope_volume
        out.append((name, truth, obj))
    assert len({id(o) for _, _, o in out}) == len(out), "two cases measured as one object"
    return tuple(out)


def _check(cases, methods: tuple[str, ...]) -> None:
    for name, truth, obj in cases:
        error = obj.volume_m3 / truth - 1
        assert abs(error) <= 0.10, f"{name}: {error:+.1%} by {obj.volume_method}"
        assert obj.volume_method in methods, f"{name}: measured by {obj.volume_method}"
        # The stated uncertainty is the method's, and honest: the error is within three of it.
        assert abs(obj.volume_m3 - truth) <= 3 * obj.volume_err_m3, f"{name}: {error:+.1%}, sigma {obj.volume_err_m3}"


@pytest.mark.parametrize("slope", SLOPES)
@pytest.mark.parametrize("view", ["rays", "upper_three_quarters"])
def test_single_pipes_are_fitted_circles_within_ten_percent(slope, view):
    _check(_cases("pipes", slope, view), ("cylinder",))


@pytest.mark.parametrize("slope", SLOPES)
def test_bundles_are_their_outline_within_ten_percent(slope):
    cases = _cases("bundles", slope)
    _check(cases, ("outline", "cylinder"))
    # Bundles of five and more are no circle; three small pipes may pass for one (its volume is still right).
    assert all(obj.volume_method == "outline" for name, _, obj in cases if not name.startswith("bundle of 3 "))


@pytest.mark.parametrize("slope", SLOPES)
def test_girders_are_fitted_rectangles_within_ten_percent(slope):
    _check(_cases("girders", slope), ("rectangle",))


def test_the_fit_states_a_smaller_uncertainty_than_the_grid():
    # The grid's uncertainty is the outline's (a pipe two cells wide is mostly outline); the fit's is its
    # section's parameters', the base's and the ends'.
    fitted, grid = _cases("pipes", 0.0), _cases("pipes", 0.0, fit=False)
    for (name, _, f), (_, _, g) in zip(fitted, grid, strict=True):
        assert g.volume_method == "grid"
        assert f.volume_err_m3 < 0.5 * g.volume_err_m3, name


def test_a_rod_no_section_fits_keeps_the_grid_and_other_classes_the_grid():
    # A stubby thing labelled PVC pipe (no rod: shorter than three widths) and a plywood stack.
    site = SyntheticSite((-3.0, 3.0, -2.0, 2.0), [GroundPlane(4.0, 10.0)], [
        SiteObject("box", 3, -1.2, 0.0, 0.9, 0.5, 0.3, yaw_deg=20.0),
        SiteObject("box", 4, 1.3, 0.0, 2.44, 1.22, 0.18, yaw_deg=-10.0),
    ])  # fmt: skip
    result = measure_cloud(sample_site(site, spacing=0.02, noise=0.01, seed=3), CLASSES)
    assert sorted(o.volume_method for o in result.objects) == ["grid", "grid"]


def test_debris_csv_says_which_method_measured_each_object():
    cases = _cases("pipes", 0.0)
    assert "volume_method" in MEASURE_COLUMNS
    assert MEASURE_COLUMNS[-1] == "volume_method"  # after the columns older readers index
    objects = [obj for _, _, obj in cases]

    class _Result:
        pass

    fake = _Result()
    fake.objects = objects
    rows = table_rows(fake)  # type: ignore[arg-type]
    assert [row["volume_method"] for row in rows] == [o.volume_method for o in objects]
    assert set(rods.METHODS) >= {row["volume_method"] for row in rows}


def _figures() -> None:
    print("| case | ground | cloud | grid | fit | method | fit sigma |")
    print("|---|---|---|---|---|---|---|")
    runs = [("pipes", "rays"), ("pipes", "upper_three_quarters"), ("bundles", "rays"), ("girders", "rays")]
    for kind, view in runs:
        for slope in SLOPES:
            grid, fitted = _cases(kind, slope, view, fit=False), _cases(kind, slope, view)
            for (name, truth, g), (_, _, f) in zip(grid, fitted, strict=True):
                print(f"| {name} | {slope:g} deg | {view.replace('_', ' ')} | {g.volume_m3 / truth - 1:+.1%} | "
                      f"{f.volume_m3 / truth - 1:+.1%} | {f.volume_method} | {f.volume_err_m3 / truth:.1%} |")


if __name__ == "__main__":
    _figures()
