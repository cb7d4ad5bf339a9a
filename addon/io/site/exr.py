"""Read the passes of Blender's multilayer OpenEXR renders with numpy alone (no bpy, no OpenEXR).

Blender 5 writes a multilayer render as a multi-part scanline EXR, one part per pass
('ViewLayer.Depth', 'ViewLayer.Object Index', ...). This reads parts of that kind with
uncompressed, ZIPS or ZIP data and FLOAT or HALF channels, which is what the renderer here is set
to write; anything else is refused with a clear message. Blender's own Python has no EXR module
and the render has to be read inside it too, hence this small reader.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

_COMPRESSION = {0: "NONE", 1: "RLE", 2: "ZIPS", 3: "ZIP", 4: "PIZ", 5: "PXR24", 6: "B44", 7: "B44A", 8: "DWAA",
                9: "DWAB"}
_LINES = {0: 1, 2: 1, 3: 16}
_PIXEL = {1: ("<f2", 2), 2: ("<f4", 4)}  # HALF, FLOAT (UINT = 0 is not used for passes)
_MULTIPART = 0x1000
_TILED = 0x200


class ExrError(ValueError):
    pass


def _cstr(data: bytes, pos: int) -> tuple[str, int]:
    end = data.index(b"\0", pos)
    return data[pos:end].decode("latin-1"), end + 1


def _headers(data: bytes) -> tuple[list[dict], int]:
    if data[:4] != b"\x76\x2f\x31\x01":
        raise ExrError("not an OpenEXR file")
    flags = struct.unpack_from("<I", data, 4)[0]
    if flags & _TILED:
        raise ExrError("tiled EXR is not supported")
    pos = 8
    parts = []
    while True:
        header: dict = {}
        while True:
            name, pos = _cstr(data, pos)
            if not name:
                break
            kind, pos = _cstr(data, pos)
            size = struct.unpack_from("<i", data, pos)[0]
            pos += 4
            value = data[pos : pos + size]
            pos += size
            if kind == "chlist":
                channels, q = [], 0
                while value[q] != 0:
                    cname, q = _cstr(value, q)
                    ptype = struct.unpack_from("<i", value, q)[0]
                    xs, ys = struct.unpack_from("<ii", value, q + 8)
                    if xs != 1 or ys != 1:
                        raise ExrError("subsampled channels are not supported")
                    channels.append((cname, ptype))
                    q += 16
                header["channels"] = channels
            elif kind == "box2i":
                header[name] = struct.unpack("<iiii", value)
            elif kind == "compression":
                header[name] = value[0]
            elif kind == "string":
                header[name] = value.decode("latin-1")
            elif kind == "int":
                header[name] = struct.unpack("<i", value)[0]
        if not header:
            break
        parts.append(header)
        if not flags & _MULTIPART:
            break
    return parts, pos


def _unzip(raw: bytes, expected: int) -> np.ndarray:
    """Undo EXR's ZIP coding: zlib, then a byte-delta predictor, then the two interleaved halves."""
    if len(raw) == expected:
        return np.frombuffer(raw, np.uint8)  # stored uncompressed because it would not shrink
    t = np.frombuffer(zlib.decompress(raw), np.uint8).astype(np.int16)
    # t[i] = t[i-1] + t[i] - 128 (mod 256), with t[0] stored as is.
    t = ((np.cumsum(t - 128, dtype=np.int64) + 128) % 256).astype(np.uint8)
    half = (len(t) + 1) // 2
    out = np.empty(len(t), np.uint8)
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out


def read_parts(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """{part name or channel name: (H, W) or (H, W, C) float32 array} of every part in the file.

    A part with one channel gives (H, W); one with several gives (H, W, C) in the channel order of
    the file (alphabetical, e.g. A, B, G, R). Row 0 is the top of the image.
    """
    data = Path(path).read_bytes()
    parts, pos = _headers(data)
    multipart = bool(struct.unpack_from("<I", data, 4)[0] & _MULTIPART)
    buf = np.frombuffer(data, np.uint8)
    out: dict[str, np.ndarray] = {}
    tables = []
    for header in parts:
        x0, y0, x1, y1 = header["dataWindow"]
        lines = _LINES.get(header.get("compression", 0))
        if lines is None:
            raise ExrError(f"EXR compression {_COMPRESSION.get(header['compression'], header['compression'])} "
                           "is not supported (write NONE, ZIPS or ZIP)")  # fmt: skip
        count = header.get("chunkCount", -(-(y1 - y0 + 1) // lines))
        tables.append(np.frombuffer(data, "<u8", count=count, offset=pos).astype(np.int64))
        pos += 8 * count
    for index, (header, offsets) in enumerate(zip(parts, tables, strict=True)):
        x0, y0, x1, y1 = header["dataWindow"]
        width, height = x1 - x0 + 1, y1 - y0 + 1
        channels = header["channels"]
        for _, ptype in channels:
            if ptype not in _PIXEL:
                raise ExrError(f"EXR pixel type {ptype} is not supported")
        row_bytes = sum(_PIXEL[p][1] for _, p in channels) * width
        skip = 4 if multipart else 0  # each chunk starts with its part number in a multipart file
        compression = header.get("compression", 0)
        if compression == 0:
            # Every chunk is one row of the same size: gather all rows at once.
            starts = offsets + skip + 8
            rows = buf[starts[:, None] + np.arange(row_bytes)]
            ys = np.ascontiguousarray(buf[(offsets + skip)[:, None] + np.arange(4)]).view("<i4").ravel() - y0
            image_rows = np.empty((height, row_bytes), np.uint8)
            image_rows[ys] = rows
        else:
            lines = _LINES[compression]
            image_rows = np.empty((height, row_bytes), np.uint8)
            for o in offsets:
                y, size = struct.unpack_from("<ii", data, o + skip)
                n = min(lines, y1 - y + 1)
                block = _unzip(data[o + skip + 8 : o + skip + 8 + size], n * row_bytes)
                image_rows[y - y0 : y - y0 + n] = block.reshape(n, row_bytes)
        planes = []
        col = 0
        for _, ptype in channels:
            dtype, size = _PIXEL[ptype]
            chunk = np.ascontiguousarray(image_rows[:, col : col + size * width])
            planes.append(chunk.view(dtype).reshape(height, width).astype(np.float32))
            col += size * width
        name = header.get("name", f"part{index}")
        out[name] = planes[0] if len(planes) == 1 else np.stack(planes, axis=-1)
        for (cname, _), plane in zip(channels, planes, strict=True):
            out[cname] = plane
    return out


def find_pass(parts: dict[str, np.ndarray], pass_name: str) -> np.ndarray:
    """The part whose name ends with '.<pass_name>' (the view layer's name comes first)."""
    for name, array in parts.items():
        if name == pass_name or name.endswith("." + pass_name):
            if array.ndim == 2:
                return array
    raise ExrError(f"the render has no '{pass_name}' pass (parts: {', '.join(sorted(parts))})")
