"""measure's outputs: measured.ply (the labelled cloud with each point's object), debris.csv (one row per
object, with its place on the map) and the console table; measure.py finds and measures the objects."""

from __future__ import annotations

import os
import sys
from dataclasses import asdict
from typing import TYPE_CHECKING, TextIO

import numpy as np

from ..errors import InputError
from ..io.debris_table import GEO_COLUMNS, MEASURE_COLUMNS, MEASURE_DIGEST, UNCLASSIFIED, table_digest, write_table
from ..io.plyio import GeoOrigin, PointCloud, write_ply
from ..pipeline.workdir import WorkDir

if TYPE_CHECKING:
    import pyproj

    from .measure import DebrisObject, MeasureResult


# Per-object facts risk needs beyond debris.csv: a rod's length, and volume and mass unrounded.
OBJECT_EXTRAS = ("id", "class_id", "volume_m3", "mass_kg", "length_m", "width_m", "base", "filled_share",
                 "unsurveyed_share", "unclassified_reason", "mean_confidence", "mean_views", "top_roughness_m",
                 "top_height_m", "volume_method")


def measured_cloud(cloud: PointCloud, result: MeasureResult, rows: list[dict]) -> PointCloud:
    """measure's cloud: the input with each point's object and volume, and the digest of `rows`, the
    table written after it."""
    out = cloud.with_fields(instance=result.instance, volume=result.volume)
    out.meta = {
        "stage": "measure",
        # debris.csv is written after this cloud: a reader can tell it belongs (io/debris_table.py)
        MEASURE_DIGEST: table_digest(MEASURE_COLUMNS, rows),
        **result.summary(),
        "objects": [
            {k: v for k, v in asdict(o).items() if k in OBJECT_EXTRAS} for o in result.objects
        ],
    }
    return out


def table_rows(result: MeasureResult, geo: GeoOrigin | None = None, crs: pyproj.CRS | str | None = None,
               where: str = "cloud") -> list[dict]:  # fmt: skip
    """The rows of debris.csv, one per object, in the measure columns; where on the map each one is from the
    cloud's origin `geo` (empty without one), its easting and northing in `crs` (stages/export.py's
    output_crs: by default the cloud's projected CRS, else the site's UTM zone)."""
    located = object_locations(result.objects, geo, crs, where)
    return [
        {
            "id": o.id, "class": UNCLASSIFIED if o.is_unclassified else o.class_name, "n_points": o.n_points,
            "x": o.x, "y": o.y, "z": o.z, **place, "footprint_m2": o.footprint_m2, "height_m": o.height_m,
            "volume_m3": o.volume_m3, "volume_err_m3": o.volume_err_m3,
            "mass_kg": None if o.is_unclassified else o.mass_kg, "labelled_as": o.class_name,
            "unclassified_reason": o.unclassified_reason, "volume_method": o.volume_method,
        }  # fmt: skip
        for o, place in zip(result.objects, located, strict=True)
    ]


def object_locations(objects: list[DebrisObject], geo: GeoOrigin | None, crs: pyproj.CRS | str | None,
                     where: str) -> list[dict]:  # fmt: skip
    """debris.csv's GEO_COLUMNS of each object's centroid: WGS84 latitude and longitude, easting and northing
    in the output CRS and its name; all None where the cloud has no georeference."""
    from .export import crs_name, is_georeferenced, local_to_lonlat, output_crs, to_output_crs

    if not is_georeferenced(geo):
        return [dict.fromkeys(GEO_COLUMNS) for _ in objects]
    pcrs = output_crs(geo, crs, where)  # a bad CRS is refused on a site without objects too
    if not objects:
        return []
    xyz = np.array([[o.x, o.y, o.z] for o in objects], dtype=np.float64)
    lon, lat, _ = local_to_lonlat(geo, xyz, where)
    placed = to_output_crs(geo, xyz, pcrs, where)
    if not (np.isfinite(lon).all() and np.isfinite(lat).all() and np.isfinite(placed[:, :2]).all()):
        raise InputError(f"{where}: some objects cannot be converted to WGS84 or {pcrs.name} (is the site inside "
                         "the CRS's area?)")  # fmt: skip
    name = crs_name(pcrs)
    return [{"latitude": float(la), "longitude": float(lo), "easting": float(e), "northing": float(n), "crs": name}
            for la, lo, e, n in zip(lat, lon, placed[:, 0], placed[:, 1], strict=True)]  # fmt: skip


def write_outputs(outdir: str | os.PathLike[str], cloud: PointCloud, result: MeasureResult,
                  crs: pyproj.CRS | str | None = None) -> WorkDir:  # fmt: skip
    """Write measured.ply, then debris.csv, into the work folder `outdir`, after removing what risk made of
    the previous table (risk.ply and the heatmaps). `crs`: the table's easting and northing (default: the
    cloud's `output_crs`, which reconstruct --crs puts in its metadata, else see table_rows). Returns the
    work folder."""
    work = WorkDir(outdir)
    if crs is None:
        crs = cloud.meta.get("output_crs")  # named at reconstruct (--crs), carried by the cloud
    rows = table_rows(result, cloud.geo, crs)  # a CRS that fails fails before anything is removed
    # What risk made of the previous table goes first: an interruption then leaves measure's old pair,
    # or its new cloud before its new table, which readers refuse as not belonging together.
    for stale in (*work.root.glob(WorkDir.RISK), *work.risk_maps()):
        stale.unlink()  # (glob: none under a path that is not a folder)
    write_ply(work.measured, measured_cloud(cloud, result, rows))
    write_table(work.debris_table, list(MEASURE_COLUMNS), rows)
    return work


def summary_line(result: MeasureResult, n_points: int) -> str:
    """The line measure prints before its table: the ground, and how many points the objects hold."""
    n_debris = int(np.count_nonzero(result.instance > 0))
    return (f"ground: slope {result.ground_plane.slope_deg:.2f} deg, fit rms {result.ground_plane.rms * 100:.1f} cm; "
            f"{len(result.objects)} objects from {n_debris} of {n_points} points; base: {result.params.ground}")


def print_table(result: MeasureResult, stream: TextIO | None = None, units: str = "si") -> None:
    """The objects as measure prints them: unclassified ones in brackets, with the first one's reason; the
    numbers in `units` (io/units.py: "si" or "us")."""
    from ..io.units import Units

    u = Units(units)
    stream = stream or sys.stdout
    footprint, height = f"footprint {u.label('area')}", f"height {u.label('length')}"
    wf, wh = max(12, len(footprint)), max(8, len(height))
    print(f"{'id':>3} {'class':<16} {'volume ' + u.label('volume'):>10} {'+-':>7} {'mass ' + u.label('mass'):>9} "
          f"{footprint:>{wf}} {height:>{wh}}  x, y ({u.label('position')})", file=stream)  # fmt: skip
    for o in result.objects:
        name = f"({o.class_name})" if o.is_unclassified else o.class_name
        mass = f"{'-':>9}" if o.is_unclassified else f"{u.value('mass', o.mass_kg):>9.1f}"
        volume, error = u.value("volume", o.volume_m3), u.value("volume", o.volume_err_m3)
        print(f"{o.id:>3} {name:<16} {volume:>10.3f} {error:>7.3f} {mass} "
              f"{u.value('area', o.footprint_m2):>{wf}.2f} {u.value('length', o.height_m):>{wh}.2f}  "
              f"{u.num('position', o.x)}, {u.num('position', o.y)}", file=stream)  # fmt: skip
    unclassified = [o for o in result.objects if o.is_unclassified]
    if unclassified:
        print(f"in brackets: {len(unclassified)} unclassified (not ranked), the first: #{unclassified[0].id} "
              f"{unclassified[0].unclassified_reason}", file=stream)  # fmt: skip
