"""The editable tables: debris classes and Saffir-Simpson categories (TOML files in core/data)."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ..errors import InputError

FIXED_CLASS_NAMES = {
    0: "background",
    1: "metal_girder",
    2: "portable_toilet",
    3: "pvc_pipe",
    4: "plywood",
    5: "metal_pipe",
}
SHAPES = ("compact", "sheet", "rod")
RANGE_KEYS = ("height_range_m", "length_range_m", "width_range_m")
_COMMON_KEYS = ("id", "name", "label", "color")
_DEBRIS_KEYS = ("shape", "bulk_density_kg_m3", "unit_width_m", "unit_height_m", "unit_length_m", "envelope_fill",
                "force_coefficient", "restraint_factor", "asprs_code", *RANGE_KEYS, "min_aspect",
                "max_height_over_width", "min_top_fill", "max_top_roughness_m")  # fmt: skip


@dataclass(frozen=True)
class DebrisClass:
    id: int
    name: str
    label: str
    color: str  # "#RRGGBB"
    bulk_density_kg_m3: float = 0.0
    shape: str = ""
    unit_length_m: float = 0.0
    unit_width_m: float = 0.0
    unit_height_m: float = 0.0
    envelope_fill: float = 1.0
    force_coefficient: float = 1.0
    restraint_factor: float = 1.0
    asprs_code: int = 1  # LAS classification code (ASPRS: 64-255 are user-definable)
    # The physical envelope of one object of the class (core/plausibility.py); None: not checked.
    height_range_m: tuple[float, float] | None = None
    length_range_m: tuple[float, float] | None = None
    width_range_m: tuple[float, float] | None = None
    min_aspect: float | None = None
    max_height_over_width: float | None = None
    min_top_fill: float | None = None
    max_top_roughness_m: float | None = None

    @property
    def is_debris(self) -> bool:
        return self.id != 0

    @property
    def rgb(self) -> tuple[int, int, int]:
        return tuple(int(self.color[i : i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]


@dataclass(frozen=True)
class ClassTable:
    classes: tuple[DebrisClass, ...]
    source: str

    def __getitem__(self, class_id: int) -> DebrisClass:
        for c in self.classes:
            if c.id == class_id:
                return c
        raise KeyError(class_id)

    @property
    def ids(self) -> np.ndarray:
        return np.array([c.id for c in self.classes], dtype=np.int64)

    @property
    def debris(self) -> tuple[DebrisClass, ...]:
        return tuple(c for c in self.classes if c.is_debris)

    def by_name(self, name: str) -> DebrisClass:
        for c in self.classes:
            if c.name == name:
                return c
        raise KeyError(name)

    def lut(self, attribute: str, fill: float = 0.0) -> np.ndarray:
        """A lookup array indexed by class id (0..255) of one numeric attribute."""
        out = np.full(256, fill, dtype=np.float64)
        for c in self.classes:
            out[c.id] = getattr(c, attribute)
        return out

    def color_lut(self) -> np.ndarray:
        """uint8 (256, 3) RGB by class id; ids not in the table are magenta, so they stand out."""
        out = np.tile(np.array([255, 0, 255], dtype=np.uint8), (256, 1))
        for c in self.classes:
            out[c.id] = c.rgb
        return out


@dataclass(frozen=True)
class Category:
    number: int
    lower_mps: float
    mph: str
    knots: str


def _load_toml(path: Path | None, default_name: str) -> tuple[dict, str]:
    if path is None:
        package = __package__.rpartition(".")[0]  # the tables live in the engine's data/, beside io/
        text = resources.files(package).joinpath("data", default_name).read_text(encoding="utf-8")
        source = f"<built-in {default_name}>"
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise InputError(f"{source}: cannot read ({exc.strerror or exc})") from None
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{source}: not valid TOML ({exc})") from None


def _number(entry: dict, key: str, where: str, *, positive: bool, default: float | None = None) -> float:
    if key not in entry:
        if default is None:
            raise InputError(f"{where}: missing key '{key}'")
        return default
    value = entry[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: key '{key}' must be a number, got {value!r}")
    if positive and value <= 0:
        raise InputError(f"{where}: key '{key}' must be > 0, got {value!r}")
    if value < 0:
        raise InputError(f"{where}: key '{key}' must be >= 0, got {value!r}")
    return float(value)


def check_keys(entry: dict, known: tuple[str, ...], where: str) -> None:
    """Refuse a key the table does not know: a misspelt one would silently leave its default in force."""
    import difflib

    for key in entry:
        if key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else f" (known: {', '.join(known)})"
            raise InputError(f"{where}: unknown key '{key}'{hint}")


def _range(entry: dict, key: str, where: str) -> tuple[float, float] | None:
    if key not in entry:
        return None
    value = entry[key]
    ok = isinstance(value, list) and len(value) == 2 and all(
        not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v) and v >= 0 for v in value)
    if not ok or value[0] > value[1]:
        raise InputError(f"{where}: key '{key}' must be [min, max] in metres with 0 <= min <= max, got {value!r}")
    return float(value[0]), float(value[1])


def _optional_number(entry: dict, key: str, where: str) -> float | None:
    return _number(entry, key, where, positive=True) if key in entry else None


def load_classes(path: str | Path | None = None) -> ClassTable:
    """Read a class table; None gives the built-in one. Every error names the file and the key."""
    data, source = _load_toml(Path(path) if path is not None else None, "classes.toml")
    check_keys(data, ("class",), source)
    entries = data.get("class")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{source}: no [[class]] entries")
    classes = []
    for index, entry in enumerate(entries):
        where = f"{source}: [[class]] #{index + 1}"
        class_id = entry.get("id")
        if isinstance(class_id, bool) or not isinstance(class_id, int) or not 0 <= class_id <= 255:
            raise InputError(f"{where}: key 'id' must be an integer 0..255, got {class_id!r}")
        where = f"{source}: class id {class_id}"
        check_keys(entry, _COMMON_KEYS + (_DEBRIS_KEYS if class_id != 0 else ()), where)
        name = entry.get("name")
        if not isinstance(name, str) or not name.isidentifier():
            raise InputError(f"{where}: key 'name' must be an identifier-like string, got {name!r}")
        expected = FIXED_CLASS_NAMES.get(class_id)
        if expected is not None and name != expected:
            raise InputError(f"{where}: id {class_id} is fixed as '{expected}', got name '{name}'")
        color = entry.get("color", "#808080")
        if not (isinstance(color, str) and len(color) == 7 and color[0] == "#"):
            raise InputError(f"{where}: key 'color' must look like '#RRGGBB', got {color!r}")
        try:
            int(color[1:], 16)
        except ValueError:
            raise InputError(f"{where}: key 'color' must look like '#RRGGBB', got {color!r}") from None
        fields: dict = {"id": class_id, "name": name, "label": str(entry.get("label", name)), "color": color}
        if class_id != 0:
            shape = entry.get("shape")
            if shape not in SHAPES:
                raise InputError(f"{where}: key 'shape' must be one of {', '.join(SHAPES)}, got {shape!r}")
            fields["shape"] = shape
            fields["bulk_density_kg_m3"] = _number(entry, "bulk_density_kg_m3", where, positive=True)
            fields["unit_width_m"] = _number(entry, "unit_width_m", where, positive=True)
            fields["unit_height_m"] = _number(entry, "unit_height_m", where, positive=True)
            # Rods may leave the length to the measurement (0); sheets and boxes need theirs.
            fields["unit_length_m"] = _number(entry, "unit_length_m", where, positive=shape != "rod")
            fields["envelope_fill"] = _number(entry, "envelope_fill", where, positive=True, default=1.0)
            fields["force_coefficient"] = _number(entry, "force_coefficient", where, positive=True)
            fields["restraint_factor"] = _number(entry, "restraint_factor", where, positive=True, default=1.0)
            code = entry.get("asprs_code", 63 + class_id)
            if isinstance(code, bool) or not isinstance(code, int) or not 0 <= code <= 255 or code in (1, 2):
                raise InputError(f"{where}: key 'asprs_code' must be an integer 0..255 other than 1 and 2 "
                                 f"(unclassified, ground), got {code!r}")  # fmt: skip
            fields["asprs_code"] = code
            for key in RANGE_KEYS:
                fields[key] = _range(entry, key, where)
            fields["min_aspect"] = _optional_number(entry, "min_aspect", where)
            fields["max_height_over_width"] = _optional_number(entry, "max_height_over_width", where)
            fields["min_top_fill"] = _optional_number(entry, "min_top_fill", where)
            fields["max_top_roughness_m"] = _optional_number(entry, "max_top_roughness_m", where)
        classes.append(DebrisClass(**fields))
    ids = [c.id for c in classes]
    if len(set(ids)) != len(ids):
        raise InputError(f"{source}: duplicate class ids {sorted(i for i in set(ids) if ids.count(i) > 1)}")
    if 0 not in ids:
        raise InputError(f"{source}: the table must have class id 0 (background)")
    return ClassTable(tuple(sorted(classes, key=lambda c: c.id)), source)


def load_categories(path: str | Path | None = None) -> tuple[Category, ...]:
    """Read the Saffir-Simpson table; None gives the built-in one (NHC lower bounds in m/s)."""
    data, source = _load_toml(Path(path) if path is not None else None, "saffir_simpson.toml")
    check_keys(data, ("category",), source)
    entries = data.get("category")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{source}: no [[category]] entries")
    categories = []
    for index, entry in enumerate(entries):
        where = f"{source}: [[category]] #{index + 1}"
        check_keys(entry, ("number", "lower_mps", "mph", "knots"), where)
        number = entry.get("number")
        if isinstance(number, bool) or not isinstance(number, int):
            raise InputError(f"{where}: key 'number' must be an integer, got {number!r}")
        lower = _number(entry, "lower_mps", where, positive=True)
        categories.append(Category(number, lower, str(entry.get("mph", "")), str(entry.get("knots", ""))))
    categories.sort(key=lambda c: c.number)
    speeds = [c.lower_mps for c in categories]
    if speeds != sorted(speeds):
        raise InputError(f"{source}: lower_mps must increase with the category number")
    return tuple(categories)
