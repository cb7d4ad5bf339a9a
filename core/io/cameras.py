"""Camera models and poses from COLMAP models, with COLMAP's distortion, vectorised over points.

Conventions are COLMAP's: the pose is cam_from_world (x_cam = R x_world + t), the camera looks
along +z with image x right and y down, and pixel (col, row) covers [col, col + 1) x [row, row + 1),
so its centre is at (col + 0.5, row + 0.5). Depth is z in the camera frame (along the optical axis).

Supported models (parameter order as in COLMAP's cameras.txt):
    SIMPLE_PINHOLE f cx cy          PINHOLE fx fy cx cy
    SIMPLE_RADIAL  f cx cy k        RADIAL  f cx cy k1 k2
    OPENCV         fx fy cx cy k1 k2 p1 p2
    FULL_OPENCV    fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import InputError

_N_PARAMS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "FULL_OPENCV": 12,
}
CAMERA_MODELS = tuple(_N_PARAMS)


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one COLMAP camera: model name, image size in pixels and the model's parameters."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    _dist: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _r2_valid: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.model not in _N_PARAMS:
            raise ValueError(
                f"camera model {self.model} is not supported (use one of {', '.join(CAMERA_MODELS)})"
            )
        if len(self.params) != _N_PARAMS[self.model]:
            raise ValueError(
                f"camera model {self.model} takes {_N_PARAMS[self.model]} parameters, got {len(self.params)}"
            )
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        p = self.params
        # (k1, k2, p1, p2, k3, k4, k5, k6) in the FULL_OPENCV form, which covers every model here.
        if self.model in ("SIMPLE_PINHOLE", "PINHOLE"):
            dist = (0.0,) * 8
        elif self.model == "SIMPLE_RADIAL":
            dist = (p[3],) + (0.0,) * 7
        elif self.model == "RADIAL":
            dist = (p[3], p[4]) + (0.0,) * 6
        elif self.model == "OPENCV":
            dist = p[4:8] + (0.0,) * 4
        else:
            dist = p[4:12]
        object.__setattr__(self, "_dist", dist)
        object.__setattr__(self, "_r2_valid", self._monotonic_radius2())

    @property
    def fx(self) -> float:
        return self.params[0]

    @property
    def fy(self) -> float:
        return (
            self.params[0] if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else self.params[1]
        )

    @property
    def cx(self) -> float:
        return (
            self.params[1] if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else self.params[2]
        )

    @property
    def cy(self) -> float:
        return (
            self.params[2] if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else self.params[3]
        )

    @property
    def focal(self) -> float:
        return 0.5 * (self.fx + self.fy)

    @property
    def has_distortion(self) -> bool:
        return any(self._dist)

    @property
    def max_radius2(self) -> float:
        """Squared normalised radius beyond which the distortion polynomial folds back (no valid view)."""
        return self._r2_valid

    def _radial(self, r2: np.ndarray) -> np.ndarray:
        k1, k2, _, _, k3, k4, k5, k6 = self._dist
        num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if k4 or k5 or k6:
            return num / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        return num

    def _monotonic_radius2(self) -> float:
        """Polynomial distortion is only a bijection up to the first radius where r * radial(r) stops growing.

        Points beyond it would be folded back into the image at a wrong place, so projection rejects them.
        """
        if not any(self._dist[:2] + self._dist[4:]):
            return np.inf
        corner = max(abs(-self.cx), abs(self.width - self.cx)) / self.fx
        corner = np.hypot(corner, max(abs(-self.cy), abs(self.height - self.cy)) / self.fy)
        r = np.linspace(0.0, 4.0 * corner + 1.0, 8192)
        g = r * self._radial(r * r)
        bad = np.flatnonzero(np.diff(g) <= 0)
        return float(r[bad[0]] ** 2) if bad.size else np.inf

    def distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised coordinates of undistorted ones (COLMAP's formulas)."""
        if not self.has_distortion:
            return x, y
        _, _, p1, p2 = self._dist[:4]
        x2, y2, xy = x * x, y * y, x * y
        r2 = x2 + y2
        radial = self._radial(r2)
        xd = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x2)
        yd = y * radial + 2.0 * p2 * xy + p1 * (r2 + 2.0 * y2)
        return xd, yd

    def undistort(
        self, xd: np.ndarray, yd: np.ndarray, iterations: int = 40
    ) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised coordinates of distorted ones, by fixed-point iteration (vectorised)."""
        if not self.has_distortion:
            return xd, yd
        _, _, p1, p2 = self._dist[:4]
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            x2, y2, xy = x * x, y * y, x * y
            r2 = x2 + y2
            radial = self._radial(r2)
            x = (xd - 2.0 * p1 * xy - p2 * (r2 + 2.0 * x2)) / radial
            y = (yd - 2.0 * p2 * xy - p1 * (r2 + 2.0 * y2)) / radial
        return x, y

    def img_from_cam(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates of (N, 3) camera-frame points; NaN behind the camera or past the fold."""
        points = np.asarray(points, dtype=np.float64)
        z = points[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = points[:, 0] / z, points[:, 1] / z
        bad = ~(z > 0) | ~(x * x + y * y < self._r2_valid)
        xd, yd = self.distort(x, y)
        uv = np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy])
        uv[bad] = np.nan
        return uv

    def cam_from_img(self, uv: np.ndarray) -> np.ndarray:
        """(N, 3) rays with z = 1 in the camera frame through (N, 2) pixel coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        x, y = self.undistort((uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy)
        return np.column_stack([x, y, np.ones_like(x)])


@dataclass(frozen=True)
class View:
    """One registered image: its name in the model, its camera and its pose cam_from_world (R, t)."""

    name: str
    camera: Camera
    R: np.ndarray
    t: np.ndarray

    @property
    def stem(self) -> str:
        return PurePosixPath(self.name).stem

    @property
    def center(self) -> np.ndarray:
        """Projection centre in world coordinates."""
        return -self.R.T @ self.t

    def project(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2; NaN where not projectable) and depth (N,) of (N, 3) world points."""
        cam = np.asarray(xyz, dtype=np.float64) @ self.R.T + self.t
        return self.camera.img_from_cam(cam), cam[:, 2]


def look_at(
    center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)
) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at `center` looking at `target`, image top towards `up`.

    Straight down views need an `up` that is not vertical (e.g. north, (0, 1, 0)).
    """
    center = np.asarray(center, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - center
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: `up` is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ center


def _find_model_files(path: Path) -> None:
    if not path.is_dir():
        raise InputError(f"{path}: no such COLMAP model directory")
    for part in ("cameras", "images"):
        if not ((path / f"{part}.bin").is_file() or (path / f"{part}.txt").is_file()):
            raise InputError(f"{path}: not a COLMAP model ({part}.bin or {part}.txt is missing)")


def open_reconstruction(path: str | os.PathLike[str]):  # noqa: ANN201 (pycolmap is imported lazily)
    """pycolmap's Reconstruction of a model folder, or a one-line InputError that names the folder."""
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError for any unreadable model
        message = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
        raise InputError(f"{path}: unreadable COLMAP model ({message})") from None


def read_model(path: str | os.PathLike[str]) -> list[View]:
    """The registered images of a COLMAP model (binary or text), sorted by name."""

    path = Path(path)
    _find_model_files(path)
    rec = open_reconstruction(path)
    cameras: dict[int, Camera] = {}
    for camera_id, cam in rec.cameras.items():
        model = cam.model.name
        try:
            cameras[camera_id] = Camera(model, int(cam.width), int(cam.height), tuple(cam.params))
        except ValueError as exc:
            raise InputError(f"{path}: camera {camera_id}: {exc}") from None
    views = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        matrix = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
        views.append(View(image.name, cameras[image.camera_id], matrix[:, :3].copy(), matrix[:, 3].copy()))
    if not views:
        raise InputError(f"{path}: the COLMAP model has no registered images (no image with a pose)")
    return sorted(views, key=lambda v: v.name)


def write_model(views: list[View], path: str | os.PathLike[str], *, text: bool = False) -> None:
    """Write views as a COLMAP model (no 3D points); views sharing a Camera share its camera id."""
    import pycolmap

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    camera_ids: dict[Camera, int] = {}
    for image_id, view in enumerate(views, start=1):
        cam = view.camera
        if cam not in camera_ids:
            camera_ids[cam] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(
                pycolmap.Camera(
                    model=cam.model, width=cam.width, height=cam.height,
                    params=list(cam.params), camera_id=camera_ids[cam],
                )
            )  # fmt: skip
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(view.R, dtype=np.float64)), np.asarray(view.t))
        image = pycolmap.Image(name=view.name, camera_id=camera_ids[cam], image_id=image_id)
        rec.add_image_with_trivial_frame(image, pose)
    if text:
        rec.write_text(str(path))
    else:
        rec.write_binary(str(path))
