"""`import-odm`: an OpenDroneMap / WebODM project (or a bare OpenSfM dataset) into WORKDIR, so that a user who
already ran ODM skips our reconstruction. The work folder ends up exactly as `import-reconstruction` leaves it
(stages/importer.py does the writing), and `run IMAGES -o WORKDIR` starts at segment.

What is read, from PROJECT_DIR:
- opensfm/reconstruction.json, OpenSfM's reconstruction. Its format, as OpenSfM documents it ("Reconstruction
  file format" in https://opensfm.org/docs/dataset.html; the camera models and frames in "Geometric models",
  https://opensfm.org/docs/geometry.html): the file is a list of reconstructions, largest first, each an object
  with "cameras" (camera id -> intrinsics: "projection_type", "width" and "height" in pixels, then the type's own
  parameters), "shots" (image file name -> "camera", "rotation", "translation", and capture metadata) and
  "points" (id -> "coordinates", "color"), with "reference_lla" (latitude, longitude, altitude of the world
  origin) in recent versions. A shot's pose maps world to camera coordinates, x_cam = R(rotation) X + translation,
  where "rotation" is an angle-axis vector (direction the axis, length the angle in radians); the camera looks
  along +z, x to the right and y down, as in COLMAP. Focal lengths and principal point offsets ("focal",
  "focal_x", "focal_y", "c_x", "c_y") are normalised by the larger image side, with (0, 0) at the image centre.
  With GPS, the world frame is topocentric: east, north, up metres on the plane tangent to the WGS84 ellipsoid
  at the reference, which may also sit in opensfm/reference_lla.json (geo/georef.py's LocalFrame is the same
  frame).
- ODM rewrites that file once it georeferences (its stages/run_opensfm.py, via OpenSfM's export_geocoords): the
  topocentric one is moved to opensfm/reconstruction.topocentric.json, and reconstruction.json then holds the
  poses and points in the output CRS minus the offset of odm_georeferencing/coords.txt (first line the CRS, such
  as "WGS84 UTM 17N"; second the easting and northing offset). ODM's dense cloud is made from those poses, so the
  presence of reconstruction.topocentric.json says which frame reconstruction.json is in.
- odm_georeferencing/odm_georeferenced_model.laz, the dense cloud in the CRS its header names (or --cloud).

The frame: the cloud is brought into OpenSfM's topocentric frame at the reference, and the work folder is placed
there (its origin that latitude, longitude and altitude), rather than the cameras into the cloud's UTM. The engine
works in east-north-up metres (geo/georef.py); in a UTM frame its distances would be grid metres, the zone's scale
factor (0.9997 on the demo site, 0.9996 to 1.001 across a zone) in every length and twice in every volume, and,
since that scale is horizontal only, no turn of a camera could make it see the cloud as the photo did: on the
demo 0.4 px at the oblique views' far edges, more for higher flights and at a zone's edge. In the topocentric
frame the cameras are OpenSfM's own. ODM's projected reconstruction.json is the image of that frame under one
affine map (OpenSfM's export_geocoords builds it from the reference and the CRS: the projected images of the
origin and of the unit vectors), so that map is computed the same way and inverted: the cameras come back exactly
as OpenSfM made them, and ODM's cloud, which ODM placed with that map, back onto them. A cloud in another CRS, or
beside a topocentric reconstruction.json (older ODM, a bare OpenSfM dataset), goes through PROJ (geo/crs.py)
point by point. A cloud that names no frame (a LAS without CRS, a PLY without origin: OpenSfM's merged.ply, ODM's
odm_filterpoints cloud) is taken to be in reconstruction.json's frame. The cost is one pass over the cloud,
written once more to a temporary PLY (in TMPDIR) that `import-reconstruction` reads; export and debris.csv give
the user's CRS from the work folder's origin, as for any reconstruction.

Camera models (OpenSfM -> COLMAP, pixel focal = normalised focal x max(width, height); principal point
= (width / 2 + c_x max, height / 2 + c_y max) in COLMAP's pixels, whose (0, 0) is a corner, where OpenSfM's
pixel (0, 0) is the first pixel's centre; both are the image centre when c_x = c_y = 0):
    perspective    f k1 k2                    -> RADIAL (SIMPLE_RADIAL when k2 = 0), principal point at the centre
    simple_radial  fx fy cx cy k1             -> SIMPLE_RADIAL when fx = fy, else OPENCV with k2 = p1 = p2 = 0
    radial         fx fy cx cy k1 k2          -> RADIAL (SIMPLE_RADIAL when k2 = 0) when fx = fy, else OPENCV with
                                                 p1 = p2 = 0
    brown          fx fy cx cy k1 k2 p1 p2 k3 -> OPENCV when k3 = 0, else FULL_OPENCV with k4 = k5 = k6 = 0 (both
                                                 OpenCV's tangential terms, as OpenSfM's)
    fisheye        f k1 k2                    -> OPENCV_FISHEYE with k3 = k4 = 0, principal point at the centre
    fisheye_opencv fx fy cx cy k1 k2 k3 k4    -> OPENCV_FISHEYE
The fisheye ones are refused for now, since the engine's projection (io/cameras.py) has no fisheye model;
fisheye62, fisheye624, dual and spherical have no COLMAP model of the same form and are refused too.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.plyio import PointCloud, make_points, read_ply, write_ply
from ..pipeline.workdir import WorkDir

if TYPE_CHECKING:
    import pyproj

    from ..geo.georef import LocalFrame


# --- The project's layout ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class OdmProject:
    """Where an ODM project (or an OpenSfM dataset under opensfm/) keeps what import-odm reads."""

    root: Path

    OPENSFM = "opensfm"
    # OpenSfM's own model, not the work folder's record of the same name (tests/test_workdir.py allows it here).
    RECONSTRUCTION = "reconstruction.json"
    TOPOCENTRIC = "reconstruction.topocentric.json"  # ODM's copy of the topocentric reconstruction
    REFERENCE_LLA = "reference_lla.json"
    GEOREFERENCING = "odm_georeferencing"
    COORDS = "coords.txt"
    CLOUD = "odm_georeferenced_model.laz"
    IMAGES = "images"

    @property
    def reconstruction(self) -> Path:
        return self.root / self.OPENSFM / self.RECONSTRUCTION

    @property
    def topocentric(self) -> Path:
        return self.root / self.OPENSFM / self.TOPOCENTRIC

    @property
    def reference_lla(self) -> Path:
        return self.root / self.OPENSFM / self.REFERENCE_LLA

    @property
    def coords(self) -> Path:
        return self.root / self.GEOREFERENCING / self.COORDS

    @property
    def cloud(self) -> Path:
        return self.root / self.GEOREFERENCING / self.CLOUD

    @property
    def images(self) -> Path:
        return self.root / self.IMAGES


# --- reconstruction.json -----------------------------------------------------------------------------------


def _number(value: object, where: Path, what: str) -> float:
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{where}: {what} is not a number ({value!r})") from None
    if not math.isfinite(out):
        raise InputError(f"{where}: {what} is not finite ({value!r})")
    return out


def _vector(value: object, where: Path, what: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError(f"{where}: {what} is not three numbers ({value!r})")
    return np.array([_number(v, where, what) for v in value], dtype=np.float64)


def read_reconstruction(path: Path) -> tuple[dict, list[int]]:
    """The first (largest) reconstruction of an OpenSfM reconstruction.json, and the shot counts of the others."""
    if not path.is_file():
        raise InputError(f"{path}: no such file (an OpenDroneMap project keeps its OpenSfM reconstruction there)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(f"{path}: unreadable OpenSfM reconstruction ({exc})") from None
    if isinstance(data, dict):
        data = [data]  # a single reconstruction, as some tools write it
    if not isinstance(data, list) or not data or not all(isinstance(r, dict) for r in data):
        raise InputError(f"{path}: not an OpenSfM reconstruction (a list of objects with cameras and shots)")
    first = data[0]
    for key in ("cameras", "shots"):
        if not isinstance(first.get(key), dict):
            raise InputError(f"{path}: the reconstruction has no {key!r} object")
    if not first["shots"]:
        raise InputError(f"{path}: the reconstruction has no shots (no image was placed)")
    points = first.get("points", {})
    if not isinstance(points, dict):
        raise InputError(f"{path}: 'points' is not an object")
    return first, [len(r.get("shots") or {}) for r in data[1:]]


# --- Cameras -----------------------------------------------------------------------------------------------

HANDLED = ("perspective", "simple_radial", "radial", "brown", "fisheye", "fisheye_opencv")


def colmap_camera(key: str, camera: dict, where: Path) -> tuple[str, int, int, tuple[float, ...]]:
    """(COLMAP model, width, height, parameters) of an OpenSfM camera (the module's doc has the table)."""
    what = f"camera {key!r}"
    if not isinstance(camera, dict):
        raise InputError(f"{where}: {what} is not an object")
    kind = camera.get("projection_type", "perspective")
    if kind not in HANDLED:
        raise InputError(f"{where}: {what} has projection type {kind!r}, which has no COLMAP camera model of its "
                         f"form (import-odm maps {', '.join(HANDLED)})")  # fmt: skip
    width, height = (_number(camera.get(k), where, f"{what} {k}") for k in ("width", "height"))
    if width < 1 or height < 1 or width != int(width) or height != int(height):
        raise InputError(f"{where}: {what} has no usable image size "
                         f"({camera.get('width')!r} x {camera.get('height')!r})")  # fmt: skip
    w, h = int(width), int(height)
    side = float(max(w, h))

    def get(name: str) -> float:
        return _number(camera.get(name, 0.0), where, f"{what} {name}")

    if kind in ("perspective", "fisheye"):
        if "focal" not in camera:
            raise InputError(f"{where}: {what} ({kind}) has no 'focal'")
        fx = fy = get("focal") * side
        cx, cy = w / 2.0, h / 2.0
    else:
        for name in ("focal_x", "focal_y"):
            if name not in camera:
                raise InputError(f"{where}: {what} ({kind}) has no {name!r}")
        fx, fy = get("focal_x") * side, get("focal_y") * side
        cx, cy = w / 2.0 + get("c_x") * side, h / 2.0 + get("c_y") * side
    if not (fx > 0 and fy > 0):
        raise InputError(f"{where}: {what} has a focal length that is not positive")
    k1, k2 = get("k1"), get("k2")
    if kind == "fisheye":
        return "OPENCV_FISHEYE", w, h, (fx, fy, cx, cy, k1, k2, 0.0, 0.0)
    if kind == "fisheye_opencv":
        return "OPENCV_FISHEYE", w, h, (fx, fy, cx, cy, k1, k2, get("k3"), get("k4"))
    if kind == "brown":
        p1, p2, k3 = get("p1"), get("p2"), get("k3")
        if k3 == 0.0:
            return "OPENCV", w, h, (fx, fy, cx, cy, k1, k2, p1, p2)
        return "FULL_OPENCV", w, h, (fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0)
    if kind == "simple_radial":
        k2 = 0.0
    if fx != fy:
        return "OPENCV", w, h, (fx, fy, cx, cy, k1, k2, 0.0, 0.0)
    if k2 == 0.0:
        return "SIMPLE_RADIAL", w, h, (fx, cx, cy, k1)
    return "RADIAL", w, h, (fx, cx, cy, k1, k2)


# --- Frames ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SourceFrame:
    """The frame reconstruction.json is in: OpenSfM's topocentric one at `reference`, ODM's projected one
    ("geocoords": `crs` minus `offset`, the image of the topocentric frame under x -> `linear` x + `shift`), or
    one of its own ("local": no reference, no place on Earth)."""

    kind: str
    reference: LocalFrame | None = None
    crs: pyproj.CRS | None = None
    offset: tuple[float, float] = (0.0, 0.0)
    linear: np.ndarray | None = None
    shift: np.ndarray | None = None

    def to_topocentric(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) points of this frame in the topocentric one (the same points in a local frame)."""
        xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
        if self.kind != "geocoords":
            return xyz.copy()
        return np.linalg.solve(self.linear, (xyz - self.shift).T).T

    def turn(self) -> np.ndarray:
        """The rotation that takes directions of this frame into the topocentric one (the orthonormal part of
        the inverse map: exactly undoes the turn export_geocoords gave the shots)."""
        if self.kind != "geocoords":
            return np.eye(3)
        u, _, vt = np.linalg.svd(np.linalg.inv(self.linear))
        return u @ vt

    def describe(self) -> str:
        r = self.reference
        at = f"topocentric at {r.lat:.8f}, {r.lon:.8f}, {r.alt:.3f} m" if r is not None else ""
        if self.kind == "geocoords":
            return f"{self.crs.name} minus ({self.offset[0]:.3f}, {self.offset[1]:.3f}) (ODM's), from {at}"
        if self.kind == "topocentric":
            return f"{at} (OpenSfM's)"
        return "OpenSfM's own frame (no reference_lla: not placed on Earth, not metric)"


def read_coords(path: Path) -> tuple[pyproj.CRS, tuple[float, float]]:
    """ODM's coords.txt: the CRS (first line) and the easting, northing offset (second line)."""
    from ..geo.crs import parse_crs

    if not path.is_file():
        raise InputError(f"{path}: no such file; the {OdmProject.TOPOCENTRIC} of the project says ODM has projected "
                         "its reconstruction, and this file gives the CRS and offset it used")  # fmt: skip
    try:
        lines = [line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable ({exc})") from None
    if len(lines) < 2:
        raise InputError(f"{path}: expected a CRS line and an 'EASTING NORTHING' offset line")
    crs = parse_crs(lines[0], f"{path}: line 1")
    words = lines[1].split()
    if len(words) < 2:
        raise InputError(f"{path}: line 2 is not 'EASTING NORTHING' ({lines[1]!r})")
    return crs, (_number(words[0], path, "the easting offset"), _number(words[1], path, "the northing offset"))


def _reference(rec: dict, where: Path, project: OdmProject) -> LocalFrame | None:
    """The reference from the reconstruction, else from ODM's topocentric copy, else from reference_lla.json."""
    from ..geo.georef import LocalFrame

    lla = rec.get("reference_lla")
    if lla is None and project.topocentric.is_file():
        topocentric, _ = read_reconstruction(project.topocentric)
        where, lla = project.topocentric, topocentric.get("reference_lla")
    if lla is None and project.reference_lla.is_file():
        where = project.reference_lla
        try:
            lla = json.loads(project.reference_lla.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise InputError(f"{where}: unreadable ({exc})") from None
    if lla is None:
        return None
    if not isinstance(lla, dict):
        raise InputError(f"{where}: reference_lla is not an object with latitude, longitude, altitude")
    lat, lon, alt = (_number(lla.get(k), where, f"reference_lla {k}") for k in ("latitude", "longitude", "altitude"))
    if abs(lat) > 90 or abs(lon) > 360:
        raise InputError(f"{where}: reference_lla ({lat}, {lon}) is not a latitude and longitude")
    return LocalFrame(lat, lon, alt)


def geocoords_map(reference: LocalFrame, crs: pyproj.CRS, offset: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of OpenSfM's export_geocoords: x -> A x + b takes topocentric points to the CRS minus the offset,
    A's columns the CRS's images of the unit vectors less that of the origin (heights as they are)."""
    from ..geo import crs as C

    lat, lon, h = reference.geodetic_from_enu(np.vstack([np.eye(3), np.zeros(3)]))
    x, y = C.from_lonlat(crs, lon, lat)
    q = np.column_stack([x, y, h])
    return (q[:3] - q[3]).T, q[3] - np.array([offset[0], offset[1], 0.0])


def source_frame(rec: dict, project: OdmProject) -> SourceFrame:
    """Which frame reconstruction.json is in (the module's doc says how ODM tells)."""
    where = project.reconstruction
    reference = _reference(rec, where, project)
    if project.topocentric.is_file():
        crs, offset = read_coords(project.coords)
        if reference is None:
            raise InputError(f"{where}: ODM's projected reconstruction, but neither it nor {project.topocentric} nor "
                             f"{project.reference_lla} gives the reference_lla it was projected from")  # fmt: skip
        linear, shift = geocoords_map(reference, crs, offset)
        return SourceFrame("geocoords", reference, crs, offset, linear, shift)
    if reference is not None:
        return SourceFrame("topocentric", reference)
    return SourceFrame("local")


def read_cloud(path: Path) -> tuple[PointCloud, pyproj.CRS | None]:
    """The cloud as the importer reads it (local metres and its origin), and its projected CRS where it has one."""
    if not path.is_file():
        raise InputError(f"{path}: no such file (the project's dense cloud; give another with --cloud)")
    suffix = path.suffix.lower()
    if suffix in (".las", ".laz"):
        from ..io.lasio import las_to_cloud

        cloud = las_to_cloud(path)
    elif suffix == ".ply":
        cloud = read_ply(path)
    else:
        raise InputError(f"{path}: the dense cloud must be .las, .laz or .ply")
    if len(cloud) == 0:
        raise InputError(f"{path}: the cloud has no points")
    bad = ~np.isfinite(cloud.xyz).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: {int(bad.sum())} points have non-finite coordinates (first at index "
                         f"{int(np.argmax(bad))}); remove them before importing")  # fmt: skip
    return cloud, cloud.geo.pyproj_crs() if cloud.geo is not None and cloud.geo.offset is not None else None


def cloud_to_topocentric(cloud: PointCloud, crs: pyproj.CRS | None, source: SourceFrame) -> tuple[np.ndarray, str]:
    """The cloud's points in the topocentric frame at the source's reference, and how they got there."""
    from ..geo import crs as C
    from ..geo.georef import LocalFrame

    geo, reference = cloud.geo, source.reference
    if geo is None:
        return source.to_topocentric(cloud.xyz), "none: named no frame, so taken to be in the reconstruction's"
    if geo.offset is None:  # east-north-up at an origin of its own
        frame = LocalFrame.from_geo_origin(geo)
        if frame == reference:
            return cloud.xyz, "none: already topocentric at the reference"
        return reference.enu_from_geodetic(*frame.geodetic_from_enu(cloud.xyz)), "from its east-north-up through WGS84"
    full = geo.to_crs(cloud.xyz)  # the coordinates in the file, in the CRS's own units
    if source.kind == "geocoords" and C.horizontal_crs(crs) == C.horizontal_crs(source.crs) and geo.units_m() == (1, 1):
        xyz = full - np.array([source.offset[0], source.offset[1], 0.0])
        return source.to_topocentric(xyz), f"from {crs.name} by the inverse of ODM's map"
    lon, lat, h = C.to_lonlat(crs, full[:, 0], full[:, 1], full[:, 2])
    if not (np.isfinite(lon).all() and np.isfinite(lat).all()):
        raise InputError(f"some of the cloud's points cannot be converted from {crs.name} to WGS84 (is its CRS right?)")
    return reference.enu_from_geodetic(lat, lon, h), f"from {crs.name} through PROJ"


# --- The model ---------------------------------------------------------------------------------------------


def _check_images(shots: dict, cameras: dict, images: Path, where: Path) -> None:
    from PIL import Image, UnidentifiedImageError

    from ..io.images import list_image_files

    if not images.is_dir():
        raise InputError(f"{images}: no such image folder (the survey's photos; give them with --images DIR)")
    names = set(list_image_files(images))
    missing = sorted(name for name in shots if name not in names)
    if missing:
        raise InputError(f"{where}: {len(missing)} of its {len(shots)} shots are not images in {images} (first: "
                         f"{missing[0]}); give the folder of the photos ODM was run on with --images DIR")  # fmt: skip
    for name in sorted(shots):
        w, h = cameras[shots[name]["camera"]][1:3]
        try:
            with Image.open(images / name) as im:
                size = im.size
        except (UnidentifiedImageError, OSError) as exc:
            raise InputError(f"{images / name}: not a readable image ({exc})") from None
        if size != (w, h):
            raise InputError(f"{images / name}: {size[0]}x{size[1]} pixels, while the reconstruction's camera for it "
                             f"is {w}x{h} ({where}); give the photos ODM was run on, at their size")  # fmt: skip


def build_model(rec: dict, where: Path, images: Path, source: SourceFrame):  # noqa: ANN201 (pycolmap)
    """The reconstruction as a pycolmap Reconstruction in the topocentric frame (or its own, without a reference),
    and what import-odm reports of it."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    from ..io.cameras import CAMERA_MODELS

    shots = rec["shots"]
    for name, shot in shots.items():
        if not isinstance(shot, dict) or shot.get("camera") not in rec["cameras"]:
            camera = shot.get("camera") if isinstance(shot, dict) else None
            raise InputError(f"{where}: shot {name!r} uses camera {camera!r}, which 'cameras' does not hold")
    used = sorted({shot["camera"] for shot in shots.values()})
    cameras = {key: colmap_camera(key, rec["cameras"][key], where) for key in used}
    for key, (model, *_) in cameras.items():
        if model not in CAMERA_MODELS:
            kind = rec["cameras"][key].get("projection_type")
            raise InputError(f"{where}: camera {key!r} ({kind}) is COLMAP's {model}, which the engine's projection "
                             f"(io/cameras.py: {', '.join(CAMERA_MODELS)}) does not handle yet")  # fmt: skip
    _check_images(shots, cameras, images, where)

    names = sorted(shots)
    rot = np.stack([Rotation.from_rotvec(_vector(shots[n].get("rotation"), where, f"shot {n!r} rotation")).as_matrix()
                    for n in names])  # fmt: skip
    trans = np.stack([_vector(shots[n].get("translation"), where, f"shot {n!r} translation") for n in names])
    centres = source.to_topocentric(-np.einsum("nji,nj->ni", rot, trans))  # C = -R^T t
    turn = source.turn()
    rot = rot @ turn.T  # x_cam = R (X - C) = R Q^T (Q (X - C)): Q takes the frame's directions to topocentric ones
    trans = -np.einsum("nij,nj->ni", rot, centres)

    model = pycolmap.Reconstruction()
    camera_ids = {key: i for i, key in enumerate(used, start=1)}
    for key, (name, w, h, params) in cameras.items():
        model.add_camera_with_trivial_rig(pycolmap.Camera(model=name, width=w, height=h, params=list(params),
                                                          camera_id=camera_ids[key]))  # fmt: skip
    for image_id, (name, r, t) in enumerate(zip(names, rot, trans, strict=True), start=1):
        image = pycolmap.Image(name=name, camera_id=camera_ids[shots[name]["camera"]], image_id=image_id)
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(r), t))
    points = [p for p in rec.get("points", {}).values() if isinstance(p, dict)]
    if points:
        xyz = source.to_topocentric(np.array([_vector(p.get("coordinates"), where, "a point's coordinates")
                                              for p in points]))  # fmt: skip
        colours = np.array([p.get("color", (0, 0, 0)) for p in points], dtype=np.float64).reshape(-1, 3)
        colours = np.clip(np.nan_to_num(colours), 0, 255).round().astype(np.uint8)
        for p, c in zip(xyz, colours, strict=True):
            model.add_point3D(p, pycolmap.Track(), c)
    info = {
        "cameras": {key: {"projection_type": rec["cameras"][key].get("projection_type", "perspective"),
                          "colmap_model": cameras[key][0], "params": list(cameras[key][3])}
                    for key in used},  # fmt: skip
        "shots": len(names),
        "points": len(points),
        "turn_deg": float(np.degrees(np.arccos(np.clip((np.trace(turn) - 1) / 2, -1.0, 1.0)))),
    }
    return model, info


def _check_cameras_over_cloud(model, xyz: np.ndarray, cloud_path: Path) -> None:  # noqa: ANN001 (pycolmap)
    """A cloud where no camera is (another frame) is refused, also when the model has no points to compare it
    with (the importer's check_cloud_on_model)."""
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    margin = max(float(np.linalg.norm(hi - lo)), 1.0)  # an oblique survey's cameras stand beside the site
    centres = np.array([model.images[i].projection_center() for i in model.reg_image_ids()])[:, :2]
    if not np.all((centres >= lo - margin) & (centres <= hi + margin), axis=1).any():
        raise InputError(f"{cloud_path}: the cloud is not where the cameras are (none of the {len(centres)} cameras "
                         "is over it or near it in plan): it is in another frame than the reconstruction")  # fmt: skip


# --- The import --------------------------------------------------------------------------------------------


def import_odm(
    project_dir: str | os.PathLike[str],
    workdir: str | os.PathLike[str],
    images: str | os.PathLike[str] | None = None,
    cloud: str | os.PathLike[str] | None = None,
    trust_cloud_frame: bool = False,
) -> dict:
    """Import an ODM project into WORKDIR; returns the report written to WORKDIR's reconstruction record."""
    from ..stages.importer import import_reconstruction

    project = OdmProject(Path(project_dir))
    if not project.root.is_dir():
        raise InputError(f"{project.root}: no such OpenDroneMap project folder")
    where = project.reconstruction
    rec, others = read_reconstruction(where)
    images = Path(images) if images is not None else project.images
    cloud_path = Path(cloud) if cloud is not None else project.cloud
    source = source_frame(rec, project)
    model, info = build_model(rec, where, images, source)
    dense, crs = read_cloud(cloud_path)
    if source.kind == "local":
        if dense.geo is not None:
            where_to = crs.name if crs is not None else "a geographic frame"
            raise InputError(f"{where}: the reconstruction has no reference_lla (nor {project.reference_lla}): its "
                             f"frame is not on Earth, while {cloud_path} is in {where_to}; give a cloud in the "
                             "reconstruction's own frame with --cloud")  # fmt: skip
        xyz, how = dense.xyz, "none: both in the reconstruction's own frame"
    else:
        try:
            xyz, how = cloud_to_topocentric(dense, crs, source)
        except InputError as exc:
            raise InputError(f"{cloud_path}: {exc}") from None
    if not trust_cloud_frame:
        _check_cameras_over_cloud(model, xyz, cloud_path)
    warnings: list[str] = []
    if others:
        warnings.append(f"{where}: {len(others)} further partial reconstruction(s) with {sum(others)} shots are left "
                        "out: only the first, largest one is imported")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="debris-twin-odm-") as tmp:
        model_dir = Path(tmp) / "model"
        model_dir.mkdir()
        model.write_binary(str(model_dir))
        given = cloud_path
        if source.kind != "local":
            fields = {c: dense.points[c] for c in ("red", "green", "blue") if dense.has(c)}
            given = Path(tmp) / f"{cloud_path.stem}.ply"
            write_ply(given, PointCloud(make_points(xyz, **fields), source.reference.geo_origin, {}))
        del dense, xyz
        try:
            report = import_reconstruction(model_dir, workdir, cloud=given, trust_cloud_frame=trust_cloud_frame)
        except InputError as exc:
            text = str(exc).replace(str(given), str(cloud_path)).replace(str(model_dir), str(where))
            raise InputError(text) from None
    report["imported"] = {"model": str(where.resolve()), "cloud": str(cloud_path.resolve()),
                          "odm_project": str(project.root.resolve())}  # fmt: skip
    report["odm"] = {"frame": source.describe(), "cloud": how, "images": str(images.resolve()), **info}
    report["warnings"] = warnings + report.get("warnings", [])
    with atomic_write(WorkDir(workdir).reconstruction, "w") as handle:
        json.dump(report, handle, indent=1, default=str)
    return report


def summary(report: dict, workdir: str | os.PathLike[str]) -> list[str]:
    """What `debris-twin import-odm` says of an import (its warnings aside)."""
    from ..stages.importer import summary as import_summary

    odm = report["odm"]
    cams = ", ".join(f"{c['projection_type']} -> {c['colmap_model']}" for c in odm["cameras"].values())
    lines = [f"read {report['imported']['model']}: {odm['shots']} shots, {odm['points']} points, cameras {cams}",
             f"its frame: {odm['frame']}; the cloud's conversion: {odm['cloud']}"]  # fmt: skip
    return lines + import_summary(report, workdir)
