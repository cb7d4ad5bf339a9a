"""The Blender add-on with bpy as a module: import, colours in real renders, animations, headless script.

Renders are tiny (160 x 120, a few samples); pixel colours are checked where objects project
through the camera. Subprocess tests (extension build/install, the headless script) keep the test
process's Blender state clean.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
from mathutils import Vector  # noqa: E402
from PIL import Image  # noqa: E402

from debris_twin.io import plyio, tables  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "render_heatmaps.py"
PYTHON = sys.executable
BLENDER_EXT = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"

_spec = importlib.util.spec_from_file_location("render_heatmaps_script", SCRIPT)
render_script = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(render_script)
extension = render_script.load_extension()
PKG = render_script.PACKAGE


def _mod(name: str):
    return importlib.import_module(f"{PKG}.{name}")


cloudmod = _mod("addon.cloud")
nodes = _mod("addon.nodes")
scales = _mod("addon.io.scales")
scenemod = _mod("addon.scene")
framing = _mod("addon.io.framing")
animate = _mod("addon.animate")
rendermod = _mod("addon.render_output")
colmap_cameras = _mod("addon.colmap_cameras")
render_cli = _mod("addon.render_cli")
InputError = _mod("core.errors").InputError

CLASSES = tables.load_classes()
COLORS = {c.id: np.array(c.rgb) for c in CLASSES.classes}
CAT_SPEEDS = [c.lower_mps for c in tables.load_categories()]
# Debris objects of the test site: class, centre (x, y); 3 m squares 1 m above the ground.
OBJECTS = [(1, (5.0, 5.0)), (2, (12.0, 5.0)), (3, (19.0, 6.0)), (4, (6.0, 13.0)), (5, (16.0, 13.0))]
SIDE = 3.0


def site_ke(class_id: int) -> np.ndarray:
    """KE per category of each test object: class 2 keeps the same energy in every category
    (say, it is tied down and slides at a fixed speed); class 3 only flies from category 3."""
    u2 = np.array(CAT_SPEEDS) ** 2 / CAT_SPEEDS[0] ** 2
    if class_id == 2:
        return np.full(5, 5000.0)
    if class_id == 3:
        return np.array([0.0, 0.0, 2e3, 4e3, 8e3])
    return 10.0 ** (class_id - 1) * 150.0 * u2


def make_site(path: Path, *, ke: bool = True, offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
              drop: tuple[str, ...] = (), seed: int = 0) -> plyio.PointCloud:  # fmt: skip
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(0, 24, 0.25), np.arange(0, 18, 0.25)), -1).reshape(-1, 2)
    xyz = [np.column_stack([g, np.zeros(len(g))])]
    cls = [np.zeros(len(g), np.uint8)]
    inst = [np.full(len(g), -1, np.int32)]
    vol = [np.zeros(len(g), np.float32)]
    kes = [np.zeros((len(g), 5), np.float32)]
    for k, (class_id, (cx, cy)) in enumerate(OBJECTS):
        s = np.arange(-SIDE / 2, SIDE / 2, 0.125) + 0.0625
        top = np.stack(np.meshgrid(s + cx, s + cy), -1).reshape(-1, 2)
        xyz.append(np.column_stack([top, np.ones(len(top))]))
        cls.append(np.full(len(top), class_id, np.uint8))
        inst.append(np.full(len(top), k, np.int32))
        vol.append(np.full(len(top), SIDE * SIDE * (k + 1) / 2, np.float32))
        kes.append(np.tile(site_ke(class_id).astype(np.float32), (len(top), 1)))
    xyz = np.concatenate(xyz) + np.array(offset)
    ke_all = np.concatenate(kes)
    fields = {
        "red": rng.integers(0, 256, len(xyz)).astype(np.uint8),
        "green": rng.integers(0, 256, len(xyz)).astype(np.uint8),
        "blue": rng.integers(0, 256, len(xyz)).astype(np.uint8),
        "class": np.concatenate(cls),
        "confidence": rng.uniform(0.3, 1.0, len(xyz)).astype(np.float32),
        "n_views": rng.integers(0, 40, len(xyz)).astype(np.uint16),
        "instance": np.concatenate(inst),
        "volume": np.concatenate(vol),
    }
    if ke:
        for k in range(5):
            fields[f"ke_cat{k + 1}"] = ke_all[:, k]
    fields = {k: v for k, v in fields.items() if k not in drop}
    cloud = plyio.PointCloud(
        plyio.make_points(xyz, **fields),
        plyio.GeoOrigin(lat=46.78312345678901, lon=-92.10612345678901, alt=183.25),
        {"stage": "risk"},
    )
    plyio.write_ply(path, cloud)
    return cloud


@pytest.fixture(scope="module")
def registered():
    extension.register()
    yield
    extension.unregister()


@pytest.fixture
def fresh():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("site") / "risk.ply"
    make_site(path)
    return path


def read_attribute(mesh, name: str) -> np.ndarray:
    attr = mesh.attributes[name]
    kind = {"FLOAT": (np.float32, "value"), "INT": (np.int32, "value")}[attr.data_type]
    out = np.empty(len(attr.data), dtype=kind[0])
    attr.data.foreach_get(kind[1], out)
    return out


def render(sc, path: Path) -> np.ndarray:
    rendermod.render_still(sc, path)
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def pixel(sc, cam, img: np.ndarray, world: tuple[float, float, float]) -> np.ndarray:
    """Median colour of the 3 x 3 pixels where a world point projects."""
    co = world_to_camera_view(sc, cam, Vector(world))
    h, w = img.shape[:2]
    x, y = int(co.x * w), int((1.0 - co.y) * h)
    assert 1 <= x < w - 1 and 1 <= y < h - 1, f"{world} projects outside the image ({co})"
    return np.median(img[y - 1 : y + 2, x - 1 : x + 2].reshape(-1, 3), axis=0)


def setup_still(sc, cloud, view: str, mode: str, size=(160, 120), samples: int = 4):
    rendermod.configure(sc, samples=samples, resolution=size)
    nodes.set_input(cloud, "Mode", scales.MODE_INDEX[mode])
    cam = scenemod.frame_view(sc, cloud, view)
    state = scenemod.hud_state(cloud, mode, category=cloudmod.category_of(cloud))
    hud = scenemod.build_hud(sc, cam, [state])
    return cam, hud


# --- import ------------------------------------------------------------------------------------


def test_import_keeps_every_property_exactly(fresh, site):
    source = plyio.read_ply(site)
    obj, warnings = cloudmod.import_cloud(site)
    assert warnings == []
    mesh = obj.data
    assert len(mesh.vertices) == len(source)
    pos = np.empty(3 * len(source), np.float32)
    mesh.attributes["position"].data.foreach_get("vector", pos)
    np.testing.assert_array_equal(pos.reshape(-1, 3), source.xyz.astype(np.float32))
    for name in source.names:
        if name in "xyz":
            continue
        got = read_attribute(mesh, name)
        np.testing.assert_array_equal(got, source.points[name], err_msg=name)
    # The georeference is kept at full double precision, as JSON and as numbers.
    assert obj["geo_lat"] == 46.78312345678901 and obj["geo_lon"] == -92.10612345678901
    assert plyio.GeoOrigin.from_json(obj["geo_origin"], "prop") == source.geo
    assert list(obj["dt_local_shift"]) == [0.0, 0.0, 0.0]
    # Class colours stored as bytes, exactly the class table's.
    col = np.empty(4 * len(source), np.float32)
    mesh.attributes[nodes.CLASS_COLOR_ATTRIBUTE].data.foreach_get("color_srgb", col)
    want = CLASSES.color_lut()[source.points["class"]]
    np.testing.assert_array_equal(np.round(col.reshape(-1, 4)[:, :3] * 255).astype(int), want)
    # Defaults: KE colouring at category 3 on one decade-aligned scale for all categories.
    assert cloudmod.mode_of(obj) == "KE" and cloudmod.category_of(obj) == 3
    assert nodes.get_input(obj, "KE min") == pytest.approx(100.0)
    assert nodes.get_input(obj, "KE max") == pytest.approx(1e7)


def test_import_far_coordinates_moves_them_local(fresh, tmp_path):
    path = tmp_path / "utm.ply"
    source = make_site(path, offset=(576700.0, 5188150.0, 160.0))
    obj, warnings = cloudmod.import_cloud(path)
    assert any("moved" in w for w in warnings)
    shift = np.array(obj["dt_local_shift"])
    pos = np.empty(3 * len(source), np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", pos)
    back = pos.reshape(-1, 3).astype(np.float64) + shift
    assert np.abs(back - source.xyz).max() < 1e-5  # float32 keeps 10 micrometres near the origin


def test_import_operator_and_panel_properties(fresh, registered, site):
    assert bpy.ops.debris_twin.import_cloud(filepath=str(site)) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert cloudmod.is_cloud(obj) and obj["dt_file"] == "risk.ply"
    assert bpy.context.scene.camera.name == scenemod.CAMERA_NAME  # camera, legend and look set up
    props = obj.debris_twin
    props.color_mode = "VOLUME"
    assert nodes.get_input(obj, "Mode") == 2
    props.category = 4
    assert nodes.get_input(obj, "Wind speed") == pytest.approx(CAT_SPEEDS[3])
    assert props.category == 4
    props.highlight = "plywood"
    assert nodes.get_input(obj, "Highlight class") == 4
    props.highlight = "ALL"
    assert nodes.get_input(obj, "Highlight class") == -1
    props.shape = "SPHERE"
    assert nodes.get_input(obj, "Shape") == 1
    # The panel's legend follows the panel: volume heading after the switch.
    hud = bpy.data.collections[scenemod.HUD_COLLECTION]
    headings = [o.data.body for o in hud.objects if o.name.startswith("DT legend heading")]
    assert headings == ["Object volume"]


def test_panel_operators_frame_animate_and_render(fresh, registered, site, tmp_path):
    sc = fresh
    sc.render.resolution_x, sc.render.resolution_y = 64, 48
    assert bpy.ops.debris_twin.import_cloud(filepath=str(site), setup_view=False) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    obj["user_prop"] = 1.0
    obj.keyframe_insert('["user_prop"]', frame=3)
    assert bpy.ops.debris_twin.frame_view(view="TOP") == {"FINISHED"}
    assert sc.camera.data.type == "ORTHO"
    assert bpy.ops.debris_twin.animate(kind="CATEGORIES", hold=0.5) == {"FINISHED"}
    assert animate.fcurve(obj, nodes.data_path("Wind speed")) is not None
    assert bpy.ops.debris_twin.render(directory=str(tmp_path), what="STILLS", samples=1) == {"FINISHED"}
    made = sorted(p.name for p in tmp_path.glob("*.png"))
    assert made == ["oblique_ke_cat1.png", "top_ke_cat1.png"]  # what frame 1 of the animation shows
    # Stills drop the keys they would fight, and only those.
    assert animate.fcurve(obj, nodes.data_path("Wind speed")) is None
    assert animate.fcurve(obj, '["user_prop"]') is not None


@pytest.mark.parametrize(
    ("drop", "content", "needle"),
    [
        (("class",), None, "'class'"),
        ((), b"not a ply at all\n", "not a PLY"),
    ],
)
def test_import_bad_input_reports_in_ui(fresh, registered, tmp_path, drop, content, needle):
    path = tmp_path / "bad.ply"
    if content is None:
        make_site(path, drop=drop)
    else:
        path.write_bytes(content)
    with pytest.raises(RuntimeError) as info:  # bpy turns an operator's ERROR report into this
        bpy.ops.debris_twin.import_cloud(filepath=str(path))
    message = str(info.value)
    assert "bad.ply" in message and needle in message
    assert not [o for o in bpy.data.objects if cloudmod.is_cloud(o)]


def test_colouring_needs_its_properties(fresh, tmp_path):
    path = tmp_path / "measured.ply"
    make_site(path, ke=False)
    obj, _ = cloudmod.import_cloud(path)
    assert cloudmod.mode_of(obj) == "CLASS"
    with pytest.raises(InputError, match=r"measured\.ply.*ke_cat1"):
        cloudmod.require(obj, "KE")
    cloudmod.require(obj, "VOLUME")


# --- renders -----------------------------------------------------------------------------------


def test_class_render_shows_class_colours_where_objects_project(fresh, site, tmp_path):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    cam, hud = setup_still(sc, obj, "TOP", "CLASS")
    img = render(sc, tmp_path / "class.png")
    for class_id, (cx, cy) in OBJECTS:
        got = pixel(sc, cam, img, (cx, cy, 1.0))
        nearest = min(COLORS, key=lambda c: np.abs(COLORS[c] - got).sum())
        assert nearest == class_id, f"class {class_id}: got {got}, nearest class {nearest}"
        # Centres of discs keep the exact colour; their darker rims (relief) cost a little.
        assert np.abs(got - COLORS[class_id]).max() <= 24, (class_id, got, COLORS[class_id])
    ground = pixel(sc, cam, img, (22.0, 16.5, 0.0))
    assert np.abs(ground - COLORS[0]).max() <= 24
    # Legend swatches are flat emission: exact colours.
    swatches = [o for o in hud[0] if o.name.startswith("DT swatch ") and "label" not in o.name]
    assert len(swatches) == 6
    for sw in swatches:
        centre = sw.matrix_world @ (sum((Vector(v.co) for v in sw.data.vertices), Vector()) / 4)
        want = np.array([round(255 * c) for c in scales.hex_to_srgb(sw.data.materials[0].name.split()[-1])])
        assert np.abs(pixel(sc, cam, img, centre) - want).max() <= 2
    # A title is there: dark pixels in the top band.
    assert (img[: int(0.1 * img.shape[0])].sum(axis=2) < 600).sum() > 20


def test_flat_points_render_exact_class_colours(fresh, site, tmp_path):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    bpy.data.materials[nodes.MATERIAL_NAME].node_tree.nodes["Relief"].outputs[0].default_value = 0.0
    cam, _ = setup_still(sc, obj, "OBLIQUE", "CLASS")
    img = render(sc, tmp_path / "flat.png")
    for class_id, (cx, cy) in OBJECTS:
        assert np.abs(pixel(sc, cam, img, (cx, cy, 1.0)) - COLORS[class_id]).max() <= 2


def test_category_change_recolours_only_objects_whose_energy_changes(fresh, site, tmp_path):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    bpy.data.materials[nodes.MATERIAL_NAME].node_tree.nodes["Relief"].outputs[0].default_value = 0.0
    lo, hi = nodes.get_input(obj, "KE min"), nodes.get_input(obj, "KE max")
    colours = {}
    for category in (1, 5):
        cloudmod.set_category(obj, category)
        cam, _ = setup_still(sc, obj, "TOP", "KE")
        img = render(sc, tmp_path / f"cat{category}.png")
        colours[category] = {c: pixel(sc, cam, img, (x, y, 1.0)) for c, (x, y) in OBJECTS}
        colours[category][0] = pixel(sc, cam, img, (22.0, 16.5, 0.0))
        for class_id, _ in OBJECTS:
            ke = site_ke(class_id)[category - 1]
            if ke > 0:
                want = np.round(255 * scales.ramp_srgb(scales.KE_STOPS, scales.ke_position(ke, lo, hi)))
            else:
                want = np.round(255 * np.array(scales.hex_to_srgb(scales.NEUTRAL_GREY)))
            assert np.abs(colours[category][class_id] - want).max() <= 3, (category, class_id)
        if category == 5:  # the legend reads true: the bar at an object's energy shows its colour
            bar = bpy.data.objects["DT bar 0"]
            bl, br, _, tl = (bar.matrix_world @ v.co for v in bar.data.vertices)
            for class_id in (1, 4):
                t = float(scales.ke_position(site_ke(class_id)[4], lo, hi))
                at = bl.lerp(br, 0.5) + (tl - bl) * t
                # A pixel of the bar spans ~1/60 of the scale; 12 levels allow for landing one off.
                assert np.abs(pixel(sc, cam, img, at) - colours[5][class_id]).max() <= 12, class_id
    for class_id in (0, 1, 2, 3, 4, 5):
        change = np.abs(colours[5][class_id] - colours[1][class_id]).max()
        if class_id in (0, 2):  # background and the object with the same energy in every category
            assert change <= 2, (class_id, change)
        else:
            assert change >= 20, (class_id, change)


def test_highlight_greys_other_classes(fresh, site, tmp_path):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    nodes.set_input(obj, "Highlight class", 4)
    cam, _ = setup_still(sc, obj, "TOP", "CLASS")
    img = render(sc, tmp_path / "plywood.png")
    dim = np.array([round(255 * c) for c in scales.hex_to_srgb(scales.DIMMED_GREY)])
    for class_id, (cx, cy) in OBJECTS:
        got = pixel(sc, cam, img, (cx, cy, 1.0))
        want = COLORS[4] if class_id == 4 else dim
        assert np.abs(got - want).max() <= 24, (class_id, got)


# --- cameras and animations --------------------------------------------------------------------


def _corners(obj):
    lo, hi = scenemod.cloud_bounds(obj)
    return [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]


@pytest.mark.parametrize("size", [(160, 120), (192, 108), (90, 160)])
@pytest.mark.parametrize("view", ["TOP", "OBLIQUE"])
def test_views_fit_the_site_beside_the_legend(fresh, site, size, view):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    sc.render.resolution_x, sc.render.resolution_y = size
    cam = scenemod.frame_view(sc, obj, view)
    region = framing.site_region(*size)
    cos = [world_to_camera_view(sc, cam, Vector(c)) for c in _corners(obj)]
    eps = 1e-4
    assert all(region.u0 - eps <= c.x <= region.u1 + eps and region.v0 - eps <= c.y <= region.v1 + eps for c in cos)
    # Tight: the site touches the region on at least one side.
    us, vs = [c.x for c in cos], [c.y for c in cos]
    slack = min(min(us) - region.u0, region.u1 - max(us), min(vs) - region.v0, region.v1 - max(vs))
    assert slack < 0.03


def test_categories_animation_keys_wind_speed_and_labels(fresh, site):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    sc.render.resolution_x, sc.render.resolution_y = 160, 120
    cam = scenemod.frame_view(sc, obj, "OBLIQUE")
    steps = animate.categories(sc, obj, cam, hold=6)
    assert [s.frame for s in steps] == [1, 7, 13, 19, 25] and sc.frame_end == 30
    curve = animate.fcurve(obj, nodes.data_path("Wind speed"))
    assert [k.interpolation for k in curve.keyframe_points] == ["CONSTANT"] * 5
    assert [k.co.y for k in curve.keyframe_points] == pytest.approx(CAT_SPEEDS)
    hud = bpy.data.collections[scenemod.HUD_COLLECTION]
    for k, step in enumerate(steps, start=1):
        for frame in (step.frame, step.frame + step.length - 1):
            sc.frame_set(frame)
            assert cloudmod.category_of(obj) == k
            titles = [o.data.body for o in hud.objects if o.name.startswith("DT title") and not o.hide_render]
            assert titles == [f"Debris kinetic energy, Category {k} hurricane"]


def test_classes_animation_steps_through_present_classes(fresh, site):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    cam = scenemod.frame_view(sc, obj, "TOP")
    steps = animate.classes(sc, obj, cam, hold=3)
    assert [s.label for s in steps] == [c.name for c in CLASSES.debris]
    for class_id, step in zip((1, 2, 3, 4, 5), steps, strict=True):
        sc.frame_set(step.frame + 1)
        assert nodes.get_input(obj, "Highlight class") == class_id


def test_orbit_circles_and_keeps_the_site_in_frame(fresh, site):
    sc = fresh
    obj, _ = cloudmod.import_cloud(site)
    sc.render.resolution_x, sc.render.resolution_y = 160, 120
    cam, steps = animate.orbit(sc, obj, 8, "CLASS")
    region = framing.site_region(160, 120)
    headings = []
    for step in steps:
        sc.frame_set(step.frame)
        forward = cam.matrix_world.to_3x3() @ Vector((0, 0, -1))
        headings.append(math.degrees(math.atan2(forward.x, forward.y)) % 360)
        for c in _corners(obj):
            co = world_to_camera_view(sc, cam, Vector(c))
            assert region.u0 - 1e-3 <= co.x <= region.u1 + 1e-3 and region.v0 - 1e-3 <= co.y <= region.v1 + 1e-3
    steps_deg = np.diff(np.unwrap(np.radians(headings))) * 180 / np.pi
    np.testing.assert_allclose(np.abs(steps_deg), 45.0, atol=1e-3)  # even, linear turns
    hud = bpy.data.collections[scenemod.HUD_COLLECTION]
    assert all(o.parent == cam for o in hud.objects)


def test_colmap_cameras_project_like_colmap(fresh, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.PINHOLE, 1000.0, 800, 600)
    cam.params = [1100.0, 1100.0, 430.0, 280.0]
    rec.add_camera_with_trivial_rig(cam)
    q = np.array([0.1, 0.2, 0.3, 0.927])
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(q / np.linalg.norm(q)), np.array([1.0, -2.0, 30.0]))
    rec.add_image_with_trivial_frame(pycolmap.Image(name="0001.jpg", camera_id=1, image_id=1), pose)
    points = np.array([[0.0, 0.0, 0.0], [3.0, -2.0, 1.0], [-4.0, 5.0, 2.0]])
    for binary in (False, True):
        folder = tmp_path / ("bin" if binary else "txt")
        folder.mkdir()
        (rec.write_binary if binary else rec.write_text)(str(folder))
        sc = fresh
        sc.render.resolution_x, sc.render.resolution_y = 800, 600
        objs = colmap_cameras.import_cameras(sc, folder)
        assert [o.name for o in objs] == ["0001.jpg"]
        for p in points:
            want = cam.img_from_cam(pose * p)
            co = world_to_camera_view(sc, objs[0], Vector(p))
            assert co.x * 800 == pytest.approx(want[0], abs=1e-3)
            assert (1 - co.y) * 600 == pytest.approx(want[1], abs=1e-3)
        for o in objs:
            bpy.data.objects.remove(o)


# --- headless script and the extension ---------------------------------------------------------


def run_script(*args: str, home: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, HOME=str(home))
    return subprocess.run([PYTHON, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=300)


def test_script_categories_animation_png_and_mp4(site, tmp_path):
    out = tmp_path / "renders"
    res = run_script(str(site), "-o", str(out), "--animation", "categories", "--resolution", "96x72",
                     "--samples", "2", "--fps", "4", "--hold", "0.5", home=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    frames = sorted((out / "categories_oblique").glob("*.png"))
    assert [f.name for f in frames] == [f"cat{k}.png" for k in range(1, 6)]
    manifest = json.loads((out / "renders.json").read_text())
    assert manifest["options"]["animation"] == "CATEGORIES"
    cv2 = pytest.importorskip("cv2")
    video = cv2.VideoCapture(str(out / "categories_oblique.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 10 and video.get(cv2.CAP_PROP_FPS) == 4
    first = np.asarray(Image.open(frames[0]).convert("RGB")).astype(int)
    last = np.asarray(Image.open(frames[-1]).convert("RGB")).astype(int)
    assert np.abs(first - last).max() > 60  # energies, colours and label differ between cat 1 and 5
    ok, decoded = video.read()
    assert ok and np.abs(decoded[..., ::-1].astype(int) - first).mean() < 6


@pytest.mark.parametrize(
    ("make", "args", "needle"),
    [
        ({"drop": ("class",)}, (), "'class'"),
        ({"ke": False}, (), "ke_cat1"),
        ({}, ("--category", "7"), "--category must be 1..5"),
        ({}, ("--class", "crane"), "unknown class 'crane'"),
        (None, (), "no such file"),
    ],
)
def test_script_bad_input_one_line_and_nonzero_exit(tmp_path, make, args, needle):
    path = tmp_path / "input.ply"
    if make is not None:
        make_site(path, **make)
    res = run_script(str(path), "-o", str(tmp_path / "out"), "--resolution", "64x48", "--samples", "1",
                     *args, home=tmp_path)  # fmt: skip
    assert res.returncode == 2
    errors = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(errors) == 1 and errors[0].startswith("render_heatmaps: error:"), res.stderr
    assert needle in errors[0] and "Traceback" not in res.stderr + res.stdout
    if make is not None and "--category" not in args and "--class" not in args:
        assert "input.ply" in errors[0]
    assert not list((tmp_path / "out").glob("*.png")) if (tmp_path / "out").exists() else True


def test_script_reads_arguments_after_double_dash():
    argv = ["blender", "-b", "-P", "scripts/render_heatmaps.py", "--", "risk.ply", "-o", "out"]
    assert render_script.script_args(argv) == ["risk.ply", "-o", "out"]
    assert render_script.script_args(["render_heatmaps.py", "risk.ply"]) == ["risk.ply"]
    args = render_cli.build_parser().parse_args(["r.ply", "-o", "o", "--resolution", "320x240"])
    assert args.resolution == (320, 240) and args.engine == "cycles" and args.device == "cpu"


def test_extension_builds_validates_and_installs(tmp_path, site):
    build = subprocess.run([PYTHON, str(BLENDER_EXT), "build", "--source-dir", str(ROOT), "--output-dir",
                            str(tmp_path)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert build.returncode == 0, build.stdout + build.stderr
    (zip_path,) = tmp_path.glob("debris_twin-*.zip")
    check = subprocess.run([PYTHON, str(BLENDER_EXT), "validate", str(zip_path)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
    import zipfile

    names = zipfile.ZipFile(zip_path).namelist()
    assert {"addon/cloud_ui.py", "core/io/plyio.py", "wheels/plyfile-1.1.3-py3-none-any.whl"} <= set(names)
    assert not [n for n in names if n.startswith(("tests/", ".venv/", "scenes/"))]
    probe = f"""
import bpy, json, sys
from pathlib import Path
r = bpy.ops.extensions.package_install_files(filepath={str(zip_path)!r}, repo="user_default",
                                             enable_on_install=True)
out = {{"install": sorted(r), "ops": [hasattr(bpy.ops.debris_twin, n) for n in
       ("import_cloud", "frame_view", "animate", "render", "import_cameras")]}}
out["import"] = sorted(bpy.ops.debris_twin.import_cloud(filepath={str(site)!r}))
obj = bpy.context.active_object
out["module"] = type(obj.debris_twin).__module__
out["points"] = len(obj.data.vertices)
ext = Path(bpy.utils.user_resource("EXTENSIONS"))
out["wheel"] = any(ext.glob(".local/lib/python*/site-packages/plyfile.py"))
print("RESULT" + json.dumps(out))
"""
    home = tmp_path / "home"
    home.mkdir()
    res = subprocess.run([PYTHON, "-c", probe], capture_output=True, text=True, timeout=180,
                         env=dict(os.environ, HOME=str(home)))  # fmt: skip
    line = next((x for x in res.stdout.splitlines() if x.startswith("RESULT")), None)
    assert line is not None, res.stdout + res.stderr
    out = json.loads(line[len("RESULT") :])
    assert out["install"] == ["FINISHED"] and all(out["ops"]) and out["import"] == ["FINISHED"]
    assert out["module"].startswith("bl_ext.user_default.debris_twin")
    assert out["points"] == len(plyio.read_ply(site)) and out["wheel"]


@pytest.mark.skipif(not os.environ.get("DEBRIS_TWIN_EEVEE_TESTS"), reason="EEVEE via software GL takes ~20 s; "
                    "set DEBRIS_TWIN_EEVEE_TESTS=1")  # fmt: skip
def test_eevee_render_shows_class_colours(site, tmp_path):
    out = tmp_path / "eevee"
    res = run_script(str(site), "-o", str(out), "--engine", "eevee", "--resolution", "160x120", "--samples", "4",
                     "--view", "top", "--color", "class", "--save-blend", home=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    img = np.asarray(Image.open(out / "top_class.png").convert("RGB")).astype(int)
    bpy.ops.wm.open_mainfile(filepath=str(out / "scene.blend"))
    sc = bpy.context.scene
    assert sc.render.engine.startswith("BLENDER_EEVEE")
    for class_id, (cx, cy) in OBJECTS:
        got = pixel(sc, sc.camera, img, (cx, cy, 1.0))
        assert np.abs(got - COLORS[class_id]).max() <= 24, (class_id, got)
    bpy.ops.wm.read_factory_settings(use_empty=True)


# --- scales ------------------------------------------------------------------------------------


def test_scales():
    pts = plyio.make_points(np.zeros((3, 3)), ke_cat1=np.array([0.0, 3.2, 40.0]), ke_cat5=np.array([0, 9e4, 2e5]))
    assert scales.ke_range(pts) == (1.0, 1e6)
    assert scales.ke_range(plyio.make_points(np.zeros((1, 3)), ke_cat1=np.zeros(1))) == (1.0, 10.0)
    tiny = plyio.make_points(np.zeros((2, 3)), ke_cat1=np.array([1e-12, 1e4]))
    assert scales.ke_range(tiny) == (1e-3, 1e4)  # no more than 7 decades
    assert [scales.format_energy(v) for v in (10, 1e3, 2.5e4, 1e6)] == ["10 J", "1 kJ", "25 kJ", "1 MJ"]
    assert [scales.nice_max(v) for v in (0.7, 1.0, 3.1, 24.0, 0.0)] == [1.0, 1.0, 5.0, 25.0, 1.0]
    stops = scales.ramp_srgb(scales.KE_STOPS, np.linspace(0, 1, len(scales.KE_STOPS)))
    want = np.array([scales.hex_to_srgb(c) for c in scales.KE_STOPS])
    np.testing.assert_allclose(stops, want, atol=1e-9)
    legend = scales.ke_legend(10.0, 1e7)
    assert legend.ticks[0] == (0.0, "10 J") and legend.ticks[-1] == (1.0, "10 MJ")
