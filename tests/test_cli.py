"""Bad input: one line naming the file and the problem, a non-zero exit, nothing half-written."""

import subprocess
import sys

import numpy as np
import pytest

from debris_twin.cli.main import main
from debris_twin.io.plyio import PointCloud, make_points, write_ply
from sites import standard_site


@pytest.fixture(scope="module")
def good_cloud():
    return standard_site(0.0)[1]


def _measure_fails(capsys, cloud_path, outdir, expected):
    code = main(["measure", str(cloud_path), "-o", str(outdir)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert str(cloud_path) in err
    assert expected in err
    assert "Traceback" not in err
    assert not outdir.exists() or list(outdir.iterdir()) == []


def _with(cloud, **changes):
    points = cloud.points.copy()
    for name, values in changes.items():
        points[name] = values
    return PointCloud(points, cloud.geo, dict(cloud.meta))


def test_empty_cloud(tmp_path, capsys):
    write_ply(tmp_path / "empty.ply", PointCloud(make_points(np.zeros((0, 3)), **{"class": np.zeros(0, np.uint8)})))
    _measure_fails(capsys, tmp_path / "empty.ply", tmp_path / "out", "no points")


def test_no_ground(tmp_path, capsys, good_cloud):
    cls = good_cloud.points["class"]
    write_ply(tmp_path / "c.ply", PointCloud(good_cloud.points[cls != 0]))
    _measure_fails(capsys, tmp_path / "c.ply", tmp_path / "out", "no ground")


def test_missing_class_property(tmp_path, capsys):
    write_ply(tmp_path / "c.ply", PointCloud(make_points(np.random.default_rng(0).random((50, 3)))))
    _measure_fails(capsys, tmp_path / "c.ply", tmp_path / "out", "'class' is missing")


def test_class_not_in_table(tmp_path, capsys, good_cloud):
    cls = good_cloud.points["class"].copy()
    cls[:3] = 9
    write_ply(tmp_path / "c.ply", _with(good_cloud, **{"class": cls}))
    _measure_fails(capsys, tmp_path / "c.ply", tmp_path / "out", "class ids [9] are not in the class table")


def test_nan_coordinates(tmp_path, capsys, good_cloud):
    z = good_cloud.points["z"].copy()
    z[[10, 20]] = np.nan
    write_ply(tmp_path / "c.ply", _with(good_cloud, z=z))
    _measure_fails(capsys, tmp_path / "c.ply", tmp_path / "out", "2 points have non-finite coordinates")


def test_truncated_file(tmp_path, capsys, good_cloud):
    write_ply(tmp_path / "c.ply", good_cloud)
    data = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[: len(data) // 2])
    _measure_fails(capsys, tmp_path / "t.ply", tmp_path / "out", "truncated")


def test_missing_file(tmp_path, capsys):
    _measure_fails(capsys, tmp_path / "nope.ply", tmp_path / "out", "no such file")


def test_unscaled_reconstruction_is_refused(tmp_path, capsys, good_cloud):
    write_ply(tmp_path / "c.ply", PointCloud(good_cloud.points, None, {"unscaled": True}))
    _measure_fails(capsys, tmp_path / "c.ply", tmp_path / "out", "not metric")


def test_bad_run_keeps_earlier_outputs(tmp_path, capsys, good_cloud):
    write_ply(tmp_path / "good.ply", good_cloud)
    assert main(["measure", str(tmp_path / "good.ply"), "-o", str(tmp_path / "out")]) == 0
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    (tmp_path / "bad.ply").write_bytes(b"not a ply")
    assert main(["measure", str(tmp_path / "bad.ply"), "-o", str(tmp_path / "out")]) == 2
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == before
    assert "not a PLY file" in capsys.readouterr().err


def test_risk_without_measure(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["risk", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "debris.csv: no such file" in err


def test_bad_class_table_option(tmp_path, capsys, good_cloud):
    write_ply(tmp_path / "c.ply", good_cloud)
    (tmp_path / "t.toml").write_text("[[class]]\nid = 0\nname = 'ground'\n")
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(tmp_path / "out"), "--classes",
                 str(tmp_path / "t.toml")]) == 2  # fmt: skip
    assert "id 0 is fixed as 'background'" in capsys.readouterr().err


def test_console_script_help():
    for command in ([], ["measure"], ["risk"]):
        done = subprocess.run([sys.executable, "-m", "debris_twin.cli.main", *command, "--help"], capture_output=True,
                              text=True, check=False)  # fmt: skip
        assert done.returncode == 0
        assert "usage: debris-twin" in done.stdout
