"""What each view brings to project: its label image, probabilities and depth map, found by the image's name
in a folder (or a mapping), read and checked against the view's camera and the class table."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import InputError
from ..io.cameras import View
from ..io.tables import ClassTable
from .mvs import colmap_array_header

Source = str | os.PathLike | Mapping[str, np.ndarray] | None


class _Source:
    """Per-view arrays from a directory (files keyed by image stem) or a mapping stem -> array."""

    def __init__(self, obj: Source, what: str, patterns: Sequence[str]) -> None:
        self.what = what
        self.patterns = patterns
        self.mapping: Mapping[str, np.ndarray] | None = None
        self.directory: Path | None = None
        if isinstance(obj, Mapping):
            self.mapping = obj
        elif obj is not None:
            self.directory = Path(obj)
            if not self.directory.is_dir():
                raise InputError(f"{self.directory}: no such {what} directory")

    def __bool__(self) -> bool:
        return self.mapping is not None or self.directory is not None

    @property
    def where(self) -> str:
        return str(self.directory) if self.directory is not None else f"the given {self.what}"

    def find(self, view: View) -> tuple[np.ndarray | Path, str] | None:
        if self.mapping is not None:
            value = self.mapping.get(view.stem)
            return None if value is None else (np.asarray(value), f"{self.what} for view {view.name}")
        assert self.directory is not None
        name = PurePosixPath(view.name)
        for pattern in self.patterns:
            # The image's relative path first (names may hold folders), then its bare stem.
            nested = pattern.format(stem=str(name.with_suffix("")), name=str(name))
            flat = pattern.format(stem=view.stem, name=name.name)
            for candidate in (nested, flat) if nested != flat else (flat,):
                path = self.directory / candidate
                if path.is_file():
                    return path, str(path)
        return None


def _read_label_image(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            mode = image.mode
            array = np.asarray(image)
    except (OSError, UnidentifiedImageError, ValueError) as exc:
        raise InputError(f"{path}: unreadable label image ({exc})") from None
    # 'P' (palette) images store the index, which is the class id; colour images are not class ids.
    if mode not in ("L", "P") or array.ndim != 2 or array.dtype != np.uint8:
        raise InputError(f"{path}: label image must be single-channel 8-bit class ids, got mode {mode}")
    return array


def _read_probs(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        with np.load(path, allow_pickle=False) as npz:
            keys = list(npz.keys())
            ids = npz["class_ids"] if "class_ids" in keys else None
            arrays = [k for k in keys if k != "class_ids"]
            key = "probs" if "probs" in arrays else (arrays[0] if len(arrays) == 1 else None)
            if key is None:
                raise InputError(f"{path}: expected one probability array (or 'probs'), found {keys}")
            return npz[key], ids
    except InputError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: unreadable probability file ({exc})") from None


def read_depth_map(path: str | os.PathLike[str]) -> np.ndarray:
    """A depth map as float32 H x W: .npy, or COLMAP's binary format ('W&H&C&' then float32 rows)."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"{path}: unreadable depth map ({exc})") from None
        if depth.ndim != 2 or depth.dtype.kind not in "fiu":
            raise InputError(
                f"{path}: depth map must be a 2-D numeric array, got {depth.dtype} {depth.shape}"
            )
        return depth.astype(np.float32, copy=False)
    width, height, channels, offset = colmap_array_header(path)
    if channels != 1 or width <= 0 or height <= 0:
        raise InputError(
            f"{path}: COLMAP depth map must have 1 channel, header says {width}x{height}x{channels}"
        )
    expected = offset + 4 * width * height
    if path.stat().st_size != expected:
        raise InputError(
            f"{path}: {path.stat().st_size} bytes, a {width}x{height} depth map needs {expected}"
        )
    return np.fromfile(path, dtype="<f4", offset=offset).reshape(height, width)


def _check_view_array(array: np.ndarray, view: View, where: str, what: str) -> None:
    cam = view.camera
    if array.shape[-2:] != (cam.height, cam.width):
        h, w = array.shape[-2:] if array.ndim >= 2 else (0, 0)
        raise InputError(
            f"{where}: {what} is {w}x{h} but image {view.name} is {cam.width}x{cam.height} in the model"
        )


def _view_depth(view: View, hit: tuple[np.ndarray | Path, str]) -> np.ndarray:
    """A view's dense depth map (float32), checked to be of its image, or of the image scaled."""
    depth_map = hit[0] if isinstance(hit[0], np.ndarray) else read_depth_map(hit[0])
    if depth_map.ndim != 2:
        raise InputError(f"{hit[1]}: depth map must be 2-D, got shape {depth_map.shape}")
    sx, sy = depth_map.shape[1] / view.camera.width, depth_map.shape[0] / view.camera.height
    if abs(sx - sy) > 0.02 * max(sx, sy):
        # A smaller map (COLMAP's max_image_size) keeps the aspect; another one is another image.
        raise InputError(
            f"{hit[1]}: depth map is {depth_map.shape[1]}x{depth_map.shape[0]}, not a scaled "
            f"{view.camera.width}x{view.camera.height} like image {view.name}"
        )
    return depth_map.astype(np.float32, copy=False)


def _check_labels(image: np.ndarray, view: View, where: str, table: ClassTable, valid_id: np.ndarray) -> None:
    if image.ndim != 2 or image.dtype != np.uint8:
        raise InputError(f"{where}: label image must be 2-D uint8 class ids, got {image.dtype} {image.shape}")
    _check_view_array(image, view, where, "label image")
    if image.size == 0 or valid_id[: int(image.max()) + 1].all():
        return  # the usual case, tables with ids 0..K, without the bincount over the whole image
    present = np.flatnonzero(np.bincount(image.ravel(), minlength=256))
    unknown = present[~valid_id[present]]
    if unknown.size:
        raise InputError(
            f"{where}: class ids {', '.join(map(str, unknown))} are not in the class table ({table.source})"
        )


def _check_probs(
    probs: np.ndarray,
    ids: np.ndarray | None,
    view: View,
    where: str,
    table: ClassTable,
    column_of: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The probability array and, per channel, the evidence column of its class."""
    if probs.ndim != 3 or probs.dtype.kind != "f":
        raise InputError(
            f"{where}: probabilities must be a float C x H x W array, got {probs.dtype} {probs.shape}"
        )
    _check_view_array(probs, view, where, "probability map")
    channels = probs.shape[0]
    if ids is None:
        # Without 'class_ids' the channels are the table's classes in id order.
        if channels != len(table.ids):
            raise InputError(
                f"{where}: {channels} probability channels but the class table ({table.source}) has "
                f"{len(table.ids)} classes (add 'class_ids' to say which class each channel is)"
            )
        return probs, np.arange(channels)
    ids = np.asarray(ids).astype(np.int64).ravel()
    if len(ids) != channels or len(set(ids.tolist())) != len(ids):
        raise InputError(
            f"{where}: 'class_ids' must name each of the {channels} channels once, got {ids.tolist()}"
        )
    bad = [int(i) for i in ids if not 0 <= i <= 255 or column_of[i] < 0]
    if bad:
        raise InputError(
            f"{where}: class ids {', '.join(map(str, bad))} are not in the class table ({table.source})"
        )
    return probs, column_of[ids]
