"""The truth files of a synthetic site (no bpy): COLMAP cameras, objects.json, label maps, cloud.

Everything here needs numpy and the standard library only (plus plyfile for the cloud), so it
runs in Blender's own Python as well as in the project's environment.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np

from ....core.geo import envelope
from ....core.io.atomic import atomic_write
from ....core.io.plyio import PointCloud, write_ply
from ....core.io.tables import ClassTable
from .flight import Intrinsics, Shot
from .layout import GROUND_ID, Site


def quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion of a rotation matrix, w >= 0 (COLMAP's convention)."""
    m = np.asarray(R, dtype=np.float64)
    trace = np.trace(m)
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
        q = np.empty(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def write_colmap_text(directory: Path, shots: list[Shot], k: Intrinsics) -> None:
    """cameras.txt (one PINHOLE camera), images.txt (true cam_from_world poses), empty points3D.txt."""
    directory.mkdir(parents=True, exist_ok=True)
    with atomic_write(directory / "cameras.txt", "w") as f:
        f.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"1 PINHOLE {k.width} {k.height} {k.fx!r} {k.fy!r} {k.cx!r} {k.cy!r}\n")
    with atomic_write(directory / "images.txt", "w") as f:
        f.write("# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                "#   POINTS2D[] as (X, Y, POINT3D_ID)\n")  # fmt: skip
        for image_id, shot in enumerate(shots, start=1):
            qw, qx, qy, qz = quaternion(shot.R)
            tx, ty, tz = shot.t
            f.write(f"{image_id} {qw!r} {qx!r} {qy!r} {qz!r} {tx!r} {ty!r} {tz!r} 1 {shot.name}\n\n")
    with atomic_write(directory / "points3D.txt", "w") as f:
        f.write("# 3D point list with one line of data per point:\n"
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")  # fmt: skip


def object_record(obj: object, classes: ClassTable) -> dict:
    """One entry of objects.json: pose, size, solid volume, 2.5D envelope volume and mass."""
    mesh = obj.mesh
    lo, hi = mesh.bounds
    closed = envelope.is_closed(mesh.faces)
    solid = envelope.closed_mesh_volume(mesh.vertices, mesh.faces) if closed else None
    env = envelope.envelope_volume(mesh.vertices, mesh.faces, base_z=0.0)
    record = {
        "id": obj.id,
        "name": obj.name,
        "class": classes[obj.class_id].name if obj.class_id in classes.ids else str(obj.class_id),
        "class_id": obj.class_id,
        "kind": obj.kind,
        "is_debris": obj.class_id != 0,
        "pose": {
            "position_m": [float(v) for v in obj.matrix[:3, 3]],
            "rotation": [[float(v) for v in row] for row in obj.matrix[:3, :3]],
            "yaw_deg": math.degrees(math.atan2(obj.matrix[1, 0], obj.matrix[0, 0])),
            "frame": "object frame: x along the length, z up from the ground plane it rests on; "
                     "world = rotation @ local + position",
        },
        "dimensions_m": {"length": float(hi[0] - lo[0]), "width": float(hi[1] - lo[1]), "height": float(hi[2])},
        "solid_volume_m3": solid,
        "envelope_volume_m3": env,
        "mass_kg": None,
        "details": obj.details,
        "triangles": int(len(mesh.faces)),
    }
    if obj.class_id != 0 and obj.class_id in classes.ids:
        record["bulk_density_kg_m3"] = classes[obj.class_id].bulk_density_kg_m3
        record["mass_kg"] = classes[obj.class_id].bulk_density_kg_m3 * env
    return record


def write_objects_json(path: Path, site: Site, classes: ClassTable, extra: dict) -> None:
    records = [{"id": GROUND_ID, "name": "ground", "class": classes[0].name, "class_id": 0, "kind": "ground",
                "is_debris": False}]  # fmt: skip
    records += [object_record(o, classes) for o in site.objects]
    data = {
        **extra,
        "units": "metres, local east-north-up about the geographic origin; volumes m3, masses kg",
        "envelope": "2.5D envelope: plan cells of the mesh rasterised from above in its own ground frame, "
                    "height of the top surface above the plane it rests on (Eq. 2 of the seed paper)",
        "mass": "bulk density per envelope volume (class table) x envelope volume",
        "classes_source": classes.source,
        "pass_index": "labels come from object pass indices: id 0 nothing, 1 ground, then debris, then clutter",
        "objects": records,
    }
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")


def png_bytes(image: np.ndarray) -> bytes:
    """A greyscale PNG (uint8 or uint16) with zlib alone, so label maps need no Pillow inside Blender."""
    a = np.asarray(image)
    if a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
        raise ValueError("png_bytes takes a 2-D uint8 or uint16 array")
    height, width = a.shape
    depth = 8 if a.dtype == np.uint8 else 16
    rows = a.astype(">u2") if depth == 16 else a
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rows.view(np.uint8).reshape(height, -1)], axis=1)

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(
        b"IEND", b""
    )


def write_png(path: Path, image: np.ndarray) -> None:
    with atomic_write(path, "wb") as f:
        f.write(png_bytes(image))


def write_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path, "wb") as f:
        np.save(f, array)


def backproject(depth: np.ndarray, shot: Shot, k: Intrinsics, stride: int, offset: tuple[int, int]) -> tuple:
    """World points of every `stride`-th pixel centre with a surface: (xyz (N, 3), rows, cols)."""
    rows = np.arange(offset[0], depth.shape[0], stride)
    cols = np.arange(offset[1], depth.shape[1], stride)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    rr, cc = rr.ravel(), cc.ravel()
    z = depth[rr, cc].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    rr, cc, z = rr[ok], cc[ok], z[ok]
    cam = np.column_stack([(cc + 0.5 - k.cx) / k.fx * z, (rr + 0.5 - k.cy) / k.fy * z, z])
    return (cam - shot.t) @ shot.R, rr, cc


def write_cloud(path: Path, cloud: PointCloud) -> None:
    write_ply(path, cloud)
