"""Render scenes/tiny.toml once (headless, through scripts/make_site.py) and check its truth.

- labels and instances agree with the true meshes projected through the true cameras (z-buffer);
- depth agrees with that projection and with Blender's own ray casts (distance along the optical axis);
- EXIF GPS and focal length read back to the spec's camera positions; geo.txt says the same;
- the cloud lies on the true objects; objects.json carries envelope volumes and masses;
- pycolmap registers at least 90 % of the images from the photos and their EXIF alone;
- a second run resumes (renders nothing, or only a deleted view, identically).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from debris_twin.geo import envelope
from debris_twin.io import cameras, exif, plyio, tables
from debris_twin.synth.site_spec import load_spec
from sites import site_module

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "make_site.py"
TINY = ROOT / "scenes" / "tiny.toml"
PYTHON = sys.executable


def _site_modules():
    return site_module("layout")


def run_make_site(spec: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, str(SCRIPT), str(spec), "-o", str(out), "--quiet", *extra],
                          capture_output=True, text=True, timeout=600)  # fmt: skip


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    pytest.importorskip("bpy")
    out = tmp_path_factory.mktemp("tiny") / "site"
    result = run_make_site(TINY, out)
    assert result.returncode == 0, result.stderr[-2000:]
    return out


@pytest.fixture(scope="module")
def truth_site():
    """The site the spec describes, rebuilt here without Blender: meshes in world coordinates."""
    layout = _site_modules()
    site = layout.build_site(load_spec(TINY))
    ground = site.ground.mesh()
    tris = [ground.vertices[ground.faces]]
    ids = [np.full(len(ground.faces), layout.GROUND_ID)]
    for obj in site.objects:
        tris.append(obj.world_vertices[obj.mesh.faces])
        ids.append(np.full(len(obj.mesh.faces), obj.id))
    return site, np.concatenate(tris), np.concatenate(ids)


def project(view: cameras.View, tris: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(id map, depth map) of triangles seen through a view: z-buffer on 1/z at pixel centres."""
    cam = tris @ view.R.T + view.t
    z = cam[..., 2]
    front = (z > 0.05).all(axis=1)
    cam, z = cam[front], z[front]
    k = view.camera
    uv = np.stack([k.fx * cam[..., 0] / z + k.cx, k.fy * cam[..., 1] / z + k.cy], axis=-1)
    inv, winner = envelope.rasterize(uv, 1.0 / z, (k.height, k.width), mode="max")
    id_map = np.where(winner >= 0, ids[front][np.maximum(winner, 0)], 0)
    return id_map, np.where(winner >= 0, 1.0 / inv, np.inf)


@pytest.fixture(scope="module")
def views(tiny):
    return cameras.read_model(tiny / "truth" / "cameras")


def test_outputs(tiny, views):
    spec = load_spec(TINY)
    names = [f"{i:04d}" for i in range(spec.flight.images)]
    assert [v.name for v in views] == [f"{n}.jpg" for n in names]
    for n in names:
        assert Image.open(tiny / "images" / f"{n}.jpg").size == spec.camera.resolution
        label = np.asarray(Image.open(tiny / "truth" / "labels" / f"{n}.png"))
        assert label.dtype == np.uint8 and label.shape == spec.camera.resolution[::-1]
        depth = np.load(tiny / "truth" / "depth" / f"{n}.npy")
        assert depth.dtype == np.float32 and depth.shape == label.shape
    model = tiny / "truth" / "cameras"
    assert (model / "points3D.txt").read_text().strip().startswith("#")
    assert (tiny / "scene.blend").stat().st_size > 0
    assert not (tiny / ".work").exists()
    record = json.loads((tiny / "truth" / "site.json").read_text())
    assert record["complete"] and record["images"] == len(names)


def test_labels_agree_with_projected_truth(tiny, views, truth_site):
    site, tris, ids = truth_site
    lut = site.class_lut()
    agree_class, agree_id, debris_pixels = [], [], 0
    for view in views:
        id_map, _ = project(view, tris, ids)
        label = np.asarray(Image.open(tiny / "truth" / "labels" / f"{view.stem}.png"))
        inst = np.asarray(Image.open(tiny / "truth" / "instances" / f"{view.stem}.png"))
        agree_class.append((label == lut[id_map]).mean())
        agree_id.append((inst == id_map).mean())
        debris_pixels += int((label > 0).sum())
    assert debris_pixels > 0.01 * len(views) * label.size  # the test sees debris, not just ground
    assert min(agree_class) >= 0.99, agree_class
    assert min(agree_id) >= 0.99, agree_id


def test_every_debris_class_is_seen(tiny):
    seen = set()
    for path in (tiny / "truth" / "labels").glob("*.png"):
        seen |= set(np.unique(np.asarray(Image.open(path))).tolist())
    assert seen == {0, 1, 2, 3, 4, 5}


def test_depth_agrees_with_projected_truth(tiny, views, truth_site):
    _, tris, ids = truth_site
    for view in views:
        id_map, expected = project(view, tris, ids)
        depth = np.load(tiny / "truth" / "depth" / f"{view.stem}.npy")
        inst = np.asarray(Image.open(tiny / "truth" / "instances" / f"{view.stem}.png"))
        same = (inst == id_map) & np.isfinite(expected)
        err = np.abs(depth[same] - expected[same])
        assert np.median(err) < 2e-3, view.name
        assert np.quantile(err, 0.99) < 0.02, view.name


def test_depth_is_along_the_optical_axis_by_blender_ray_casts(tiny, views):
    bpy = pytest.importorskip("bpy")
    from mathutils import Vector

    bpy.ops.wm.open_mainfile(filepath=str(tiny / "scene.blend"), load_ui=False)
    try:
        scene = bpy.data.scenes["tiny"]
        depsgraph = bpy.context.evaluated_depsgraph_get()
        rng = np.random.default_rng(0)
        ratios, errors = [], []
        for view in views[::3]:
            depth = np.load(tiny / "truth" / "depth" / f"{view.stem}.npy")
            k = view.camera
            rows = rng.integers(0, k.height, 40)
            cols = rng.integers(0, k.width, 40)
            rays = k.cam_from_img(np.column_stack([cols + 0.5, rows + 0.5]))
            world_dirs = rays @ view.R  # R^T applied to each ray
            lengths = np.linalg.norm(world_dirs, axis=1)
            for (r, c), d, n in zip(zip(rows, cols, strict=True), world_dirs / lengths[:, None], lengths,
                                    strict=True):  # fmt: skip
                hit, location, *_ = scene.ray_cast(depsgraph, Vector(view.center), Vector(d))
                assert hit
                distance = (np.array(location) - view.center) @ d
                # Along the optical axis the depth is the ray distance over the ray's length at z = 1.
                errors.append(depth[r, c] - distance / n)
                ratios.append(distance / depth[r, c])
        errors = np.abs(np.array(errors))
        assert np.median(errors) < 2e-3
        assert np.quantile(errors, 0.95) < 0.02
        # Off-axis rays are longer than their depth: the map is not ray distance.
        assert max(ratios) > 1.05
    finally:
        bpy.ops.wm.read_factory_settings(use_empty=True)


def test_exif_gps_and_focal_read_back_to_the_spec_positions(tiny, views):
    spec = load_spec(TINY)
    o = spec.origin
    geo = exif.read_geo_txt(tiny / "geo.txt")
    for view in views:
        meta = exif.read_exif(tiny / "images" / view.name)
        enu = exif.wgs84_to_enu([[meta.lat, meta.lon, meta.alt]], o.lat, o.lon, o.alt)[0]
        np.testing.assert_allclose(enu, view.center, atol=0.005)  # tiny has no GPS noise
        np.testing.assert_allclose(geo[view.name][:2], (meta.lat, meta.lon), atol=1e-7)
        assert geo[view.name][2] == pytest.approx(meta.alt, abs=1e-3)  # EXIF holds altitude to the mm
        assert meta.focal_mm == pytest.approx(spec.camera.focal_mm)
        assert meta.focal_px == pytest.approx(view.camera.fx)
        assert meta.focal_35mm == round(spec.camera.focal_mm * 36 / spec.camera.sensor_width_mm)
    # The flight is where the spec puts it: altitude above the site centre's ground.
    heights = np.array([v.center[2] for v in views])
    assert np.median(heights) == pytest.approx(spec.flight.altitude_m, abs=1.0)


def test_cloud_lies_on_the_true_objects(tiny, truth_site):
    site, _, _ = truth_site
    cloud = plyio.read_ply(tiny / "truth" / "cloud.ply")
    assert cloud.geo is not None and cloud.geo.lat == pytest.approx(site.spec.origin.lat)
    for name in ("class", "instance", "red", "view"):
        assert cloud.has(name)
    pts = cloud.points
    assert set(np.unique(pts["class"]).tolist()) == {0, 1, 2, 3, 4, 5}
    xyz = cloud.xyz
    for obj in site.objects:
        mine = pts["instance"] == obj.id
        if not mine.any():
            continue
        local = (xyz[mine] - obj.matrix[:3, 3]) @ obj.matrix[:3, :3]
        lo, hi = obj.mesh.bounds
        inside = np.all((local >= lo - 0.01) & (local <= hi + 0.01), axis=1)
        assert inside.mean() > 0.99, obj.name
        assert np.all(pts["class"][mine] == obj.class_id)


def test_objects_json_volumes_and_masses(tiny):
    data = json.loads((tiny / "truth" / "objects.json").read_text())
    classes = tables.load_classes()
    debris = [o for o in data["objects"] if o["is_debris"]]
    assert {o["class"] for o in debris} == {"plywood", "metal_girder", "pvc_pipe", "metal_pipe", "portable_toilet"}
    for o in debris:
        density = classes.by_name(o["class"]).bulk_density_kg_m3
        assert o["mass_kg"] == pytest.approx(density * o["envelope_volume_m3"])
        assert o["envelope_volume_m3"] >= o["solid_volume_m3"] * 0.999
        if o["kind"] == "pipe":
            d = o["details"]["outside_diameter_m"]
            expected = (2 + math.pi / 2) * (d / 2) ** 2 * o["details"]["pipe_length_m"]
            assert o["envelope_volume_m3"] == pytest.approx(expected, rel=0.01)
        if o["kind"] == "girder":
            dims = o["dimensions_m"]
            assert o["envelope_volume_m3"] == pytest.approx(dims["length"] * dims["width"] * dims["height"], rel=0.01)
        if o["kind"] == "plywood_stack":
            det = o["details"]
            nominal = det["sheets"] * det["sheet_length_m"] * det["sheet_width_m"] * det["sheet_thickness_m"]
            assert o["solid_volume_m3"] == pytest.approx(nominal, rel=1e-6)


def test_pycolmap_registers_the_photos(tiny, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    db = tmp_path / "database.db"
    images = tiny / "images"
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = 2
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=options)
    pycolmap.match_exhaustive(db)
    maps = pycolmap.incremental_mapping(db, images, tmp_path / "sparse")
    assert maps, "no reconstruction"
    registered = max(m.num_reg_images() for m in maps.values())
    total = len(list(images.glob("*.jpg")))
    assert registered >= 0.9 * total, f"{registered} of {total} registered"


def test_a_second_run_resumes(tiny):
    label_before = (tiny / "truth" / "labels" / "0004.png").read_bytes()
    result = run_make_site(TINY, tiny)
    assert result.returncode == 0, result.stderr
    assert "rendered 0 now" in result.stdout
    (tiny / "images" / "0004.jpg").unlink()
    result = run_make_site(TINY, tiny)
    assert result.returncode == 0, result.stderr
    assert "rendered 1 now" in result.stdout and "complete" in result.stdout
    assert (tiny / "truth" / "labels" / "0004.png").read_bytes() == label_before
    assert (tiny / "images" / "0004.jpg").is_file()


def test_a_changed_spec_is_refused_on_resume(tiny, tmp_path):
    changed = tmp_path / "tiny.toml"
    changed.write_text(TINY.read_text().replace("seed = 3", "seed = 4"))
    result = run_make_site(changed, tiny)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "another spec" in lines[0] and str(tiny) in lines[0]
