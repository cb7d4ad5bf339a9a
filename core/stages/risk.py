"""Wind-borne kinetic energy of each debris object per Saffir-Simpson category (Eq. 3 and beyond).

`paper`: KE = 1/2 * m * U^2 with m = bulk density * V (the seed paper's Eq. 3, after Wills et al.
2002): the whole object at the full wind speed, whether or not it can fly.

`flight`: the debris-flight physics of docs/domain.md:
  - a stack or bundle releases one unit at a time (a sheet, a pipe), so the missile is one unit;
  - the unit flies when U >= U_f = sqrt(2 I m g / (rho_air C_F A)) (Wills et al. 2002 form),
    A the unit's plan area; a compact box also goes when it overturns,
    U_o = sqrt(m g b / (rho_air C_F A_f h)), and it then tumbles as debris;
  - its speed after a flight of x metres is u = U (1 - exp(-sqrt(C_F rho_air A x / m)))
    (Lin, Holmes & Letchford 2006-2007), x = `flight_distance_m` (default 10 m, a missile
    crossing a jobsite to the next building; typical flights last 1-2.5 s);
  - KE = 1/2 m_unit u^2 when U >= U_f, else 0.
Both models report U_f and the lowest category whose lower-bound speed reaches it
(`flies_from_cat`, 0 when even category 5's lower bound is below U_f).

The heatmaps: a PNG per case, and for a georeferenced cloud heatmaps.tif, the same energies as one
GeoTIFF band per case on a grid north-up in the output CRS (stages/heatmap.py), for a GIS.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.debris_table import (
    MEASURE_COLUMNS,
    RISK_DIGEST,
    check_table_for,
    is_unclassified,
    read_table,
    table_digest,
    write_table,
)
from ..io.plyio import PointCloud, read_ply, write_ply
from ..io.tables import Category, ClassTable, DebrisClass
from ..pipeline.workdir import WorkDir
from .export import crs_name, is_georeferenced, parse_output_crs, table_crs, to_output_crs
from .heatmap import Backdrop, energy_raster, render_heatmap, shared_range, site_backdrop, write_energy_geotiff

if TYPE_CHECKING:
    import pyproj

AIR_DENSITY_KG_M3 = 1.225  # ISA sea level
GRAVITY_M_S2 = 9.80665
DEFAULT_FLIGHT_DISTANCE_M = 10.0
MODELS = ("paper", "flight")
_SPEED_UNITS = {"m/s": 1.0, "mps": 1.0, "mph": 0.44704, "kmh": 1 / 3.6, "km/h": 1 / 3.6, "kt": 0.514444, "kn": 0.514444}


@dataclass(frozen=True)
class WindCase:
    """One wind speed to evaluate: a category's lower bound or a speed the user gave."""

    key: str  # column stem: "ke_cat3" or "ke"
    speed_mps: float
    label: str
    category: int | None = None  # the Saffir-Simpson category; None for a speed given


def wind_cases(wind: str | None, categories: tuple[Category, ...]) -> list[WindCase]:
    """All categories when wind is None; one category for '1'..'5'; one speed for '45m/s', '100mph'."""
    if wind is None:
        return [_category_case(c) for c in categories]
    text = wind.strip().lower().replace(" ", "")
    if text.isdigit():
        number = int(text)
        for c in categories:
            if c.number == number:
                return [_category_case(c)]
        raise InputError(f"--wind {wind}: no such category (have {', '.join(str(c.number) for c in categories)})")
    match = re.fullmatch(r"([0-9]*\.?[0-9]+)(m/s|mps|mph|kmh|km/h|kt|kn)", text)
    if not match:
        raise InputError(f"--wind {wind}: give a category 1..5 or a speed such as 45m/s, 100mph, 160kmh, 90kt")
    speed = float(match.group(1)) * _SPEED_UNITS[match.group(2)]
    if not 0 < speed < 150:
        raise InputError(f"--wind {wind}: speed must be between 0 and 150 m/s")
    return [WindCase("ke", speed, f"{speed:.1f} m/s ({speed / 0.44704:.0f} mph)")]


def _category_case(c: Category) -> WindCase:
    return WindCase(f"ke_cat{c.number}", c.lower_mps, f"Category {c.number} (>= {c.lower_mps:.1f} m/s, {c.mph} mph)",
                    c.number)


@dataclass(frozen=True)
class Missile:
    """The unit that flies first, and when."""

    units: int  # how many units the object holds (sheets in a stack, pipes in a bundle)
    unit_mass_kg: float
    unit_area_m2: float  # plan area (lift and drag reference)
    u_flight_mps: float


def missile_of(debris: DebrisClass, volume_m3: float, mass_kg: float, length_m: float) -> Missile:
    """Split an object into units by the class table and find the speed at which one flies."""
    length = debris.unit_length_m if debris.unit_length_m > 0 else max(length_m, debris.unit_width_m)
    unit_volume = debris.envelope_fill * length * debris.unit_width_m * debris.unit_height_m
    units = max(1, int(round(volume_m3 / unit_volume)))
    # An object smaller than one unit (an offcut) flies as itself.
    unit_mass = min(debris.bulk_density_kg_m3 * unit_volume, mass_kg) if units == 1 else (mass_kg / units)
    if debris.shape == "sheet" or debris.shape == "rod":
        # A rod lying on the ground meets the wind with its deeper side (a girder's web depth).
        across = debris.unit_width_m if debris.shape == "sheet" else max(debris.unit_width_m, debris.unit_height_m)
        area = length * across
        u_f = math.sqrt(2 * debris.restraint_factor * unit_mass * GRAVITY_M_S2 /
                        (AIR_DENSITY_KG_M3 * debris.force_coefficient * area))  # fmt: skip
    else:
        frontal = max(length, debris.unit_width_m) * debris.unit_height_m
        base = min(length, debris.unit_width_m)
        area = length * debris.unit_width_m
        lift = math.sqrt(2 * debris.restraint_factor * unit_mass * GRAVITY_M_S2 /
                         (AIR_DENSITY_KG_M3 * debris.force_coefficient * frontal))  # fmt: skip
        overturn = math.sqrt(
            debris.restraint_factor * unit_mass * GRAVITY_M_S2 * base
            / (AIR_DENSITY_KG_M3 * debris.force_coefficient * frontal * debris.unit_height_m)
        )
        u_f = min(lift, overturn)
    return Missile(units, unit_mass, area, u_f)


def missile_speed(wind_mps: float, missile: Missile, drag_coefficient: float, distance_m: float) -> float:
    """Horizontal speed after `distance_m` of flight (Lin, Holmes & Letchford)."""
    k = drag_coefficient * AIR_DENSITY_KG_M3 * missile.unit_area_m2 * distance_m / missile.unit_mass_kg
    return wind_mps * (1.0 - math.exp(-math.sqrt(k)))


def kinetic_energy(
    model: str,
    debris: DebrisClass,
    mass_kg: float,
    missile: Missile,
    wind_mps: float,
    flight_distance_m: float = DEFAULT_FLIGHT_DISTANCE_M,
) -> float:
    if model == "paper":
        return 0.5 * mass_kg * wind_mps**2
    if model == "flight":
        if wind_mps < missile.u_flight_mps:
            return 0.0
        u = missile_speed(wind_mps, missile, debris.force_coefficient, flight_distance_m)
        return 0.5 * missile.unit_mass_kg * u**2
    raise InputError(f"--model must be one of {', '.join(MODELS)}, got {model!r}")


def flies_from_category(u_flight_mps: float, categories: tuple[Category, ...]) -> int:
    for c in categories:
        if c.lower_mps >= u_flight_mps:
            return c.number
    return 0


def urgency(flies_from_cat: int, design_ke_j: float) -> tuple[int, float]:
    """Sort key of the action list: what flies in the weakest storm first, then the most energy.

    Objects that no category moves (flies_from_cat 0) come last; `design_ke_j` is the energy at
    the design category (category 3, the first major hurricane).
    """
    return (int(flies_from_cat) or 99, -float(design_ke_j))


def rate_workdir(outdir: str | os.PathLike[str], classes: ClassTable, categories: tuple[Category, ...],
                 cases: list[WindCase], model: str, flight_distance_m: float = DEFAULT_FLIGHT_DISTANCE_M,
                 heatmaps: bool = True, crs: pyproj.CRS | str | None = None) -> list[dict]:  # fmt: skip
    """risk's stage in a work folder after measure: each object's energy per case, written as risk.ply (the
    energies per point) and then debris.csv with the energy columns, and last the heatmaps: the PNGs, and for
    a georeferenced cloud the GeoTIFF of their energies in `crs` (a pyproj CRS or what
    stages/export.parse_output_crs reads; default: the CRS of debris.csv's easting and northing). Returns the
    rows of the table as written."""
    if not flight_distance_m > 0:
        raise InputError(f"--flight-distance must be > 0, got {flight_distance_m}")
    pcrs = parse_output_crs(crs) if isinstance(crs, str) else crs  # a bad CRS before anything is read
    work = WorkDir(outdir)
    rows = read_table(work.debris_table)
    cloud = read_ply(work.measured)
    if not cloud.has("instance"):
        raise InputError(f"{work.measured}: no 'instance' property (run `debris-twin measure` first)")
    check_table_for(rows, cloud.meta, work.measured)
    if heatmaps and is_georeferenced(cloud.geo) and pcrs is None:
        pcrs = table_crs(rows, cloud.geo, str(work.debris_table))
    out_rows, ke_lut = _rated_rows(work, rows, cloud.meta, classes, categories, cases, model, flight_distance_m)
    instance = np.asarray(cloud.points["instance"]).astype(np.int64)
    if instance.max(initial=-1) > max((r["id"] for r in rows), default=0):
        raise InputError(f"{work.measured}: instance ids beyond those in {WorkDir.DEBRIS_TABLE} (rerun measure)")
    index = np.maximum(instance, 0)
    per_point = {case.key: np.where(instance > 0, ke_lut[case.key][index], 0.0).astype(np.float32) for case in cases}
    risk_cloud = cloud.with_fields(**per_point)
    risk_cloud.meta = {**cloud.meta, "stage": "risk", "risk_model": model,
                       "wind": {case.key: case.speed_mps for case in cases},
                       "flight_distance_m": flight_distance_m}  # fmt: skip
    columns = list(MEASURE_COLUMNS) + [f"{case.key}_J" for case in cases] + ["flies_from_cat", "u_flight_mps"]
    risk_cloud.meta[RISK_DIGEST] = table_digest(columns, out_rows)  # the table follows this cloud
    # Heatmaps of another wind or an earlier table would show in the report (or a GIS) as this run's.
    for stale in work.risk_maps():
        stale.unlink()
    write_ply(work.risk, risk_cloud)
    write_table(work.debris_table, columns, out_rows)
    # The heatmaps come last: an interruption leaves the new pair without them, never old ones beside it.
    if heatmaps:
        backdrop = _write_heatmaps(work, cloud, rows, cases, per_point, model)
        if pcrs is not None and is_georeferenced(cloud.geo):
            _write_geotiff(work, cloud, cases, per_point, model, flight_distance_m, backdrop.cell, pcrs)
    return out_rows


def _rated_rows(work: WorkDir, rows: list[dict], meta: dict, classes: ClassTable, categories: tuple[Category, ...],
                cases: list[WindCase], model: str,
                flight_distance_m: float) -> tuple[list[dict], dict[str, np.ndarray]]:  # fmt: skip
    """The table's rows with each case's energy, the flight speed and category, and per case each object
    id's energy (for the points)."""
    extras = {o["id"]: o for o in meta.get("objects", [])}
    by_name = {c.name: c for c in classes.classes}
    out_rows = []
    max_id = max((r["id"] for r in rows), default=0)
    ke_lut = {case.key: np.zeros(max_id + 1) for case in cases}
    for row in rows:
        if is_unclassified(row):
            # No class, so no density, unit or flight threshold: not rated rather than rated as what it is not.
            out_rows.append({**{c: row[c] for c in MEASURE_COLUMNS}, **{f"{case.key}_J": None for case in cases},
                             "flies_from_cat": None, "u_flight_mps": None})  # fmt: skip
            continue
        debris = by_name.get(row["class"])
        if debris is None or not debris.is_debris:
            raise InputError(f"{work.debris_table}: object {row['id']}: class {row['class']!r} not in the table")
        extra = extras.get(row["id"], {})
        length = float(extra.get("length_m", 0.0))
        volume = float(extra.get("volume_m3", row["volume_m3"]))
        mass = float(extra.get("mass_kg", row["mass_kg"]))
        missile = missile_of(debris, volume, mass, length)
        out = {c: row[c] for c in MEASURE_COLUMNS}
        for case in cases:
            ke = kinetic_energy(model, debris, mass, missile, case.speed_mps, flight_distance_m)
            out[f"{case.key}_J"] = ke
            ke_lut[case.key][row["id"]] = ke
        out["flies_from_cat"] = flies_from_category(missile.u_flight_mps, categories)
        out["u_flight_mps"] = missile.u_flight_mps
        out_rows.append(out)
    return out_rows, ke_lut


def _write_heatmaps(work: WorkDir, cloud: PointCloud, rows: list[dict], cases: list[WindCase],
                    per_point: dict[str, np.ndarray], model: str) -> Backdrop:  # fmt: skip
    """One heatmap per case (heatmap_cat<N>.png, or heatmap_ke.png for a speed given), on one shared scale;
    returns the site's backdrop they share (its cell is the GeoTIFF's)."""
    xyz = cloud.xyz
    rgb = None
    if all(cloud.has(c) for c in ("red", "green", "blue")):
        rgb = np.column_stack([cloud.points[c] for c in ("red", "green", "blue")])
    value_range = shared_range(list(per_point.values()))
    labels = [(r["x"], r["y"], str(r["id"])) for r in rows if not is_unclassified(r)]
    backdrop = site_backdrop(xyz, rgb)
    for case in cases:
        path = work.heatmap(case.category) if case.category is not None else work.heatmap_ke
        render_heatmap(path, xyz, rgb, per_point[case.key], value_range, f"{case.label}, {model} model", labels,
                       backdrop)  # fmt: skip
    return backdrop


def _write_geotiff(work: WorkDir, cloud: PointCloud, cases: list[WindCase], per_point: dict[str, np.ndarray],
                   model: str, flight_distance_m: float, cell_m: float, crs: pyproj.CRS) -> None:  # fmt: skip
    """heatmaps.tif: the PNGs' energies, one band per case named by its key (ke_cat1 .. ke_cat5, or ke), J
    per cell, on a grid north-up in `crs` with the PNGs' cell size (stages/heatmap.py)."""
    from ..geo.crs import linear_unit

    xy = to_output_crs(cloud.geo, cloud.xyz, crs, str(work.measured))[:, :2]
    if not np.isfinite(xy).all():
        raise InputError(f"{work.measured}: some points cannot be converted to {crs.name} (is the site inside "
                         "the CRS's area?)")  # fmt: skip
    unit_name, metres_per_unit = linear_unit(crs)
    raster = energy_raster(xy, {case.key: per_point[case.key] for case in cases}, cell_m / metres_per_unit)
    tags = {
        "stage": "risk", "risk_model": model, "flight_distance_m": f"{flight_distance_m:g}",
        "crs": crs_name(crs), "cell_size": f"{raster.cell:.6g} {unit_name}",
        "value": "per cell, the largest kinetic energy of the debris points in it (J); 0: surveyed, nothing "
        "that flies; nodata: no point",
        **{f"wind_{case.key}_mps": f"{case.speed_mps:.3f}" for case in cases},
    }  # fmt: skip
    write_energy_geotiff(work.heatmap_geotiff, raster, crs, tags)


def ranking_lines(rows: list[dict], cases: list[WindCase], model: str, units: str = "si") -> list[str]:
    """risk's console table: the rated objects by their energy at the middle case, largest first; kg, m/s and
    kJ, or with units="us" lb, mph and ft-lbf (io/units.py)."""
    from ..io.units import Units

    u = Units(units)
    key = cases[len(cases) // 2].key
    ranked = sorted((r for r in rows if not is_unclassified(r)), key=lambda r: -r[f"{key}_J"])
    header = " ".join(f"{case.key.replace('ke_', ''):>10}" for case in cases)
    energy = "ft-lbf" if u.us else "kJ"
    lines = [f"risk model: {model}; ranked by KE at {cases[len(cases) // 2].label}",
             f"{'rank':>4} {'id':>3} {'class':<16} {'mass ' + u.label('mass'):>9} {'U_f ' + u.label('speed'):>8} "
             f"{'flies':>5} {header}  (KE in {energy})"]  # fmt: skip
    for rank, r in enumerate(ranked, start=1):
        joules = [r[f"{case.key}_J"] for case in cases]
        energies = " ".join(f"{u.value('energy', j):>10,.0f}" if u.us else f"{j / 1000:>10.2f}" for j in joules)
        flies = r["flies_from_cat"] or "-"
        lines.append(f"{rank:>4} {r['id']:>3} {r['class']:<16} {u.value('mass', r['mass_kg']):>9.1f} "
                     f"{u.value('speed', r['u_flight_mps']):>8.1f} {flies!s:>5} {energies}")  # fmt: skip
    return lines
