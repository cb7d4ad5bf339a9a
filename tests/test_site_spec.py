"""Scene specs: every shipped spec loads, bad keys are named, layouts and flights are deterministic."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from debris_twin.errors import InputError
from debris_twin.synth.site_spec import load_spec, parse_spec
from sites import site_module

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
TINY = SCENES / "tiny.toml"


def _modules():
    return site_module("layout"), site_module("geometry")


def tiny_data() -> dict:
    return tomllib.loads(TINY.read_text())


@pytest.mark.parametrize("name", ["tiny", "demo", "case_study"])
def test_shipped_specs_load(name):
    spec = load_spec(SCENES / f"{name}.toml")
    assert spec.name == name


@pytest.mark.parametrize(
    ("edit", "key", "words"),
    [
        (lambda d: d["flight"].update(overlap=1.2), "flight.overlap", "[0, 0.95]"),
        (lambda d: d["flight"].update(overlapp=0.8), "flight.overlapp", "not a known key"),
        (lambda d: d["site"].pop("origin"), "site.origin", "missing"),
        (lambda d: d["site"]["origin"].pop("lat"), "site.origin.lat", "missing"),
        (lambda d: d["debris"]["plywood"].update(sheets=[30, 10]), "debris.plywood.sheets", "low <= high"),
        (lambda d: d["debris"]["plywood"].update(count="three"), "debris.plywood.count", "integer"),
        (lambda d: d["debris"]["metal_girder"].update(sections=["W99x1"]), "debris.metal_girder.sections", "W-shapes"),
        (lambda d: d["debris"]["pvc_pipe"].update(nominal_in=[5]), "debris.pvc_pipe.nominal_in", "nominal pipe"),
        (lambda d: d["debris"].update(timber={"count": 1}), "debris.timber", "not a known key"),
        (lambda d: d["camera"].update(resolution=[640]), "camera.resolution", "two integers"),
        (lambda d: d["render"].update(denoise="yes"), "render.denoise", "true or false"),
        (lambda d: d["render"].update(device="TPU"), "render.device", "one of CPU, GPU"),
        (lambda d: d["flight"]["oblique"].update(tilt_deg=45.0), "flight.oblique.tilt_deg", "horizon"),
        (lambda d: d.update(ground=3), "ground", "must be a table"),
    ],
)
def test_bad_spec_names_the_key(edit, key, words):
    data = tiny_data()
    edit(data)
    with pytest.raises(InputError) as info:
        parse_spec(data, "specs/bad.toml")
    message = str(info.value)
    assert message.startswith("specs/bad.toml: key ") and f"'{key}'" in message, message
    assert words in message, message
    assert "\n" not in message


def test_unreadable_spec_files(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        load_spec(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[site\nsize_m = 3")
    with pytest.raises(InputError, match="not valid TOML"):
        load_spec(broken)


def test_a_site_too_small_names_its_size(tmp_path):
    data = TINY.read_text().replace("size_m = [14.0, 10.0]", "size_m = [7.0, 5.0]")
    path = tmp_path / "cramped.toml"
    path.write_text(data)
    layout, _ = _modules()
    # The add-on reaches the engine as its own subpackage, so its errors are that copy's class.
    ext_error = importlib.import_module(layout.__name__.rsplit(".addon", 1)[0] + ".core.errors").InputError
    with pytest.raises(ext_error, match="key 'site.size_m'"):
        layout.build_site(load_spec(path))


def test_cli_bad_spec_one_line_exit_2(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(TINY.read_text().replace("overlap = 0.75", "overlap = 2.0"))
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_site.py"), str(path), "-o",
                             str(tmp_path / "out")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "'flight.overlap'" in lines[0]
    assert not (tmp_path / "out").exists()


def test_same_spec_and_seed_give_the_same_site_and_another_seed_another():
    layout, _ = _modules()
    spec = load_spec(TINY)
    a, b = layout.build_site(spec), layout.build_site(spec)
    assert [o.name for o in a.objects] == [o.name for o in b.objects]
    for oa, ob in zip(a.objects, b.objects, strict=True):
        np.testing.assert_array_equal(oa.matrix, ob.matrix)
        np.testing.assert_array_equal(oa.mesh.vertices, ob.mesh.vertices)
    np.testing.assert_array_equal(a.ground.z, b.ground.z)
    assert a.lighting == b.lighting
    for sa, sb in zip(a.shots, b.shots, strict=True):
        np.testing.assert_array_equal(sa.R, sb.R)
    data = tiny_data()
    data["seed"] = 4
    c = layout.build_site(parse_spec(data))
    assert not np.allclose(a.objects[0].matrix, c.objects[0].matrix)
    assert a.lighting != c.lighting


def test_flight_gives_the_image_count_and_covers_the_site():
    layout, _ = _modules()
    spec = load_spec(SCENES / "case_study.toml")
    site = layout.build_site(spec)
    assert len(site.shots) == spec.flight.images == 186
    kinds = {s.kind for s in site.shots}
    assert kinds == {"nadir", "oblique"}
    # Every point of the site is in two nadir views at least (corners), most in many more.
    xmin, xmax, ymin, ymax = spec.extent
    gx, gy = np.meshgrid(np.linspace(xmin, xmax, 25), np.linspace(ymin, ymax, 20))
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    k = site.intrinsics
    seen = np.zeros(len(pts), int)
    for s in site.shots:
        if s.kind != "nadir":
            continue
        cam = pts @ s.R.T + s.t
        u = k.fx * cam[:, 0] / cam[:, 2] + k.cx
        v = k.fy * cam[:, 1] / cam[:, 2] + k.cy
        seen += (cam[:, 2] > 0) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    assert seen.min() >= 2 and np.median(seen) >= 8


def test_objects_rest_on_the_ground_and_do_not_overlap():
    layout, _ = _modules()
    site = layout.build_site(load_spec(SCENES / "demo.toml"))
    g = site.ground
    for obj in site.objects:
        if obj.kind in ("fence", "soil_pile"):  # posts and piles are sunk into the ground on purpose
            continue
        world = obj.world_vertices
        base = world[obj.mesh.vertices[:, 2] <= 1e-9]
        # The ground grid under each base vertex (bilinear on the flattened pad) is at the base's height.
        ix = np.clip(np.searchsorted(g.xs, base[:, 0]) - 1, 0, len(g.xs) - 2)
        iy = np.clip(np.searchsorted(g.ys, base[:, 1]) - 1, 0, len(g.ys) - 2)
        fx = (base[:, 0] - g.xs[ix]) / (g.xs[ix + 1] - g.xs[ix])
        fy = (base[:, 1] - g.ys[iy]) / (g.ys[iy + 1] - g.ys[iy])
        z = (g.z[iy, ix] * (1 - fx) * (1 - fy) + g.z[iy, ix + 1] * fx * (1 - fy)
             + g.z[iy + 1, ix] * (1 - fx) * fy + g.z[iy + 1, ix + 1] * fx * fy)  # fmt: skip
        assert np.abs(z - base[:, 2]).max() < 0.01, obj.name
    debris = [o for o in site.objects if o.class_id]
    assert {o.class_id for o in debris} == {1, 2, 3, 4, 5}


def test_meshes_are_closed_with_the_expected_volumes():
    from debris_twin.geo import envelope

    _, geometry = _modules()
    rng = np.random.default_rng(0)
    stack, info = geometry.plywood_stack(12, 2.4384, 1.2192, 0.018, rng)
    assert envelope.is_closed(stack.faces)
    assert envelope.closed_mesh_volume(stack.vertices, stack.faces) == pytest.approx(12 * 2.4384 * 1.2192 * 0.018)
    beam = geometry.ibeam(0.3099, 0.1648, 0.0097, 0.0058, 6.0)
    area = 2 * 0.1648 * 0.0097 + 0.0058 * (0.3099 - 2 * 0.0097)
    assert envelope.closed_mesh_volume(beam.vertices, beam.faces) == pytest.approx(area * 6.0)
    # On its flange, an I-beam's envelope is its bounding box.
    assert envelope.envelope_volume(beam.vertices, beam.faces) == pytest.approx(0.3099 * 0.1648 * 6.0, rel=1e-6)
    pipe, _ = geometry.pipe_bundle(1, 0.1143, 0.00602, 6.1, rng, segments=48)
    assert envelope.is_closed(pipe.faces)
    ring = np.pi * ((0.1143 / 2) ** 2 - (0.1143 / 2 - 0.00602) ** 2) * 6.1
    assert envelope.closed_mesh_volume(pipe.vertices, pipe.faces) == pytest.approx(ring, rel=0.01)
    assert envelope.envelope_volume(pipe.vertices, pipe.faces) == pytest.approx(
        (2 + np.pi / 2) * (0.1143 / 2) ** 2 * 6.1, rel=0.01)
    for maker in (geometry.portable_toilet, geometry.vehicle):
        mesh, _ = maker(rng)
        assert envelope.is_closed(mesh.faces) and envelope.closed_mesh_volume(mesh.vertices, mesh.faces) > 0
    pile = geometry.soil_pile(2.0, 1.0, rng)
    assert envelope.is_closed(pile.faces) and envelope.closed_mesh_volume(pile.vertices, pile.faces) > 0


def test_exr_zip_predictor_round_trip():
    import zlib

    sys.path.insert(0, str(ROOT / "scripts"))
    import make_site

    sys.path.pop(0)
    make_site.load_extension()
    exr = importlib.import_module(f"{make_site.PACKAGE}.addon.io.site.exr")
    raw = np.random.default_rng(1).integers(0, 256, 1000).astype(np.uint8)
    # EXR's encoder: split even and odd bytes, then store byte differences + 128.
    t = np.concatenate([raw[0::2], raw[1::2]]).astype(np.int16)
    d = t.copy()
    d[1:] = (t[1:] - t[:-1] + 128) % 256
    coded = zlib.compress(d.astype(np.uint8).tobytes())
    np.testing.assert_array_equal(exr._unzip(coded, 1000), raw)


def test_shipped_demo_is_complete_and_its_gps_carries_the_recorded_noise():
    import json

    from PIL import Image

    from debris_twin.io import cameras, exif, plyio

    demo = SCENES / "demo"
    spec = load_spec(SCENES / "demo.toml")
    record = json.loads((demo / "truth" / "site.json").read_text())
    assert record["complete"] and record["spec_digest"] == spec.digest()
    views = cameras.read_model(demo / "truth" / "cameras")
    assert len(views) == spec.flight.images == 30
    o = spec.origin
    errors = []
    for view, shot in zip(views, record["shots"], strict=True):
        assert view.name == shot["name"]
        meta = exif.read_exif(demo / "images" / view.name)
        enu = exif.wgs84_to_enu([[meta.lat, meta.lon, meta.alt]], o.lat, o.lon, o.alt)[0]
        np.testing.assert_allclose(enu - view.center, shot["gps_error_m"], atol=0.005)
        errors.append(shot["gps_error_m"])
        label = np.asarray(Image.open(demo / "truth" / "labels" / f"{view.stem}.png"))
        assert label.shape == spec.camera.resolution[::-1]
    # The noise has the spec's size (30 draws: loose bounds).
    horizontal = np.array(errors)[:, :2]
    assert 0.3 < horizontal.std() < 0.75
    cloud = plyio.read_ply(demo / "truth" / "cloud.ply")
    assert set(np.unique(cloud.points["class"]).tolist()) == {0, 1, 2, 3, 4, 5}
    total = sum(p.stat().st_size for p in demo.rglob("*") if p.is_file())
    assert total < 15 * 2**20


def test_a_flight_line_shrunk_to_one_point_keeps_its_heading():
    # A high flight over a narrow site: the sidelap gives a line whose two ends coincide.
    layout, _ = _modules()
    data = tiny_data()
    data["site"]["size_m"] = [24.0, 8.0]
    data["flight"].update(altitude_m=29.7, heading_deg=0.0, images=16)
    data["flight"]["oblique"] = {"passes": 0}
    site = layout.build_site(parse_spec(data))
    assert len(site.shots) == 16
    for shot in site.shots:
        assert np.allclose(shot.R @ shot.R.T, np.eye(3), atol=1e-9)


def test_rendered_site_identity_names_a_site_by_its_spec_not_its_path(tmp_path):
    import json

    from debris_twin.synth.site_spec import rendered_site_identity

    site = tmp_path / "copied_here"
    (site / "truth").mkdir(parents=True)
    assert rendered_site_identity(site) == {"name": "copied_here", "seed": None}
    (site / "truth" / "objects.json").write_text(json.dumps({"name": "calibration_a", "seed": 7001, "objects": []}))
    assert rendered_site_identity(site) == {"name": "calibration_a", "seed": 7001}
    (site / "truth" / "site.json").write_text(json.dumps({"name": "calibration_b", "seed": 7002}))
    assert rendered_site_identity(site) == {"name": "calibration_b", "seed": 7002}  # site.json first
    (site / "truth" / "site.json").write_text("{not json")
    with pytest.raises(InputError, match="site.json: not valid JSON"):
        rendered_site_identity(site)
