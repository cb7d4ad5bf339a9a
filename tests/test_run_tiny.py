"""The whole chain on the tiny site, rendered here: true labels, then the shipped network.

The tiny spec is rendered at 800 x 600 with 16 views (two oblique passes) instead of its
400 x 300 and 10: at 400 px the ground sample is 5.6 cm, coarser than the 5 cm measuring grid,
and a 10-view cloud is too thin for volumes. Both runs share one reconstruction: the network run
reuses the work folder, so only segmentation and the stages after it run again.
"""

import json
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import laspy
import numpy as np
import pytest
from scipy.spatial import cKDTree

from debris_twin.cli.main import main
from debris_twin.geo.georef import LocalFrame
from debris_twin.io.debris_table import read_table
from debris_twin.io.plyio import GeoOrigin, read_ply
from debris_twin.io.tables import load_classes
from debris_twin.stages.segment import DEFAULT_MODEL

ROOT = Path(__file__).resolve().parents[1]
CLASSES = load_classes()
# Volume tolerances on a reconstructed cloud, per class. The stack meets the measuring stage's
# 5 %. Rods (a 6 in pipe is 6 pixels wide here) and the toilet, whose walls the stereo recovers
# poorly (the reconstruction issue's open gap), get what the chain delivers today with room for
# the run-to-run scatter of the stereo (seen: rods -13 to +17 %, the toilet -15 to -28 %), so
# that a regression shows without the test failing on noise.
# The steel pipe: +31 % on the model the seeded, ordered SfM gives every run (the varying model of before
# passed 25 % on the runs CI saw; with 8 stereo sources and 2 agreeing it is -12 %, the girder -29 %).
TOLERANCE = {"plywood": 0.06, "metal_girder": 0.25, "pvc_pipe": 0.25, "metal_pipe": 0.35, "portable_toilet": 0.35}


def tiny_spec(out: Path) -> Path:
    text = (ROOT / "scenes" / "tiny.toml").read_text()
    for old, new in (("resolution = [400, 300]", "resolution = [800, 600]"), ("images = 10", "images = 16"),
                     ("passes = 1", "passes = 2")):  # fmt: skip
        assert old in text, f"scenes/tiny.toml no longer has {old!r}"
        text = text.replace(old, new)
    spec = out / "tiny_800.toml"
    spec.write_text(text)
    assert tomllib.loads(text)["camera"]["resolution"] == [800, 600]
    return spec


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    pytest.importorskip("bpy")
    base = tmp_path_factory.mktemp("tiny_run")
    site = base / "site"
    rendered = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_site.py"), str(tiny_spec(base)), "-o",
                               str(site), "--quiet"], capture_output=True, text=True, timeout=900)  # fmt: skip
    assert rendered.returncode == 0, rendered.stderr[-2000:]
    # A survey folder as users have them: one photo cut short by a failed copy.
    good = (site / "images" / "0003.jpg").read_bytes()
    (site / "images" / "0099.jpg").write_bytes(good[: len(good) // 3])
    work = base / "work"
    truth_run = ["run", str(site / "images"), "-o", str(work), "--truth-labels", str(site / "truth" / "labels"),
                 "--no-render"]  # fmt: skip
    assert main(truth_run) == 0
    assert main(["evaluate", str(work), str(site)]) == 0
    shutil.copytree(work, base / "truth_run", ignore=shutil.ignore_patterns("dense", "sfm", "database.db"))
    result = {"site": site, "truth": base / "truth_run"}
    if DEFAULT_MODEL.is_file():
        assert main(["run", str(site / "images"), "-o", str(work), "--no-render"]) == 0
        assert main(["evaluate", str(work), str(site)]) == 0
        result["network"] = work
    return result


def evaluation(work: Path) -> dict:
    return json.loads((work / "evaluation.json").read_text())


def test_truth_labels_give_every_object_at_its_volume(runs):
    rejected = json.loads((runs["truth"] / "reconstruction.json").read_text())["rejected"]
    assert list(rejected) == ["0099.jpg"] and len(json.loads((runs["truth"] / "run.json").read_text())["stages"]) == 6
    result = evaluation(runs["truth"])
    assert result["summary"] == {**result["summary"], "matched": 5, "missed": 0, "false": 0}
    assert abs(result["scale_error"]) < 0.005 and result["camera_offset_m"] < 0.1
    assert result["label_accuracy"] > 0.97
    # The GPS fit's scale sigma reached measure through the clouds, and is in every stated error.
    georef = json.loads((runs["truth"] / "reconstruction.json").read_text())["georef"]
    measured = read_ply(runs["truth"] / "measured.ply").meta
    assert georef["scale_sigma"] > 0 and measured["scale_sigma"] == pytest.approx(georef["scale_sigma"], rel=1e-5)
    for obj in result["objects"]:
        assert abs(obj["volume_error"]) < TOLERANCE[obj["class"]], obj


def test_ranked_list_follows_the_truth(runs):
    ranking = evaluation(runs["truth"])["ranking"]
    assert len(ranking["run_order"]) == 5
    # What to secure first is right; lower down only near-equals may trade places (two rods
    # within their 20-25 % volume tolerances, or one whose lift-off speed sits on a category
    # bound and moves to the category below).
    assert ranking["run_order"][:3] == ranking["true_order"][:3]
    for swap in ranking["swaps"]:
        assert swap["true_energy_ratio"] < 1.5, swap
    assert ranking["pairs_in_order"] >= 0.85


def test_las_and_geojson_read_back_with_the_run_values(runs):
    work, site = runs["truth"], runs["site"]
    risk = read_ply(work / "risk.ply")
    las = laspy.read(work / "site.laz")
    assert las.header.point_count == len(risk)
    code = np.asarray(las.classification)
    cls = np.asarray(risk.points["class"])
    for c in CLASSES.debris:
        assert np.all(code[cls == c.id] == c.asprs_code)
    # Background splits into ground (2) and the rest (1): the container's roof is not ground.
    truth = json.loads((site / "truth" / "objects.json").read_text())
    site_frame = LocalFrame.from_geo_origin(GeoOrigin(**truth["geo_origin"]))
    local = site_frame.enu_from_geodetic(*LocalFrame.from_geo_origin(risk.geo).geodetic_from_enu(risk.xyz))
    true_cloud = read_ply(site / "truth" / "cloud.ply")
    _, nearest = cKDTree(true_cloud.xyz).query(local, workers=-1)
    surface_of = {o["kind"]: o["id"] for o in truth["objects"]}
    true_instance = np.asarray(true_cloud.points["instance"])[nearest]
    assert np.isin(code[cls == 0], (1, 2)).all()
    assert np.mean(code[(cls == 0) & (true_instance == surface_of["ground"])] == 2) > 0.85
    assert np.mean(code[(cls == 0) & (true_instance == surface_of["container"])] == 2) < 0.05
    for name in ("instance", "ke_cat1", "ke_cat3", "ke_cat5"):
        np.testing.assert_array_equal(np.asarray(las[name]), risk.points[name])

    rows = {r["id"]: r for r in read_table(work / "debris.csv")}
    features = json.loads((work / "objects.geojson").read_text())["features"]
    assert sorted(f["properties"]["id"] for f in features) == sorted(rows)
    by_name = {o["name"]: o for o in truth["objects"]}
    matched = {o["id"]: by_name[o["truth"]] for o in evaluation(work)["objects"]}
    for feature in features:
        props = feature["properties"]
        row = rows[props["id"]]
        for key in ("volume_m3", "mass_kg", "ke_cat1_J", "ke_cat5_J", "flies_from_cat"):
            assert props[key] == pytest.approx(float(row[key]), rel=1e-9), key
        # The footprint, in WGS84, lies where the object is.
        lon, lat = np.asarray(feature["geometry"]["coordinates"][0]).T
        east, north, _ = site_frame.enu_from_geodetic(lat, lon, np.zeros_like(lat)).T
        true_xy = np.asarray(matched[props["id"]]["pose"]["position_m"][:2])
        # Its area centroid, not the mean of its vertices: those crowd where the outline bends.
        cross = east * np.roll(north, -1) - np.roll(east, -1) * north
        centroid = np.array([((east + np.roll(east, -1)) * cross).sum(), ((north + np.roll(north, -1)) * cross).sum()])
        centroid /= 3 * cross.sum()
        assert np.hypot(*(centroid - true_xy)) < 0.3


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="no shipped model yet (scripts/train_segmenter.py)")
def test_shipped_network_finds_the_objects(runs):
    result = evaluation(runs["network"])
    state = json.loads((runs["network"] / "run.json").read_text())
    assert state["labels"] == f"network {DEFAULT_MODEL.name}"
    # Every object over 0.1 m3 found (the end-to-end target), nothing invented that is larger.
    true_large = {o["truth"] for o in evaluation(runs["truth"])["objects"] if o["true_volume_m3"] > 0.1}
    assert not true_large & set(result["missed"])
    rows = {r["id"]: r for r in read_table(runs["network"] / "debris.csv")}
    assert all(float(rows[i]["volume_m3"]) < 0.1 for i in result["false_objects"]), result["false_objects"]
    assert result["label_accuracy"] > 0.95
    for obj in result["objects"]:
        if obj["class"] == "plywood":
            assert abs(obj["volume_error"]) < 0.1, obj
