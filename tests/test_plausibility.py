"""The plausibility check: an object that is not physically of its class, or that the photos did not agree
on, is reported as unclassified with the reason, and never rated as a missile."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from debris_twin.cli.main import main
from debris_twin.errors import InputError
from debris_twin.io.plyio import GeoOrigin, read_ply, write_ply
from debris_twin.io.tables import load_classes
from debris_twin.stages.plausibility import Measured, assess, envelope_reasons
from debris_twin.synth.site_spec import load_spec
from debris_twin.synth.synthetic import SiteObject, SyntheticSite, sample_site
from sites import site_module

CLASSES = load_classes()
ROOT = Path(__file__).resolve().parents[1]

# (class, fits: height, length, width), (does not fit: height, length, width, the word in the reason)
CASES = [
    ("portable_toilet", (2.3, 1.25, 1.15), (0.30, 0.5, 0.4, "tall")),
    ("portable_toilet", (2.35, 1.69, 1.66), (2.3, 6.0, 1.2, "long")),  # the demo's toilet, widened by the stereo
    ("plywood", (0.55, 2.53, 1.38), (0.4, 4.0, 3.0, "long")),
    ("plywood", (0.02, 0.6, 0.4), (1.5, 0.7, 0.24, "as tall as wide")),
    ("pvc_pipe", (0.19, 3.9, 0.26), (0.15, 0.6, 0.5, "long and thin")),
    ("pvc_pipe", (0.32, 4.54, 0.47), (0.9, 4.0, 0.8, "tall")),
    ("metal_pipe", (0.18, 2.99, 0.20), (0.60, 2.0, 0.12, "as tall as wide")),
    ("metal_pipe", (0.43, 3.0, 0.14), (0.2, 0.35, 0.3, "long and thin")),  # calibration site a's thin pipe
    ("metal_girder", (0.33, 5.72, 0.38), (0.13, 0.98, 0.48, "long and thin")),
    ("metal_girder", (0.25, 6.0, 0.2), (0.03, 3.0, 0.2, "tall")),
]


@pytest.mark.parametrize(("name", "inside", "outside"), CASES)
def test_an_object_inside_its_class_is_kept_and_one_outside_is_unclassified_with_the_reason(name, inside, outside):
    h, length, w = inside
    assert assess(Measured(name, h, length, w), CLASSES) == ""
    h, length, w, word = outside
    reason = assess(Measured(name, h, length, w), CLASSES)
    assert reason.startswith(f"labelled {CLASSES.by_name(name).label.lower()}, but ")
    assert word in reason


def test_the_short_toilet_of_the_real_survey_is_not_a_toilet():
    # 0.3 m tall on 0.2 m2: the top of a precast box or a patch the network took for a toilet roof.
    reason = assess(Measured("portable_toilet", 0.30, 0.5, 0.4), CLASSES)
    assert "0.30 m tall, where a portable toilet is 2.1-2.6 m" in reason
    assert "would fit: plywood" in reason  # the hint names the classes its size would fit


def test_the_margin_is_what_is_documented():
    toilet = CLASSES.by_name("portable_toilet")
    # Upper bounds widen by 15 % plus 0.15 m in plan; lower bounds by 15 % alone.
    assert not envelope_reasons(Measured("portable_toilet", 2.3, 1.2, 1.6 * 1.15 + 0.15 - 1e-3), toilet)
    assert envelope_reasons(Measured("portable_toilet", 2.3, 1.2, 1.6 * 1.15 + 0.15 + 1e-3), toilet)
    assert not envelope_reasons(Measured("portable_toilet", 2.1 * 0.85 + 1e-3, 1.2, 1.2), toilet)
    assert envelope_reasons(Measured("portable_toilet", 2.1 * 0.85 - 1e-3, 1.2, 1.2), toilet)


def test_an_object_at_the_edge_of_the_survey_keeps_its_plan_lower_bounds_off_but_not_its_height():
    cut_toilet = Measured("portable_toilet", 2.4, 1.5, 0.6, may_be_truncated=True)
    assert assess(cut_toilet, CLASSES) == ""
    assert assess(Measured("portable_toilet", 2.4, 1.5, 0.6), CLASSES) != ""
    assert "tall" in assess(Measured("portable_toilet", 1.1, 1.2, 1.0, may_be_truncated=True), CLASSES)


def test_evidence_across_views(tmp_path):
    fine = Measured("plywood", 0.3, 2.4, 1.2, mean_confidence=0.9, mean_views=8)
    assert assess(fine, CLASSES) == ""
    outvoted = Measured("plywood", 0.3, 2.4, 1.2, mean_confidence=0.42, mean_views=8)
    assert "42 % of their votes" in assess(outvoted, CLASSES)
    seen_once = Measured("plywood", 0.3, 2.4, 1.2, mean_confidence=1.0, mean_views=1.0)
    assert "seen by 1.0 photos" in assess(seen_once, CLASSES)
    within_noise = Measured("plywood", 0.3, 2.4, 1.2, volume_m3=0.01, volume_err_m3=0.02)
    assert "not measurably above the ground" in assess(within_noise, CLASSES)
    assert "measured from 99 points" in assess(Measured("plywood", 0.3, 2.4, 1.2, n_points=99), CLASSES)
    assert assess(Measured("plywood", 0.3, 2.4, 1.2, n_points=100), CLASSES) == ""
    # Not in the shipped table (a real stack in a noisy cloud was as rough as a boulder): a survey's own
    # table may set it, and then it counts.
    rough = Measured("plywood", 0.33, 0.71, 0.69, top_roughness_m=0.051)
    assert assess(rough, CLASSES) == ""
    table = (ROOT / "core" / "data" / "classes.toml").read_text().replace(
        "min_top_fill = 0.35\n", "min_top_fill = 0.35\nmax_top_roughness_m = 0.035\n")
    (tmp_path / "rough.toml").write_text(table)
    assert "rough (5.1 cm about a plane)" in assess(rough, load_classes(tmp_path / "rough.toml"))
    domed = Measured("plywood", 0.16, 1.6, 1.37, mean_height_m=0.023)
    assert "flat top" in assess(domed, CLASSES)


def _layout():
    return site_module("layout")


# Clutter that no debris class's envelope admits. Hard negatives such as rocks, puddles or culvert
# pieces can have a debris class's size: what tells them apart is the flatness of a top, the views'
# agreement and, above all, the network, so they are not asserted here.
SIZED_APART = ("container", "vehicle", "building_frame", "fence", "soil_pile")


@pytest.mark.parametrize("spec", sorted(p.name for p in (ROOT / "scenes").glob("*.toml")))
def test_every_object_of_the_shipped_sites_fits_its_class_and_no_clutter_fits_any(spec):
    site = _layout().build_site(load_spec(ROOT / "scenes" / spec))
    debris = 0
    for obj in site.objects:
        extent = np.ptp(obj.mesh.vertices, axis=0)
        size = (float(extent[2]), float(max(extent[:2])), float(min(extent[:2])))
        if obj.class_id:
            debris += 1
            name = CLASSES[obj.class_id].name
            assert not envelope_reasons(Measured(name, *size), CLASSES[obj.class_id]), (obj.name, size)
        elif obj.kind in SIZED_APART:
            fits = [c.name for c in CLASSES.debris if not envelope_reasons(Measured(c.name, *size), c)]
            assert not fits, (obj.name, obj.kind, size, fits)
        elif obj.kind == "precast_box":  # the real survey's "toilets": too low for one
            toilet = CLASSES.by_name("portable_toilet")
            assert envelope_reasons(Measured("portable_toilet", *size), toilet), (obj.name, size)
    assert debris > 0 or spec == "hard_negatives.toml"  # the one site without debris


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def site_with_a_false_toilet(tmp_path_factory):
    """A real toilet and a plywood stack, and a 0.3 m box labelled as a toilet (what a precast box's top
    becomes in the network's eyes)."""
    site = SyntheticSite((-6.0, 6.0, -5.0, 5.0), objects=[
        SiteObject("box", 2, -3.0, 2.0, 1.22, 1.12, 2.29),
        SiteObject("box", 4, 2.0, 2.0, 2.44, 1.22, 0.30),
        SiteObject("box", 2, 0.0, -2.5, 0.6, 0.45, 0.30),
    ], geo=GeoOrigin(lat=29.7604, lon=-95.3698, alt=15.0))  # fmt: skip
    cloud = sample_site(site, spacing=0.03, noise=0.005, seed=3)
    root = tmp_path_factory.mktemp("false_toilet")
    write_ply(root / "labelled.ply", cloud)
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root)]) == 0
    assert main(["risk", str(root)]) == 0
    return root


def test_measure_lists_the_false_toilet_as_unclassified_and_risk_does_not_rate_it(site_with_a_false_toilet):
    rows = _rows(site_with_a_false_toilet / "debris.csv")
    by_class = {}
    for row in rows:
        by_class.setdefault(row["class"], []).append(row)
    assert sorted(by_class) == ["plywood", "portable_toilet", "unclassified"]
    false = by_class["unclassified"][0]
    assert false["labelled_as"] == "portable_toilet"
    assert abs(float(false["x"])) < 0.2 and abs(float(false["y"]) + 2.5) < 0.2
    assert "m tall, where a portable toilet is 2.1-2.6 m" in false["unclassified_reason"]
    # No density, no unit, no flight threshold: nothing is made up for it.
    assert false["mass_kg"] == "" and false["ke_cat3_J"] == "" and false["flies_from_cat"] == ""
    assert float(false["volume_m3"]) == pytest.approx(0.6 * 0.45 * 0.30, rel=0.25)
    real = by_class["portable_toilet"][0]
    assert real["unclassified_reason"] == "" and float(real["ke_cat3_J"]) > 0
    risk = read_ply(site_with_a_false_toilet / "risk.ply")
    on_false = risk.points["instance"] == int(false["id"])
    assert on_false.any() and np.all(risk.points["ke_cat3"][on_false] == 0)


def test_report_and_export_list_the_unclassified_object_apart(site_with_a_false_toilet):
    root = site_with_a_false_toilet
    assert main(["report", str(root)]) == 0
    page = (root / "report.html").read_text()
    ranked = page.split("What to secure or remove, in order")[1].split("Not ranked")[0]
    assert "Portable toilet" in ranked and "Plywood" in ranked
    assert "2 loose objects found" in page and "1 more fit no debris class" in page
    apart = page.split("Not ranked: objects that fit no debris class")[1].split("</table>")[0]
    assert "Portable toilet" in apart and "m tall, where a portable toilet is 2.1-2.6 m" in apart
    assert main(["export", str(root)]) == 0
    features = json.loads((root / "objects.geojson").read_text())["features"]
    props = [f["properties"] for f in features if f["properties"]["class"] == "unclassified"]
    assert len(props) == 1 and props[0]["mass_kg"] is None and props[0]["ke_cat3_J"] is None
    assert props[0]["labelled_as"] == "portable_toilet"


def test_an_object_of_too_few_points_is_listed_but_not_ranked(tmp_path):
    # Two offcuts of plywood's size at 3 cm spacing: 0.22 x 0.15 m gives 86 points (what a boulder of
    # a coarse real survey gives), 0.40 x 0.30 m gives 281.
    site = SyntheticSite((-4.0, 4.0, -3.0, 3.0), objects=[
        SiteObject("box", 4, -1.0, 1.0, 2.44, 1.22, 0.30),
        SiteObject("box", 4, 1.5, -1.5, 0.22, 0.15, 0.05),
        SiteObject("box", 4, 1.5, 1.5, 0.40, 0.30, 0.05),
    ], geo=GeoOrigin(lat=29.7604, lon=-95.3698, alt=15.0))  # fmt: skip
    write_ply(tmp_path / "labelled.ply", sample_site(site, spacing=0.03, noise=0.005, seed=3))
    assert main(["measure", str(tmp_path / "labelled.ply"), "-o", str(tmp_path)]) == 0
    rows = sorted(_rows(tmp_path / "debris.csv"), key=lambda r: int(r["n_points"]))
    assert [r["class"] for r in rows] == ["unclassified", "plywood", "plywood"]
    few = rows[0]
    assert float(few["x"]) == pytest.approx(1.5, abs=0.05) and float(few["y"]) == pytest.approx(-1.5, abs=0.05)
    assert f"measured from {few['n_points']} points (at least 100 needed" in few["unclassified_reason"]
    assert int(rows[1]["n_points"]) >= 100 and rows[1]["unclassified_reason"] == ""


def test_a_misspelt_key_in_the_class_table_is_refused_with_the_closest_one(tmp_path):
    table = (ROOT / "core" / "data" / "classes.toml").read_text()
    text = table.replace("restraint_factor = 1.0", "restraint_factr = 1.0", 1)
    (tmp_path / "classes.toml").write_text(text)
    misspelt = r"unknown key 'restraint_factr' \(did you mean 'restraint_factor'\?\)"
    with pytest.raises(InputError, match=misspelt):
        load_classes(tmp_path / "classes.toml")
    bad_range = (ROOT / "core" / "data" / "classes.toml").read_text().replace(
        "height_range_m = [2.1, 2.6]", "height_range_m = [2.6, 2.1]")
    (tmp_path / "ranges.toml").write_text(bad_range)
    with pytest.raises(InputError, match=r"class id 2: key 'height_range_m' must be \[min, max\]"):
        load_classes(tmp_path / "ranges.toml")


def test_an_edited_range_changes_the_verdict(tmp_path):
    # ADA units: the table says how to accept them, and the check follows the table.
    ada = Measured("portable_toilet", 2.3, 2.2, 2.2)
    assert assess(ada, CLASSES) != ""
    text = (ROOT / "core" / "data" / "classes.toml").read_text().replace(
        "width_range_m = [1.0, 1.6]", "width_range_m = [1.0, 2.4]")
    (tmp_path / "ada.toml").write_text(text)
    assert assess(ada, load_classes(tmp_path / "ada.toml")) == ""
