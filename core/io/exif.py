"""Drone-like photo metadata: local ENU metres to WGS84, GPS and focal-length EXIF, ODM's geo.txt.

Positions are local east-north-up metres about a geographic origin (WGS84 lat, lon, ellipsoidal
height taken as the altitude), converted exactly through ECEF, so a point 100 m east of the origin
reads back 100 m east to well under a millimetre. EXIF (IFD0, Exif and GPS IFDs) is written with the
standard library alone, so it also runs in Blender's own Python (which has no Pillow), and is
inserted into the renderer's JPEG as an APP1 segment, so the pixels are never encoded twice;
Pillow reads it back. Focal length goes in three forms, as cameras write it: FocalLength in mm, the 35 mm
equivalent (what COLMAP and ODM read first) and the focal-plane resolution (pixels per mm on the
sensor), from which readers get the exact focal length in pixels.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geo.georef import LocalFrame
from ..io.atomic import atomic_write
from ..io.images import focal_px_from_exif

GPS_IFD = 0x8825
EXIF_IFD = 0x8769
_TAG_MAKE, _TAG_MODEL, _TAG_SOFTWARE, _TAG_DATETIME = 0x010F, 0x0110, 0x0131, 0x0132
_TAG_FOCAL, _TAG_FOCAL35 = 0x920A, 0xA405
_TAG_FPX, _TAG_FPY, _TAG_FPUNIT = 0xA20E, 0xA20F, 0xA210
_TAG_PIXX, _TAG_PIXY, _TAG_DATETIME_ORIGINAL = 0xA002, 0xA003, 0x9003
_FPUNIT_MM = 4


def enu_to_wgs84(enu: np.ndarray, lat0: float, lon0: float, alt0: float) -> np.ndarray:
    """(N, 3) local east, north, up metres to (N, 3) latitude, longitude (degrees), height (m)."""
    lat, lon, h = LocalFrame(lat0, lon0, alt0).geodetic_from_enu(np.atleast_2d(np.asarray(enu, np.float64)))
    return np.column_stack([lat, lon, h])


def wgs84_to_enu(lla: np.ndarray, lat0: float, lon0: float, alt0: float) -> np.ndarray:
    """(N, 3) latitude, longitude (degrees), height (m) to local east, north, up metres."""
    lla = np.atleast_2d(np.asarray(lla, dtype=np.float64))
    return LocalFrame(lat0, lon0, alt0).enu_from_geodetic(lla[:, 0], lla[:, 1], lla[:, 2])


@dataclass(frozen=True)
class PhotoMeta:
    """What a drone camera writes into each photo."""

    lat: float
    lon: float
    alt: float
    focal_mm: float
    sensor_width_mm: float
    width: int
    height: int
    make: str = "debris-twin"
    model: str = "synthetic"
    time: datetime | None = None


def _dms(value: float) -> list[tuple[int, int]]:
    """Degrees, minutes and seconds as EXIF rationals; seconds to a millionth (3e-8 m)."""
    value = abs(value)
    degrees = int(value)
    minutes_full = (value - degrees) * 60.0
    minutes = int(minutes_full)
    micro_seconds = round((minutes_full - minutes) * 60.0 * 1_000_000)
    if micro_seconds >= 60_000_000:  # rounding carried into the next minute
        micro_seconds -= 60_000_000
        minutes += 1
    if minutes >= 60:
        minutes -= 60
        degrees += 1
    return [(degrees, 1), (minutes, 1), (micro_seconds, 1_000_000)]


# TIFF field types: BYTE, ASCII, SHORT, LONG, RATIONAL, UNDEFINED.
_BYTE, _ASCII, _SHORT, _LONG, _RATIONAL, _UNDEFINED = 1, 2, 3, 4, 5, 7


def _tiff(ifds: list[list[tuple[int, int, object]]], links: dict[tuple[int, int], int]) -> bytes:
    """Little-endian TIFF with the given IFDs (entries: tag, type, value); links[(ifd, tag)] = target ifd.

    Written by hand with struct, so it needs nothing beyond the standard library: it runs inside
    Blender's own Python too, which has no Pillow.
    """

    def payload(kind: int, value: object) -> tuple[int, bytes]:
        if kind == _ASCII:
            raw = str(value).encode("ascii", "replace") + b"\0"
            return len(raw), raw
        if kind in (_BYTE, _UNDEFINED):
            return len(value), bytes(value)  # type: ignore[arg-type]
        values = value if isinstance(value, list) else [value]
        if kind == _SHORT:
            return len(values), struct.pack(f"<{len(values)}H", *values)
        if kind == _LONG:
            return len(values), struct.pack(f"<{len(values)}I", *values)
        flat = [int(x) for pair in values for x in pair]  # type: ignore[union-attr]
        return len(values), struct.pack(f"<{len(flat)}I", *flat)

    sizes = [2 + 12 * len(entries) + 4 for entries in ifds]
    encoded = [[payload(kind, value) for _, kind, value in entries] for entries in ifds]
    # Layout: header, then each IFD followed by its out-of-line data (word aligned).
    starts, pos = [], 8
    for size, enc in zip(sizes, encoded, strict=True):
        starts.append(pos)
        pos += size + sum(len(raw) + (len(raw) & 1) for _, raw in enc if len(raw) > 4)
    out = bytearray(b"II*\0" + struct.pack("<I", 8))
    for index, (entries, enc) in enumerate(zip(ifds, encoded, strict=True)):
        data_pos = starts[index] + sizes[index]
        table = bytearray(struct.pack("<H", len(entries)))
        extra = bytearray()
        for (tag, kind, _), (count, raw) in sorted(zip(entries, enc, strict=True), key=lambda e: e[0][0]):
            if (index, tag) in links:
                raw = struct.pack("<I", starts[links[(index, tag)]])
            if len(raw) <= 4:
                table += struct.pack("<HHI", tag, kind, count) + raw.ljust(4, b"\0")
            else:
                table += struct.pack("<HHII", tag, kind, count, data_pos + len(extra))
                extra += raw + (b"\0" if len(raw) & 1 else b"")
        table += struct.pack("<I", 0)
        out += table + extra
    return bytes(out)


def exif_bytes(meta: PhotoMeta) -> bytes:
    """The EXIF block (b'Exif\\0\\0' + TIFF) of one photo: GPS, focal length, size, camera, time."""
    stamp = (meta.time or datetime(2024, 8, 1, 12, 0, 0)).strftime("%Y:%m:%d %H:%M:%S")
    micro_mm = round(meta.sensor_width_mm * 1_000_000)
    ifd0 = [
        (_TAG_MAKE, _ASCII, meta.make),
        (_TAG_MODEL, _ASCII, meta.model),
        (_TAG_SOFTWARE, _ASCII, "debris-twin make_site"),
        (_TAG_DATETIME, _ASCII, stamp),
        (EXIF_IFD, _LONG, 0),
        (GPS_IFD, _LONG, 0),
    ]
    exif_ifd = [
        (_TAG_DATETIME_ORIGINAL, _ASCII, stamp),
        (_TAG_FOCAL, _RATIONAL, [(round(meta.focal_mm * 1000), 1000)]),
        # 35 mm equivalent: the same angle of view across a 36 mm wide frame.
        (_TAG_FOCAL35, _SHORT, max(1, round(meta.focal_mm * 36.0 / meta.sensor_width_mm))),
        (_TAG_FPX, _RATIONAL, [(round(meta.width * 1_000_000), micro_mm)]),  # pixels per mm
        (_TAG_FPY, _RATIONAL, [(round(meta.width * 1_000_000), micro_mm)]),  # square pixels
        (_TAG_FPUNIT, _SHORT, _FPUNIT_MM),
        (_TAG_PIXX, _LONG, int(meta.width)),
        (_TAG_PIXY, _LONG, int(meta.height)),
    ]
    gps = [
        (0, _BYTE, b"\x02\x03\x00\x00"),
        (1, _ASCII, "N" if meta.lat >= 0 else "S"),
        (2, _RATIONAL, _dms(meta.lat)),
        (3, _ASCII, "E" if meta.lon >= 0 else "W"),
        (4, _RATIONAL, _dms(meta.lon)),
        (5, _BYTE, b"\x00" if meta.alt >= 0 else b"\x01"),
        (6, _RATIONAL, [(round(abs(meta.alt) * 1000), 1000)]),
        (18, _ASCII, "WGS-84"),
    ]
    return b"Exif\x00\x00" + _tiff([ifd0, exif_ifd, gps], {(0, EXIF_IFD): 1, (0, GPS_IFD): 2})


def insert_exif(jpeg: bytes, exif: bytes) -> bytes:
    """The JPEG with its EXIF APP1 segment replaced by `exif` (b'Exif\\0\\0' + TIFF); pixels untouched."""
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG (no SOI marker)")
    if not exif.startswith(b"Exif\x00\x00"):
        raise ValueError("EXIF block must start with b'Exif\\0\\0'")
    if len(exif) + 2 > 0xFFFF:
        raise ValueError("EXIF block too large for one APP1 segment")
    pos = 2
    head = bytearray(b"\xff\xd8")
    keep = bytearray()
    # Walk the marker segments before the image data; drop old EXIF, keep JFIF first as the standard asks.
    while pos + 4 <= len(jpeg) and jpeg[pos] == 0xFF and jpeg[pos + 1] in range(0xE0, 0xF0):
        marker = jpeg[pos + 1]
        size = int.from_bytes(jpeg[pos + 2 : pos + 4], "big")
        segment = jpeg[pos : pos + 2 + size]
        if marker == 0xE0 and not keep:
            head += segment
        elif not (marker == 0xE1 and segment[4:10] == b"Exif\x00\x00"):
            keep += segment
        pos += 2 + size
    app1 = b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif
    return bytes(head) + app1 + bytes(keep) + jpeg[pos:]


def write_jpeg_with_exif(source: str | os.PathLike[str], target: str | os.PathLike[str], meta: PhotoMeta) -> None:
    """Copy a JPEG to `target` (atomically) with this photo's EXIF."""
    data = insert_exif(Path(source).read_bytes(), exif_bytes(meta))
    with atomic_write(target, "wb") as handle:
        handle.write(data)


def _rational(value: object) -> float:
    return float(value)  # IFDRational and plain numbers alike


@dataclass(frozen=True)
class ReadMeta:
    lat: float
    lon: float
    alt: float
    focal_mm: float | None
    focal_35mm: int | None
    focal_px: float | None


def read_exif(path: str | os.PathLike[str]) -> ReadMeta:
    """GPS position (WGS84 degrees, m) and focal length (mm, 35 mm equivalent, pixels) of a photo."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            exif = image.getexif()
            width = image.size[0]
    except OSError as exc:
        raise InputError(f"{path}: cannot read image ({exc})") from None
    gps = exif.get_ifd(GPS_IFD)
    if 2 not in gps or 4 not in gps:
        raise InputError(f"{path}: no GPS position in EXIF")

    def degrees(dms: Sequence, ref: str, negative: str) -> float:
        d, m, s = (_rational(v) for v in dms)
        value = d + m / 60.0 + s / 3600.0
        return -value if ref == negative else value

    lat = degrees(gps[2], gps.get(1, "N"), "S")
    lon = degrees(gps[4], gps.get(3, "E"), "W")
    alt = _rational(gps.get(6, 0.0))
    if gps.get(5, b"\x00") in (b"\x01", 1):
        alt = -alt
    ex = exif.get_ifd(EXIF_IFD)
    focal = _rational(ex[_TAG_FOCAL]) if _TAG_FOCAL in ex else None
    focal35 = int(ex[_TAG_FOCAL35]) if _TAG_FOCAL35 in ex else None
    # Any of EXIF's focal-plane units (inch, cm, mm), as compact cameras write inches.
    focal_px = focal_px_from_exif(focal, _rational(ex[_TAG_FPX]) if _TAG_FPX in ex else None, ex.get(_TAG_FPUNIT),
                                  ex.get(_TAG_PIXX), width)  # fmt: skip
    return ReadMeta(lat, lon, alt, focal, focal35, focal_px)


def write_geo_txt(path: str | os.PathLike[str], names: Sequence[str], lla: np.ndarray) -> None:
    """OpenDroneMap's geo.txt: a CRS line, then `image_name lon lat alt` per image (WGS84)."""
    lla = np.asarray(lla, dtype=np.float64)
    lines = ["EPSG:4326"]
    lines += [f"{name} {lon:.9f} {lat:.9f} {alt:.4f}" for name, (lat, lon, alt) in zip(names, lla, strict=True)]
    with atomic_write(path, "w") as handle:
        handle.write("\n".join(lines) + "\n")


def read_geo_txt(path: str | os.PathLike[str]) -> dict[str, tuple[float, float, float]]:
    """{image name: (lat, lon, alt)} (WGS84 degrees, metres) from an ODM geo.txt `name x y z` per line.

    The first line names the CRS: EPSG:4326 (x = longitude, y = latitude; read with the standard
    library alone, as in Blender's Python) or any geographic or projected CRS geo/crs.py reads
    (EPSG:6346, EPSG:2236 in US survey feet, EPSG:6346+5703, a PROJ string, WKT), converted through
    pyproj, imported then; heights in the CRS's vertical unit are read into metres, otherwise as given.
    """
    text = Path(path).read_text(encoding="utf-8").splitlines()
    header = text[0].strip() if text else ""
    if not header:
        raise InputError(f"{path}: first line must name the CRS (EPSG:4326, or a projected CRS such as EPSG:32617)")
    names: list[str] = []
    rows: list[tuple[float, float, float]] = []
    for number, line in enumerate(text[1:], start=2):
        words = line.split()
        if not words:
            continue
        if len(words) < 4:
            raise InputError(f"{path}: line {number}: expected 'name x y z' (lon lat alt for EPSG:4326)")
        try:
            x, y, z = float(words[1]), float(words[2]), float(words[3])
        except ValueError:
            raise InputError(f"{path}: line {number}: x, y, z must be numbers") from None
        names.append(words[0])
        rows.append((x, y, z))
    if " ".join(header.upper().split()) in ("EPSG:4326", "WGS84", "WGS 84"):
        return {n: (y, x, z) for n, (x, y, z) in zip(names, rows, strict=True)}
    from ..geo.crs import parse_crs, to_lonlat

    crs = parse_crs(header, f"{path}: first line")
    xyz = np.array(rows, np.float64).reshape(-1, 3)
    lon, lat, alt = to_lonlat(crs, xyz[:, 0], xyz[:, 1], xyz[:, 2])
    failed = ~(np.isfinite(lon) & np.isfinite(lat))
    if failed.any():
        raise InputError(f"{path}: {names[int(np.argmax(failed))]}: cannot be converted from {crs.name} to WGS84 "
                         "(is the first line the file's CRS?)")  # fmt: skip
    return {n: (float(a), float(o), float(h)) for n, a, o, h in zip(names, lat, lon, alt, strict=True)}
