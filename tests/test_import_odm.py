"""import-odm (stages/import_odm.py): an OpenDroneMap project made here from the demo site's true cameras and cloud,
in the two layouts it comes in (ODM's projected reconstruction.json beside reconstruction.topocentric.json, and
OpenSfM's topocentric one alone), goes into a work folder with the cameras and the cloud where the truth has them;
`run` then finds on it what it finds on the same truth brought in by import-reconstruction.

The site: scenes/demo/truth/cameras is the true COLMAP model of scenes/demo/images, and scenes/demo/truth/cloud.ply
(the rendered depth maps back-projected, 56,250 points) is a cloud of that site in the same frame: local
east-north-up at the origin of truth/site.json. scenes/demo_labelled.ply, although it carries the same origin, is
another site (scripts/make_demo_cloud.py): the photos do not see it (test_the_truth_cloud_is_the_photos_site).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from debris_twin.geo import crs as C
from debris_twin.geo.georef import LocalFrame
from debris_twin.io.cameras import read_model
from debris_twin.io.images import decode_rgb
from debris_twin.io.plyio import read_ply

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo"
TRUTH_MODEL = DEMO / "truth" / "cameras"
TRUTH_CLOUD = DEMO / "truth" / "cloud.ply"
LABELS = DEMO / "truth" / "labels"
UTM17N = 32617
OFFSET = (581000.0, 2849500.0)  # coords.txt: ODM's round easting, northing near the site
MM = 1e-3


def _main(argv: list[str]) -> int:
    from debris_twin.cli.main import main

    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def truth():
    views = read_model(TRUTH_MODEL)
    cloud = read_ply(TRUTH_CLOUD)
    site = json.loads((DEMO / "truth" / "site.json").read_text())["geo_origin"]
    frame = LocalFrame(site["lat"], site["lon"], site["alt"])
    assert cloud.geo is not None and (cloud.geo.lat, cloud.geo.lon, cloud.geo.alt) == (frame.lat, frame.lon, frame.alt)
    return views, cloud, frame


def _grey_correlation(views, cloud, every: int = 10) -> list[float]:
    xyz, grey = cloud.xyz, np.mean([cloud.points[c].astype(float) for c in ("red", "green", "blue")], axis=0)
    out = []
    for view in views[::every]:
        photo = decode_rgb(DEMO / "images" / view.name).astype(float).mean(axis=2)
        uv, z = view.project(xyz)
        h, w = photo.shape
        seen = (np.isfinite(uv).all(axis=1) & (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0)
                & (uv[:, 1] < h))  # fmt: skip
        px = uv[seen].astype(int)
        out.append(float(np.corrcoef(photo[px[:, 1], px[:, 0]], grey[seen])[0, 1]))
    return out


def test_the_truth_cloud_is_the_photos_site(truth):
    """The grey levels of truth/cloud.ply's points and of the photos' pixels they project to correlate 0.7-0.87
    (occlusions aside); those of demo_labelled.ply, placed at the same origin, 0.06-0.10: another site."""
    views, cloud, _ = truth
    assert min(_grey_correlation(views, cloud)) > 0.6
    assert max(_grey_correlation(views, read_ply(ROOT / "scenes" / "demo_labelled.ply"))) < 0.2


# --- An ODM project -----------------------------------------------------------------------------------------


def _to_utm(frame: LocalFrame, enu: np.ndarray) -> np.ndarray:
    lat, lon, h = frame.geodetic_from_enu(enu)
    x, y, z = C.from_lonlat(UTM17N, lon, lat, h)
    return np.column_stack([x, y, z])


def _polar(a: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(a)
    return u @ vt


def _shot(R: np.ndarray, centre: np.ndarray) -> dict:
    from scipy.spatial.transform import Rotation

    return {"rotation": list(Rotation.from_matrix(R).as_rotvec()), "translation": list(-R @ centre),
            "camera": "v2 demo 800 600 perspective 0.6667", "orientation": 1, "gps_dop": 5.0}  # fmt: skip


def write_odm_project(root: Path, truth, layout: str = "odm", n_points: int = 3000, cloud_crs: int = UTM17N,
                      shift_cloud: tuple[float, float] = (0.0, 0.0), step: float = 0.001) -> Path:  # fmt: skip
    """An ODM project of the demo site as ODM writes one: images/, opensfm/ and odm_georeferencing/.

    "odm" (ODM 2 and later): reconstruction.json in UTM 17N minus coords.txt's offset, the topocentric one moved
    to reconstruction.topocentric.json, both as OpenSfM's export_geocoords makes them (the affine map of the
    topocentric frame at the reference), and the cloud placed with that map. "opensfm" (older ODM, a bare OpenSfM
    dataset): reconstruction.json topocentric, the reference only in reference_lla.json, and a cloud that some
    other tool put into `cloud_crs` exactly (PROJ). The cloud is a LAZ, LAS 1.2 with GeoTIFF keys (as PDAL
    writes it), at `step` (1 mm) steps in its CRS's units."""
    import laspy

    views, cloud, frame = truth
    (root / "opensfm").mkdir(parents=True)
    (root / "odm_georeferencing").mkdir()
    os.symlink(DEMO / "images", root / "images")
    cam = views[0].camera
    assert cam.model == "PINHOLE" and cam.params == (533.3333333333334, 533.3333333333334, 400.0, 300.0)
    camera = {"projection_type": "perspective", "width": cam.width, "height": cam.height,
              "focal": cam.params[0] / max(cam.width, cam.height), "k1": 0.0, "k2": 0.0}  # fmt: skip
    sample = np.random.default_rng(3).choice(len(cloud), n_points, replace=False) if n_points else []
    colours = np.column_stack([cloud.points[c][sample] for c in ("red", "green", "blue")]) if n_points else []
    reference = {"latitude": frame.lat, "longitude": frame.lon, "altitude": frame.alt}

    def reconstruction(rotation, centre, point) -> list:  # noqa: ANN001
        return [{
            "cameras": {"v2 demo 800 600 perspective 0.6667": camera},
            "shots": {v.name: _shot(rotation(v.R, v.center), centre(v.center)) for v in views},
            "points": {str(i): {"coordinates": list(point(p)), "color": [float(c) for c in colour]}
                       for i, (p, colour) in enumerate(zip(cloud.xyz[sample], colours, strict=True))},
            "reference_lla": reference,
        }]  # fmt: skip

    topocentric = reconstruction(lambda R, c: R, lambda c: c, lambda p: p)
    if layout == "odm":
        # OpenSfM's export_geocoords: x -> A x + b from the images of the unit vectors and of the origin.
        q = _to_utm(frame, np.vstack([np.eye(3), np.zeros(3)]))
        A, b = (q[:3] - q[3]).T, q[3] - [*OFFSET, 0.0]
        placed = cloud.xyz @ A.T + q[3]  # ODM's cloud: made in that frame, then shifted by the offset
        # The shots' rotations R A^-1, kept as the rotations closest to them (an angle-axis vector holds no more).
        projected = reconstruction(lambda R, c: _polar(R @ np.linalg.inv(A)), lambda c: A @ c + b,
                                   lambda p: A @ p + b)  # fmt: skip
        (root / "opensfm" / "reconstruction.topocentric.json").write_text(json.dumps(topocentric))
        (root / "opensfm" / "reconstruction.json").write_text(json.dumps(projected))
        (root / "odm_georeferencing" / "coords.txt").write_text(f"WGS84 UTM 17N\n{OFFSET[0]:.0f} {OFFSET[1]:.0f}\n")
    else:
        for r in topocentric:
            del r["reference_lla"]  # older OpenSfM: the reference only in reference_lla.json
        (root / "opensfm" / "reconstruction.json").write_text(json.dumps(topocentric))
        (root / "opensfm" / "reference_lla.json").write_text(json.dumps(reference))
        lat, lon, h = frame.geodetic_from_enu(cloud.xyz)
        placed = np.column_stack(C.from_lonlat(cloud_crs, lon, lat, h))
    placed += [*shift_cloud, 0.0]
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets, header.scales = np.round(placed.mean(axis=0)), [step, step, step]
    header.add_crs(C.parse_crs(f"EPSG:{cloud_crs}", "test"))
    las = laspy.LasData(header)
    las.x, las.y, las.z = placed[:, 0], placed[:, 1], placed[:, 2]
    for c in ("red", "green", "blue"):
        las[c] = cloud.points[c].astype(np.uint16) * 257
    las.write(str(root / "odm_georeferencing" / "odm_georeferenced_model.laz"))
    return root


@pytest.mark.parametrize(("layout", "cloud_crs"), [("odm", UTM17N), ("opensfm", UTM17N), ("opensfm", 2236)])
def test_import_puts_cameras_and_cloud_where_the_truth_has_them(truth, tmp_path, layout, cloud_crs, capsys):
    """The work folder is topocentric at the reference (the truth's frame here): the cameras come back as
    OpenSfM had them, from ODM's projected file too, and the cloud, from UTM 17N or Florida East in US feet
    (EPSG:2236), onto the truth's points; every photo sees every point at the pixel the truth sees it at."""
    views, cloud, frame = truth
    project = write_odm_project(tmp_path / "project", truth, layout, cloud_crs=cloud_crs)
    work = tmp_path / "work"
    assert _main(["import-odm", project, "-o", work]) == 0
    out = capsys.readouterr().out
    assert "perspective -> SIMPLE_RADIAL" in out and "30 shots, 3000 points" in out
    report = json.loads((work / "reconstruction.json").read_text())
    assert report["georef"]["source"] == "cloud geo origin" and report["unscaled"] is False
    assert report["imported"]["model"] == str((project / "opensfm" / "reconstruction.json").resolve())
    assert report["odm"]["frame"].startswith("WGS 84 / UTM zone 17N minus (581000.000, 2849500.000)" if layout == "odm"
                                             else "topocentric at 25.76170000, -80.19180000, 2.000 m")  # fmt: skip
    assert report["odm"]["cloud"] == ("from WGS 84 / UTM zone 17N by the inverse of ODM's map" if layout == "odm" else
                                      f"from {C.parse_crs(f'EPSG:{cloud_crs}', 'test').name} through PROJ")  # fmt: skip
    # The meridian convergence the projected shots were turned by, turned back: 0.81 deg west of 81 W at 25.8 N.
    assert report["odm"]["turn_deg"] == (pytest.approx(0.35, abs=0.01) if layout == "odm" else 0.0)
    placed = read_ply(work / "dense" / "fused.ply")
    assert (placed.geo.lat, placed.geo.lon, placed.geo.alt) == (frame.lat, frame.lon, frame.alt)
    assert np.abs(placed.xyz - cloud.xyz).max() < 0.6 * MM  # the LAZ's steps of 1 mm (or 1 mft)
    ours = read_model(work / "sparse")
    assert [v.name for v in ours] == [v.name for v in views]
    error = np.linalg.norm(np.array([v.center for v in ours]) - np.array([v.center for v in views]), axis=1).max()
    assert error < 1e-6, error  # the round trip through ODM's map: float rounding only
    sample = cloud.xyz[::20]
    for v, w in zip(views, ours, strict=True):
        (uv_true, z_true), (uv, _) = v.project(sample), w.project(sample)
        seen = (z_true > 0) & np.isfinite(uv_true).all(axis=1)
        assert np.abs(uv[seen] - uv_true[seen]).max() < 1e-4, v.name  # px


def test_a_cloud_without_a_crs_is_in_the_reconstructions_frame(truth, tmp_path):
    """OpenSfM's own dense cloud (merged.ply, topocentric, no origin) beside the topocentric reconstruction:
    placed at the reference, metric, and nothing moves."""
    views, cloud, frame = truth
    project = write_odm_project(tmp_path / "project", truth, "opensfm", n_points=0)
    plain = tmp_path / "merged.ply"
    from debris_twin.io.plyio import PointCloud, make_points, write_ply

    write_ply(plain, PointCloud(make_points(cloud.xyz, **{c: cloud.points[c] for c in ("red", "green", "blue")})))
    work = tmp_path / "work"
    assert _main(["import-odm", project, "--cloud", plain, "-o", work]) == 0
    placed = read_ply(work / "dense" / "fused.ply")
    assert (placed.geo.lat, placed.geo.lon, placed.geo.alt) == (frame.lat, frame.lon, frame.alt)
    assert json.loads((work / "reconstruction.json").read_text())["unscaled"] is False
    assert np.abs(placed.xyz - cloud.xyz).max() < 1e-9
    ours = read_model(work / "sparse")
    assert np.abs(np.array([v.center for v in ours]) - np.array([v.center for v in views])).max() < 1e-9
    # The truth's own cloud, with its origin (the reference): the same.
    assert _main(["import-odm", project, "--cloud", TRUTH_CLOUD, "-o", tmp_path / "work2"]) == 0
    ours = read_model(tmp_path / "work2" / "sparse")
    assert np.abs(np.array([v.center for v in ours]) - np.array([v.center for v in views])).max() < 1e-9


# --- Camera models ------------------------------------------------------------------------------------------


def _opensfm_pixels(camera: dict, xyz: np.ndarray) -> np.ndarray:
    """OpenSfM's projection (its "Geometric models" page) to COLMAP pixels: normalised coordinates times the
    larger side, plus (w - 1) / 2, (h - 1) / 2 (OpenSfM's pixel (0, 0) is the first pixel's centre), plus 0.5."""
    kind, w, h = camera["projection_type"], camera["width"], camera["height"]
    g = camera.get
    x, y, z = xyz.T
    if kind in ("fisheye", "fisheye_opencv"):
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        k = [g("k1", 0.0), g("k2", 0.0), g("k3", 0.0), g("k4", 0.0)]
        d = 1 + k[0] * theta**2 + k[1] * theta**4 + k[2] * theta**6 + k[3] * theta**8
        xn, yn = d * theta * x / r, d * theta * y / r
    else:
        xn, yn = x / z, y / z
        r2 = xn**2 + yn**2
        d = 1 + g("k1", 0.0) * r2 + g("k2", 0.0) * r2**2 + g("k3", 0.0) * r2**3
        p1, p2 = g("p1", 0.0), g("p2", 0.0)
        xn, yn = d * xn + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn**2), d * yn + 2 * p2 * xn * yn + p1 * (r2 + 2 * yn**2)
    fx, fy = (g("focal"), g("focal")) if "focal" in camera else (g("focal_x"), g("focal_y"))
    u, v = fx * xn + g("c_x", 0.0), fy * yn + g("c_y", 0.0)
    side = max(w, h)
    return np.column_stack([u * side + (w - 1) / 2 + 0.5, v * side + (h - 1) / 2 + 0.5])


BROWN = {"focal_x": 0.85, "focal_y": 0.86, "c_x": 0.01, "c_y": -0.02, "k1": -0.05, "k2": 0.01, "p1": 0.001,
         "p2": -0.002}  # fmt: skip
CAMERAS = {  # case: (projection type, its parameters, the COLMAP model expected)
    "perspective": ("perspective", {"focal": 0.85, "k1": -0.05, "k2": 0.01}, "RADIAL"),
    "perspective_k1": ("perspective", {"focal": 0.85, "k1": -0.05}, "SIMPLE_RADIAL"),
    "simple_radial": ("simple_radial", {"focal_x": 0.85, "focal_y": 0.85, "c_x": 0.01, "c_y": -0.02, "k1": -0.05},
                      "SIMPLE_RADIAL"),  # fmt: skip
    "simple_radial_fx_fy": ("simple_radial", {"focal_x": 0.85, "focal_y": 0.86, "k1": -0.05}, "OPENCV"),
    "radial": ("radial", {"focal_x": 0.85, "focal_y": 0.85, "c_x": 0.01, "c_y": -0.02, "k1": -0.05, "k2": 0.01},
               "RADIAL"),  # fmt: skip
    "radial_fx_fy": ("radial", {"focal_x": 0.85, "focal_y": 0.86, "c_x": 0.01, "k1": -0.05, "k2": 0.01}, "OPENCV"),
    "brown": ("brown", {**BROWN, "k3": 0.0}, "OPENCV"),
    "brown_k3": ("brown", {**BROWN, "k3": 0.003}, "FULL_OPENCV"),
    "fisheye": ("fisheye", {"focal": 0.5, "k1": -0.02, "k2": 0.003}, "OPENCV_FISHEYE"),
    "fisheye_opencv": ("fisheye_opencv", {"focal_x": 0.5, "focal_y": 0.51, "c_x": 0.01, "c_y": -0.02, "k1": -0.02,
                                          "k2": 0.003, "k3": -0.001, "k4": 0.0002}, "OPENCV_FISHEYE"),  # fmt: skip
}


@pytest.mark.parametrize("case", sorted(CAMERAS))
def test_each_opensfm_camera_is_the_colmap_camera_that_projects_the_same(case):
    """pycolmap's projection through the mapped camera equals OpenSfM's own (written out from its docs) to a
    micro-pixel, principal point offsets and the half-pixel difference of the two pixel conventions included."""
    import pycolmap

    from debris_twin.stages.import_odm import colmap_camera

    kind, params, expected = CAMERAS[case]
    camera = {"projection_type": kind, "width": 4000, "height": 3000, **params}
    model, w, h, colmap = colmap_camera("c", camera, Path("reconstruction.json"))
    assert (model, w, h) == (expected, 4000, 3000)
    xyz = np.random.default_rng(0).uniform([-0.6, -0.45, 1.0], [0.6, 0.45, 1.0], (500, 3))
    ours = pycolmap.Camera(model=model, width=w, height=h, params=list(colmap)).img_from_cam(xyz)
    assert np.abs(ours - _opensfm_pixels(camera, xyz)).max() < 1e-6


# --- Bad input ----------------------------------------------------------------------------------------------


def _refused(capsys, argv: list, *words: str) -> str:
    capsys.readouterr()
    assert _main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for word in words:
        assert word in err, err
    return err


def test_bad_projects_are_refused_in_one_line_naming_the_file(truth, tmp_path, capsys):
    work = tmp_path / "work"
    project = write_odm_project(tmp_path / "p", truth, "odm", n_points=0)
    recon = project / "opensfm" / "reconstruction.json"
    saved = recon.read_text()

    (project / "opensfm" / "reconstruction.json").unlink()
    _refused(capsys, ["import-odm", project, "-o", work], f"{recon}: no such file")
    recon.write_text("[{]")
    _refused(capsys, ["import-odm", project, "-o", work], f"{recon}: unreadable OpenSfM reconstruction")
    for kind in ("spherical", "fisheye62", "dual"):
        data = json.loads(saved)
        data[0]["cameras"]["v2 demo 800 600 perspective 0.6667"]["projection_type"] = kind
        recon.write_text(json.dumps(data))
        _refused(capsys, ["import-odm", project, "-o", work], f"{recon}: camera ",
                 f"projection type '{kind}', which has no COLMAP")  # fmt: skip
    data = json.loads(saved)
    data[0]["cameras"]["v2 demo 800 600 perspective 0.6667"]["projection_type"] = "fisheye"
    recon.write_text(json.dumps(data))
    _refused(capsys, ["import-odm", project, "-o", work], f"{recon}: camera ", "OPENCV_FISHEYE", "io/cameras.py")
    recon.write_text(saved)

    few = tmp_path / "few"
    few.mkdir()
    for name in sorted(os.listdir(DEMO / "images"))[:10]:
        shutil.copy(DEMO / "images" / name, few / name)
    _refused(capsys, ["import-odm", project, "--images", few, "-o", work],
             f"{recon}: 20 of its 30 shots are not images in {few}")  # fmt: skip
    _refused(capsys, ["import-odm", project, "--images", tmp_path / "none", "-o", work],
             f"{tmp_path / 'none'}: no such image folder")  # fmt: skip
    laz = project / "odm_georeferencing" / "odm_georeferenced_model.laz"
    moved = laz.with_name("elsewhere.laz")
    laz.rename(moved)
    _refused(capsys, ["import-odm", project, "-o", work], f"{laz}: no such file")
    moved.rename(laz)
    coords = project / "odm_georeferencing" / "coords.txt"
    coords.unlink()  # reconstruction.topocentric.json says reconstruction.json is projected: by what, it tells
    _refused(capsys, ["import-odm", project, "-o", work], f"{coords}: no such file", "reconstruction.topocentric.json")
    assert not work.exists()


def test_a_cloud_in_another_frame_is_refused(truth, tmp_path, capsys):
    """The LAZ 30 m east of where the cameras are (with the reconstruction's points: the importer's check), and
    300 m east without them (the cameras over no part of it)."""
    work = tmp_path / "work"
    project = write_odm_project(tmp_path / "p", truth, "odm", shift_cloud=(30.0, 0.0))
    laz = project / "odm_georeferencing" / "odm_georeferenced_model.laz"
    _refused(capsys, ["import-odm", project, "-o", work], f"{laz}: the cloud is not")
    far = write_odm_project(tmp_path / "far", truth, "opensfm", n_points=0, shift_cloud=(300.0, 0.0))
    laz = far / "odm_georeferencing" / "odm_georeferenced_model.laz"
    _refused(capsys, ["import-odm", far, "-o", work], f"{laz}: the cloud is not where the cameras are")
    assert not work.exists()


# --- The chain on it ----------------------------------------------------------------------------------------


def _objects(work: Path, frame: LocalFrame) -> list[dict]:
    with open(work / "debris.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        row["enu"] = frame.enu_from_geodetic(np.array([float(row["latitude"])]), np.array([float(row["longitude"])]),
                                             np.array([0.0]))[0, :2]  # fmt: skip
    return rows


@pytest.fixture(scope="module")
def two_runs(truth, tmp_path_factory):
    """`run` on the demo's photos with the truth labels, in a work folder filled by import-odm (the ODM layout)
    and in one filled by import-reconstruction from the truth model and cloud.

    The LAZ holds the points at 1 um steps: at ODM's 1 mm, the half millimetre they move changes which of 30
    views see 200 of the 56,250 points (project's z-buffer), and measure then finds one of the eleven objects
    with 29 points instead of 47; the chain's sensitivity to the cloud, not to the import."""
    tmp = tmp_path_factory.mktemp("chain")
    project = write_odm_project(tmp / "project", truth, "odm", step=1e-6)
    odm, colmap = tmp / "odm", tmp / "colmap"
    assert _main(["import-odm", project, "-o", odm]) == 0
    assert _main(["import-reconstruction", TRUTH_MODEL, "--cloud", TRUTH_CLOUD, "-o", colmap]) == 0
    for work in (odm, colmap):
        assert _main(["run", DEMO / "images", "-o", work, "--truth-labels", LABELS, "--no-render"]) == 0
    return odm, colmap


def test_run_on_the_odm_import_finds_what_it_finds_on_the_colmap_import(truth, two_runs):
    _, _, frame = truth
    odm, colmap = two_runs
    state = json.loads((odm / "run.json").read_text())
    assert state["stages"]["reconstruct"]["imported"]
    ours, theirs = _objects(odm, frame), _objects(colmap, frame)
    assert len(ours) == len(theirs) >= 5
    for row in theirs:
        match = min(ours, key=lambda r: np.linalg.norm(r["enu"] - row["enu"]))
        assert np.linalg.norm(match["enu"] - row["enu"]) < 0.05, (row["id"], match["id"])
        assert (match["class"], match["labelled_as"]) == (row["class"], row["labelled_as"])
        a, b = float(match["volume_m3"]), float(row["volume_m3"])
        assert abs(a - b) <= 0.01 * b, (row["labelled_as"], a, b)
