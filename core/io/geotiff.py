"""Georeferenced rasters (heatmaps of kinetic energy per map cell) as Cloud Optimized GeoTIFFs.

A PNG heatmap is a picture; a GeoTIFF is data a GIS (QGIS, ArcGIS, a web map through a tile server)
lays on its map in the right place and queries cell by cell. What is written:
- float32 bands, one per name ("ke_cat1" .. "ke_cat5"), each band's description set to its name, so
  that the bands are told apart by name, not by position;
- north-up: row 0 is the northern edge, column 0 the western one; `origin` is the outer corner of the
  top-left cell (its west and north edges), pixel-is-area, in the CRS's own units (feet for a CRS in
  feet);
- the CRS through pyproj (geo/crs.py), its horizontal part only: a raster of values per map cell has no
  heights, and a compound CRS's vertical keys only trouble readers;
- a Cloud Optimized GeoTIFF (GDAL's COG driver): tiled, DEFLATE with the floating-point predictor,
  with internal overviews (halvings until a level fits in one tile), so that a viewer reads only the
  tiles and the level it shows. Overviews average the cells (GDAL 3.10 has no maximum for them): a
  zoomed-out view shows a peak diluted, the full-resolution band holds the values;
- atomically: the file is built in memory (/vsimem) and replaces `path` through io/atomic.py, so an
  error never leaves half a raster behind. That holds the compressed raster in memory once, a few
  tens of MB for the largest heatmaps.

rasterio (which carries its own GDAL) is imported on first use.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from .atomic import atomic_write

if TYPE_CHECKING:
    import pyproj

# What GDAL 3.10's COG driver accepts for its overviews (no MIN or MAX).
OVERVIEW_RESAMPLING = ("NEAREST", "AVERAGE", "BILINEAR", "CUBIC", "CUBICSPLINE", "LANCZOS", "MODE", "RMS")


def write_geotiff(
    path: str | os.PathLike[str],
    bands: Mapping[str, np.ndarray],
    *,
    origin: tuple[float, float],
    pixel_size: float | tuple[float, float],
    crs: pyproj.CRS | str | int,
    nodata: float | None = math.nan,
    units: str | None = None,
    tags: Mapping[str, str] | None = None,
    blocksize: int = 256,
    overview_resampling: str = "AVERAGE",
) -> Path:
    """Write `bands` (name -> (rows, cols) array, all one shape) as a COG at `path`; returns the path.

    origin: (x, y) of the top-left cell's outer corner (west edge, north edge), in the CRS's units.
    pixel_size: cell width and height (or one number for square cells), positive, in the same units.
    crs: a pyproj CRS, anything geo/crs.parse_crs reads ("EPSG:32617", WKT, PROJ), or an EPSG code.
    nodata: the value that marks cells without data (NaN by default, what heatmaps hold there).
    units: every band's unit ("J"); tags: dataset metadata (provenance, the wind speeds, ...).
    blocksize: the tile side in pixels (a multiple of 16, 128 or more); overviews are made until a level
    fits in one tile. overview_resampling: one of OVERVIEW_RESAMPLING.
    """
    import rasterio
    from rasterio.io import MemoryFile
    from rasterio.transform import Affine

    from ..geo.crs import horizontal_crs, parse_crs

    target = Path(path)
    if not bands:
        raise InputError(f"{target}: no bands to write")
    arrays = {str(name): np.asarray(values) for name, values in bands.items()}
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2 or 0 in next(iter(shapes)):
        raise InputError(f"{target}: bands must be 2-D arrays of one non-empty shape, got {sorted(shapes)}")
    if any(not name for name in arrays):
        raise InputError(f"{target}: every band needs a name")
    rows, cols = next(iter(shapes))
    size = np.atleast_1d(np.asarray(pixel_size, np.float64))
    if size.shape not in ((1,), (2,)):
        raise InputError(f"{target}: pixel size must be one number or (width, height), got {pixel_size!r}")
    width, height = float(size[0]), float(size[-1])
    x0, y0 = (float(v) for v in origin)
    if not all(math.isfinite(v) for v in (x0, y0, width, height)) or width <= 0 or height <= 0:
        raise InputError(f"{target}: origin {origin} and pixel size {pixel_size} must be finite, the size positive")
    if blocksize < 128 or blocksize % 16:
        raise ValueError(f"blocksize must be a multiple of 16 and at least 128 (GDAL's COG), got {blocksize}")
    if overview_resampling.upper() not in OVERVIEW_RESAMPLING:
        choices = ", ".join(OVERVIEW_RESAMPLING)
        raise ValueError(f"overview_resampling must be one of {choices}, got {overview_resampling!r}")

    if isinstance(crs, int):
        crs = f"EPSG:{crs}"
    pcrs = horizontal_crs(parse_crs(crs, str(target)) if isinstance(crs, str) else crs)
    profile = {
        "driver": "COG",
        "width": cols,
        "height": rows,
        "count": len(arrays),
        "dtype": "float32",
        "crs": rasterio.crs.CRS.from_wkt(pcrs.to_wkt()),
        "transform": Affine(width, 0.0, x0, 0.0, -height, y0),
        "nodata": nodata,
        "blocksize": blocksize,
        "compress": "DEFLATE",
        "predictor": "YES",  # floating-point predictor (3) for float32
        "overviews": "AUTO",
        "overview_resampling": overview_resampling.upper(),
        "bigtiff": "IF_SAFER",
    }
    with MemoryFile() as memory:
        with memory.open(**profile) as dataset:
            for index, (name, values) in enumerate(arrays.items(), start=1):
                dataset.write(values.astype(np.float32, copy=False), index)
                dataset.set_band_description(index, name)
            if units is not None:
                dataset.units = tuple(units for _ in arrays)
            if tags:
                dataset.update_tags(**{str(k): str(v) for k, v in tags.items()})
        data = memory.read()  # the COG is made when the dataset closes
    with atomic_write(target, "wb") as handle:
        handle.write(data)
    return target
