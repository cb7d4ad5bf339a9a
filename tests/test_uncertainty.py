"""The stated volume errors: the outline term, its fit on held-out sites, and evaluate's check of it."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from debris_twin.cli.main import main
from debris_twin.io.plyio import PointCloud
from debris_twin.io.tables import load_classes
from debris_twin.stages.measure import OUTLINE_SIGMA_SPACINGS, MeasureParams, measure_cloud
from debris_twin.stages.project import point_spacing
from debris_twin.synth.evaluate import stated_error_coverage
from sites import standard_site

ROOT = Path(__file__).resolve().parents[1]
CLASSES = load_classes()


def _script():
    path = ROOT / "scripts" / "calibrate_uncertainty.py"
    spec = importlib.util.spec_from_file_location("calibrate_uncertainty", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_outline_term_follows_the_debris_spacing_and_adds_in_quadrature():
    _, cloud = standard_site(0.0)
    default = measure_cloud(cloud, CLASSES)
    debris = cloud.xyz[np.asarray(cloud.points["class"]) != 0]
    assert default.outline_sigma_m == pytest.approx(OUTLINE_SIGMA_SPACINGS * point_spacing(debris), rel=1e-6)
    assert default.summary()["outline_sigma_m"] == pytest.approx(default.outline_sigma_m, abs=1e-5)
    bare = measure_cloud(cloud, CLASSES, MeasureParams(outline_sigma_m=0.0))
    wide = measure_cloud(cloud, CLASSES, MeasureParams(outline_sigma_m=0.08))
    raster = MeasureParams().grid_size / 3 / np.sqrt(12)
    for b, d, w in zip(bare.objects, default.objects, wide.objects, strict=True):
        assert b.volume_m3 == d.volume_m3 == w.volume_m3  # only the stated error moves
        assert b.volume_err_m3 < d.volume_err_m3 < w.volume_err_m3
        # sigma^2 = other^2 + (s_outline P h)^2 with s_outline = hypot(raster, outline sigma): two
        # measurements fix the other terms and P h, and the third must follow.
        ph2 = (w.volume_err_m3**2 - b.volume_err_m3**2) / (0.08**2)
        predicted = np.sqrt(b.volume_err_m3**2 + ph2 * default.outline_sigma_m**2)
        assert d.volume_err_m3 == pytest.approx(predicted, rel=1e-6)
        assert ph2 * raster**2 <= b.volume_err_m3**2


def test_fit_recovers_the_outline_sigma_of_simulated_errors():
    script = _script()
    rng = np.random.default_rng(5)
    s0 = rng.uniform(0.005, 0.03, 600)  # m3: base, top and rasterisation terms
    s1 = np.sqrt(s0**2 + rng.uniform(0.01, 0.05, 600) ** 2)  # with one spacing of outline sigma
    k_true = 1.7
    sigma = np.sqrt(s0**2 + k_true**2 * (s1**2 - s0**2))
    errors = rng.normal(0, sigma)
    objects = [{"error_m3": e, "sigma_0": a, "sigma_1": b} for e, a, b in zip(errors, s0, s1, strict=True)]
    k = script.fit_k(objects)
    assert k == pytest.approx(k_true, rel=0.08)
    honest = script.coverage(objects, k)
    assert 0.63 < honest["within_1_sigma"] < 0.73 and 0.92 < honest["within_2_sigma"] < 0.98
    assert script.coverage(objects, 0.0)["within_2_sigma"] < 0.6
    # Errors already within their stated sigma need no outline term.
    assert script.fit_k([{**o, "error_m3": 0.1 * o["sigma_0"]} for o in objects]) == 0.0
    # A few gross misses (an object the network nearly lost) do not widen every other object's error:
    # a fit to a root mean square of one would more than double k here.
    gross = [{**o, "error_m3": 30 * o["sigma_1"]} for o in objects[:5]]
    assert script.fit_k(gross + objects) == pytest.approx(k, rel=0.05)


def test_stated_error_coverage_counts_objects_of_the_size_asked():
    objects = [
        {"true_volume_m3": 1.0, "volume_m3": 1.05, "volume_err_m3": 0.1},  # z = 0.5
        {"true_volume_m3": 1.0, "volume_m3": 0.85, "volume_err_m3": 0.1},  # 1.5
        {"true_volume_m3": 1.0, "volume_m3": 1.25, "volume_err_m3": 0.1},  # 2.5
        {"true_volume_m3": 2.0, "volume_m3": 2.09, "volume_err_m3": 0.1},  # 0.9
        {"true_volume_m3": 0.05, "volume_m3": 0.5, "volume_err_m3": 0.01},  # too small to count
    ]
    assert stated_error_coverage(objects) == {"objects": 4, "min_volume_m3": 0.1, "within_1_sigma": 0.5,
                                              "within_2_sigma": 0.75}  # fmt: skip
    assert stated_error_coverage(objects[4:]) is None


def test_a_negative_outline_sigma_is_refused(tmp_path, capsys):
    code = main(["measure", str(tmp_path / "c.ply"), "-o", str(tmp_path / "out"), "--outline-sigma", "-0.01"])
    assert code == 2
    assert "--outline-sigma must be zero or a positive number of metres, got -0.01" in capsys.readouterr().err


def test_the_scale_term_adds_three_scale_sigmas_of_each_volume_in_quadrature():
    _, cloud = standard_site(0.0)
    assert "scale_sigma" not in cloud.meta
    unknown = measure_cloud(cloud, CLASSES)
    assert unknown.scale_sigma is None and unknown.summary()["scale_sigma"] is None
    # A copy: standard_site's clouds are cached and shared with the other tests.
    cloud = PointCloud(cloud.points, cloud.geo, {**cloud.meta, "scale_sigma": 0.01})  # as reconstruct writes it
    from_meta = measure_cloud(cloud, CLASSES)
    given = measure_cloud(cloud, CLASSES, MeasureParams(scale_sigma=0.02))  # the option wins over the metadata
    assert from_meta.summary()["scale_sigma"] == 0.01 and given.scale_sigma == 0.02
    for u, m, g in zip(unknown.objects, from_meta.objects, given.objects, strict=True):
        assert u.volume_m3 == m.volume_m3 == g.volume_m3
        assert m.volume_err_m3 == pytest.approx(np.hypot(u.volume_err_m3, 0.03 * u.volume_m3), rel=1e-9)
        assert g.volume_err_m3 == pytest.approx(np.hypot(u.volume_err_m3, 0.06 * u.volume_m3), rel=1e-9)


@pytest.mark.parametrize("value", [-0.01, 1.5])
def test_a_scale_sigma_outside_zero_to_one_is_refused(tmp_path, capsys, value):
    code = main(["measure", str(tmp_path / "c.ply"), "-o", str(tmp_path / "out"), "--scale-sigma", str(value)])
    assert code == 2
    assert f"--scale-sigma must be a fraction from 0 to 1, got {value}" in capsys.readouterr().err


def test_a_bad_scale_sigma_in_the_metadata_names_the_file(tmp_path):
    from debris_twin.errors import InputError

    _, cloud = standard_site(0.0)
    cloud = PointCloud(cloud.points, cloud.geo, {**cloud.meta, "scale_sigma": "big"})
    with pytest.raises(InputError, match=r"c\.ply: scale_sigma in the metadata must be a fraction"):
        measure_cloud(cloud, CLASSES, where="c.ply")
