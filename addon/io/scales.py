"""Colour scales, legends and label text for the renders; numpy only, no bpy.

The node trees (nodes.py) and the legend colour bars use the same ramp stops through
`ramp_elements`, and `ramp_srgb` evaluates a ramp exactly as Blender's Color Ramp node does
(linear interpolation of scene-linear colours), so tests can predict rendered colours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# ColorBrewer YlOrRd (9-class) without its near-white first class, which vanishes on a white page:
# pale yellow for little energy to dark red for the most.
KE_STOPS = ("#ffeda0", "#fed976", "#feb24c", "#fd8d3c", "#fc4e2a", "#e31a1c", "#bd0026", "#800026")
# matplotlib's viridis sampled at 9 points: perceptually uniform, readable by colour-blind viewers.
VIRIDIS_STOPS = (
    "#440154", "#472d7b", "#3b528b", "#2c728e", "#21918c", "#28ae80", "#5ec962", "#addc30", "#fde725",
)  # fmt: skip
# Points with nothing to show in a scale (background, no volume, 0 J) and classes greyed out.
NEUTRAL_GREY = "#c8c8c8"
DIMMED_GREY = "#e1e1e1"
TEXT_COLOR = "#202020"
PAGE_COLOR = "#ffffff"

MODES = ("CLASS", "KE", "VOLUME", "CONFIDENCE")
MODE_INDEX = {name: index for index, name in enumerate(MODES)}
# Per-point properties each colouring needs, beyond x, y, z.
MODE_NEEDS = {
    "CLASS": ("class",),
    "KE": ("class", "ke_cat1", "ke_cat2", "ke_cat3", "ke_cat4", "ke_cat5"),
    "VOLUME": ("class", "volume"),
    "CONFIDENCE": ("class", "confidence"),
}
KE_FIELDS = ("ke_cat1", "ke_cat2", "ke_cat3", "ke_cat4", "ke_cat5")
# A log scale wider than this stops being readable; lower energies clamp to the lowest colour.
MAX_KE_DECADES = 7


def hex_to_srgb(color: str) -> tuple[float, float, float]:
    return tuple(int(color[i : i + 2], 16) / 255.0 for i in (1, 3, 5))  # type: ignore[return-value]


def srgb_to_linear(c: np.ndarray | float) -> np.ndarray:
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray | float) -> np.ndarray:
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1.0 / 2.4) - 0.055)


def hex_to_linear(color: str) -> tuple[float, float, float]:
    return tuple(float(v) for v in srgb_to_linear(np.array(hex_to_srgb(color))))  # type: ignore[return-value]


def ramp_elements(stops: tuple[str, ...]) -> list[tuple[float, tuple[float, float, float]]]:
    """Evenly spaced (position, scene-linear RGB) pairs for a Color Ramp node."""
    n = len(stops)
    return [(i / (n - 1), hex_to_linear(c)) for i, c in enumerate(stops)]


def ramp_srgb(stops: tuple[str, ...], t: np.ndarray | float) -> np.ndarray:
    """sRGB in 0..1 of a ramp at t (clamped to 0..1), as Blender's Color Ramp then the Standard view."""
    elements = ramp_elements(stops)
    pos = np.array([p for p, _ in elements])
    lin = np.array([c for _, c in elements])
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)
    out = np.stack([np.interp(t, pos, lin[:, k]) for k in range(3)], axis=-1)
    return linear_to_srgb(out)


def ke_range(points: np.ndarray) -> tuple[float, float]:
    """Whole decades spanning the positive kinetic energies of all categories, so one scale fits all."""
    positive = []
    for name in KE_FIELDS:
        if name in (points.dtype.names or ()):
            values = np.asarray(points[name], dtype=np.float64)
            positive.append(values[np.isfinite(values) & (values > 0)])
    values = np.concatenate(positive) if positive else np.empty(0)
    if len(values) == 0:
        return 1.0, 10.0
    hi = math.ceil(math.log10(values.max()) - 1e-9)
    lo = math.floor(math.log10(values.min()) + 1e-9)
    if hi <= lo:
        hi = lo + 1
    lo = max(lo, hi - MAX_KE_DECADES)
    return 10.0**lo, 10.0**hi


def ke_position(ke: np.ndarray | float, lo: float, hi: float) -> np.ndarray:
    """Where an energy sits on the log scale, 0..1 (clamped)."""
    ke = np.maximum(np.asarray(ke, dtype=np.float64), 1e-30)
    return np.clip((np.log10(ke) - math.log10(lo)) / (math.log10(hi) - math.log10(lo)), 0.0, 1.0)


def nice_max(value: float) -> float:
    """The smallest 1, 2, 2.5 or 5 times a power of ten at or above value (1 for nothing)."""
    if not value > 0 or not math.isfinite(value):
        return 1.0
    exp = math.floor(math.log10(value))
    for step in (1.0, 2.0, 2.5, 5.0, 10.0):
        if step * 10.0**exp >= value * (1 - 1e-9):
            return step * 10.0**exp
    return 10.0 ** (exp + 1)


def linear_ticks(hi: float, count: int = 5) -> list[float]:
    return [hi * i / (count - 1) for i in range(count)]


def format_energy(joules: float) -> str:
    """10 J, 100 J, 1 kJ, ... with SI prefixes."""
    for factor, unit in ((1e9, "GJ"), (1e6, "MJ"), (1e3, "kJ"), (1.0, "J"), (1e-3, "mJ")):
        if joules >= factor * (1 - 1e-9) or unit == "mJ":
            return f"{joules / factor:g} {unit}"
    return f"{joules:g} J"  # pragma: no cover - loop always returns


def format_number(value: float) -> str:
    return f"{value:.3g}" if value else "0"


@dataclass(frozen=True)
class Swatch:
    color: str  # "#RRGGBB", as it should appear in the image
    label: str


@dataclass(frozen=True)
class Legend:
    """What the legend shows: a colour bar (stops + ticks) or swatches, plus a heading with the unit."""

    heading: str
    stops: tuple[str, ...] = ()
    ticks: tuple[tuple[float, str], ...] = ()  # (position 0..1 on the bar, label)
    swatches: tuple[Swatch, ...] = ()
    extra: tuple[Swatch, ...] = field(default_factory=tuple)  # shown under the bar (e.g. 0 J)


def class_legend(classes: list[dict]) -> Legend:
    swatches = tuple(Swatch(c["color"], c["label"]) for c in classes)
    return Legend(heading="Debris class", swatches=swatches)


def ke_legend(lo: float, hi: float) -> Legend:
    decades = round(math.log10(hi) - math.log10(lo))
    step = 1 if decades <= 6 else 2
    ticks = []
    for k in range(0, decades + 1, step):
        value = lo * 10.0**k
        ticks.append((k / decades, format_energy(value)))
    return Legend(
        heading="Kinetic energy\n(log scale)",
        stops=KE_STOPS,
        ticks=tuple(ticks),
        extra=(Swatch(NEUTRAL_GREY, "0 J / not debris"),),
    )


def volume_legend(vmax: float) -> Legend:
    ticks = tuple((v / vmax, f"{format_number(v)} m³") for v in linear_ticks(vmax))
    return Legend(
        heading="Object volume",
        stops=VIRIDIS_STOPS,
        ticks=ticks,
        extra=(Swatch(NEUTRAL_GREY, "not debris"),),
    )


def confidence_legend() -> Legend:
    ticks = tuple((v, format_number(v)) for v in linear_ticks(1.0))
    return Legend(heading="Label confidence (0-1)", stops=VIRIDIS_STOPS, ticks=ticks)


def category_label(category: dict) -> str:
    """'Category 3: 49.6 m/s (111-129 mph)' from a categories entry."""
    text = f"Category {category['number']}: {category['lower_mps']:g} m/s"
    if category.get("mph"):
        text += f" ({category['mph']} mph)"
    return text


def mode_title(mode: str, *, category: dict | None = None, highlight: str | None = None) -> str:
    if mode == "KE":
        title = "Debris kinetic energy"
        if category is not None:
            title += f", Category {category['number']} hurricane"
    elif mode == "VOLUME":
        title = "Debris volume per object"
    elif mode == "CONFIDENCE":
        title = "Semantic label confidence"
    else:
        title = "Wind-borne debris by class"
    if highlight:
        title += f" - {highlight}"
    return title
