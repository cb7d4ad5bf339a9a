"""US customary units in the report and the console tables (io/units.py): exact factors, every number of a
`--units us` page converted and labelled, the files left SI."""

from __future__ import annotations

import contextlib
import html
import io
import json
import math
import re
import shutil
from pathlib import Path

import pytest

from debris_twin.cli.main import main
from debris_twin.io.debris_table import is_unclassified, read_table
from debris_twin.io.units import J_PER_FT_LBF, KG_PER_LB, M_PER_FT, MPS_PER_MPH, Units

ROOT = Path(__file__).resolve().parents[1]
FT3 = M_PER_FT**3


def test_factors_are_the_exact_definitions():
    assert (M_PER_FT, KG_PER_LB, MPS_PER_MPH, J_PER_FT_LBF) == (0.3048, 0.45359237, 0.44704, 1.3558179483314004)
    us = Units("us")
    assert us.value("length", 0.3048) == 1.0 and us.value("mass", 0.45359237) == 1.0
    assert us.value("speed", 0.44704) == 1.0 and us.value("energy", J_PER_FT_LBF) == 1.0
    assert us.value("small", 0.0254) == pytest.approx(1.0, rel=1e-15)  # metres to inches
    assert us.value("volume", 1.0) == pytest.approx(35.31466672148859, rel=1e-15)
    assert us.value("area", 1.0) == pytest.approx(10.763910416709722, rel=1e-15)
    si = Units()
    assert si.value("volume", 1.0) == 1.0 and si.value("small", 0.05) == 5.0  # cm
    assert (us.text("mass", 100.0), si.text("mass", 100.0)) == ("220 lb", "100 kg")
    assert (us.label("volume", html=True), si.label("area", html=True)) == ("ft&sup3;", "m&sup2;")
    assert (us.energy(1e6), si.energy(1e6), si.energy(1234.0), us.energy(0.0)) == (
        "738,000 ft-lbf", "1.0 MJ", "1.2 kJ", "0")  # fmt: skip
    with pytest.raises(ValueError, match="si, us"):
        Units("imperial")


def test_numbers_with_a_unit_in_text_are_converted_and_others_kept():
    us = Units("us")
    assert us.convert_text("0.35 m tall, where a plywood stack is 0.5-1.2 m") == \
        "1.1 ft tall, where a plywood stack is 1.6-3.9 ft"  # fmt: skip
    assert us.convert_text("1.20 x 0.30 m in plan") == "3.94 x 0.98 ft in plan"
    assert us.convert_text("rough (4.5 cm about a plane); its volume (0.0123 m3)") == \
        "rough (1.8 in about a plane); its volume (0.434 ft3)"  # fmt: skip
    assert us.convert_text("drifts by +12.3 m; 45 m/s; 120 kg") == "drifts by +40.4 ft; 100 mph; 265 lb"
    kept = "seen by 3.2 photos on average, 80 % of them, object near (12.3, 4.5), 3 min, 10 mph"
    assert us.convert_text(kept) == kept
    assert Units("si").convert_text("0.35 m") == "0.35 m"


def _sig3(value: float) -> float:
    return round(value, 2 - int(math.floor(math.log10(abs(value))))) if value else 0.0


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> tuple[Path, str, str]:
    """measure and risk of the demo site, its console tables in US units, and a reconstruction record."""
    tmp = tmp_path_factory.mktemp("units")
    shutil.copy(ROOT / "scenes" / "demo_labelled.ply", tmp / "c.ply")
    out = tmp / "out"
    measured, rated = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(measured):
        assert main(["measure", str(tmp / "c.ply"), "-o", str(out), "--units", "us"]) == 0
    with contextlib.redirect_stdout(rated):
        assert main(["risk", str(out), "--units", "us"]) == 0
    georef = {"source": "exif", "inliers": 30, "rms_m": 0.9066, "scale_sigma": 0.0093,
              "gsd": {"per_pixel": 0.0304, "image_size": 800}}  # fmt: skip
    (out / "reconstruction.json").write_text(json.dumps({"registered": ["a.jpg"], "georef": georef}))
    return out, measured.getvalue(), rated.getvalue()


def _cells(page: str, table_marker: str, object_id: int) -> list[str]:
    table = page.split(table_marker)[1].split("</table>")[0]
    row = re.search(rf"<tr[^>]*><td>\d+</td><td>{object_id}</td>(.*?)</tr>", table)
    assert row, f"object {object_id} not in the table"
    return re.findall(r"<td[^>]*>(.*?)</td>", row.group(1))


def test_us_report_converts_and_labels_every_number(work):
    out, _, _ = work
    assert main(["report", str(out), "--units", "us", "-o", str(out / "us.html")]) == 0
    assert main(["report", str(out), "-o", str(out / "si.html")]) == 0
    page, si_page = (out / "us.html").read_text(), (out / "si.html").read_text()
    rows = [r for r in read_table(out / "debris.csv") if not is_unclassified(r)]
    # A known object, converted from debris.csv's SI values: position ft, mass lb, volume and its error ft3,
    # flight speed mph, energy per category in ft-lbf.
    r = max(rows, key=lambda row: row["volume_m3"])
    r = {k: float(v) if k.startswith("ke_cat") or k == "u_flight_mps" else v for k, v in r.items()}
    what, where, _, mass, volume, flies, *energies = _cells(page, "What to secure or remove", r["id"])
    assert where == f"{r['x'] / 0.3048:.1f}, {r['y'] / 0.3048:.1f}"
    assert mass == f"{r['mass_kg'] / 0.45359237:,.0f}"
    assert volume == f"{r['volume_m3'] * 35.31466672148859:.2f} &plusmn; {r['volume_err_m3'] * 35.31466672148859:.2f}"
    assert flies.endswith(f"({r['u_flight_mps'] / 0.44704:.0f} mph)")
    assert energies == [f"{_sig3(r[f'ke_cat{c}_J'] / 1.3558179483314004):,.0f} ft&middot;lbf" for c in range(1, 6)]
    header = page.split("What to secure or remove")[1].split("</thead>")[0]
    assert all(h in header for h in ("where (local ft)", "mass lb", "volume ft&sup3;"))
    # The same cells in SI on the SI page.
    _, si_where, _, si_mass, si_volume, si_flies, *_ = _cells(si_page, "What to secure or remove", r["id"])
    assert (si_where, si_volume) == (f"{r['x']:.1f}, {r['y']:.1f}", f"{r['volume_m3']:.3f} &plusmn; "
                                     f"{r['volume_err_m3']:.3f}")  # fmt: skip
    assert si_flies.endswith(f"({r['u_flight_mps']:.0f} m/s)") and si_mass == f"{r['mass_kg']:,.0f}"
    # A class's totals, the whole site's mass, the first to secure.
    totals = page.split("Totals per class")[1].split("</table>")[0]
    of = [row for row in rows if row["class"] == r["class"]]
    assert (f"<td>{sum(x['volume_m3'] for x in of) / FT3:.1f}</td><td>{sum(x['mass_kg'] for x in of) / KG_PER_LB:,.0f}"
            in totals)  # fmt: skip
    assert f"{sum(x['mass_kg'] for x in rows) / KG_PER_LB:,.0f} lb in all" in page
    assert re.search(r"<b>Secure first:</b>[^<]* ft, [\d,]+ lb, airborne from category \d \(\d+ mph\)", page)
    # The survey and the method: ground sample and outline in inches, residuals in feet, the grid in inches.
    assert "1.20 in per photo pixel" in page and f"within {0.9066 / 0.3048:.2f} ft RMS" in page
    assert "grid 1.97 in" in page
    # Nothing left in SI: no number followed by an SI unit anywhere the page shows text, but the sentence
    # that states the conversions and the origin as the files hold it.
    text = re.sub(r"data:image/png;base64,[^'\"]+", "", page.split("</style>")[1])
    text = re.sub(r"<li>Units: US customary.*?</li>", "", text)
    text = re.sub(r"geographic origin \(as in the files\).*?</tr>", "", text)
    visible = html.unescape(re.sub(r"<[^>]+>", " ", text))
    left = re.findall(r"\d\s*(?:m|cm|mm|kg|m/s|J|kJ|MJ|m²|m³|m2|m3)(?![\w/·²³])", visible)
    assert left == [], left
    assert re.findall(r"\d\s*(?:m|kg|m/s|kJ|m³)(?![\w/·²³])", html.unescape(re.sub(r"<[^>]+>", " ", si_page)))


def test_console_tables_in_us_units_and_the_files_in_si(work):
    out, measured, rated = work
    rows = {r["id"]: r for r in read_table(out / "debris.csv")}
    header = measured.splitlines()[1]
    assert "volume ft3" in header and "mass lb" in header and "footprint ft2" in header and "(ft)" in header
    first = next(line for line in measured.splitlines() if re.match(r"\s+1 ", line)).split()
    r = rows[1]
    # (the console shows the measurement, the table its value to 5 decimals of a m3)
    assert [float(v) for v in first[2:5]] == pytest.approx(
        [r["volume_m3"] / FT3, r["volume_err_m3"] / FT3, r["mass_kg"] / KG_PER_LB], abs=0.06)  # fmt: skip
    lines = rated.splitlines()
    assert "mass lb" in lines[1] and "U_f mph" in lines[1] and "(KE in ft-lbf)" in lines[1]
    top = lines[2].split()
    r = rows[int(top[1])]
    assert [float(v) for v in top[3:5]] == pytest.approx([r["mass_kg"] / KG_PER_LB,
                                                          float(r["u_flight_mps"]) / MPS_PER_MPH], abs=0.06)
    energies = [float(v.replace(",", "")) for v in top[6:11]]
    assert energies == pytest.approx([float(r[f"ke_cat{c}_J"]) / J_PER_FT_LBF for c in range(1, 6)], abs=0.6)
    # debris.csv stays SI whatever the console showed: its volumes are those of the cloud, in m3.
    assert "volume_m3" in (out / "debris.csv").read_text().splitlines()[0]
    assert r["mass_kg"] == pytest.approx(float(top[3]) * KG_PER_LB, rel=1e-3)
