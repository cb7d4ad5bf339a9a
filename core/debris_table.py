"""debris.csv: the per-object table that measure writes and risk extends (see docs/contracts.md)."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from .atomic import atomic_write
from .errors import InputError

MEASURE_COLUMNS = (
    "id", "class", "n_points", "x", "y", "z", "footprint_m2", "height_m", "volume_m3", "volume_err_m3", "mass_kg",
    "labelled_as", "unclassified_reason",
)  # fmt: skip
_NUMBERS = MEASURE_COLUMNS[3:11]
# An object that fits no class (core/plausibility.py): its class column says so, its mass and energies
# are left empty (no density to give it), and `labelled_as` keeps the class its labels had.
UNCLASSIFIED = "unclassified"
_DECIMALS = {
    "x": 3, "y": 3, "z": 3, "footprint_m2": 4, "height_m": 4, "volume_m3": 5, "volume_err_m3": 5, "mass_kg": 2,
    "u_flight_mps": 2,
}  # fmt: skip


def format_value(column: str, value: object) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        if column.startswith("ke") and column.endswith("_J"):
            return f"{value:.1f}"
        return f"{value:.{_DECIMALS.get(column, 6)}f}"
    return str(value)


def write_table(path: str | os.PathLike[str], columns: list[str], rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([format_value(c, row[c]) for c in columns])
    with atomic_write(path, "w") as handle:
        handle.write(buffer.getvalue())


def read_table(path: str | os.PathLike[str]) -> list[dict]:
    """Rows with the measure columns parsed (ints and floats); extra columns kept as text."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file (run `debris-twin measure` first)")
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in MEASURE_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(f"{path}: missing columns {', '.join(missing)} (made by an older measure? run "
                             "`debris-twin measure` again)")
        rows = []
        for line, raw in enumerate(reader, start=2):
            try:
                row = dict(raw)
                for c in ("id", "n_points"):
                    row[c] = int(raw[c])
                for c in _NUMBERS:
                    if c == "mass_kg" and raw["class"] == UNCLASSIFIED and raw[c] == "":
                        row[c] = None
                    else:
                        row[c] = float(raw[c])
            except (TypeError, ValueError):
                raise InputError(f"{path}: line {line}: unreadable number") from None
            rows.append(row)
    return rows


def is_unclassified(row: dict) -> bool:
    return row["class"] == UNCLASSIFIED
