"""Top-down heatmaps of kinetic energy per location: PNGs with a legend and a scale bar (matplotlib), and
the same energies as a georeferenced raster (a Cloud Optimized GeoTIFF, io/geotiff.py) for a GIS.

A PNG is drawn in the cloud's local metres (east-north-up around a WGS84 origin, or a projected CRS's
grid). That frame is turned against any map grid by the meridian convergence (a degree or two in a
UTM zone away from its central meridian) and scaled by it, so the GeoTIFF is not the PNG's raster
relabelled: the points' positions are first converted to the output CRS, then rastered on a grid
north-up in that CRS (`energy_raster`), cell for cell what the PNG shows (`raster_max`: the largest
energy among a cell's points) on cells of the same size.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..io.atomic import atomic_write

if TYPE_CHECKING:
    import pyproj

# Reference missile energies, marked on the colour bar so a reader can place a number
# (ASTM E1996 impact levels; FEMA P-361 tornado shelter missile).
REFERENCE_ENERGIES_J = ((105.0, "E1996 B"), (474.0, "E1996 D"), (1214.0, "E1996 E"), (6800.0, "FEMA P-361"))
MAX_PIXELS = 1400


def shared_range(values: list[np.ndarray]) -> tuple[float, float]:
    """One log range for every category's map, so colours compare across categories."""
    positive = [v[v > 0] for v in values if np.any(v > 0)]
    if not positive:
        return 1.0, 10.0
    low = min(float(p.min()) for p in positive)
    high = max(float(p.max()) for p in positive)
    low = 10 ** math.floor(math.log10(low))
    high = 10 ** math.ceil(math.log10(high))
    return low, max(high, low * 10)


def raster_max(
    xy: np.ndarray, values: np.ndarray, extent: tuple[float, float, float, float], cell: float
) -> np.ndarray:
    """Max of values per cell (NaN where no point or no finite value), rows north-up."""
    xmin, xmax, ymin, ymax = extent
    nx = max(1, int(math.ceil((xmax - xmin) / cell)))
    ny = max(1, int(math.ceil((ymax - ymin) / cell)))
    # Energy maps are -inf almost everywhere: only the debris points need a cell.
    keep = np.isfinite(values)
    if not keep.all():
        xy, values = xy[keep], values[keep]
    ix = np.clip(((xy[:, 0] - xmin) / cell).astype(np.int64), 0, nx - 1)
    iy = np.clip(((ymax - xy[:, 1]) / cell).astype(np.int64), 0, ny - 1)
    out = np.full(ny * nx, -np.inf)
    np.maximum.at(out, iy * nx + ix, values)  # numpy >= 1.25 runs this at sort-free speed
    out[np.isneginf(out)] = np.nan
    return out.reshape(ny, nx)


@dataclass(frozen=True)
class Backdrop:
    """The site in grey, rastered once and shared by every category's map."""

    grey: np.ndarray  # (rows, cols), NaN where no point
    extent: tuple[float, float, float, float]
    cell: float
    span: float


def site_backdrop(xyz: np.ndarray, rgb: np.ndarray | None) -> Backdrop:
    xy = xyz[:, :2]
    xmin, ymin = xy.min(axis=0)
    xmax, ymax = xy.max(axis=0)
    span = max(xmax - xmin, ymax - ymin, 1e-3)
    # Cells about twice the mean point spacing, so the map has no holes between points.
    spacing = math.sqrt(max((xmax - xmin) * (ymax - ymin), 1e-6) / max(len(xy), 1))
    cell = max(span / MAX_PIXELS, 2.0 * spacing)
    extent = (float(xmin), float(xmax), float(ymin), float(ymax))
    if rgb is not None:
        grey = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    else:
        z = xyz[:, 2]
        grey = 255 * (z - z.min()) / max(np.ptp(z), 1e-6)
    return Backdrop(raster_max(xy, grey, extent, cell), extent, float(cell), float(span))


def render_heatmap(
    path: str | os.PathLike[str],
    xyz: np.ndarray,
    rgb: np.ndarray | None,
    ke: np.ndarray,
    value_range: tuple[float, float],
    title: str,
    labels: list[tuple[float, float, str]] = (),  # type: ignore[assignment]
    backdrop: Backdrop | None = None,
) -> None:
    """Write a PNG: the site in grey, each location's KE on a log colour scale, legend, scale bar.

    `backdrop` (from `site_backdrop` on the same points) saves rastering the site again per map.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    site = backdrop or site_backdrop(xyz, rgb)
    extent, span = site.extent, site.span
    energy = raster_max(xyz[:, :2], np.where(ke > 0, ke, -np.inf), extent, site.cell)

    fig, ax = plt.subplots(figsize=(9, 7.5), dpi=120)
    ax.imshow(site.grey, cmap="gray", vmin=0, vmax=255, extent=extent, alpha=0.55, interpolation="nearest")
    image = ax.imshow(
        np.ma.masked_invalid(energy), cmap="inferno", norm=LogNorm(*value_range), extent=extent,
        interpolation="nearest",
    )  # fmt: skip
    for x, y, text in labels:
        ax.annotate(text, (x, y), color="black", fontsize=7, ha="center", va="center",
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75})  # fmt: skip
    ax.set_title(title)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal")
    bar_m = 10 ** math.floor(math.log10(span / 4))
    if span / bar_m > 12:
        bar_m *= 2
    ax.add_artist(AnchoredSizeBar(ax.transData, bar_m, f"{bar_m:g} m", "lower left", pad=0.4,
                                  frameon=True, size_vertical=span / 300))  # fmt: skip
    colorbar = fig.colorbar(image, ax=ax, shrink=0.85)
    colorbar.set_label("kinetic energy if wind-borne (J, log scale)")
    for energy_j, name in REFERENCE_ENERGIES_J:
        if value_range[0] <= energy_j <= value_range[1]:
            colorbar.ax.axhline(energy_j, color="cyan", linewidth=0.8)
            colorbar.ax.text(1.05, energy_j, name, transform=colorbar.ax.get_yaxis_transform(), fontsize=6,
                             va="center", color="teal")  # fmt: skip
    fig.tight_layout()
    with atomic_write(path, "wb") as handle:
        fig.savefig(handle, format="png")
    plt.close(fig)


@dataclass(frozen=True)
class EnergyRaster:
    """Per-cell energies on a grid north-up in a CRS: what the GeoTIFF holds."""

    bands: dict[str, np.ndarray]  # name -> (rows, cols) float64: J; 0 where surveyed without energy; NaN: no point
    origin: tuple[float, float]  # (west, north) edges of the top-left cell, in the CRS's units
    cell: float  # in the CRS's units

    @property
    def shape(self) -> tuple[int, int]:
        return next(iter(self.bands.values())).shape

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) of the grid's outer edges, rasterio's order."""
        rows, cols = self.shape
        west, north = self.origin
        return west, north - rows * self.cell, west + cols * self.cell, north


def energy_raster(xy: np.ndarray, energies: Mapping[str, np.ndarray], cell: float) -> EnergyRaster:
    """Rasters per-point energies (J) of points at `xy` (N, 2; x east, y north, in a CRS's units) on a
    north-up grid of `cell` over the points' extent: per cell the largest energy of its points (the
    PNG's rule), 0 where the cell holds points but none with energy (surveyed, nothing that flies), NaN
    where it holds none (not surveyed)."""
    xy = np.asarray(xy, np.float64)
    xmin, ymin = xy.min(axis=0)
    xmax, ymax = xy.max(axis=0)
    extent = (float(xmin), float(xmax), float(ymin), float(ymax))
    surveyed = np.isfinite(raster_max(xy, np.zeros(len(xy)), extent, cell))
    bands = {}
    for name, ke in energies.items():
        ke = np.asarray(ke, np.float64)
        energy = raster_max(xy, np.where(ke > 0, ke, -np.inf), extent, cell)
        bands[str(name)] = np.where(np.isnan(energy), np.where(surveyed, 0.0, np.nan), energy)
    return EnergyRaster(bands, (extent[0], extent[3]), float(cell))


def write_energy_geotiff(path: str | os.PathLike[str], raster: EnergyRaster, crs: pyproj.CRS,
                         tags: Mapping[str, str] | None = None) -> None:  # fmt: skip
    """The raster as a Cloud Optimized GeoTIFF in `crs` (io/geotiff.py): one float32 band per name, in J,
    NaN for no data, with averaged overviews."""
    from ..io.geotiff import write_geotiff

    write_geotiff(path, raster.bands, origin=raster.origin, pixel_size=raster.cell, crs=crs, units="J",
                  tags=tags)  # fmt: skip
