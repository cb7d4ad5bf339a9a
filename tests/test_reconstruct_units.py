"""Pieces of the reconstruction with exact answers: geodesy, robust similarity, sidecar files,
COLMAP array files, and the plane-sweep stereo on a rendered scene with known depth."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import ExifTags, Image

from debris_twin.errors import InputError
from debris_twin.geo.georef import (
    WGS84_A,
    WGS84_E2,
    LocalFrame,
    Similarity,
    ecef_from_geodetic,
    geodetic_from_ecef,
    geodetic_from_utm,
    parse_crs,
    ransac_similarity,
    read_gcp_file,
    read_geo_txt,
    scale_sigma,
    triangulate_rays,
    umeyama,
    utm_from_geodetic,
)
from debris_twin.io.cameras import look_at
from debris_twin.io.images import ImageInfo, read_image_info
from debris_twin.stages.dense import choose_dense_size
from debris_twin.stages.mvs import DenseView, MvsOptions, read_colmap_array, sweep_view, write_colmap_array
from debris_twin.stages.mvs_geometry import consistency_filter, normals_from_depth
from debris_twin.stages.project import read_depth_map
from debris_twin.stages.reconstruct import ReconstructOptions
from debris_twin.stages.sfm import focal_prior

# --- Geodesy ---------------------------------------------------------------------------------------


def test_ecef_round_trip_and_known_values():
    lat = np.array([0.0, 45.0, -33.9, 89.99, 46.84])
    lon = np.array([0.0, 90.0, 18.4, -120.0, -91.99])
    h = np.array([0.0, 1000.0, -20.0, 5.0, 198.3])
    xyz = ecef_from_geodetic(lat, lon, h)
    assert xyz[0] == pytest.approx([WGS84_A, 0, 0])
    assert xyz[1][0] == pytest.approx(0, abs=1e-6)
    la, lo, hh = geodetic_from_ecef(xyz)
    assert np.allclose(la, lat, atol=1e-10) and np.allclose(lo, lon, atol=1e-10) and np.allclose(hh, h, atol=1e-5)


def test_enu_frame():
    frame = LocalFrame(46.84, -91.99, 190.0)
    # 1/1000 degree north is about 111 m; the tangent plane falls below the ellipsoid as r^2 / 2R.
    enu = frame.enu_from_geodetic(np.array([46.841]), np.array([-91.99]), np.array([190.0]))[0]
    assert enu[0] == pytest.approx(0, abs=1e-6) and enu[1] == pytest.approx(111.16, abs=0.05)
    assert enu[2] == pytest.approx(-enu[1] ** 2 / (2 * 6.37e6), rel=0.01)
    pts = np.random.default_rng(0).uniform(-500, 500, (100, 3))
    back = frame.enu_from_geodetic(*frame.geodetic_from_enu(pts))
    assert np.allclose(back, pts, atol=1e-6)


def test_utm_against_meridian_arc_and_round_trip():
    from scipy.integrate import quad

    # On the central meridian, northing is k0 times the meridian arc, integrated here independently.
    for lat in (10.0, 46.84, 70.0):
        arc = quad(lambda p: WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * np.sin(p) ** 2) ** 1.5, 0, np.radians(lat))[0]
        e, n = utm_from_geodetic(np.array([lat]), np.array([-93.0]), 15, False)
        assert e[0] == pytest.approx(500000.0, abs=1e-6)
        assert n[0] == pytest.approx(0.9996 * arc, abs=1e-3)
    # Grid convergence at Brighton Beach: about (lon - lon0) sin(lat) = 0.733 deg.
    e0, n0 = utm_from_geodetic(np.array([46.8426]), np.array([-91.9946]), 15, False)
    e1, n1 = utm_from_geodetic(np.array([46.8436]), np.array([-91.9946]), 15, False)
    assert np.degrees(np.arctan2(e1 - e0, n1 - n0))[0] == pytest.approx(-0.7334, abs=1e-3)
    rng = np.random.default_rng(1)
    lat, lon = rng.uniform(-80, 84, 500), rng.uniform(-96, -90, 500)
    south = lat < 0
    for s in (False, True):
        e, n = utm_from_geodetic(lat[south == s], lon[south == s], 15, s)
        la, lo = geodetic_from_utm(e, n, 15, s)
        assert np.allclose(la, lat[south == s], atol=1e-9) and np.allclose(lo, lon[south == s], atol=1e-9)


# --- Similarity ------------------------------------------------------------------------------------


def _random_similarity(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return Similarity(float(rng.uniform(0.1, 10)), q, rng.normal(size=3) * 100)


def test_ransac_similarity_ignores_bad_gps():
    rng = np.random.default_rng(2)
    truth = _random_similarity(rng)
    src = rng.uniform(-5, 5, (25, 3))
    dst = truth.apply(src) + rng.normal(scale=0.05, size=(25, 3))
    bad = [3, 7, 11, 19]
    dst[bad] += np.array([30.0, -20.0, 10.0])
    sim, mask = ransac_similarity(src, dst, threshold=1.0)
    assert not mask[bad].any() and mask.sum() == 21
    assert sim.scale == pytest.approx(truth.scale, rel=0.01)
    assert np.allclose(sim.R, truth.R, atol=0.01)
    with pytest.raises(InputError, match="collinear"):
        line = np.outer(np.arange(6.0), [1.0, 2.0, 0.5])
        ransac_similarity(line, line * 2, threshold=1.0)


def test_scale_sigma_predicts_the_spread_of_fitted_scales():
    # A survey's GPS: 30 camera positions over a 30 x 20 m block, 0.5 m of noise per axis.
    rng = np.random.default_rng(5)
    truth = _random_similarity(rng)
    src = np.column_stack([rng.uniform(-15, 15, 30), rng.uniform(-10, 10, 30), rng.uniform(-1, 1, 30)]) / truth.scale
    fitted, predicted = [], []
    for _ in range(400):
        dst = truth.apply(src) + rng.normal(scale=0.5, size=src.shape)
        sim = umeyama(src, dst)
        fitted.append(sim.scale / truth.scale)
        predicted.append(scale_sigma(dst, np.linalg.norm(sim.apply(src) - dst, axis=1)))
    spread = np.std(fitted)
    assert 0.006 < spread < 0.012  # about 0.5 m / sqrt(30 * 108 m^2): the bound the README quotes for the demo
    assert np.median(predicted) == pytest.approx(spread, rel=0.15)
    assert scale_sigma(src[:2], np.zeros(2)) is None  # 6 coordinates cannot fix 7 parameters


def test_triangulate_rays():
    point = np.array([3.0, -2.0, 1.0])
    centers = np.array([[0, 0, 40.0], [10, 0, 40], [0, 10, 41]])
    point_est, angle = triangulate_rays(centers, point - centers)
    assert np.allclose(point_est, point) and angle > 10


# --- Sidecar files ---------------------------------------------------------------------------------


def test_crs_lines():
    assert parse_crs("EPSG:4326", "f").epsg == 4326
    assert parse_crs("epsg:32615", "f").utm == (15, False)
    assert parse_crs("WGS84 UTM 33S", "f").epsg == 32733
    assert parse_crs("+proj=utm +zone=15 +datum=WGS84 +units=m +no_defs", "f").epsg == 32615
    with pytest.raises(InputError, match="first line must name the CRS"):
        parse_crs("DJI_0001.JPG 1 2 3", "geo.txt")


def test_geo_txt(tmp_path):
    p = tmp_path / "geo.txt"
    p.write_text("EPSG:4326\n# comment\nDJI_0018.JPG -91.9945599 46.8426071 198.309 0 0 0 2 3\nb.jpg -91.99 46.84\n")
    geo = read_geo_txt(p)
    assert geo["DJI_0018.JPG"].lat == pytest.approx(46.8426071) and geo["DJI_0018.JPG"].alt == 198.309
    assert geo["b.jpg"].alt is None
    e, n = utm_from_geodetic(np.array([46.8426071]), np.array([-91.9945599]), 15, False)
    p.write_text(f"WGS84 UTM 15N\nDJI_0018.JPG {e[0]} {n[0]} 198.3\n")
    assert read_geo_txt(p)["DJI_0018.JPG"].lon == pytest.approx(-91.9945599, abs=1e-9)
    p.write_text("EPSG:4326\nx.jpg 46.84 -91.99 100\nbad.jpg 400 10 1\n")
    with pytest.raises(InputError, match="out of range"):
        read_geo_txt(p)


def test_gcp_file(tmp_path):
    p = tmp_path / "gcp_list.txt"
    p.write_text("EPSG:32615\n576700 5188150 158.2 812.5 431 DJI_0020.JPG gcp1\n576700 5188150 158.2 300 200 b.JPG\n")
    obs = read_gcp_file(p)
    assert [o.image for o in obs] == ["DJI_0020.JPG", "b.JPG"]
    assert obs[0].name == "gcp1" and obs[1].name == "576700,5188150,158.2"
    assert obs[0].x == 812.5 and obs[0].alt == 158.2 and obs[0].lat == pytest.approx(46.842, abs=0.001)


# --- Images ----------------------------------------------------------------------------------------


def _jpeg_with_gps(path, lat_ref="S", lon_ref="E", alt_ref=1, orientation=1):
    exif = Image.Exif()
    exif[274] = orientation
    gps = exif.get_ifd(ExifTags.IFD.GPSInfo)
    gps.update({1: lat_ref, 2: (33.0, 54.0, 36.0), 3: lon_ref, 4: (18.0, 25.0, 12.0), 5: alt_ref, 6: 12.5})
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(path, exif=exif)


def test_exif_gps_signs(tmp_path):
    _jpeg_with_gps(tmp_path / "a.jpg")
    info = read_image_info(tmp_path / "a.jpg", "a.jpg")
    assert info.lat == pytest.approx(-33.91) and info.lon == pytest.approx(18.42) and info.alt == -12.5
    _jpeg_with_gps(tmp_path / "b.jpg", orientation=6)
    with pytest.raises(ValueError, match="orientation 6"):
        read_image_info(tmp_path / "b.jpg", "b.jpg")


def _info(name, f35):
    return ImageInfo(name, 1600, 900, "DJI", "FC300S", 3.61, f35, None, None, None, "x")


def test_focal_prior_and_dense_size():
    assert focal_prior([_info("a", 20.0), _info("b", 20.0)]) == pytest.approx(888.889)
    assert focal_prior([_info("a", 20.0), _info("b", None)]) is None
    opts = ReconstructOptions()
    # 4 cm per pixel at full size against a 2.5 cm aim: full size, never larger.
    assert choose_dense_size(opts, {"per_pixel": 0.04, "image_size": 1600}, False) == 1600
    assert choose_dense_size(opts, {"per_pixel": 0.0125, "image_size": 4000}, False) == 2000
    assert choose_dense_size(opts, {"per_pixel": 1.0, "image_size": 4000}, True) == 1600
    assert choose_dense_size(ReconstructOptions(dense_size=640), {"per_pixel": 0.01, "image_size": 1600}, False) == 640


# --- COLMAP arrays ---------------------------------------------------------------------------------


def test_colmap_array_round_trip(tmp_path):
    depth = np.random.default_rng(0).random((7, 5)).astype(np.float32)
    write_colmap_array(tmp_path / "a.geometric.bin", depth)
    assert (tmp_path / "a.geometric.bin").read_bytes().startswith(b"5&7&1&")
    assert np.array_equal(read_colmap_array(tmp_path / "a.geometric.bin"), depth)
    assert np.array_equal(read_depth_map(tmp_path / "a.geometric.bin"), depth)  # what project reads
    normals = np.random.default_rng(1).random((7, 5, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", normals)
    raw = np.fromfile(tmp_path / "n.bin", dtype="<f4", offset=len(b"5&7&3&"))
    assert np.array_equal(raw[:35].reshape(7, 5), normals[:, :, 0])  # one plane per channel, as COLMAP
    assert np.array_equal(read_colmap_array(tmp_path / "n.bin"), normals)


# --- Plane sweep on a rendered scene ---------------------------------------------------------------

W, H, F = 320, 240, 300.0
SLOPE = 0.1  # ground z = SLOPE * x: 5.7 degrees, not parallel to any image plane
BOX = (-3.0, 3.0, -2.0, 2.0, 2.0)  # x0, x1, y0, y1, height above the ground


def _surface_hit(center, rays):
    """Depth along each ray (world directions, z = 1 in camera) to the ground or the top of the box."""
    def plane_t(offset):
        # points c + t d with z = SLOPE x + offset
        denom = rays[:, 2] - SLOPE * rays[:, 0]
        return (SLOPE * center[0] + offset - center[2]) / denom

    t = plane_t(0.0)
    tb = plane_t(BOX[4])
    xb = center[0] + tb * rays[:, 0]
    yb = center[1] + tb * rays[:, 1]
    on_box = (xb > BOX[0]) & (xb < BOX[1]) & (yb > BOX[2]) & (yb < BOX[3]) & (tb > 0)
    return np.where(on_box, tb, t)


def _render(view, texture, extent):
    import cv2

    cols, rows = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(W * H)], 1)
    rays_cam = pix @ np.linalg.inv(view.K).T
    rays = rays_cam @ view.R  # world directions with camera z = 1
    t = _surface_hit(view.center, rays)
    pts = view.center + t[:, None] * rays
    n = texture.shape[0]
    u = ((pts[:, 0] + extent) / (2 * extent) * n - 0.5).astype(np.float32).reshape(H, W)
    v = ((pts[:, 1] + extent) / (2 * extent) * n - 0.5).astype(np.float32).reshape(H, W)
    img = cv2.remap(texture, u, v, cv2.INTER_LINEAR)
    return img, t.reshape(H, W)  # t is the depth: rays have z = 1 in the camera


@pytest.fixture(scope="module")
def scene():
    import cv2

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.random((1024, 1024)).astype(np.float32), (0, 0), 1.2)
    texture = (texture - texture.min()) / np.ptp(texture)
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])
    views, images, depths = [], [], []
    for cx, cy in [(0, 0), (5, 0), (-5, 0), (0, 5), (0, -5)]:
        center = np.array([cx, cy, 25.0])
        R, t = look_at(center, center - np.array([0, 0, 1.0]), up=(0, 1, 0))
        v = DenseView(f"{cx}_{cy}.png", K, R, t, W, H, 12.0, 45.0)
        img, depth = _render(v, texture, 40.0)
        views.append(v)
        images.append(img)
        depths.append(depth)
    views[0].sources = [1, 2, 3, 4]
    for i in range(1, 5):
        views[i].sources = [0] + [j for j in range(1, 5) if j != i][:3]
    return views, images, depths


def test_plane_sweep_recovers_depth(scene):
    views, images, depths = scene
    ref = views[0]
    depth, score = sweep_view(ref, [views[j] for j in ref.sources], images[0], [images[j] for j in ref.sources],
                              MvsOptions())  # fmt: skip
    truth = depths[0]
    ok = depth > 0
    assert ok.mean() > 0.8
    rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
    assert np.median(rel) < 0.002, np.median(rel)  # under 5 cm at 25 m
    assert np.quantile(rel, 0.9) < 0.01
    # The box top, 2 m above the ground, is found too (not smoothed into the ground).
    top = np.abs(truth - _surface_hit(ref.center, np.array([[0.0, 0.0, -1.0]]))[0]) < 0.1
    top_depth = np.median(depth[ok & top])
    assert top_depth == pytest.approx(23.0, abs=0.1)
    assert score[ok].mean() > 0.7


def test_depth_edges_stay_where_the_box_ends(scene):
    views, images, depths = scene
    ref, truth = views[0], depths[0]

    def wrong_surface(options):
        depth, _ = sweep_view(ref, [views[j] for j in ref.sources], images[0], [images[j] for j in ref.sources],
                              options)  # fmt: skip
        # A metre off at 25 m is the other surface: the box top's depth spread over the ground or back.
        return int(np.count_nonzero((depth > 0) & (np.abs(depth - truth) > 1.0)))

    # Seen 247 pixels without the neighbours' depths among the hypotheses, 196 with them.
    assert wrong_surface(MvsOptions()) < 0.85 * wrong_surface(MvsOptions(propagate_radius=0))


def test_consistency_and_normals(scene):
    views, images, depths = scene
    photometric = {}
    for i, v in enumerate(views):
        photometric[i], _ = sweep_view(v, [views[j] for j in v.sources], images[i], [images[j] for j in v.sources],
                                       MvsOptions())  # fmt: skip
    noisy = photometric[0].copy()
    noisy[100:120, 100:140] *= 1.1  # a mismatched patch no other view supports
    photometric[0] = noisy
    geometric = consistency_filter(0, views, photometric, MvsOptions(min_consistent=2))
    assert (geometric[100:120, 100:140] == 0).all()
    assert (geometric > 0).mean() > 0.6
    normals = normals_from_depth(geometric, views[0].K)
    n = normals[geometric > 0]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
    # Camera frame: x right = east, y down = south, z forward = down; the ground normal is
    # (-SLOPE, 0, 1) in the world, so (-SLOPE, 0, -1) in the camera, normalised.
    expect = np.array([-SLOPE, 0.0, -1.0]) / np.hypot(SLOPE, 1)
    angle = np.degrees(np.arccos(np.clip(n @ expect, -1, 1)))
    assert np.median(angle) < 3, np.median(angle)


def _workspace(root, views, images):
    import cv2

    (root / "images").mkdir(parents=True)
    for sub in ("depth_maps", "normal_maps"):
        (root / "stereo" / sub).mkdir(parents=True)
    for v, img in zip(views, images, strict=True):
        cv2.imwrite(str(root / "images" / v.name), np.round(img * 255).astype(np.uint8))
    return root


def _maps(root):
    return {str(f.relative_to(root)): f.read_bytes() for f in sorted((root / "stereo").rglob("*.bin"))}


def test_stereo_processes_give_the_same_maps_and_resume(scene, tmp_path, monkeypatch):
    import debris_twin.stages.mvs as mvs

    views, images, _ = scene
    # The workspace's views come from its sparse model in the parent process; the workers get them
    # from it, so replacing the loader is enough to run the real driver on the rendered scene.
    monkeypatch.setattr(mvs, "load_views", lambda *_: views)
    one = _workspace(tmp_path / "one", views, images)
    two = _workspace(tmp_path / "two", views, images)
    stats_one = mvs.run_mvs(one, MvsOptions(), workers=1)
    stats_two = mvs.run_mvs(two, MvsOptions(), workers=2)
    assert stats_one == stats_two and list(stats_two) == [v.name for v in views]
    assert min(s["geometric_valid"] for s in stats_two.values()) > 0.5
    maps = _maps(one)
    assert len(maps) == 3 * len(views) and maps == _maps(two)
    # Resume: a truncated photometric map is computed again, a whole one is kept as it is.
    broken = mvs.depth_map_path(two, views[0].name, "photometric")
    broken.write_bytes(broken.read_bytes()[:100])
    kept = mvs.depth_map_path(two, views[1].name, "photometric")
    kept.write_bytes(kept.read_bytes()[:-4] + np.float32(7.0).tobytes())  # whole, but not what stereo writes
    mvs.run_mvs(two, MvsOptions(), workers=2)
    again = _maps(two)
    assert again[str(broken.relative_to(two))] == maps[str(broken.relative_to(two))]
    assert again[str(kept.relative_to(two))][-4:] == np.float32(7.0).tobytes()


def test_negative_worker_count_is_refused():
    with pytest.raises(InputError, match="workers must be 0"):
        ReconstructOptions(workers=-1).validate()
    ReconstructOptions(workers=0).validate()


@pytest.mark.parametrize("options, message", [
    ({"max_features": 0}, "max features must be at least 100 per image, got 0"),  # pycolmap's own check failed
    ({"target_grid": -0.05}, "target grid must be a positive number of metres"),  # taken without a word
    ({"target_grid": float("nan")}, "target grid must be a positive number of metres"),
])  # fmt: skip
def test_options_pycolmap_or_the_dense_size_cannot_use_are_refused(options, message):
    with pytest.raises(InputError, match=message):
        ReconstructOptions(**options).validate()


def test_a_stage_run_again_makes_the_later_stages_run_again(tmp_path):
    from debris_twin.stages.reconstruct import Stages

    runs: list[str] = []
    out = tmp_path / "out.txt"

    def chain() -> dict:
        stages = Stages(tmp_path, {"stages": {}}, lambda: None)
        k_a, _ = stages.run("a", {"input": 1}, [out], lambda: (runs.append("a"), out.write_text("a"), {})[-1])
        stages.run("b", {"up": k_a}, [], lambda: (runs.append("b"), {})[-1])
        return stages.report["stages"]

    chain()
    assert runs == ["a", "b"]
    assert all(s["skipped"] for s in chain().values()) and runs == ["a", "b"]
    out.unlink()  # a's output gone: a runs again, with the same inputs, and b must follow
    report = chain()
    assert runs == ["a", "b", "a", "b"] and not report["b"]["skipped"]
    # A stamp from before run ids still resumes.
    stamp = tmp_path / ".stages" / "a.json"
    import json

    data = json.loads(stamp.read_text())
    del data["run"]
    stamp.write_text(json.dumps(data))
    chain()  # b's key changes once, to the one an old work folder would have had
    assert runs[-1] == "b"
    chain()
    assert runs == ["a", "b", "a", "b", "b"]


def _textured_ground(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Grey levels of a ground with patches a metre or so across, as gravel, soil and grass give."""
    x, y = xy[:, 0], xy[:, 1]
    pattern = np.sin(x * 2.1) + np.sin(y * 1.7 + 0.5 * x) + np.sin(x * 5.3 - y * 4.1)
    return np.clip(128 + 35 * pattern + rng.normal(0, 6, len(xy)), 0, 255)


@pytest.mark.parametrize("move, refused", [
    ("none", None),
    ("up 1 m", "sparse points lie a median"),  # off the surface: the distances show it
    ("east 0.4 m", "colours of the model's points"),  # along a flat ground: only the colours show it
    ("turned 4 deg", "colours of the model's points"),
    ("scaled 1.06", "colours of the model's points"),
    ("cropped to 8 x 8 m", None),  # a cloud of the jobsite only is in the model's frame all the same
    ("1 km east", "the cloud is not where the model is: 0 of the model's 3000 points"),
])  # fmt: skip
def test_an_imported_cloud_must_lie_on_the_model(move, refused):
    from pathlib import Path

    import pycolmap

    from debris_twin.stages.importer import check_cloud_on_model

    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.arange(-15, 15, 0.03), np.arange(-12, 12, 0.03))
    dense = np.column_stack([gx.ravel(), gy.ravel(), 0.05 * gx.ravel()])  # a gentle slope
    grey = _textured_ground(dense[:, :2], rng)
    rec = pycolmap.Reconstruction()
    for xy in rng.uniform([-14, -11], [14, 11], (3000, 2)):
        g = _textured_ground(xy[None], rng)[0]
        rec.add_point3D(np.array([xy[0], xy[1], 0.05 * xy[0]]), pycolmap.Track(), np.full(3, g, np.uint8))
    c = dense.mean(axis=0)
    a = np.radians(4)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = {"none": dense, "up 1 m": dense + [0, 0, 1.0], "east 0.4 m": dense + [0.4, 0, 0],
             "turned 4 deg": (dense - c) @ turn.T + c, "scaled 1.06": (dense - c) * 1.06 + c,
             "cropped to 8 x 8 m": dense, "1 km east": dense + [1000, 0, 0]}[move]  # fmt: skip
    if move.startswith("cropped"):
        keep = (np.abs(dense[:, 0]) < 4) & (np.abs(dense[:, 1]) < 4)
        moved, grey = dense[keep], grey[keep]
    if refused is None:
        check_cloud_on_model(rec, moved, Path("cloud.laz"), grey)
        check_cloud_on_model(rec, moved, Path("cloud.laz"), None)  # no colour: the distances alone
    else:
        with pytest.raises(InputError, match=rf"cloud.laz: .*{refused}"):
            check_cloud_on_model(rec, moved, Path("cloud.laz"), grey)


def test_depth_maps_move_into_a_new_frame_and_only_those_of_this_stereo_run(tmp_path):
    from debris_twin.pipeline.workdir import DenseWorkspace
    from debris_twin.stages.dense import read_frame as _read_frame
    from debris_twin.stages.dense import reframe_stereo as _reframe_stereo
    from debris_twin.stages.dense import write_frame as _write_frame

    FRAME_FILE = DenseWorkspace.FRAME

    stereo = tmp_path / "stereo"
    (stereo / "depth_maps").mkdir(parents=True)
    (stereo / "normal_maps").mkdir()
    rng = np.random.default_rng(3)
    depth = np.where(rng.random((6, 8)) < 0.8, rng.uniform(10, 30, (6, 8)), 0).astype(np.float32)
    normals = rng.normal(size=(6, 8, 3)).astype(np.float32)
    write_colmap_array(stereo / "depth_maps" / "a.jpg.photometric.bin", depth)
    write_colmap_array(stereo / "depth_maps" / "a.jpg.geometric.bin", depth)
    write_colmap_array(stereo / "normal_maps" / "a.jpg.geometric.bin", normals)
    (stereo / ".stereo_key").write_text("run-1")
    old = Similarity(2.5, np.eye(3), np.array([1.0, 2.0, 3.0]))
    angle = 0.4
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    new = Similarity(2.5 * 0.98, rot, np.array([-4.0, 0.5, 7.0]))
    _write_frame(stereo, old)
    # Maps of another stereo run are left alone (that run clears them).
    _reframe_stereo(stereo, "run-2", new)
    assert _read_frame(stereo).close_to(old)
    assert np.array_equal(read_colmap_array(stereo / "depth_maps" / "a.jpg.geometric.bin"), depth)
    _reframe_stereo(stereo, "run-1", new)
    assert _read_frame(stereo).close_to(new) and not _read_frame(stereo).close_to(old)
    for kind in ("photometric", "geometric"):
        moved = read_colmap_array(stereo / "depth_maps" / f"a.jpg.{kind}.bin")
        assert np.array_equal(moved > 0, depth > 0)
        np.testing.assert_allclose(moved, depth * np.float32(0.98), rtol=1e-6)
    assert np.array_equal(read_colmap_array(stereo / "normal_maps" / "a.jpg.geometric.bin"), normals)
    assert (stereo / ".stereo_key").read_text() == "run-1"
    assert not any(p.name.endswith(".reframe") for p in tmp_path.iterdir())
    # Moving again into the same frame changes nothing; so does a frame file that cannot be read.
    before = (stereo / "depth_maps" / "a.jpg.geometric.bin").read_bytes()
    _reframe_stereo(stereo, "run-1", new)
    (stereo / FRAME_FILE).write_text("{")
    _reframe_stereo(stereo, "run-1", old)
    assert (stereo / "depth_maps" / "a.jpg.geometric.bin").read_bytes() == before


def test_similarity_inverse_and_json_round_trip():
    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    sim = Similarity(1.7, q * np.sign(np.linalg.det(q)), rng.normal(size=3) * 100)
    x = rng.normal(size=(10, 3)) * 50
    np.testing.assert_allclose(sim.inverse().apply(sim.apply(x)), x, atol=1e-9)
    np.testing.assert_allclose(sim.then(sim.inverse()).apply(x), x, atol=1e-9)
    import json

    back = Similarity.from_dict(json.loads(json.dumps(sim.to_dict())))
    assert back.close_to(sim) and not back.close_to(Similarity(1.7 * (1 + 1e-9), back.R, back.t))


@pytest.mark.parametrize(("size", "earlier", "mapping", "dense_size", "expected"), [
    (1586, {"dense_size": 1600, "mapping": "m1"}, "m1", None, 1600),  # same model, GSD moved 0.9 %: kept
    (1480, {"dense_size": 1600, "mapping": "m1"}, "m1", None, 1480),  # 8 % away: the new size
    (1586, {"dense_size": 1600, "mapping": "m0"}, "m1", None, 1586),  # another SfM model
    (1586, {}, "m1", None, 1586),  # no workspace yet
    (1586, {"dense_size": 1600, "mapping": "m1"}, "m1", 1586, 1586),  # asked for
])  # fmt: skip
def test_a_new_georeference_keeps_the_dense_size_it_barely_moves(size, earlier, mapping, dense_size, expected):
    from debris_twin.stages.dense import kept_dense_size

    assert kept_dense_size(size, ReconstructOptions(dense_size=dense_size), earlier, mapping) == expected


def test_fusion_tiles_fit_the_memory_budget_and_drop_only_what_they_say():
    from debris_twin.stages.fusion import FUSION_BYTES_PER_PIXEL, ViewFootprint, plan_fusion_tiles

    rng = np.random.default_rng(2)
    # A 10 x 10 grid of nadir views over 100 x 100 m, each with 2,000 depths spread over 20 x 20 m around its
    # centre, and one oblique view whose depths are mostly near it but reach across the whole site.
    views = [ViewFootprint(f"{i}_{j}", 1000, rng.uniform([10.0 * i - 5, 10.0 * j - 5], [10.0 * i + 15, 10.0 * j + 15],
                                                         (2000, 2))) for i in range(10) for j in range(10)]  # fmt: skip
    oblique = np.vstack([rng.uniform([0, 0], [20, 20], (1990, 2)), rng.uniform([0, 0], [100, 100], (10, 2))])
    views.append(ViewFootprint("oblique", 1000, oblique))
    total = len(views) * 1000 * FUSION_BYTES_PER_PIXEL
    assert plan_fusion_tiles(views, total) is None
    plan = plan_fusion_tiles(views, 0.3 * total)
    assert plan is not None and len(plan.tiles) >= 4
    for tile in plan.tiles:
        assert len(tile.images) * 1000 * FUSION_BYTES_PER_PIXEL <= 0.3 * total
        for v in views:
            inside = np.mean((v.xy[:, 0] >= tile.low[0]) & (v.xy[:, 0] <= tile.high[0])
                             & (v.xy[:, 1] >= tile.low[1]) & (v.xy[:, 1] <= tile.high[1]))  # fmt: skip
            # A view is in every tile that holds 0.5 % of its depths, and in none that holds none.
            if inside >= 0.006:
                assert v.name in tile.images
            if inside == 0:
                assert v.name not in tile.images
    # What is left out is the oblique view's far depths: at most its 10 of 201,000, and more than none.
    assert 0 < plan.dropped_share <= 10 / 2000 / len(views) + 1e-12
    # The boxes tile the plane: any point is in exactly one (edges aside), the far outside included.
    for x, y in [(-1e6, 3.0), (33.3, 66.6), (1e6, 1e6), (50.01, -7.0)]:
        assert sum(t.low[0] <= x <= t.high[0] and t.low[1] <= y <= t.high[1] for t in plan.tiles) == 1, (x, y)
    # A strip that every view sees with only 0.25 % of its depths still gets views: its main sources.
    strip = [ViewFootprint(v.name, v.pixels, np.vstack([v.xy[:1995], rng.uniform([0, 200], [100, 210], (5, 2))]))
             for v in views]  # fmt: skip
    plan = plan_fusion_tiles(strip, 0.3 * total)
    assert plan is not None
    at_strip = [t for t in plan.tiles if t.low[1] <= 205 <= t.high[1] and t.low[0] <= 50 <= t.high[0]]
    assert len(at_strip) == 1 and len(at_strip[0].images) >= 10
    # Where every view sees the whole site, tiles cannot help: one fusion, whatever the budget.
    wide = [ViewFootprint(str(k), 1000, rng.uniform(0, 100, (2000, 2))) for k in range(50)]
    assert plan_fusion_tiles(wide, 1.0) is None
