"""`debris-twin risk`: kinetic energy per object and per point, per hurricane category, and heatmaps."""

from __future__ import annotations

import argparse
from pathlib import Path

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
from ..io.plyio import read_ply, write_ply
from ..io.tables import load_categories, load_classes
from ..stages.heatmap import render_heatmap, shared_range, site_backdrop
from ..stages.risk import (
    DEFAULT_FLIGHT_DISTANCE_M,
    MODELS,
    flies_from_category,
    kinetic_energy,
    missile_of,
    wind_cases,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "risk",
        help="kinetic energy of each debris object per hurricane category, and heatmaps",
        description="Kinetic energy KE = 1/2 m U^2 of each object measured in OUTDIR, per Saffir-Simpson category "
        "(or one wind speed). Adds KE columns to OUTDIR/debris.csv, writes OUTDIR/risk.ply and heatmap PNGs.",
    )
    p.add_argument("outdir", type=Path, help="folder written by `debris-twin measure`")
    p.add_argument("--model", choices=MODELS, default="paper",
                   help="paper: whole object at the full wind speed (Eq. 3); flight: one unit, only once it "
                   "can fly, at its missile speed (default %(default)s)")  # fmt: skip
    p.add_argument("--wind", default=None, metavar="CAT|SPEED",
                   help="one category 1..5 or a speed such as 45m/s, 100mph, 160kmh, 90kt (default: all categories)")
    p.add_argument("--flight-distance", type=float, default=DEFAULT_FLIGHT_DISTANCE_M, metavar="M",
                   help="flight model: distance a missile travels before impact (default %(default)s m)")
    p.add_argument("--classes", type=Path, default=None, metavar="FILE", help="class table TOML (default: built-in)")
    p.add_argument("--no-heatmaps", action="store_true", help="skip the PNG heatmaps")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    outdir: Path = args.outdir
    classes = load_classes(args.classes)
    categories = load_categories()
    cases = wind_cases(args.wind, categories)
    if not args.flight_distance > 0:
        raise InputError(f"--flight-distance must be > 0, got {args.flight_distance}")
    measured_path = outdir / "measured.ply"
    rows = read_table(outdir / "debris.csv")
    cloud = read_ply(measured_path)
    if not cloud.has("instance"):
        raise InputError(f"{measured_path}: no 'instance' property (run `debris-twin measure` first)")
    check_table_for(rows, cloud.meta, measured_path)
    extras = {o["id"]: o for o in cloud.meta.get("objects", [])}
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
            raise InputError(f"{outdir / 'debris.csv'}: object {row['id']}: class {row['class']!r} not in the table")
        extra = extras.get(row["id"], {})
        length = float(extra.get("length_m", 0.0))
        volume = float(extra.get("volume_m3", row["volume_m3"]))
        mass = float(extra.get("mass_kg", row["mass_kg"]))
        missile = missile_of(debris, volume, mass, length)
        out = {c: row[c] for c in MEASURE_COLUMNS}
        for case in cases:
            ke = kinetic_energy(args.model, debris, mass, missile, case.speed_mps, args.flight_distance)
            out[f"{case.key}_J"] = ke
            ke_lut[case.key][row["id"]] = ke
        out["flies_from_cat"] = flies_from_category(missile.u_flight_mps, categories)
        out["u_flight_mps"] = missile.u_flight_mps
        out_rows.append(out)

    instance = np.asarray(cloud.points["instance"]).astype(np.int64)
    if instance.max(initial=-1) > max_id:
        raise InputError(f"{measured_path}: instance ids beyond those in debris.csv (rerun measure)")
    index = np.maximum(instance, 0)
    per_point = {case.key: np.where(instance > 0, ke_lut[case.key][index], 0.0).astype(np.float32) for case in cases}
    risk_cloud = cloud.with_fields(**per_point)
    risk_cloud.meta = {**cloud.meta, "stage": "risk", "risk_model": args.model,
                       "wind": {case.key: case.speed_mps for case in cases},
                       "flight_distance_m": args.flight_distance}  # fmt: skip
    columns = list(MEASURE_COLUMNS) + [f"{case.key}_J" for case in cases] + ["flies_from_cat", "u_flight_mps"]
    risk_cloud.meta[RISK_DIGEST] = table_digest(columns, out_rows)  # the table follows this cloud
    # Heatmaps of another wind or an earlier table would show in the report as this run's.
    for stale in (*outdir.glob("heatmap_cat*.png"), *outdir.glob("heatmap_ke.png")):
        stale.unlink()

    write_ply(outdir / "risk.ply", risk_cloud)
    write_table(outdir / "debris.csv", columns, out_rows)
    # The heatmaps come last: an interruption leaves the new pair without them, never old ones beside it.
    if not args.no_heatmaps:
        xyz = cloud.xyz
        rgb = None
        if all(cloud.has(c) for c in ("red", "green", "blue")):
            rgb = np.column_stack([cloud.points[c] for c in ("red", "green", "blue")])
        value_range = shared_range(list(per_point.values()))
        labels = [(r["x"], r["y"], str(r["id"])) for r in rows if not is_unclassified(r)]
        backdrop = site_backdrop(xyz, rgb)
        for case in cases:
            name = f"heatmap_{case.key[3:]}.png" if case.key != "ke" else "heatmap_ke.png"
            render_heatmap(outdir / name, xyz, rgb, per_point[case.key], value_range,
                           f"{case.label}, {args.model} model", labels, backdrop)  # fmt: skip

    key = cases[len(cases) // 2].key
    ranked = sorted((r for r in out_rows if not is_unclassified(r)), key=lambda r: -r[f"{key}_J"])
    print(f"risk model: {args.model}; ranked by KE at {cases[len(cases) // 2].label}")
    header = " ".join(f"{case.key.replace('ke_', ''):>10}" for case in cases)
    print(f"{'rank':>4} {'id':>3} {'class':<16} {'mass kg':>9} {'U_f m/s':>8} {'flies':>5} {header}  (KE in kJ)")
    for rank, r in enumerate(ranked, start=1):
        energies = " ".join(f"{r[f'{case.key}_J'] / 1000:>10.2f}" for case in cases)
        flies = r["flies_from_cat"] or "-"
        print(f"{rank:>4} {r['id']:>3} {r['class']:<16} {r['mass_kg']:>9.1f} {r['u_flight_mps']:>8.1f} "
              f"{flies!s:>5} {energies}")  # fmt: skip
    print(f"wrote {outdir / 'debris.csv'}, {outdir / 'risk.ply'}" + ("" if args.no_heatmaps else " and heatmaps"))
    return 0
