"""Is a measured object physically one of its class, and did the photos agree that it is?

The network labels pixels, and on a real site it labels things that are not debris: road edges as
pipe, dirt as plywood, the top of a precast box as a toilet. Two checks run on every measured object,
and an object that fails either is reported as `unclassified`: kept in debris.csv and the report with
its size, position and the reason, never ranked as a missile of a class it cannot be.

1. The class's physical envelope (class table: height_range_m, length_range_m, width_range_m,
   min_aspect, max_height_over_width; docs/plausibility.md gives the sources). A measured size
   passes when it is within the range widened by the measuring margin: RELATIVE_MARGIN of the bound
   plus an absolute allowance (PLAN_MARGIN_M in plan, HEIGHT_MARGIN_M in height). The height is the
   90th percentile of the object's cell heights (measure's top_height_m), since a few stray points
   over a sparse cloud make its highest cell: a 0.168 m pipe of the 16-photo tiny test site has its
   highest cell at 0.78 m and its 90th percentile at 0.38 m. The stereo still widens and raises
   things: on the demo a 1.18 m toilet measures 1.66 m across (depth edges smeared outward), and the
   margins hold that. An object at the edge of the survey (measure's unsurveyed share over its
   bound) may be larger than measured, so the lower bounds of its size are not applied to it.
2. Evidence across views. `project` fuses one vote per photo that sees a point; a point's
   confidence is the share of those votes its class won. An object whose points' mean confidence is
   under MIN_MEAN_CONFIDENCE was outvoted in most photos that saw it (a road edge that one photo
   took for a pipe), and one whose points are seen on average by fewer than MIN_MEAN_VIEWS photos
   has no second opinion. A cloud without `confidence` and `n_views` (labelled elsewhere) skips
   this part. An object of fewer than MIN_POINTS points is not told apart either: its outline,
   top and section rest on a handful of cells (at the density `reconstruct` aims for, 4 points a
   5 cm cell, 100 points are 0.06 m2, a fifth of the smallest object of 0.1 m3 the product must
   find, a 3 m PVC pipe of 0.11 m). A survey whose photos are coarser than that aim (Brighton
   Beach: 4 cm ground sample, 0.5 points a cell) leaves small things unmeasurable, and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.tables import ClassTable, DebrisClass

RELATIVE_MARGIN = 0.15
PLAN_MARGIN_M = 0.15
HEIGHT_MARGIN_M = 0.12
MIN_MEAN_CONFIDENCE = 0.5
MIN_MEAN_VIEWS = 2.0
MIN_VOLUME_SIGMAS = 0.7
MIN_POINTS = 100
UNCLASSIFIED = "unclassified"


@dataclass(frozen=True)
class Measured:
    """What the check reads of one object (metres)."""

    class_name: str
    height_m: float
    length_m: float
    width_m: float
    may_be_truncated: bool = False  # at the edge of the survey: its true size may be larger
    mean_confidence: float | None = None
    mean_views: float | None = None
    mean_height_m: float | None = None  # volume over footprint
    volume_m3: float | None = None
    volume_err_m3: float | None = None  # one sigma
    top_roughness_m: float | None = None  # robust spread of its top about a plane, inside its outline
    n_points: int | None = None  # the cloud's points that make it


def _within(value: float, bounds: tuple[float, float], margin_m: float, lower: bool) -> str | None:
    """None when inside the widened range; else 'under' or 'over'. The absolute margin widens only the
    upper bound: the stereo's errors make things look larger (tops at their highest points, outlines
    smeared outward), and an absolute margin under the smallest pipe would accept flat ground."""
    lo, hi = bounds
    if lower and value < lo * (1 - RELATIVE_MARGIN):
        return "under"
    if value > hi * (1 + RELATIVE_MARGIN) + margin_m:
        return "over"
    return None


def _fmt(bounds: tuple[float, float]) -> str:
    return f"{bounds[0]:g}-{bounds[1]:g} m"


def envelope_reasons(obj: Measured, debris: DebrisClass) -> list[str]:
    """Every way the object's size falls outside its class's envelope (empty: it fits)."""
    lower = not obj.may_be_truncated  # in plan: the part beyond the cloud is not measured
    # "a portable toilet", but "plywood": sheet material has no article
    what = debris.label.lower() if debris.shape == "sheet" else f"a {debris.label.lower()}"
    reasons = []
    checks = (("height_range_m", obj.height_m, HEIGHT_MARGIN_M, "tall", True),
              ("length_range_m", obj.length_m, PLAN_MARGIN_M, "long", lower),
              ("width_range_m", obj.width_m, PLAN_MARGIN_M, "wide", lower))  # fmt: skip
    for key, value, margin, word, with_lower in checks:
        bounds = getattr(debris, key)
        if bounds is not None and _within(value, bounds, margin, with_lower):
            reasons.append(f"{value:.2f} m {word}, where {what} is {_fmt(bounds)}")
    if debris.min_aspect is not None and lower:
        aspect = obj.length_m / max(obj.width_m, 1e-6)
        if aspect < debris.min_aspect * (1 - RELATIVE_MARGIN):
            reasons.append(f"{obj.length_m:.2f} x {obj.width_m:.2f} m in plan is not long and thin enough for "
                           f"{what} (length at least {debris.min_aspect:g} times the width)")  # fmt: skip
    if debris.max_height_over_width is not None:
        limit = debris.max_height_over_width * obj.width_m * (1 + RELATIVE_MARGIN) + HEIGHT_MARGIN_M
        if obj.height_m > limit:
            reasons.append(f"{obj.height_m:.2f} m tall on a {obj.width_m:.2f} m width: {what} lying on the "
                           f"ground is at most {debris.max_height_over_width:g} times as tall as wide")  # fmt: skip
    if debris.min_top_fill is not None and obj.mean_height_m is not None and obj.height_m > 0:
        fill = obj.mean_height_m / obj.height_m
        if fill < debris.min_top_fill * (1 - RELATIVE_MARGIN):
            reasons.append(f"its mean height is {100 * fill:.0f} % of its highest point, where {what} has a flat "
                           f"top (at least {100 * debris.min_top_fill:.0f} %)")  # fmt: skip
    if (debris.max_top_roughness_m is not None and obj.top_roughness_m is not None
            and obj.top_roughness_m > debris.max_top_roughness_m * (1 + RELATIVE_MARGIN)):  # fmt: skip
        reasons.append(f"its top is rough ({100 * obj.top_roughness_m:.1f} cm about a plane), where {what} is "
                       f"flat (at most {100 * debris.max_top_roughness_m:.1f} cm)")  # fmt: skip
    return reasons


def evidence_reasons(obj: Measured) -> list[str]:
    reasons = []
    if obj.n_points is not None and obj.n_points < MIN_POINTS:
        reasons.append(f"measured from {obj.n_points} points (at least {MIN_POINTS} needed to tell its shape)")
    if obj.volume_m3 is not None and obj.volume_err_m3 is not None and obj.volume_m3 < (
            MIN_VOLUME_SIGMAS * obj.volume_err_m3):
        reasons.append(f"its volume ({obj.volume_m3:.4f} m3) is within its uncertainty of zero "
                       f"(+-{obj.volume_err_m3:.4f} m3): not measurably above the ground")  # fmt: skip
    if obj.mean_views is not None and obj.mean_views < MIN_MEAN_VIEWS:
        reasons.append(f"seen by {obj.mean_views:.1f} photos on average (at least {MIN_MEAN_VIEWS:g} needed)")
    if obj.mean_confidence is not None and obj.mean_confidence < MIN_MEAN_CONFIDENCE:
        reasons.append(f"the photos that see it agree on its class in {100 * obj.mean_confidence:.0f} % of "
                       f"their votes (more than {100 * MIN_MEAN_CONFIDENCE:.0f} % needed)")  # fmt: skip
    return reasons


def fitting_classes(obj: Measured, classes: ClassTable) -> list[str]:
    """The other debris classes whose envelope the object's size fits (a hint for the reader)."""
    return [c.name for c in classes.debris if c.name != obj.class_name and not envelope_reasons(obj, c)]


def assess(obj: Measured, classes: ClassTable) -> str:
    """'' when the object is plausibly of its class; else the reason it is unclassified, one line."""
    debris = classes.by_name(obj.class_name)
    reasons = envelope_reasons(obj, debris) + evidence_reasons(obj)
    if not reasons:
        return ""
    text = f"labelled {debris.label.lower()}, but " + "; ".join(reasons)
    others = fitting_classes(obj, classes) if envelope_reasons(obj, debris) else []
    if others:
        text += f" (its size would fit: {', '.join(others)})"
    return text


def per_object_evidence(instance: np.ndarray, confidence: np.ndarray | None, n_views: np.ndarray | None,
                        n_objects: int) -> tuple[np.ndarray | None, np.ndarray | None]:  # fmt: skip
    """Mean confidence and mean number of views of each object's points, indexed by object id."""
    if confidence is None or n_views is None:
        return None, None
    on = instance > 0
    ids = instance[on]
    count = np.maximum(np.bincount(ids, minlength=n_objects + 1), 1)
    conf = np.bincount(ids, weights=np.asarray(confidence, np.float64)[on], minlength=n_objects + 1) / count
    views = np.bincount(ids, weights=np.asarray(n_views, np.float64)[on], minlength=n_objects + 1) / count
    return conf, views
