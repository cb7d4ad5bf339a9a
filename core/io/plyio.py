"""Point clouds as binary PLY with any per-vertex properties and the geographic origin in the header.

Coordinates are local metres (east, north, up) as float64; the geographic origin that makes them
global travels as a JSON header comment, so CloudCompare, MeshLab and Blender read the file as is:

    comment debris_twin_geo {"lat": 46.8, "lon": -92.1, "alt": 180.0}
    comment debris_twin_geo {"epsg": 32615, "offset": [576700.0, 5188150.0, 160.0]}
    comment debris_twin_geo {"epsg": 2236, "offset": [920000.0, 512000.0, 10.0], "crs": "EPSG:2236+6360"}
    comment debris_twin_meta {"stage": "measure", ...}

A projected origin is a CRS and an offset in that CRS's own units (US survey feet for Florida East,
EPSG:2236): a point's coordinates in the CRS are offset + local / (metres per unit), horizontal and
vertical unit each (GeoOrigin.to_crs), while the local coordinates stay metres, so that volumes and
distances need no unit. "epsg" is the horizontal CRS's code where it has one (what readers that know
no more place points in plan with); "crs", when present, is the whole CRS as geo/crs.py reads it
("EPSG:6346+5703" for a compound one, else WKT2) and wins over "epsg". Files without it read as before.

The header is checked against the file size before any data is read, so a lying vertex count
gives a clear error instead of a huge allocation.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write

if TYPE_CHECKING:
    import pyproj

GEO_TAG = "debris_twin_geo"
META_TAG = "debris_twin_meta"
_MAX_HEADER_BYTES = 1 << 20
_PLY_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1,
    "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip


@dataclass(frozen=True)
class GeoOrigin:
    """Where local (0, 0, 0) is on Earth: WGS84 lat/lon/alt, or a projected CRS plus offset (in its units).

    `epsg`: the code of the CRS, or of its horizontal part (6346 of "EPSG:6346+5703"); `crs`: the CRS in
    full where `epsg` does not say it all (a compound CRS, one without a code: WKT2), None otherwise.
    Build a projected one with `GeoOrigin.of_crs`, which fills both; see the module's doc for the units.
    """

    lat: float | None = None
    lon: float | None = None
    alt: float | None = None
    epsg: int | None = None
    offset: tuple[float, float, float] | None = None
    crs: str | None = None

    def to_json(self) -> str:
        fields = {k: v for k, v in self.__dict__.items() if v is not None}
        if "offset" in fields:
            fields["offset"] = [float(v) for v in fields["offset"]]
        return json.dumps(fields, separators=(", ", ": "))

    @classmethod
    def from_json(cls, text: str, where: str) -> GeoOrigin:
        try:
            raw = json.loads(text)
            if not isinstance(raw, dict):
                raise ValueError("not an object")
            offset = raw.get("offset")
            crs = raw.get("crs")
            if crs is not None and (not isinstance(crs, str) or not crs.strip()):
                raise ValueError(f"crs must be a CRS's text, not {crs!r}")
            return cls(
                lat=_opt_float(raw.get("lat")),
                lon=_opt_float(raw.get("lon")),
                alt=_opt_float(raw.get("alt")),
                epsg=int(raw["epsg"]) if raw.get("epsg") is not None else None,
                offset=tuple(float(v) for v in offset) if offset is not None else None,  # type: ignore[arg-type]
                crs=crs,
            )
        except (ValueError, TypeError, KeyError) as exc:
            raise InputError(f"{where}: unreadable geographic origin comment ({exc})") from None

    # --- Projected origins (pyproj through geo/crs.py, imported on first use) ---

    @classmethod
    def of_crs(cls, crs: pyproj.CRS | str | int, offset: Sequence[float]) -> GeoOrigin:
        """A projected origin: `offset` (x, y, z in the CRS's own units) in `crs` (a pyproj CRS, anything
        geo/crs.parse_crs reads, or an EPSG code). A geographic CRS has no such origin: InputError."""
        from ..geo import crs as C

        if isinstance(crs, (str, int)):
            pcrs = C.parse_crs(f"EPSG:{crs}" if isinstance(crs, int) else crs, "the geographic origin's CRS")
        else:
            pcrs = crs
        h = C.horizontal_crs(pcrs)
        if not h.is_projected:
            raise InputError(f"{pcrs.name}: a projected origin needs a projected CRS, not a geographic one "
                             "(give a geographic origin as lat, lon, alt)")  # fmt: skip
        code, h_code = C.epsg_code(pcrs), C.epsg_code(h)
        v = C.vertical_crs(pcrs)
        if code is not None and not pcrs.is_compound:
            text = None  # "epsg" says it all: the file reads as before
        elif v is not None and h_code is not None and C.epsg_code(v) is not None:
            text = f"EPSG:{h_code}+{C.epsg_code(v)}"
        elif code is not None:
            text = f"EPSG:{code}"
        else:
            text = pcrs.to_wkt("WKT2_2019", pretty=False)
        if len(offset) != 3 or not all(math.isfinite(float(o)) for o in offset):
            raise InputError(f"a projected origin's offset must be three finite numbers, not {offset!r}")
        return cls(epsg=h_code, offset=tuple(float(o) for o in offset), crs=text)  # type: ignore[arg-type]

    @property
    def crs_text(self) -> str | None:
        """The CRS of a projected origin as text ("EPSG:32615", "EPSG:6346+5703", WKT2); None for a
        geographic origin or one that names no CRS."""
        if self.crs is not None:
            return self.crs
        return f"EPSG:{self.epsg}" if self.epsg is not None else None

    def pyproj_crs(self) -> pyproj.CRS:
        """The pyproj CRS of a projected origin (InputError when the origin has none)."""
        from ..geo import crs as C

        if self.offset is None or self.crs_text is None:
            raise InputError("the geographic origin is not a projected CRS with an offset")
        return C.parse_crs(self.crs_text, "the geographic origin's CRS")

    def units_m(self) -> tuple[float, float]:
        """(horizontal, vertical) metres per unit of the projected origin's CRS: (1200/3937, ...) for
        US survey feet."""
        from ..geo import crs as C

        pcrs = self.pyproj_crs()
        return C.linear_unit(pcrs)[1], C.vertical_unit(pcrs)[1]

    def to_crs(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) local metres to coordinates in the projected origin's CRS, in its own units."""
        h, v = self.units_m()
        return np.asarray(xyz, np.float64) / np.array([h, h, v]) + np.asarray(self.offset, np.float64)

    def from_crs(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) coordinates in the projected origin's CRS (its own units) to local metres."""
        h, v = self.units_m()
        return (np.asarray(xyz, np.float64) - np.asarray(self.offset, np.float64)) * np.array([h, h, v])


def _opt_float(value: object) -> float | None:
    return None if value is None else float(value)  # type: ignore[arg-type]


@dataclass
class PointCloud:
    """Per-point properties as one structured array (field per PLY property) plus georeference."""

    points: np.ndarray
    geo: GeoOrigin | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def names(self) -> tuple[str, ...]:
        return self.points.dtype.names or ()

    def has(self, name: str) -> bool:
        return name in self.names

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float64 copy of the coordinates."""
        p = self.points
        return np.column_stack([p["x"], p["y"], p["z"]]).astype(np.float64, copy=False)

    def with_fields(self, **arrays: np.ndarray) -> PointCloud:
        """A new cloud with these per-point fields added, or replaced where they exist."""
        return PointCloud(with_fields(self.points, **arrays), self.geo, dict(self.meta))


MAX_COORDINATE_M = 1e9  # no site is further than this from its origin: beyond, the file's units or origin are wrong


def check_coordinate_precision(cloud: PointCloud, resolution_m: float, where: str) -> None:
    """Refuse coordinates whose stored type cannot resolve `resolution_m` where they lie (float32 at UTM
    size steps by 0.25-0.5 m) or that no site can have: measured as they are, they give a silent wrong
    answer (objects merged, heights in steps, a tilted ground)."""
    for axis in ("x", "y", "z"):
        values = np.asarray(cloud.points[axis])
        if len(values) == 0 or not np.issubdtype(values.dtype, np.floating):
            continue
        reach = float(np.nanmax(np.abs(values)))
        if not np.isfinite(reach):
            continue  # non-finite coordinates are their own error, named by the caller
        if reach > MAX_COORDINATE_M:
            raise InputError(f"{where}: {axis} reaches {reach:.3g} m, beyond any site ({MAX_COORDINATE_M:.0e} m "
                             "from its origin): the coordinates' units or origin are wrong")  # fmt: skip
        step = float(np.spacing(values.dtype.type(reach)))
        if step > resolution_m / 4:
            raise InputError(f"{where}: {axis} is stored as {values.dtype.name} and reaches {reach:,.0f} m, where "
                             f"that type steps by {step:g} m, too coarse for a {resolution_m:g} m grid; store x, y, "
                             "z as double (float64), or shift them to a local origin (and give it in the "
                             f"{GEO_TAG} comment)")  # fmt: skip


def make_points(xyz: np.ndarray, **fields: np.ndarray) -> np.ndarray:
    """A structured point array with float64 x, y, z and any further per-point fields."""
    xyz = np.asarray(xyz, dtype=np.float64)
    base = np.empty(len(xyz), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    base["x"], base["y"], base["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return with_fields(base, **fields)


def with_fields(points: np.ndarray, **arrays: np.ndarray) -> np.ndarray:
    descr = [(n, points.dtype[n]) for n in points.dtype.names if n not in arrays]
    descr += [(n, np.asarray(a).dtype) for n, a in arrays.items()]
    out = np.empty(len(points), dtype=descr)
    for name in points.dtype.names:
        if name not in arrays:
            out[name] = points[name]
    for name, values in arrays.items():
        values = np.asarray(values)
        if values.shape != (len(points),):
            raise ValueError(f"field {name!r} has shape {values.shape}, expected ({len(points)},)")
        out[name] = values
    return out


def _check_header(path: Path) -> None:
    """Reject malformed headers and counts the file cannot hold, before plyfile allocates anything."""
    size = path.stat().st_size
    with open(path, "rb") as handle:
        head = handle.read(min(size, _MAX_HEADER_BYTES))
    if not head.startswith(b"ply"):
        raise InputError(f"{path}: not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(f"{path}: PLY header has no end_header (truncated or not PLY)")
    newline = head.find(b"\n", end)
    if newline < 0:
        raise InputError(f"{path}: truncated right after end_header")
    body_bytes = size - (newline + 1)
    fmt = None
    elements: list[list] = []  # [name, count, fixed_bytes, has_list]
    for raw in head[:end].decode("ascii", errors="replace").splitlines():
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info", "ply"):
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else None
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"{path}: malformed PLY header line {raw.strip()!r}")
            elements.append([words[1], int(words[2]), 0, False])
        elif words[0] == "property":
            if not elements:
                raise InputError(f"{path}: PLY property before any element")
            if len(words) >= 2 and words[1] == "list":
                if len(words) != 5 or words[2] not in _PLY_SIZES:
                    raise InputError(f"{path}: malformed PLY header line {raw.strip()!r}")
                elements[-1][2] += _PLY_SIZES[words[2]]  # at least the count of each list
                elements[-1][3] = True
            elif len(words) == 3 and words[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[words[1]]
            else:
                raise InputError(f"{path}: malformed PLY header line {raw.strip()!r}")
        else:
            raise InputError(f"{path}: unknown PLY header keyword {words[0]!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{path}: unknown PLY format {fmt!r}")
    if fmt == "ascii":
        # An ASCII record takes at least two bytes (a digit and a separator).
        needed = sum(2 * count for _, count, _, _ in elements)
    else:
        needed = sum(count * fixed for _, count, fixed, _ in elements)
    if needed > body_bytes:
        counts = ", ".join(f"{count} {name}" for name, count, _, _ in elements)
        raise InputError(
            f"{path}: header declares {counts} (at least {needed} bytes) but only {body_bytes} bytes follow "
            "(truncated file or wrong count)"
        )


def read_ply_meta(path: str | os.PathLike[str]) -> dict:
    """The debris_twin metadata of a PLY from its header alone ({} when it has none)."""
    path = Path(path)
    _check_header(path)
    with open(path, "rb") as handle:
        head = handle.read(_MAX_HEADER_BYTES)
    for raw in head[: head.find(b"end_header")].decode("ascii", errors="replace").splitlines():
        words = raw.strip().split(" ", 2)
        if len(words) == 3 and words[0] == "comment" and words[1] == META_TAG:
            try:
                return json.loads(words[2])
            except ValueError:
                raise InputError(f"{path}: unreadable {META_TAG} comment") from None
    return {}


def read_ply(path: str | os.PathLike[str]) -> PointCloud:
    """Read the 'vertex' element of a PLY file with all its properties and the georeference."""
    from plyfile import PlyData

    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a PLY file")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    _check_header(path)
    try:
        # plyfile reads binary data row by row in Python unless it may memory-map; the header
        # check above has made mapping safe, and the copy detaches the data from the file.
        with open(path, "rb") as handle:
            ply = PlyData.read(handle, mmap="c")
            if "vertex" not in ply:
                raise InputError(f"{path}: PLY has no 'vertex' element")
            points = np.array(ply["vertex"].data)
    except InputError:
        raise
    except Exception as exc:  # plyfile raises several types for malformed bodies
        raise InputError(f"{path}: unreadable PLY data ({type(exc).__name__}: {exc})") from None
    for axis in ("x", "y", "z"):
        if axis not in (points.dtype.names or ()):
            raise InputError(f"{path}: vertex property '{axis}' is missing")
    geo = None
    meta: dict = {}
    for comment in ply.comments:
        tag, _, rest = comment.strip().partition(" ")
        if tag == GEO_TAG:
            geo = GeoOrigin.from_json(rest, str(path))
        elif tag == META_TAG:
            try:
                meta = json.loads(rest)
            except ValueError:
                raise InputError(f"{path}: unreadable {META_TAG} comment") from None
    return PointCloud(points, geo, meta)


def write_ply(path: str | os.PathLike[str], cloud: PointCloud) -> None:
    """Write binary little-endian PLY atomically: the old file stays until the new one is complete."""
    from plyfile import PlyData, PlyElement

    comments = ["written by debris-twin"]
    if cloud.geo is not None:
        comments.append(f"{GEO_TAG} {cloud.geo.to_json()}")
    if cloud.meta:
        comments.append(f"{META_TAG} {json.dumps(cloud.meta, separators=(',', ':'))}")
    element = PlyElement.describe(np.ascontiguousarray(cloud.points), "vertex")
    ply = PlyData([element], text=False, byte_order="<", comments=comments)
    with atomic_write(path, "wb") as handle:
        ply.write(handle)
