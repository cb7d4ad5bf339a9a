"""Compact debris (portable toilets) measured as the box it is, where the cloud shows its top.

A portable toilet is white plastic: its roof is the blankest patch on a site, and the stereo leaves
much of it out or puts it at the height of the walls seen from the side. The grid (V = GS^2 * sum
of heights) then counts those cells low. The class table says a compact unit is a box (envelope
fill 1), so the cells inside its outline that stand well under its top are counted at the top's
height, where enough of the top is seen to know that height:

- the top: the measured cells within `TOP_BAND_SHARE` of the 90th percentile of their heights (at least
  `TOP_BAND_MIN_M`); its height, their median;
- the fit is kept when those cells cover at least `MIN_TOP_SHARE` of the footprint (a roof seen in
  one corner is not enough: that might be a vent on a lower thing); else the grid stays, and
  `volume_method` says which;
- only cells inside the outline (the footprint less one cell) are raised, and only those under the
  top by more than the band: the outline's cells are part ground, and a cloud's noise is no reason to
  raise anything. Counting the whole footprint at the top's height instead made a 4 cm, 5 cm-noise
  cloud's toilet 7 % large (its outline cells count whole);
- the uncertainty: the grid's, and half of what was raised (as the grid's filled cells count).
"""

from __future__ import annotations

import math

import numpy as np

TOP_PERCENTILE = 90.0
TOP_BAND_SHARE = 0.07  # of the top's height: a 2.3 m unit's roof within 16 cm
TOP_BAND_MIN_M = 0.10
MIN_TOP_SHARE = 0.25
METHOD = "box"


def fit_box(heights: np.ndarray, weights: np.ndarray, measured: np.ndarray, interior: np.ndarray
            ) -> tuple[float, float, float, float] | None:  # fmt: skip
    """(top height m, its robust spread m, share of the footprint at the top, weighted height raised m, summed
    over the cells) of a box over the footprint cells, or None where the top is not seen over enough of it.
    Per footprint cell: its height over the base, its weight (share of the cell in the footprint), whether
    it holds points of the object (else its height is its nearest measured neighbour's), whether it is
    inside the outline."""
    total = float(weights.sum())
    if total <= 0 or measured.sum() < 4:
        return None
    h = heights[measured]
    top_guess = float(np.percentile(h, TOP_PERCENTILE))
    if top_guess <= 0:
        return None
    band = max(TOP_BAND_MIN_M, TOP_BAND_SHARE * top_guess)
    on_top = h >= top_guess - band
    share = float(weights[measured][on_top].sum() / total)
    if share < MIN_TOP_SHARE:
        return None
    top_cells = h[on_top]
    top = float(np.median(top_cells))
    spread = float(1.4826 * np.median(np.abs(top_cells - top)))
    low = interior & (heights < top - band)
    raised = float((weights[low] * (top - heights[low])).sum())
    return top, spread, share, raised


def measure_box(record: dict, gs: float) -> None:
    """Raise a compact object's low inner cells to its top in measure's record where the box fits; say so."""
    fit = fit_box(record["cell_heights"], record["cell_weights"], record["cell_measured"], record["cell_interior"])
    if fit is None:
        return
    _, _, _, raised = fit
    added = gs * gs * raised
    record["volume"] += added
    record["box_raised"] = added  # the plausibility check judges the fill without it
    record["volume_err"] = math.hypot(record["volume_err"], 0.5 * added)
    record["method"] = METHOD


__all__ = ["METHOD", "fit_box", "measure_box"]
