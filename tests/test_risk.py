import csv
import math

import numpy as np
import pytest
from PIL import Image

from debris_twin.cli.main import main
from debris_twin.errors import InputError
from debris_twin.io.plyio import read_ply, write_ply
from debris_twin.io.tables import load_categories, load_classes
from debris_twin.stages.risk import (
    AIR_DENSITY_KG_M3,
    flies_from_category,
    kinetic_energy,
    missile_of,
    missile_speed,
    wind_cases,
)
from sites import standard_site

CLASSES = load_classes()
CATEGORIES = load_categories()


@pytest.fixture(scope="module")
def measured_dir(tmp_path_factory):
    site, cloud = standard_site(0.0)
    root = tmp_path_factory.mktemp("site")
    write_ply(root / "labelled.ply", cloud)
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root / "out")]) == 0
    return root / "out"


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_paper_model_is_half_m_u_squared_exactly(measured_dir):
    assert main(["risk", str(measured_dir)]) == 0
    measured = read_ply(measured_dir / "measured.ply")
    risk = read_ply(measured_dir / "risk.ply")
    rows = _rows(measured_dir / "debris.csv")
    assert list(rows[0])[-7:] == ["ke_cat1_J", "ke_cat2_J", "ke_cat3_J", "ke_cat4_J", "ke_cat5_J",
                                  "flies_from_cat", "u_flight_mps"]  # fmt: skip
    exact = {o["id"]: o["mass_kg"] for o in measured.meta["objects"]}
    instance = risk.points["instance"]
    for row in rows:
        mass = exact[int(row["id"])]
        assert float(row["mass_kg"]) == pytest.approx(mass, abs=0.005)
        for c in CATEGORIES:
            ke = 0.5 * mass * c.lower_mps**2
            assert float(row[f"ke_cat{c.number}_J"]) == pytest.approx(ke, abs=0.05)
            on_object = risk.points[f"ke_cat{c.number}"][instance == int(row["id"])]
            assert np.all(on_object == np.float32(ke))
    for c in CATEGORIES:
        assert np.all(risk.points[f"ke_cat{c.number}"][instance == -1] == 0)
    # risk.ply is measured.ply plus the energies.
    for name in measured.names:
        np.testing.assert_array_equal(risk.points[name], measured.points[name])
    assert risk.geo == measured.geo


def test_heatmaps_per_category_show_the_energy(measured_dir):
    assert main(["risk", str(measured_dir)]) == 0
    images = [np.asarray(Image.open(measured_dir / f"heatmap_cat{n}.png").convert("RGB")).astype(int)
              for n in range(1, 6)]  # fmt: skip
    for image in images:
        assert image.shape[0] > 500 and image.shape[1] > 500
        saturation = image.max(axis=2) - image.min(axis=2)
        assert np.count_nonzero(saturation > 60) > 2000  # coloured energy, not only the grey site
    # One log scale for all: stronger wind, different colours at the same places.
    assert np.abs(images[0] - images[4]).sum() > 0


def test_single_speed_and_rerun_replace_the_energy_columns(measured_dir):
    assert main(["risk", str(measured_dir), "--wind", "100mph"]) == 0
    rows = _rows(measured_dir / "debris.csv")
    assert not any(k.startswith("ke_cat") for k in rows[0])
    measured = read_ply(measured_dir / "measured.ply")
    exact = {o["id"]: o["mass_kg"] for o in measured.meta["objects"]}
    for row in rows:
        assert float(row["ke_J"]) == pytest.approx(0.5 * exact[int(row["id"])] * (100 * 0.44704) ** 2, abs=0.05)
    risk = read_ply(measured_dir / "risk.ply")
    assert "ke" in risk.names and "ke_cat1" not in risk.names
    assert (measured_dir / "heatmap_ke.png").is_file()


def test_flight_model_on_the_cli(measured_dir):
    assert main(["risk", str(measured_dir), "--model", "flight"]) == 0
    rows = {r["class"]: r for r in _rows(measured_dir / "debris.csv")}
    steel = rows["metal_pipe"]
    assert float(steel["u_flight_mps"]) > CATEGORIES[2].lower_mps
    assert int(steel["flies_from_cat"]) == 4
    assert float(steel["ke_cat1_J"]) == 0.0 and float(steel["ke_cat4_J"]) > 0
    toilet = rows["portable_toilet"]
    assert int(toilet["flies_from_cat"]) == 1
    # A 40-sheet stack throws one sheet: far less than the paper model's whole stack.
    sheet_mass = 550 * 2.438 * 1.219 * 0.018
    stacks = [r for r in _rows(measured_dir / "debris.csv") if r["class"] == "plywood"]
    for stack in stacks:
        assert float(stack["ke_cat5_J"]) < 0.5 * sheet_mass * 70.2**2 * 1.0001
        assert float(stack["ke_cat5_J"]) < 0.1 * 0.5 * float(stack["mass_kg"]) * 70.2**2


@pytest.mark.parametrize(
    ("name", "low", "high", "category"),
    [
        ("plywood", 13.0, 18.0, 1),  # one 18 mm sheet: 13-18 m/s (domain.md)
        ("pvc_pipe", 17.0, 25.0, 1),  # 4 in PVC: about 19 m/s
        ("metal_pipe", 40.0, 56.0, 4),  # 4 in steel: about 43 m/s
        ("metal_girder", 45.0, 60.0, 4),  # W12x26: about 50 m/s
        ("portable_toilet", 10.0, 16.0, 1),  # empty toilet overturns near 11 m/s
    ],
)
def test_flight_initiation_speeds_match_published_thresholds(name, low, high, category):
    debris = CLASSES.by_name(name)
    length = 6.0 if debris.shape == "rod" else 0.0
    unit_volume = debris.envelope_fill * (debris.unit_length_m or length) * debris.unit_width_m * debris.unit_height_m
    volume = 10 * unit_volume
    missile = missile_of(debris, volume, volume * debris.bulk_density_kg_m3, length)
    assert missile.units == 10
    assert low <= missile.u_flight_mps <= high
    assert flies_from_category(missile.u_flight_mps, CATEGORIES) == category


def test_flight_kinetic_energy_formula():
    plywood = CLASSES.by_name("plywood")
    volume = 40 * 2.438 * 1.219 * 0.018
    missile = missile_of(plywood, volume, volume * 550, 0.0)
    assert kinetic_energy("flight", plywood, volume * 550, missile, missile.u_flight_mps * 0.99) == 0.0
    wind = 49.6
    k = plywood.force_coefficient * AIR_DENSITY_KG_M3 * missile.unit_area_m2 * 10.0 / missile.unit_mass_kg
    u = wind * (1 - math.exp(-math.sqrt(k)))
    assert missile_speed(wind, missile, plywood.force_coefficient, 10.0) == pytest.approx(u, rel=1e-12)
    assert kinetic_energy("flight", plywood, volume * 550, missile, wind) == pytest.approx(
        0.5 * missile.unit_mass_kg * u**2, rel=1e-12
    )
    assert 0 < u < wind
    assert kinetic_energy("paper", plywood, 1234.5, missile, wind) == 0.5 * 1234.5 * wind**2


@pytest.mark.parametrize(
    ("text", "key", "speed"),
    [("3", "ke_cat3", 49.6), ("45m/s", "ke", 45.0), ("100mph", "ke", 44.704), ("160kmh", "ke", 160 / 3.6),
     ("90kt", "ke", 90 * 0.514444)],
)  # fmt: skip
def test_wind_parsing(text, key, speed):
    (case,) = wind_cases(text, CATEGORIES)
    assert case.key == key
    assert case.speed_mps == pytest.approx(speed, rel=1e-9)


@pytest.mark.parametrize("text", ["6", "fast", "-3m/s", "400mph"])
def test_bad_wind(text):
    with pytest.raises(InputError, match="--wind"):
        wind_cases(text, CATEGORIES)
