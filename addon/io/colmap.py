"""Read the cameras and image poses of a COLMAP model (text or binary); no bpy, no pycolmap.

Only what Blender cameras need: intrinsics (focal length, principal point; distortion is
reported, not modelled) and each image's world-to-camera rotation and translation.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...core.errors import InputError

# COLMAP's camera models: id -> (name, number of parameters).
MODELS = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}  # fmt: skip
MODEL_PARAMS = {name: count for name, count in MODELS.values()}
# Models with one focal length f, cx, cy first; all others start fx, fy, cx, cy.
SINGLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"}
UNDISTORTED = {"SIMPLE_PINHOLE", "PINHOLE"}


@dataclass(frozen=True)
class Camera:
    id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    @property
    def fx(self) -> float:
        return self.params[0]

    @property
    def fy(self) -> float:
        return self.params[0] if self.model in SINGLE_FOCAL else self.params[1]

    @property
    def cx(self) -> float:
        return self.params[1] if self.model in SINGLE_FOCAL else self.params[2]

    @property
    def cy(self) -> float:
        return self.params[2] if self.model in SINGLE_FOCAL else self.params[3]


@dataclass(frozen=True)
class Image:
    id: int
    name: str
    camera_id: int
    qvec: tuple[float, float, float, float]  # w, x, y, z of the world-to-camera rotation
    tvec: tuple[float, float, float]

    @property
    def rotation(self) -> np.ndarray:
        """World-to-camera rotation matrix (COLMAP camera: x right, y down, z forward)."""
        w, x, y, z = self.qvec
        n = (w * w + x * x + y * y + z * z) ** 0.5
        w, x, y, z = w / n, x / n, y / n, z / n
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip

    @property
    def centre(self) -> np.ndarray:
        return -self.rotation.T @ np.asarray(self.tvec)


def _text_lines(path: Path) -> list[str]:
    return [line.rstrip("\r\n") for line in path.read_text(encoding="utf-8").splitlines()]


def _read_cameras_text(path: Path) -> dict[int, Camera]:
    cameras = {}
    for number, line in enumerate(_text_lines(path), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        words = line.split()
        try:
            cam = Camera(int(words[0]), words[1], int(words[2]), int(words[3]), tuple(float(v) for v in words[4:]))
        except (ValueError, IndexError):
            raise InputError(f"{path}:{number}: not a camera line ({line.strip()!r})") from None
        _check_camera(cam, path)
        cameras[cam.id] = cam
    return cameras


def _check_camera(cam: Camera, path: Path) -> None:
    expected = MODEL_PARAMS.get(cam.model)
    if expected is None:
        raise InputError(f"{path}: camera {cam.id} has unknown model {cam.model!r}")
    if len(cam.params) != expected:
        raise InputError(f"{path}: camera {cam.id} ({cam.model}) needs {expected} parameters, has {len(cam.params)}")
    if cam.width <= 0 or cam.height <= 0 or cam.fx <= 0:
        raise InputError(f"{path}: camera {cam.id} has a non-positive size or focal length")


def _read_images_text(path: Path) -> list[Image]:
    lines = [line for line in _text_lines(path) if not line.lstrip().startswith("#")]
    images = []
    # Two lines per image; the second (its 2D points) may be empty, so empty lines count.
    for index in range(0, len(lines), 2):
        words = lines[index].split()
        if not words:
            continue
        try:
            qvec = tuple(float(v) for v in words[1:5])
            tvec = tuple(float(v) for v in words[5:8])
            images.append(Image(int(words[0]), " ".join(words[9:]), int(words[8]), qvec, tvec))  # type: ignore[arg-type]
        except (ValueError, IndexError):
            raise InputError(f"{path}: not an image line ({lines[index].strip()!r})") from None
    return images


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0

    def take(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise InputError(f"{self.path}: truncated COLMAP binary file")
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return values

    def skip(self, size: int) -> None:
        if self.pos + size > len(self.data):
            raise InputError(f"{self.path}: truncated COLMAP binary file")
        self.pos += size

    def cstring(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise InputError(f"{self.path}: truncated COLMAP binary file")
        text = self.data[self.pos : end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text


def _read_cameras_binary(path: Path) -> dict[int, Camera]:
    r = _Reader(path)
    (count,) = r.take("Q")
    cameras = {}
    for _ in range(count):
        cam_id, model_id, width, height = r.take("iiQQ")
        if model_id not in MODELS:
            raise InputError(f"{path}: camera {cam_id} has unknown model id {model_id}")
        name, n = MODELS[model_id]
        cam = Camera(cam_id, name, width, height, r.take(f"{n}d"))
        _check_camera(cam, path)
        cameras[cam_id] = cam
    return cameras


def _read_images_binary(path: Path) -> list[Image]:
    r = _Reader(path)
    (count,) = r.take("Q")
    images = []
    for _ in range(count):
        image_id, qw, qx, qy, qz, tx, ty, tz, cam_id = r.take("i7di")
        name = r.cstring()
        (n_points,) = r.take("Q")
        r.skip(24 * n_points)  # x, y (double) and point3D id (int64) per observation
        images.append(Image(image_id, name, cam_id, (qw, qx, qy, qz), (tx, ty, tz)))
    return images


def read_model(folder: str | Path) -> tuple[dict[int, Camera], list[Image]]:
    """Cameras by id and registered images of the COLMAP model in folder (.bin preferred)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder")
    if (folder / "cameras.bin").is_file() and (folder / "images.bin").is_file():
        cameras = _read_cameras_binary(folder / "cameras.bin")
        images = _read_images_binary(folder / "images.bin")
    elif (folder / "cameras.txt").is_file() and (folder / "images.txt").is_file():
        cameras = _read_cameras_text(folder / "cameras.txt")
        images = _read_images_text(folder / "images.txt")
    else:
        raise InputError(f"{folder}: no COLMAP model (cameras and images, .bin or .txt)")
    for image in images:
        if image.camera_id not in cameras:
            raise InputError(f"{folder}: image {image.name!r} uses camera {image.camera_id}, which is not defined")
    return cameras, sorted(images, key=lambda i: i.name)
