"""The input images of a survey: which can be used, their camera and their GPS position from EXIF.

Every image is decoded in full once, so a truncated or corrupt file is listed as rejected with the
reason here, instead of failing deep inside feature extraction.
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


@dataclass(frozen=True)
class ImageInfo:
    name: str  # relative to the image folder, with '/' separators (as COLMAP names images)
    width: int
    height: int
    make: str
    model: str
    focal_mm: float | None
    focal_35mm: float | None
    lat: float | None
    lon: float | None
    alt: float | None
    digest: str  # sha256 of the file, as provenance.file_digest gives it
    focal_px: float | None = None  # from FocalLength and FocalPlaneXResolution (see focal_px_from_exif)
    time: str | None = None  # EXIF DateTimeOriginal ('YYYY:MM:DD HH:MM:SS', '.ff' with SubSecTimeOriginal)

    @property
    def has_gps(self) -> bool:
        return self.lat is not None and self.lon is not None

    @property
    def camera_key(self) -> tuple:
        """What tells two cameras apart: images sharing it share the intrinsics."""
        return (self.make, self.model, self.width, self.height, self.focal_mm)

    @property
    def camera_label(self) -> str:
        who = " ".join(p for p in (self.make, self.model) if p) or "unknown camera"
        focal = f", {self.focal_mm:g} mm" if self.focal_mm else ""
        return f"{who} {self.width}x{self.height}{focal}"

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Rejected:
    name: str
    reason: str


def _clean(text: object) -> str:
    if isinstance(text, bytes):
        text = text.decode("ascii", errors="ignore")
    return str(text or "").replace("\x00", "").strip()


def _rational(value: object) -> float | None:
    try:
        f = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if f == f and f not in (float("inf"), float("-inf")) else None


def _dms(value: object) -> float | None:
    try:
        d, m, s = (float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return d + m / 60.0 + s / 3600.0


def _gps(exif: object) -> tuple[float | None, float | None, float | None]:
    from PIL import ExifTags

    try:
        g = exif.get_ifd(ExifTags.IFD.GPSInfo)  # type: ignore[attr-defined]
    except Exception:  # a malformed GPS IFD is the same as none
        return None, None, None
    lat, lon = _dms(g.get(2)), _dms(g.get(4))
    if lat is None or lon is None:
        return None, None, None
    if _clean(g.get(1)).upper() == "S":
        lat = -lat
    if _clean(g.get(3)).upper() == "W":
        lon = -lon
    if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat == 0 and lon == 0):
        return None, None, None  # (0, 0) is what cameras write without a fix
    alt = _rational(g.get(6))
    ref = g.get(5)
    if alt is not None and (ref == 1 or ref == b"\x01"):
        alt = -alt
    return lat, lon, alt


# FocalPlaneResolutionUnit: 2 inch, 3 cm, 4 mm (EXIF 2.3; 1, "no unit", is read as inch as exiftool does).
FOCAL_PLANE_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0}


def focal_px_from_exif(focal_mm: float | None, plane_x_resolution: float | None, unit: object,
                       exif_width: object, width: int) -> float | None:  # fmt: skip
    """Focal length in pixels of the stored image from FocalLength (mm) and FocalPlaneXResolution (pixels per
    unit on the sensor, of the image as the camera wrote it: PixelXDimension wide, rescaled to `width`).

    A Canon PowerShot: 4.5 mm at 16,393 px per inch, 2,904 px on its 4,000 px side. None when a value is
    missing or not positive, or the unit is not one EXIF defines.
    """
    per_mm = FOCAL_PLANE_UNIT_MM.get(int(unit)) if isinstance(unit, int) else None
    if not focal_mm or not plane_x_resolution or per_mm is None or focal_mm <= 0 or plane_x_resolution <= 0:
        return None
    written = _rational(exif_width)
    resize = width / written if written and written > 0 else 1.0
    return focal_mm * plane_x_resolution / per_mm * resize


def _capture_time(sub: object) -> str | None:
    stamp = _clean(sub.get(36867))  # type: ignore[attr-defined]  (DateTimeOriginal)
    if not stamp:
        return None
    fraction = _clean(sub.get(37521))  # type: ignore[attr-defined]  (SubSecTimeOriginal)
    return f"{stamp}.{fraction}" if fraction.isdigit() else stamp


def _decoded(path: Path):  # noqa: ANN202 (a PIL image; PIL is imported lazily)
    """The photo decoded in full, so that a truncated or corrupt file raises ValueError here: the one
    reading of photos behind both read_image_info (reconstruct) and decode_rgb (segment)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()  # a full decode: truncated data raises here
            return im
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise ValueError(f"not a readable image ({exc})") from None


def decode_rgb(path: Path) -> np.ndarray:
    """A photo's pixels as stored (no turn by its EXIF orientation: COLMAP's cameras are in the stored
    grid), as uint8 H x W x 3; ValueError for a file read_image_info rejects as unreadable."""
    return np.asarray(_decoded(path).convert("RGB"))


def read_image_info(path: Path, name: str) -> ImageInfo:
    """Decode one image fully and read its EXIF; raises ValueError with the reason if unusable."""
    from PIL import ExifTags

    data = path.read_bytes()
    if not data:
        raise ValueError("empty file")
    im = _decoded(path)
    width, height = im.size
    exif = im.getexif()
    if width < 64 or height < 64:
        raise ValueError(f"too small ({width}x{height})")
    try:
        sub = exif.get_ifd(ExifTags.IFD.Exif)
    except Exception:
        sub = {}
    orientation = exif.get(274, 1)
    if orientation not in (1, None):
        # Features and poses would be computed on the stored pixels while viewers rotate them.
        raise ValueError(f"EXIF orientation {orientation} (rotated); save the image upright first")
    lat, lon, alt = _gps(exif)
    focal_mm = _rational(sub.get(37386))
    return ImageInfo(
        name=name, width=width, height=height, make=_clean(exif.get(271)), model=_clean(exif.get(272)),
        focal_mm=focal_mm, focal_35mm=_rational(sub.get(41989)),
        lat=lat, lon=lon, alt=alt, digest=hashlib.sha256(data).hexdigest(),
        focal_px=focal_px_from_exif(focal_mm, _rational(sub.get(41486)), sub.get(41488), sub.get(40962), width),
        time=_capture_time(sub),
    )  # fmt: skip


def list_image_files(folder: Path) -> list[str]:
    """Image file names under `folder` (recursive), relative with '/' separators, sorted: the one listing of a
    survey's photos, for reconstruct, segment and run alike (hidden files and folders left out)."""
    names = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for f in files:
            if f.lower().endswith(IMAGE_SUFFIXES) and not f.startswith("."):
                names.append(Path(root, f).relative_to(folder).as_posix())
    return sorted(names)


def list_images(folder: str | os.PathLike[str]) -> list[Path]:
    """The paths of `list_image_files(folder)`; InputError when the folder is missing or holds no image."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such image folder")
    names = list_image_files(folder)
    if not names:
        raise InputError(f"{folder}: no images (looked for {', '.join(IMAGE_SUFFIXES)})")
    return [folder / name for name in names]


def scan_images(folder: str | os.PathLike[str], progress: bool = False) -> tuple[list[ImageInfo], list[Rejected]]:
    """All usable images in a folder and the rejected ones with why; InputError if there is nothing."""
    folder = Path(folder)
    names = [path.relative_to(folder).as_posix() for path in list_images(folder)]
    from tqdm import tqdm

    good, bad = [], []
    for name in tqdm(names, desc="images", unit="img", disable=None if progress else True, leave=False):
        try:
            good.append(read_image_info(folder / name, name))
        except (ValueError, OSError) as exc:
            bad.append(Rejected(name, str(exc)))
    return good, bad


def camera_groups(images: list[ImageInfo]) -> list[tuple[str, int]]:
    """(camera label, image count) per distinct camera, most images first."""
    counts = Counter(im.camera_key for im in images)
    label = {im.camera_key: im.camera_label for im in images}
    return [(label[k], n) for k, n in counts.most_common()]
