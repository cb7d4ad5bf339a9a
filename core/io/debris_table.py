"""debris.csv: the per-object table that measure writes and risk extends (see docs/contracts.md and the
columns in docs/commands.md).

The table and the cloud written beside it (measured.ply by measure, risk.ply by risk) are one result.
The cloud is written first and carries the digest of the table that follows it (`table_digest` over
the measure columns, `risk_table_digest` over the whole table), so a reader can tell a table that
belongs with its cloud from one left by another run or by an interrupted one, or edited by hand
(rows removed, values changed): `read_table_for` is the one check every reader makes.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
from pathlib import Path

from ..errors import InputError
from ..io.atomic import atomic_write

# Where each object is on the map, beside its local x, y, z (the centroid of its points): WGS84 latitude
# and longitude (degrees), easting and northing in the output CRS (its units: US survey feet for
# EPSG:2236), and that CRS, named in every row ("EPSG:32617", "EPSG:6346+5703", else WKT2). All empty for
# a cloud without a georeference. Where the CRS comes from: stages/export.py's output_crs.
GEO_COLUMNS = ("latitude", "longitude", "easting", "northing", "crs")
MEASURE_COLUMNS = (
    "id", "class", "n_points", "x", "y", "z", *GEO_COLUMNS, "footprint_m2", "height_m", "volume_m3", "volume_err_m3",
    "mass_kg", "labelled_as", "unclassified_reason", "volume_method",
)  # fmt: skip
_NUMBERS = ("x", "y", "z", "footprint_m2", "height_m", "volume_m3", "volume_err_m3", "mass_kg")
_GEO_NUMBERS = GEO_COLUMNS[:4]  # numbers, or empty without a georeference
_GEO_RANGE = {"latitude": 90.0, "longitude": 180.0}
_NON_NEGATIVE = ("footprint_m2", "height_m", "volume_m3", "volume_err_m3", "mass_kg")
# An object that fits no class (stages/plausibility.py): its class column says so, its mass and energies
# are left empty (no density to give it), and `labelled_as` keeps the class its labels had.
UNCLASSIFIED = "unclassified"
MEASURE_DIGEST = "table_digest"  # cloud metadata keys
RISK_DIGEST = "risk_table_digest"
_DECIMALS = {
    "x": 3, "y": 3, "z": 3, "latitude": 9, "longitude": 9, "easting": 3, "northing": 3, "footprint_m2": 4,
    "height_m": 4, "volume_m3": 5, "volume_err_m3": 5, "mass_kg": 2,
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


def _digest(columns: list[str] | tuple[str, ...], text_rows: list[list[str]]) -> str:
    h = hashlib.sha256(",".join(columns).encode())
    for values in text_rows:
        h.update(b"\n" + "\x1f".join(values).encode())
    return h.hexdigest()[:32]


def table_digest(columns: list[str] | tuple[str, ...], rows: list[dict]) -> str:
    """The digest of these columns of rows as write_table writes them."""
    return _digest(columns, [[format_value(c, row[c]) for c in columns] for row in rows])


def write_table(path: str | os.PathLike[str], columns: list[str], rows: list[dict]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([format_value(c, row[c]) for c in columns])
    with atomic_write(path, "w") as handle:
        handle.write(buffer.getvalue())


class Table(list):
    """The rows of debris.csv (dicts, measure columns parsed), with the text they were read from."""

    def __init__(self, rows: list[dict], columns: list[str], text: list[dict[str, str]], path: Path) -> None:
        super().__init__(rows)
        self.columns = columns
        self.text = text
        self.path = path

    def digest(self, columns: list[str] | tuple[str, ...] | None = None) -> str:
        columns = list(columns or self.columns)
        return _digest(columns, [[raw[c] for c in columns] for raw in self.text])


def _number(raw: dict, column: str) -> float | None:
    text = raw[column]
    if column == "mass_kg" and raw["class"] == UNCLASSIFIED and text == "":
        return None
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{column} is {text}")
    if column in _NON_NEGATIVE and value < 0:
        raise ValueError(f"{column} is negative ({text})")
    return value


def _geo_number(raw: dict, column: str) -> float | None:
    text = raw[column]
    if text == "":
        return None
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"{column} is {text}")
    if abs(value) > _GEO_RANGE.get(column, math.inf):
        raise ValueError(f"{column} is {text}, beyond +-{_GEO_RANGE[column]:g} degrees")
    return value


_RISK_NUMBERS = ("flies_from_cat", "u_flight_mps")


def _check_risk_value(raw: dict, column: str, path: Path, line: int) -> None:
    """risk's columns stay text in the rows, but must read as finite, non-negative numbers (empty only for
    an unclassified object, which risk does not rate)."""
    text = raw[column]
    if text == "" and raw["class"] == UNCLASSIFIED:
        return
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: unreadable number in {column} ({text!r})") from None
    if not (math.isfinite(value) and value >= 0):
        raise InputError(f"{path}: line {line}: {column} must be a finite number >= 0, got {text}")


def read_table(path: str | os.PathLike[str]) -> Table:
    """Rows with the measure columns parsed (ints and floats); extra columns kept as text. Any row that is
    cut short, unreadable, not finite or out of range is refused with its line."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a table")
    if not path.is_file():
        raise InputError(f"{path}: no such file (run `debris-twin measure` first)")
    try:
        with open(path, newline="", encoding="utf-8") as handle:
            return _parse(csv.DictReader(handle), path)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text table (binary or not UTF-8)") from None
    except csv.Error as exc:
        raise InputError(f"{path}: not a readable CSV table ({exc})") from None


def _parse(reader: csv.DictReader, path: Path) -> Table:
    columns = list(reader.fieldnames or [])
    missing = [c for c in MEASURE_COLUMNS if c not in columns]
    if missing:
        raise InputError(f"{path}: missing columns {', '.join(missing)} (made by an older measure? run "
                         "`debris-twin measure` again)")  # fmt: skip
    rows, text, seen = [], [], set()
    for line, raw in enumerate(reader, start=2):
        if None in raw or any(v is None for v in raw.values()):
            raise InputError(f"{path}: line {line}: {len([v for v in raw.values() if v is not None])} values for "
                             f"{len(columns)} columns (cut short or a stray comma)")  # fmt: skip
        try:
            row: dict = dict(raw)
            for c in ("id", "n_points"):
                row[c] = int(raw[c])
            for c in _NUMBERS:
                row[c] = _number(raw, c)
            for c in _GEO_NUMBERS:
                row[c] = _geo_number(raw, c)
        except ValueError as exc:
            detail = f" ({exc})" if "is " in str(exc) else ""
            raise InputError(f"{path}: line {line}: unreadable number{detail}") from None
        for c in columns:
            if c in _RISK_NUMBERS or (c.startswith("ke") and c.endswith("_J")):
                _check_risk_value(raw, c, path, line)
        if row["id"] < 1 or row["id"] in seen or row["n_points"] < 0:
            raise InputError(f"{path}: line {line}: object id {row['id']} repeated or out of range")
        seen.add(row["id"])
        rows.append(row)
        text.append(raw)
    return Table(rows, columns, text, path)


def read_table_for(path: str | os.PathLike[str], cloud_meta: dict, cloud_path: str | os.PathLike[str]) -> Table:
    """debris.csv, checked to be the table written with that cloud (measured.ply or risk.ply)."""
    return check_table_for(read_table(path), cloud_meta, cloud_path)


def check_table_for(table: Table, cloud_meta: dict, cloud_path: str | os.PathLike[str]) -> Table:
    """The table itself, once it is known to be the one written with that cloud; else a one-line error."""
    risk = cloud_meta.get("stage") == "risk"
    key, stage = (RISK_DIGEST, "risk") if risk else (MEASURE_DIGEST, "measure")
    expected = cloud_meta.get(key)
    ids = [o.get("id") for o in cloud_meta.get("objects") or []]
    if expected is not None:
        consistent = table.digest(None if risk else MEASURE_COLUMNS) == expected
    else:  # written before the digest: its objects' ids at least
        consistent = not ids or sorted(ids) == sorted(r["id"] for r in table)
    if not consistent:
        raise InputError(f"{table.path}: not the table {stage} wrote with {cloud_path} (rows changed or removed, "
                         f"or files of two runs: an interrupted one?); run `debris-twin {stage}` again")  # fmt: skip
    return table


def is_unclassified(row: dict) -> bool:
    return row["class"] == UNCLASSIFIED
