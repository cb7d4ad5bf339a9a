"""Nothing silent: a work folder whose files do not belong together, a table edited or torn, coordinates
that cannot hold their precision and a grid that cannot measure are refused with one line, exit 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from debris_twin.cli.main import main
from debris_twin.io.debris_table import read_table
from debris_twin.io.plyio import GeoOrigin, read_ply, write_ply
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site
from sites import FT

ORIGIN = GeoOrigin(lat=29.7604, lon=-95.3698, alt=15.0)


def _site(seed: int, stack_sheets: int = 20):
    objects = [SiteObject("box", 4, -2.0, 0.0, 8 * FT, 4 * FT, stack_sheets * 0.018, yaw_deg=30),
               SiteObject("pipe", 5, 2.5, 1.0, 3.0, 0.1143, 0.1143, yaw_deg=80),
               SiteObject("box", 2, 2.0, -2.5, 1.22, 1.12, 2.29)]  # fmt: skip
    site = SyntheticSite((-5.0, 5.0, -5.0, 4.0), [GroundPlane(4.0, 20.0)], objects, geo=ORIGIN)
    return sample_site(site, spacing=0.03, noise=0.01, seed=seed)


def _finished(root, cloud, heatmaps: bool = False):
    root.mkdir(parents=True, exist_ok=True)
    write_ply(root / "labelled.ply", cloud)
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root)]) == 0
    assert main(["risk", str(root)] + ([] if heatmaps else ["--no-heatmaps"])) == 0
    return root


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Two finished work folders of the same site, measured from slightly different clouds."""
    base = tmp_path_factory.mktemp("runs")
    return _finished(base / "a", _site(4)), _finished(base / "b", _site(5, stack_sheets=24))


def _fails_in_one_line(capsys, argv, *expected):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for text in expected:
        assert text in err, err
    return err


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


@pytest.mark.parametrize("reader", ["report", "export"])
def test_a_table_with_rows_removed_or_only_its_header_is_refused(tmp_path, two_runs, capsys, reader):
    work = _copy(two_runs[0], tmp_path / "w")
    lines = (work / "debris.csv").read_text().splitlines(keepends=True)
    (work / "debris.csv").write_text("".join(lines[:-1]))
    _fails_in_one_line(capsys, [reader, str(work)], "debris.csv: not the table risk wrote with", "risk.ply")
    (work / "debris.csv").write_text(lines[0])
    _fails_in_one_line(capsys, [reader, str(work)], "not the table risk wrote with")


@pytest.mark.parametrize(("column", "value", "expected"), [
    ("mass_kg", "nan", "mass_kg is nan"),
    ("volume_m3", "-0.5", "volume_m3 is negative"),
    ("ke_cat3_J", "inf", "ke_cat3_J must be a finite number >= 0"),
    ("latitude", "95.000000000", "latitude is 95.000000000, beyond +-90 degrees"),
    ("easting", "nan", "easting is nan"),
])  # fmt: skip
@pytest.mark.parametrize("reader", ["risk", "report", "export"])
def test_a_value_out_of_range_is_refused_by_every_reader(tmp_path, two_runs, capsys, column, value, expected, reader):
    work = _copy(two_runs[0], tmp_path / "w")
    lines = (work / "debris.csv").read_text().splitlines()
    header = lines[0].split(",")
    if column not in header:
        pytest.skip("column not in the table")
    cells = lines[1].split(",")
    cells[header.index(column)] = value
    lines[1] = ",".join(cells)
    (work / "debris.csv").write_text("\n".join(lines) + "\n")
    _fails_in_one_line(capsys, [reader, str(work)], "debris.csv: line 2", expected)


@pytest.mark.parametrize("reader", ["risk", "report", "export"])
def test_a_binary_or_cut_table_is_one_line(tmp_path, two_runs, capsys, reader):
    work = _copy(two_runs[0], tmp_path / "w")
    (work / "debris.csv").write_bytes(bytes(range(256)) * 4)
    _fails_in_one_line(capsys, [reader, str(work)], "debris.csv", "not a text table")
    text = _copy(two_runs[0], tmp_path / "v") / "debris.csv"
    content = text.read_text()
    text.write_text(content[: len(content) * 2 // 3])
    _fails_in_one_line(capsys, [reader, str(text.parent)], "debris.csv: line")


def test_a_torn_measure_new_cloud_beside_the_old_table_is_refused(tmp_path, two_runs, capsys):
    # What Ctrl-C between measure's two writes leaves: the other run's measured.ply beside this table.
    work = _copy(two_runs[0], tmp_path / "w")
    for name in ("risk.ply", "site.laz", "objects.geojson"):
        (work / name).unlink(missing_ok=True)
    shutil.copy(two_runs[1] / "measured.ply", work / "measured.ply")
    shutil.copy(two_runs[0] / "debris.csv", work / "debris.csv")
    for reader in ("risk", "export"):
        _fails_in_one_line(capsys, [reader, str(work)], "not the table measure wrote with", "measured.ply",
                           "run `debris-twin measure` again")  # fmt: skip
    assert not (work / "site.laz").exists() and not (work / "objects.geojson").exists()


def test_risk_without_heatmaps_removes_the_old_ones_and_the_report_shows_none(tmp_path, capsys):
    work = _finished(tmp_path / "w", _site(6), heatmaps=True)
    assert sorted(p.name for p in work.glob("heatmap_*.png")) == [f"heatmap_cat{n}.png" for n in range(1, 6)]
    assert main(["risk", str(work), "--wind", "3", "--no-heatmaps"]) == 0
    assert list(work.glob("heatmap_*.png")) == []
    assert main(["report", str(work)]) == 0
    assert "data:image/png;base64" not in (work / "report.html").read_text().split("Heatmaps")[-1][:200]


def test_float32_coordinates_at_utm_size_and_absurd_offsets_are_refused(tmp_path, capsys):
    cloud = _site(7)
    points = cloud.points
    utm = np.empty(len(points), dtype=[(n, "<f4" if n in "xyz" else points.dtype[n]) for n in points.dtype.names])
    for name in points.dtype.names:
        utm[name] = points[name]
    utm["x"] = points["x"] + 580_000.0
    utm["y"] = points["y"] + 2_850_000.0
    write_ply(tmp_path / "utm32.ply", type(cloud)(utm, None, {}))
    _fails_in_one_line(capsys, ["measure", str(tmp_path / "utm32.ply"), "-o", str(tmp_path / "o1")],
                       "x is stored as float32 and reaches 580,00", "store x, y, z as double")  # fmt: skip
    far = points.copy()
    far["x"] = far["x"] + 1e30
    write_ply(tmp_path / "far.ply", type(cloud)(far, None, {}))
    _fails_in_one_line(capsys, ["measure", str(tmp_path / "far.ply"), "-o", str(tmp_path / "o2")],
                       "x reaches 1e+30 m, beyond any site")  # fmt: skip
    # The same points as double at UTM size measure as they do near the origin.
    utm64 = points.copy()
    utm64["x"] = points["x"] + 580_000.0
    utm64["y"] = points["y"] + 2_850_000.0
    write_ply(tmp_path / "utm64.ply", type(cloud)(utm64, None, {}))
    write_ply(tmp_path / "local.ply", cloud)
    volumes = []
    for name in ("utm64", "local"):
        assert main(["measure", str(tmp_path / f"{name}.ply"), "-o", str(tmp_path / name)]) == 0
        volumes.append([r["volume_m3"] for r in read_table(tmp_path / name / "debris.csv")])
    assert len(volumes[0]) == 3 and np.allclose(volumes[0], volumes[1], rtol=1e-3)


@pytest.mark.parametrize("grid", ["10", "0.5", "0.2"])
def test_a_grid_coarser_than_the_thinnest_object_is_refused_before_measuring(tmp_path, capsys, grid):
    write_ply(tmp_path / "c.ply", _site(8))
    argv = ["measure", str(tmp_path / "c.ply"), "-o", str(tmp_path / "o"), "--grid-size", grid]
    _fails_in_one_line(capsys, argv, f"--grid-size {grid} m is coarser than the smallest section",
                       "use 0.1143 m or less")
    assert not (tmp_path / "o").exists()


CORRUPTIONS = ("truncate", "flip", "delete", "swap")
FILES = ("debris.csv", "risk.ply", "measured.ply")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(CORRUPTIONS), name=st.sampled_from(FILES), fraction=st.floats(0.0, 1.0),
       reader=st.sampled_from(("risk", "report", "export")))  # fmt: skip
def test_random_corruptions_give_consistent_outputs_or_one_line(tmp_path_factory, two_runs, kind, name, fraction,
                                                                 reader):  # fmt: skip
    work = _copy(two_runs[0], tmp_path_factory.mktemp("corrupt") / "w")
    target = work / name
    data = target.read_bytes()
    at = min(int(fraction * len(data)), len(data) - 1)
    if kind == "truncate":
        target.write_bytes(data[:at])
    elif kind == "flip":
        target.write_bytes(data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :])
    elif kind == "delete":
        target.unlink()
    else:
        shutil.copy(two_runs[1] / name, target)
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([reader, str(work)] + (["--no-heatmaps"] if reader == "risk" else []))
    assert code in (0, 2)
    if code == 2:
        assert len(err.getvalue().strip().splitlines()) == 1, err.getvalue()
        return
    # Exit 0: what was written agrees with the cloud it was made from, object for object.
    cloud = read_ply(work / ("risk.ply" if (work / "risk.ply").is_file() else "measured.ply"))
    ids = sorted(o["id"] for o in cloud.meta["objects"])
    assert sorted(r["id"] for r in read_table(work / "debris.csv")) == ids
    if reader == "export":
        features = json.loads((work / "objects.geojson").read_text())["features"]
        assert sorted(f["properties"]["id"] for f in features) == ids
    if reader == "report":
        page = (work / "report.html").read_text()
        ranked = [r for r in read_table(work / "debris.csv") if r["class"] != "unclassified"]
        assert f"{len(ranked)} loose objects found" in page


def test_run_refuses_a_bad_wind_before_the_first_stage(tmp_path, capsys):
    images = Path(__file__).resolve().parents[1] / "scenes" / "demo" / "images"
    _fails_in_one_line(capsys, ["run", str(images), "-o", str(tmp_path / "work"), "--wind", "cat7"],
                       "--wind cat7: give a category 1..5 or a speed")  # fmt: skip
    assert not (tmp_path / "work").exists()


def test_a_folder_for_a_cloud_or_an_output_is_named_as_such(tmp_path, capsys):
    (tmp_path / "cloud.ply").mkdir()
    _fails_in_one_line(capsys, ["measure", str(tmp_path / "cloud.ply"), "-o", str(tmp_path / "o")],
                       "cloud.ply: is a folder, not a PLY file")  # fmt: skip
    write_ply(tmp_path / "c.ply", _site(9))
    (tmp_path / "o" / "debris.csv").mkdir(parents=True)
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(tmp_path / "o")]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'o' / 'debris.csv'}: is a folder, not a file to write" in err[0]
    assert ".tmp" not in err[0]


def test_segment_reads_photos_by_the_rule_reconstruct_uses(tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    good = (Path(__file__).resolve().parents[1] / "scenes" / "demo" / "images" / "0001.jpg").read_bytes()
    (photos / "0001.jpg").write_bytes(good)
    (photos / "0002.jpg").write_bytes(good[: len(good) // 2])  # a copy cut short
    assert main(["segment", str(photos), "-o", str(tmp_path / "masks"), "--size", "64"]) == 0
    summary = json.loads((tmp_path / "masks" / "segment.json").read_text())
    assert summary["unreadable"] == ["0002.jpg"] and summary["segmented"] == 1
    assert (tmp_path / "masks" / "0001.png").is_file() and not (tmp_path / "masks" / "0002.png").exists()
    capsys.readouterr()
    text = tmp_path / "text"
    text.mkdir()
    for name in ("a.jpg", "b.png"):
        (text / name).write_text("not a photo\n")
    _fails_in_one_line(capsys, ["segment", str(text), "-o", str(tmp_path / "m2"), "--size", "64"],
                       "none of the 2 images could be read")  # fmt: skip
    assert not (tmp_path / "m2" / "segment.json").exists()


def test_an_imported_cloud_with_nan_coordinates_is_one_line(tmp_path, capsys):
    from debris_twin.io.plyio import PointCloud, make_points

    xyz = np.random.default_rng(0).uniform(-5, 5, (1000, 3))
    xyz[10, 0] = np.nan
    write_ply(tmp_path / "nan.ply", PointCloud(make_points(xyz)))
    model = Path(__file__).resolve().parents[1] / "scenes" / "demo" / "truth" / "cameras"
    _fails_in_one_line(capsys, ["import-reconstruction", str(model), "--cloud", str(tmp_path / "nan.ply"), "-o",
                                str(tmp_path / "imp")], "nan.ply: 1 points have non-finite coordinates")  # fmt: skip


def test_an_output_that_cannot_be_written_names_the_users_path(tmp_path, capsys):
    write_ply(tmp_path / "c.ply", _site(10))
    (tmp_path / "file").write_text("a file where a folder was meant\n")
    out = tmp_path / "file" / "o"
    assert main(["measure", str(tmp_path / "c.ply"), "-o", str(out)]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out / "measured.ply") in err[0] and ".tmp" not in err[0], err
