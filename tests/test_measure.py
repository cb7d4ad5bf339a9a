import json
import math
import re

import numpy as np
import pytest

from debris_twin.io.plyio import PointCloud
from debris_twin.io.tables import load_classes
from debris_twin.stages.measure import MeasureParams, measure_cloud
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site
from sites import FT, standard_site, tolerance, truth_of

CLASSES = load_classes()


@pytest.mark.parametrize("slope_deg", [0.0, 10.0])
def test_every_object_found_and_measured_within_tolerance(slope_deg):
    site, cloud = standard_site(slope_deg)
    result = measure_cloud(cloud, CLASSES)
    assert len(result.objects) == len(site.objects)
    matched = set()
    for obj in result.objects:
        truth = truth_of(site, cloud, result.instance, obj.id)
        matched.add(id(truth))
        assert obj.class_id == truth.class_id
        error = obj.volume_m3 / truth.envelope_volume - 1
        assert abs(error) <= tolerance(truth), f"{obj.class_name}: {error:+.2%}"
        # The stated uncertainty is honest: the error stays within three of it.
        assert abs(obj.volume_m3 - truth.envelope_volume) <= 3 * obj.volume_err_m3
        assert obj.mass_kg == pytest.approx(obj.volume_m3 * CLASSES[obj.class_id].bulk_density_kg_m3, rel=1e-12)
        assert obj.base == "local"
    assert len(matched) == len(site.objects)
    assert [o.id for o in result.objects] == list(range(1, len(site.objects) + 1))
    volumes = [o.volume_m3 for o in result.objects]
    assert volumes == sorted(volumes, reverse=True)


def test_points_carry_their_object():
    site, cloud = standard_site(0.0)
    result = measure_cloud(cloud, CLASSES)
    true_instance = cloud.points["true_instance"]
    for obj in result.objects:
        truth = truth_of(site, cloud, result.instance, obj.id)
        of_truth = true_instance == site.objects.index(truth)
        # Nearly every point of the true object is in the measured object, and nothing else is.
        assert np.mean(result.instance[of_truth] == obj.id) > 0.99
        assert np.all(true_instance[result.instance == obj.id] == site.objects.index(truth))
        assert obj.n_points == int(np.count_nonzero(result.instance == obj.id))
        np.testing.assert_allclose(result.volume[result.instance == obj.id], obj.volume_m3, rtol=1e-6)
    assert np.all(result.instance[cloud.points["class"] == 0] == -1)
    assert np.all(result.volume[result.instance == -1] == 0)


def test_ground_plane_recovers_a_ten_degree_slope():
    _, cloud = standard_site(10.0, azimuth_deg=30.0)
    result = measure_cloud(cloud, CLASSES, MeasureParams(ground="global"))
    assert abs(result.ground_plane.slope_deg - 10.0) < 0.5
    normal = result.ground_plane.normal
    downhill_azimuth = math.degrees(math.atan2(-normal[1], -normal[0]))
    assert abs(downhill_azimuth - 30.0) < 2.0


def test_global_and_local_agree_on_a_plane():
    _, cloud = standard_site(10.0)
    local = measure_cloud(cloud, CLASSES, MeasureParams(ground="local"))
    global_ = measure_cloud(cloud, CLASSES, MeasureParams(ground="global"))
    for a, b in zip(local.objects, global_.objects, strict=True):
        assert a.volume_m3 == pytest.approx(b.volume_m3, rel=0.02)


def test_local_base_measures_an_uneven_site_that_one_plane_cannot():
    # A valley: 3 degrees down to x = 0 from both sides; objects sit away from the fold.
    objects = [
        SiteObject("box", 4, -3.0, 2.0, 8 * FT, 4 * FT, 30 * 0.018, yaw_deg=20),
        SiteObject("box", 4, 3.5, 2.0, 8 * FT, 4 * FT, 30 * 0.018, yaw_deg=70),
        SiteObject("box", 4, -3.0, -2.5, 8 * FT, 4 * FT, 10 * 0.018, yaw_deg=-30),
        SiteObject("pipe", 5, 3.5, -2.5, 3.0, 0.1143, 0.1143, yaw_deg=35),
    ]
    site = SyntheticSite((-6.5, 6.5, -5.0, 5.0), [GroundPlane(3.0, 0.0), GroundPlane(3.0, 180.0)], objects)
    cloud = sample_site(site, spacing=0.02, noise=0.01, seed=5)
    local = measure_cloud(cloud, CLASSES, MeasureParams(ground="local"))
    global_ = measure_cloud(cloud, CLASSES, MeasureParams(ground="global"))
    local_errors, global_errors = [], []
    for result, errors in ((local, local_errors), (global_, global_errors)):
        assert len(result.objects) == 4
        for obj in result.objects:
            truth = truth_of(site, cloud, result.instance, obj.id)
            errors.append(abs(obj.volume_m3 / truth.envelope_volume - 1))
    for obj, error in zip(local.objects, local_errors, strict=True):
        assert error <= tolerance(truth_of(site, cloud, local.instance, obj.id)), f"{obj.class_name}: {error:.2%}"
    # One plane is 10-30 cm off the ground under the objects across the fold.
    assert max(global_errors) > 0.3
    assert max(global_errors) > 10 * max(local_errors)


def test_clutter_beside_debris_is_not_ground():
    # A 20 ft container (background) 30 cm from a stack: its roof must not become the stack's base.
    stack = SiteObject("box", 4, 0.0, 0.0, 8 * FT, 4 * FT, 25 * 0.018, yaw_deg=0)
    container = SiteObject("box", 0, 0.0, 4 * FT / 2 + 0.3 + 2.44 / 2, 6.06, 2.44, 2.59, yaw_deg=0)
    site = SyntheticSite((-5.0, 5.0, -4.0, 5.0), [GroundPlane(5.0, 60.0)], [stack])
    cloud = sample_site(site, spacing=0.02, noise=0.01, seed=2, clutter=[container])
    result = measure_cloud(cloud, CLASSES)
    assert len(result.objects) == 1
    assert result.objects[0].volume_m3 == pytest.approx(stack.envelope_volume, rel=0.03)
    assert abs(result.ground_plane.slope_deg - 5.0) < 0.5


def test_occlusion_gap_inside_a_footprint_is_filled_not_zero():
    _, cloud = standard_site(0.0)
    site, _ = standard_site(0.0)
    stack = site.objects[2]  # 40 sheets
    xyz = cloud.xyz
    hole = (np.hypot(xyz[:, 0] - stack.x, xyz[:, 1] - stack.y) < 0.3) & (cloud.points["class"] == 4)
    holed = PointCloud(cloud.points[~hole], cloud.geo)
    result = measure_cloud(holed, CLASSES)
    obj = next(o for o in result.objects if o.class_name == "plywood" and o.height_m > 0.5)
    assert obj.filled_share > 0.05
    assert obj.volume_m3 == pytest.approx(stack.envelope_volume, rel=0.03)


def test_an_object_cut_by_the_edge_of_the_cloud_is_warned_of(tmp_path):
    site, cloud = standard_site(0.0)
    stack = site.objects[2]  # 40 sheets
    assert not [w for w in measure_cloud(cloud, CLASSES).warnings if "holds no point" in w]
    # The cloud ends across the middle of the stack, as at the demo's corner: nothing east of its centre line.
    x, y = cloud.xyz[:, 0], cloud.xyz[:, 1]
    beyond = (x > stack.x) & (x < stack.x + 3.0) & (y < stack.y + 1.5)
    cut = PointCloud(cloud.points[~beyond], cloud.geo)
    result = measure_cloud(cut, CLASSES)
    obj = next(o for o in result.objects if o.class_name == "plywood" and o.height_m > 0.5)
    assert obj.volume_m3 < 0.7 * stack.envelope_volume  # the harm the warning names
    (warning,) = [w for w in result.warnings if "holds no point" in w]
    near = re.match(r"plywood object near \((-?[\d.]+), (-?[\d.]+)\): (\d+) % of the ground within 1 m", warning)
    assert near and math.hypot(float(near[1]) - obj.x, float(near[2]) - obj.y) < 0.2, warning
    assert 15 <= int(near[3]) <= 40 and "its volume may be too small" in warning
    assert obj.unsurveyed_share == pytest.approx(int(near[3]) / 100, abs=0.006)
    assert all(o.unsurveyed_share < 0.07 for o in result.objects if o is not obj)  # the girder beside the cut: 0.06
    # The report marks that object in the list, and no other.
    from debris_twin.cli.main import main
    from debris_twin.io.plyio import GeoOrigin, write_ply

    write_ply(tmp_path / "cut.ply", PointCloud(cut.points, GeoOrigin(25.76, -80.19, 2.0)))
    out = tmp_path / "out"
    assert main(["measure", str(tmp_path / "cut.ply"), "-o", str(out)]) == 0
    assert main(["risk", str(out)]) == 0 and main(["report", str(out)]) == 0
    rows = (out / "report.html").read_text().split("<tr")
    marked = [r for r in rows if "at the edge of the survey: may be larger" in r]
    assert len(marked) == 1 and f"<td>{obj.id}</td>" in marked[0]
    # So does the GeoJSON, for the map.
    assert main(["export", str(out)]) == 0
    shares = {f["properties"]["id"]: f["properties"]["unsurveyed_share"]
              for f in json.loads((out / "objects.geojson").read_text())["features"]}  # fmt: skip
    assert shares[obj.id] == pytest.approx(obj.unsurveyed_share, abs=1e-4)
    assert max(v for k, v in shares.items() if k != obj.id) < 0.07
    # A hole more than a metre from every object is no object's business.
    corner = (x < -5.0) & (y < -4.5)
    assert not [w for w in measure_cloud(PointCloud(cloud.points[~corner], cloud.geo), CLASSES).warnings
                if "holds no point" in w]  # fmt: skip


def test_small_fragments_are_dropped():
    _, cloud = standard_site(0.0)
    points = cloud.points.copy()
    stray = np.flatnonzero(points["class"] == 0)[:: len(points) // 7][:6]
    points["class"][stray] = 3  # six lone points mislabelled as PVC pipe across the site
    result = measure_cloud(PointCloud(points, cloud.geo), CLASSES)
    assert len(result.objects) == 6
    assert np.all(result.instance[stray] == -1)


def test_a_grid_too_fine_for_memory_is_refused_with_one_that_fits():
    from debris_twin.errors import InputError

    _, cloud = standard_site(0.0)
    extent = np.ptp(cloud.xyz[:, :2], axis=0)
    with pytest.raises(InputError, match=r"site.ply: a 0.0005 m grid over this .* M cells, more than measure holds "
                                         r"\(150 M\); use --grid-size (0\.\d+) or more") as caught:  # fmt: skip
        measure_cloud(cloud, CLASSES, MeasureParams(grid_size=0.0005), where="site.ply")
    suggested = float(caught.value.args[0].split("--grid-size ")[1].split()[0])
    assert np.prod(extent / suggested) <= 150e6 * 1.05  # the size it names fits


def test_grid_size_changes_little():
    site, cloud = standard_site(0.0)
    coarse = measure_cloud(cloud, CLASSES, MeasureParams(grid_size=0.10))
    for obj in coarse.objects:
        truth = truth_of(site, cloud, coarse.instance, obj.id)
        if truth.envelope_volume >= 0.5:
            assert obj.volume_m3 == pytest.approx(truth.envelope_volume, rel=0.05)


def test_sparse_noisy_stereo_cloud_keeps_stacks_and_boxes_unbiased():
    # A 16-view stereo cloud: about 3 points per 5 cm cell, 5 cm of noise. The top of a cell is
    # then not its highest point, nor the ground its lowest (that made a stack 29 % high).
    site = SyntheticSite((-4.0, 4.0, -3.5, 3.5), [GroundPlane(2.0, 40.0)], [
        SiteObject("box", 4, -1.5, 1.5, 8 * FT, 4 * FT, 15 * 0.018, yaw_deg=20.0),
        SiteObject("box", 2, 2.0, -1.0, 1.22, 1.12, 2.29, yaw_deg=65.0),
    ])  # fmt: skip
    cloud = sample_site(site, spacing=0.04, noise=0.05, seed=5)
    result = measure_cloud(cloud, load_classes())
    assert len(result.objects) == 2
    for obj in result.objects:
        true = truth_of(site, cloud, result.instance, obj.id)
        assert obj.volume_m3 == pytest.approx(true.envelope_volume, rel=0.06), (obj.class_name, true.envelope_volume)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_girder_flange_is_a_flat_top_under_noise(seed):
    # 5 cm of stereo noise: with the rods' narrow band the median of the few points near the highest
    # rides on the noise, and this girder came out 6-10 % high (seen); its flange is flat like a
    # stack's top and takes the noise-wide band (seen -1 to +3 %).
    site = SyntheticSite((-4.0, 4.0, -3.0, 3.0), [GroundPlane(3.0, 40.0)], [
        SiteObject("ibeam", 1, 0.0, 0.0, 5.0, 0.20, 0.25, yaw_deg=25.0, flange_thickness=0.012,
                   web_thickness=0.008),
    ])  # fmt: skip
    cloud = sample_site(site, spacing=0.04, noise=0.05, seed=seed)
    (girder,) = measure_cloud(cloud, CLASSES).objects
    assert girder.volume_m3 == pytest.approx(site.objects[0].envelope_volume, rel=0.05)


def _within_plan(obj: SiteObject, n: int, rng: np.random.Generator, inset: float = 0.0):
    """x, y of n points uniform over an object's plan rectangle, `inset` in from its outline."""
    along = rng.uniform(-0.5, 0.5, n) * (obj.length - 2 * inset)
    across = rng.uniform(-0.5, 0.5, n) * (obj.width - 2 * inset)
    yaw = math.radians(obj.yaw_deg)
    return along * math.cos(yaw) - across * math.sin(yaw), along * math.sin(yaw) + across * math.cos(yaw)


def test_stereo_mismatches_under_a_stack_do_not_eat_its_footprint():
    # Stereo puts a few ground pixels beside a stack along their rays under it: background points
    # 5-30 cm below the ground inside the outline (about 100 per m2 on the case study). Each one
    # took a patch of the plan for the ground, and stacks came out 7-18 % small in area. Those
    # within hidden_inset_m of the outline stay: there they are as low as the real ground beside it.
    stack = SiteObject("box", 4, 0.0, 0.0, 8 * FT, 4 * FT, 20 * 0.018, yaw_deg=25.0)
    site = SyntheticSite((-4.0, 4.0, -3.5, 3.5), [GroundPlane(4.0, 60.0)], [stack])
    cloud = sample_site(site, spacing=0.02, noise=0.01, seed=3)
    rng = np.random.default_rng(4)
    n = int(100 * stack.length * stack.width)
    x, y = _within_plan(stack, n, rng, inset=MeasureParams().hidden_inset_m + 0.05)
    z = site.ground_height(x, y) - rng.uniform(0.05, 0.30, n)
    buried = np.zeros(n, dtype=cloud.points.dtype)
    buried["x"], buried["y"], buried["z"] = x, y, z
    noisy = PointCloud(np.concatenate([cloud.points, buried]), cloud.geo)

    result = measure_cloud(noisy, CLASSES)
    assert len(result.objects) == 1
    assert result.objects[0].volume_m3 == pytest.approx(stack.envelope_volume, rel=0.03)
    # The same points taken for ground (neither rule of _hidden_ground): what tells the two apart.
    trusting = measure_cloud(noisy, CLASSES, MeasureParams(hidden_margin_m=math.inf, covered_depth_per_height=math.inf))
    assert trusting.objects[0].volume_m3 < 0.95 * stack.envelope_volume


def test_background_under_a_tall_stack_is_not_ground_whatever_its_height():
    # The network calls the lower walls of a tall stack background in the oblique views: points from
    # the ground up to a third of the height, inside the outline (on the case study's stacks of
    # 0.7-0.8 m, about 80 per m2 of the nearest to the plan's cell centres). Not below the base, so
    # the mismatch test above keeps them, and they took 10-13 % off each of those stacks.
    stack = SiteObject("box", 4, 0.0, 0.0, 8 * FT, 4 * FT, 0.8, yaw_deg=25.0)
    site = SyntheticSite((-4.0, 4.0, -3.5, 3.5), [GroundPlane(4.0, 60.0)], [stack])
    cloud = sample_site(site, spacing=0.02, noise=0.01, seed=3)
    rng = np.random.default_rng(6)
    n = int(80 * stack.length * stack.width)
    depth = MeasureParams().covered_depth_per_height * stack.height + 0.05
    x, y = _within_plan(stack, n, rng, inset=depth)
    walls = np.zeros(n, dtype=cloud.points.dtype)
    walls["x"], walls["y"] = x, y
    walls["z"] = site.ground_height(x, y) + rng.uniform(-0.02, 0.3, n)
    noisy = PointCloud(np.concatenate([cloud.points, walls]), cloud.geo)

    result = measure_cloud(noisy, CLASSES)
    assert len(result.objects) == 1
    assert result.objects[0].volume_m3 == pytest.approx(stack.envelope_volume, rel=0.03)
    trusting = measure_cloud(noisy, CLASSES, MeasureParams(covered_depth_per_height=math.inf))
    assert trusting.objects[0].volume_m3 < 0.95 * stack.envelope_volume


def test_stray_points_above_a_stack_do_not_raise_its_top():
    # Stray points float over a stack's top: on the case study one point 13-18 cm up in 5-8 % of
    # the cells. As the highest point of its cell each one set that cell's top.
    stack = SiteObject("box", 4, 0.0, 0.0, 8 * FT, 4 * FT, 20 * 0.018, yaw_deg=25.0)
    site = SyntheticSite((-4.0, 4.0, -3.5, 3.5), [GroundPlane(4.0, 60.0)], [stack])
    cloud = sample_site(site, spacing=0.02, noise=0.01, seed=3)
    rng = np.random.default_rng(5)
    n = int(0.08 * stack.length * stack.width / 0.05**2)  # in about one cell of 12
    x, y = _within_plan(stack, n, rng)
    stray = np.zeros(n, dtype=cloud.points.dtype)
    stray["x"], stray["y"] = x, y
    stray["z"] = site.ground_height(x, y) + stack.height + rng.uniform(0.15, 0.5, n)
    stray["class"] = 4
    noisy = PointCloud(np.concatenate([cloud.points, stray]), cloud.geo)

    result = measure_cloud(noisy, CLASSES)
    assert len(result.objects) == 1
    assert result.objects[0].volume_m3 == pytest.approx(stack.envelope_volume, rel=0.02)
    trusting = measure_cloud(noisy, CLASSES, MeasureParams(stray_rise_m=math.inf))
    assert trusting.objects[0].volume_m3 > 1.04 * stack.envelope_volume


def test_a_grid_about_as_fine_as_the_points_is_warned_of_and_the_report_says_so(tmp_path):
    """On scenes/demo_labelled.ply (debris points 2.07 cm apart) a 2 cm grid leaves holes in every footprint:
    its 2.14 m3 stack measures 1.77. The measurement must say so where the report's readers see it."""
    from pathlib import Path

    from debris_twin.cli.main import main
    from debris_twin.io.plyio import read_ply

    demo = Path(__file__).resolve().parents[1] / "scenes" / "demo_labelled.ply"
    cloud = read_ply(demo)
    fine = measure_cloud(cloud, CLASSES, MeasureParams(grid_size=0.02))
    (warning,) = [w for w in fine.warnings if "finer than" in w]
    assert "debris points' spacing (2.1 cm)" in warning and "use --grid-size 0.026 or more" in warning
    assert max(o.volume_m3 for o in fine.objects if o.class_name == "plywood") < 0.9 * 2.14  # the harm it names
    assert not [w for w in measure_cloud(cloud, CLASSES).warnings if "finer than" in w]  # not at the default 5 cm
    out = tmp_path / "out"
    assert main(["measure", str(demo), "-o", str(out), "--grid-size", "0.02"]) == 0
    assert main(["risk", str(out)]) == 0 and main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert "Warnings from the measurement" in page and "use --grid-size 0.026 or more" in page
