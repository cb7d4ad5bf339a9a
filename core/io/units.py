"""The units people read: SI (what every file and every computation holds) or US customary, for the
report and the console tables only.

One table of quantities, each with its SI unit, its US unit and the exact factor between them
(international foot 0.3048 m, avoirdupois pound 0.45359237 kg, mile per hour 0.44704 m/s, and the
foot-pound-force 0.3048 m x 0.45359237 kg x 9.80665 m/s^2 = 1.3558179483314004 J). Files stay SI:
debris.csv, the clouds and their metadata never change with the units asked for.

Energy in US units is in foot-pounds-force (ft-lbf): US practice states impact energy so (hard-hat and
fall-protection tests, tornado and hurricane missile tests, which give a missile's weight in lb and speed
in mph or ft/s), and a reader of lb and mph checks 1/2 m U^2 in one system. kJ would be the one metric
number on an otherwise US page.

    units = Units("us")
    units.num("volume", 1.0)       -> "35.31"          (a table cell; the header has the label)
    units.label("volume")          -> "ft3"             (plain text, for the console)
    units.label("volume", html=True) -> "ft&sup3;"
    units.text("mass", 100.0)      -> "220 lb"
    units.energy(1.0e6)            -> "738,000 ft-lbf"  (SI: "1.0 MJ")
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

SYSTEMS = ("si", "us")
DEFAULT = "si"

M_PER_FT = 0.3048  # international foot, exact
M_PER_IN = 0.0254
KG_PER_LB = 0.45359237  # avoirdupois pound, exact
MPS_PER_MPH = 0.44704  # exact: 1609.344 m / 3600 s
# ft x lb x standard gravity, exactly 1.35581794833140040 J (the float product rounds one ulp off).
J_PER_FT_LBF = 1.3558179483314004


@dataclass(frozen=True)
class Quantity:
    """One kind of number: its SI and US labels (plain and HTML), SI units per US unit, default formats."""

    si: str
    us: str
    si_html: str
    us_html: str
    si_per_us: float
    si_spec: str
    us_spec: str


QUANTITIES: dict[str, Quantity] = {
    # positions and sizes of objects, distances, residuals
    "length": Quantity("m", "ft", "m", "ft", M_PER_FT, ".2f", ".2f"),
    # positions on the site (local x, y)
    "position": Quantity("m", "ft", "m", "ft", M_PER_FT, ".1f", ".1f"),
    # ground sample, outline error: centimetres or inches
    "small": Quantity("cm", "in", "cm", "in", M_PER_IN / 0.01, ".1f", ".2f"),
    "area": Quantity("m2", "ft2", "m&sup2;", "ft&sup2;", M_PER_FT**2, ".2f", ".1f"),
    "volume": Quantity("m3", "ft3", "m&sup3;", "ft&sup3;", M_PER_FT**3, ".3f", ".2f"),
    "mass": Quantity("kg", "lb", "kg", "lb", KG_PER_LB, ",.0f", ",.0f"),
    "speed": Quantity("m/s", "mph", "m/s", "mph", MPS_PER_MPH, ".0f", ".0f"),
    "energy": Quantity("J", "ft-lbf", "J", "ft&middot;lbf", J_PER_FT_LBF, ",.0f", ",.0f"),
}


def check_system(system: str) -> str:
    if system not in SYSTEMS:
        raise ValueError(f"units must be one of {', '.join(SYSTEMS)}, not {system!r}")
    return system


def _significant(value: float, digits: int) -> float:
    if value == 0 or not math.isfinite(value):
        return value
    return round(value, digits - 1 - int(math.floor(math.log10(abs(value)))))


@dataclass(frozen=True)
class Units:
    """What the report and the console show numbers in: `Units("si")` or `Units("us")`."""

    system: str = DEFAULT

    def __post_init__(self) -> None:
        check_system(self.system)

    @property
    def us(self) -> bool:
        return self.system == "us"

    def value(self, quantity: str, si_value: float) -> float:
        """An SI value in this system's unit of `quantity` ("small" takes metres too)."""
        q = QUANTITIES[quantity]
        v = float(si_value) * (100.0 if quantity == "small" else 1.0)  # metres to cm
        return v / q.si_per_us if self.us else v

    def label(self, quantity: str, html: bool = False) -> str:
        q = QUANTITIES[quantity]
        if html:
            return q.us_html if self.us else q.si_html
        return q.us if self.us else q.si

    def num(self, quantity: str, si_value: float, spec: str | None = None) -> str:
        """The number alone, converted and formatted (`spec`, or the quantity's default for this system)."""
        q = QUANTITIES[quantity]
        return format(self.value(quantity, si_value), spec or (q.us_spec if self.us else q.si_spec))

    def text(self, quantity: str, si_value: float, spec: str | None = None, html: bool = False) -> str:
        """Number and unit: "220 lb", "35.31 ft3"."""
        return f"{self.num(quantity, si_value, spec)} {self.label(quantity, html)}"

    def energy(self, joules: float, html: bool = False) -> str:
        """An energy as a reader takes it in: SI in J, kJ or MJ to one decimal; US in ft-lbf to three
        significant figures, with thousands separators."""
        joules = float(joules)
        if joules <= 0:
            return "0"
        if self.us:
            return f"{_significant(joules / J_PER_FT_LBF, 3):,.0f} {self.label('energy', html)}"
        for unit, scale in (("MJ", 1e6), ("kJ", 1e3)):
            if joules >= scale:
                return f"{joules / scale:.1f} {unit}"
        return f"{joules:.0f} J"

    def energy_scale(self, html: bool = False) -> tuple[float, str]:
        """(joules per plotted unit, its label) for totals of energy: kJ, or thousands of ft-lbf."""
        if self.us:
            return 1e3 * J_PER_FT_LBF, f"thousand {self.label('energy', html)}"
        return 1e3, "kJ"

    # --- Text written by other stages (warnings, reasons), with SI numbers in it ---------------

    def convert_text(self, text: str) -> str:
        """`text` with each number that carries an SI unit ("0.35 m", "0.5-1.2 m", "1.20 x 0.30 m",
        "4.5 cm", "0.0123 m3", "45 m/s", "120 kg") in this system, to as many significant figures;
        numbers without a unit stay as they are. SI: the text unchanged."""
        if not self.us:
            return text
        return _QUANTITY_IN_TEXT.sub(self._convert_match, text)

    def _convert_match(self, match: re.Match[str]) -> str:
        unit = match.group("unit")
        quantity, scale = _TEXT_UNITS[unit]
        numbers = re.split(r"(\s*(?:-|x|to)\s*)", match.group("numbers"))
        out = []
        for part in numbers:
            if _NUMBER.fullmatch(part):
                digits = max(2, len(part.lstrip("+-0.").replace(".", "")))
                converted = _significant(self.value(quantity, float(part) * scale), digits)
                decimals = max(0, digits - 1 - int(math.floor(math.log10(abs(converted))))) if converted else 0
                out.append(f"{converted:{'+' if part.startswith('+') else ''}.{decimals}f}")
            else:
                out.append(part)
        return "".join(out) + match.group("space") + self.label(quantity)


# SI unit in text: (quantity, factor to that quantity's SI base: "small" and "length" take metres).
_TEXT_UNITS = {
    "m/s": ("speed", 1.0), "m3": ("volume", 1.0), "m³": ("volume", 1.0), "m2": ("area", 1.0),
    "m²": ("area", 1.0), "cm": ("small", 0.01), "mm": ("small", 0.001), "kg": ("mass", 1.0),
    "m": ("length", 1.0),
}  # fmt: skip
_NUMBER = re.compile(r"[+-]?\d+(?:\.\d+)?")
_QUANTITY_IN_TEXT = re.compile(
    r"(?<![\w.])(?P<numbers>[+-]?\d+(?:\.\d+)?(?:\s*(?:-|x|to)\s*[+-]?\d+(?:\.\d+)?)*)(?P<space>\s?)"
    r"(?P<unit>m/s|m3|m³|m2|m²|cm|mm|kg|m)(?![\w/²³])"
)
