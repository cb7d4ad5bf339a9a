"""measure's stated volume errors: one standard deviation per object, from where its outline is, its base,
its top, its filled cells and the cloud's scale.

Uncertainty per object (one standard deviation, independent terms added in quadrature):
  edge:  sqrt(((GS / 3) / sqrt(12))^2 + s_outline^2) * P * h_mean  (P the outline's length). The first
         part is the rasterisation (a third of a cell); s_outline is where the cloud and its labels put
         the outline, which moves the whole outline at once: stereo smears depth edges outward and the
         network's edges sit a pixel or two in or out. It is `outline_sigma_spacings` times the debris
         points' spacing (about the photos' ground sample), fitted on held-out survey sites by
         `scripts/calibrate_uncertainty.py` (the smallest k that puts 95 % of their objects within two
         sigmas), or `outline_sigma_m` when given. Without it, 17-25 % of the case study's objects of
         0.1 m3 or more were within two stated sigmas (three reconstructions); with it, 96 %.
  base:  A * s_base; local: ring-fit RMS / sqrt(n ring cells); global: RMS of the ring's ground
         around the plane (how far the single plane is from this object's own ground)
  top:   GS^2 * sqrt(sum over cells of s_cell^2 / n_cell)  (per-cell top estimate noise)
  fill:  0.5 * GS^2 * sum of heights of filled cells  (an interpolated cell may be off by half)
  scale: 3 * s_scale * V  (s_scale the georeferencing fit's one-sigma scale, `scale_sigma` in the cloud's
         metadata, or `scale_sigma` when given). It moves every object's volume by the same fraction, so it
         does not change their order, but an object's true volume is as far off the stated one with it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.plyio import PointCloud
from .measure_footprint import SUBSAMPLES

if TYPE_CHECKING:
    from .measure import MeasureParams

# One sigma of the outline's position in debris-point spacings: scripts/calibrate_uncertainty.py on the
# four chain-calibration sites (seeds 7001-7004, the shipped network at 1280 px); figures in the README.
OUTLINE_SIGMA_SPACINGS = 1.46


def cloud_scale_sigma(cloud: PointCloud, params: MeasureParams, where: str) -> float | None:
    """One sigma of the cloud's scale (a fraction): `params.scale_sigma`, else what the reconstruction
    wrote in the cloud's metadata; None when neither says (an imported or older cloud)."""
    if params.scale_sigma is not None:
        return float(params.scale_sigma)
    value = cloud.meta.get("scale_sigma")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
        raise InputError(f"{where}: scale_sigma in the metadata must be a fraction from 0 to 1, got {value!r}")
    return float(value)


def outline_sigma(debris_spacing_m: float, params: MeasureParams) -> float:
    """One sigma of an outline's position (m): `outline_sigma_m`, else spacings of the debris points."""
    if params.outline_sigma_m is not None:
        return float(params.outline_sigma_m)
    return params.outline_sigma_spacings * debris_spacing_m


def debris_spacing(xyz: np.ndarray, is_ground: np.ndarray) -> float:
    """Median nearest-neighbour distance of the debris points (m); 0 with fewer than two distinct ones."""
    from ..stages.project import point_spacing

    try:
        # The debris surfaces are what is outlined; the ground's sampling can differ (trees, shadows).
        return point_spacing(xyz[~is_ground])
    except InputError:  # there is no outline to place
        return 0.0


def volume_error(gs: float, perimeter_cells: int, h_mean: float, area: float, s_base: float, top_var_sum: float,
                 filled_weighted_sum: float, volume: float, outline_sigma_m: float,
                 scale_sigma: float) -> float:  # fmt: skip
    """One standard deviation of an object's volume (m3): the terms of the module docstring in quadrature.

    `perimeter_cells` is the outline's length in cell sides, `top_var_sum` the sum over its measured cells
    of their top's variance over its count, `filled_weighted_sum` the sum of its filled cells' weighted heights.
    """
    s_outline = math.hypot(gs / SUBSAMPLES / math.sqrt(12.0), outline_sigma_m)
    s_edge = s_outline * perimeter_cells * gs * h_mean
    s_top = gs * gs * math.sqrt(top_var_sum)
    s_fill = 0.5 * gs * gs * filled_weighted_sum
    s_scale = 3.0 * scale_sigma * volume  # volumes go with the scale cubed
    return math.sqrt(s_edge**2 + (area * s_base) ** 2 + s_top**2 + s_fill**2 + s_scale**2)
