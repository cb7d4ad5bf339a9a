"""Hard negatives: the [hard_negatives] spec table, their layout (class 0, in range, clear of debris), specs
without them unchanged, one small render of two of them on the photo-textured ground, and the camera
effects ([camera_effects]) on their own and in that render."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from debris_twin.errors import InputError
from debris_twin.synth.site_spec import load_spec, parse_spec
from sites import site_module

ROOT = Path(__file__).resolve().parent.parent
SCENES = ROOT / "scenes"
HN = SCENES / "hard_negatives.toml"
HN_DEBRIS = SCENES / "hard_negatives_debris.toml"
KINDS = ("culvert", "precast_box", "manhole", "rock", "rubble_pile", "road", "tyre_track", "puddle", "tree_shadow",
         "litter")  # fmt: skip


def _layout():
    return site_module("layout")


def _data(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def test_the_specs_parse_with_every_kind_and_no_debris_in_the_first():
    spec = load_spec(HN)
    for kind in KINDS:
        table = getattr(spec.hard_negatives, kind)
        assert table.count + getattr(table, "stacks", 0) > 0, kind
    assert spec.hard_negatives.culvert.stacks > 0
    assert spec.plywood.count == spec.metal_girder.count == spec.portable_toilet.count == 0
    assert spec.pvc_pipe.singles + spec.pvc_pipe.bundles + spec.metal_pipe.singles + spec.metal_pipe.bundles == 0
    mixed = load_spec(HN_DEBRIS)
    assert mixed.hard_negatives == spec.hard_negatives
    assert mixed.plywood.count == mixed.metal_girder.count == mixed.portable_toilet.count == mixed.pvc_pipe.bundles == 1


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["hard_negatives"]["rock"].update(colour="grey"), "'hard_negatives.rock.colour'"),
    (lambda d: d["hard_negatives"].update(boulders={"count": 1}), "'hard_negatives.boulders'"),
    (lambda d: d["hard_negatives"]["culvert"].update(diameter_m=[1.5, 0.3]), "'hard_negatives.culvert.diameter_m'"),
    (lambda d: d["hard_negatives"]["road"].update(edge="ramp"), "'hard_negatives.road.edge'"),
    (lambda d: d["hard_negatives"]["precast_box"].update(count=-1), "'hard_negatives.precast_box.count'"),
])  # fmt: skip
def test_a_bad_hard_negative_key_is_named(edit, key):
    data = _data(HN)
    edit(data)
    with pytest.raises(InputError, match=key):
        parse_spec(data, "hn.toml")


def test_every_kind_is_placed_as_background_with_sizes_in_range():
    layout = _layout()
    spec = load_spec(HN)
    site = layout.build_site(spec)
    assert all(o.class_id == 0 for o in site.objects)
    kinds = {o.name.rsplit("_", 1)[0] for o in site.objects}
    assert kinds == set(KINDS)
    hn = spec.hard_negatives
    counts = {kind: sum(o.name.startswith(kind + "_") for o in site.objects) for kind in KINDS}
    assert counts["culvert"] == hn.culvert.count + hn.culvert.stacks and counts["rock"] == hn.rock.count

    def within(value: float, span: tuple) -> bool:
        return span[0] - 1e-9 <= value <= span[1] + 1e-9

    for o in site.objects:
        d = o.details
        if o.kind in ("culvert", "culvert_stack"):
            assert within(d["diameter_m"], hn.culvert.diameter_m) and within(d["length_m"], hn.culvert.length_m)
            assert d["pipes"] == 1 if o.kind == "culvert" else within(d["pipes"], hn.culvert.stack_size)
            lo, hi = o.mesh.bounds
            assert hi[2] - lo[2] >= d["diameter_m"] - 1e-6  # resting on the ground, at least one pipe high
        elif o.kind == "precast_box":
            assert all(within(s, hn.precast_box.side_m) for s in d["side_m"])
            assert within(d["height_m"], hn.precast_box.height_m)
        elif o.kind == "manhole_ring":
            assert within(d["diameter_m"], hn.manhole.diameter_m) and within(d["height_m"], hn.manhole.height_m)
        elif o.kind == "rock":
            lo, hi = o.mesh.bounds
            assert within(d["size_m"], hn.rock.size_m)
            assert max(hi[0] - lo[0], hi[1] - lo[1]) == pytest.approx(d["size_m"])
        elif o.kind == "road":
            assert within(d["width_m"], hn.road.width_m) and within(d["length_m"], hn.road.length_m)
        elif o.kind == "puddle":
            assert within(d["radius_m"], hn.puddle.radius_m)
        elif o.kind == "litter":
            assert within(d["pieces"], hn.litter.pieces)
        # Everything but the tree (standing where its shadow falls) lies inside the site.
        if o.kind != "tree_shadow":
            xy = o.world_vertices[:, :2]
            xmin, xmax, ymin, ymax = spec.extent
            assert xy[:, 0].min() >= xmin - 0.05 and xy[:, 0].max() <= xmax + 0.05, o.name
            assert xy[:, 1].min() >= ymin - 0.05 and xy[:, 1].max() <= ymax + 0.05, o.name
        assert len(o.mesh.faces) > 0, o.name
    # The flat kinds are draped just above the finished ground, never under it.
    g = site.ground
    for o in site.objects:
        if o.kind in ("puddle", "tyre_track"):
            v = o.world_vertices
            ix = np.clip(np.searchsorted(g.xs, v[:, 0]) - 1, 0, len(g.xs) - 2)
            iy = np.clip(np.searchsorted(g.ys, v[:, 1]) - 1, 0, len(g.ys) - 2)
            top = v[:, 2] > g.z[iy, ix].min() - 1.0
            assert top.all(), o.name


def test_hard_negatives_keep_clear_of_debris_and_leave_it_where_it_was():
    layout = _layout()
    data = _data(HN_DEBRIS)
    site = layout.build_site(parse_spec(data, str(HN_DEBRIS)))
    debris = [o for o in site.objects if o.class_id]
    negatives = [o for o in site.objects if o.name.rsplit("_", 1)[0] in KINDS and o.kind != "tree_shadow"]
    assert len(debris) == 4 and len(negatives) > 20
    for d in debris:
        lo, hi = d.mesh.bounds
        inverse = np.linalg.inv(d.matrix)
        for n in negatives:
            local = n.world_vertices @ inverse[:3, :3].T + inverse[:3, 3]
            inside = ((local[:, 0] > lo[0]) & (local[:, 0] < hi[0]) & (local[:, 1] > lo[1]) & (local[:, 1] < hi[1]))
            assert not inside.any(), (d.name, n.name)
    # The debris stands exactly where it stands without the hard negatives (their own random streams).
    del data["hard_negatives"]
    bare = layout.build_site(parse_spec(data, str(HN_DEBRIS)))
    assert [o.name for o in bare.objects] == [o.name for o in debris]
    for a, b in zip(bare.objects, debris, strict=True):
        np.testing.assert_array_equal(a.matrix, b.matrix)
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        assert a.id == b.id and a.tint == b.tint


def test_specs_without_hard_negatives_keep_their_layout_and_digest():
    layout = _layout()
    spec = load_spec(SCENES / "demo.toml")
    record = json.loads((SCENES / "demo" / "truth" / "site.json").read_text())
    assert spec.digest() == record["spec_digest"]
    truth = json.loads((SCENES / "demo" / "truth" / "objects.json").read_text())["objects"]
    site = layout.build_site(spec)
    placed = {o.name: o for o in site.objects}
    assert {t["name"] for t in truth} - {"ground"} == set(placed)
    for t in truth:
        if t["name"] != "ground":
            assert t["id"] == placed[t["name"]].id
            np.testing.assert_allclose(t["pose"]["position_m"], placed[t["name"]].matrix[:3, 3], rtol=0, atol=1e-9)
    # An explicit [hard_negatives] table of zero counts is the same spec.
    data = _data(SCENES / "demo.toml")
    data["hard_negatives"] = {"rock": {"count": 0}, "road": {"count": 0, "edge": "drop"}}
    same = parse_spec(data, str(SCENES / "demo.toml"))
    assert same.digest() != spec.digest()  # a non-default key counts, as any other key does
    data["hard_negatives"] = {"rock": {"count": 0}}
    assert parse_spec(data, str(SCENES / "demo.toml")).digest() == spec.digest()
    again = layout.build_site(same)
    for a, b in zip(site.objects, again.objects, strict=True):
        np.testing.assert_array_equal(a.matrix, b.matrix)
    np.testing.assert_array_equal(site.ground.z, again.ground.z)


SMALL = """
name = "hn_small"
seed = 5
[site]
size_m = [7.0, 5.0]
origin = { lat = 29.76, lon = -95.37, alt = 15.0 }
[ground]
relief_m = 0.02
texture = "photo"
[hard_negatives.precast_box]
count = 1
open_top = 1.0
lid = 0.0
[hard_negatives.puddle]
count = 1
radius_m = [0.6, 0.6]
[flight]
altitude_m = 12.0
images = 2
margin_m = 1.0
[camera]
resolution = [160, 120]
[render]
samples = 1
cloud_stride = 4
[output]
blend = false
"""


def _render_small(tmp_path: Path, name: str, extra: str = "") -> Path:
    spec = tmp_path / f"{name}.toml"
    spec.write_text(SMALL + extra)
    out = tmp_path / name
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_site.py"), str(spec), "-o", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=300)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    return out


def test_a_small_render_labels_the_hard_negatives_background(tmp_path):
    out = _render_small(tmp_path, "site")
    objects = json.loads((out / "truth" / "objects.json").read_text())["objects"]
    ids = {o["kind"]: o["id"] for o in objects}
    assert {"precast_box", "puddle"} <= set(ids)
    assert all(not o["is_debris"] for o in objects)
    seen = set()
    for name in ("0000", "0001"):
        labels = np.array(Image.open(out / "truth" / "labels" / f"{name}.png"))
        instances = np.array(Image.open(out / "truth" / "instances" / f"{name}.png"))
        assert labels.max() == 0
        seen |= set(np.unique(instances).tolist())
        # The water is dark: darker than the ground around it in the photo.
        photo = np.asarray(Image.open(out / "images" / f"{name}.jpg").convert("L"), dtype=float)
        if (instances == ids["puddle"]).sum() > 50:
            assert photo[instances == ids["puddle"]].mean() < photo[instances == 1].mean()
    assert {ids["precast_box"], ids["puddle"]} <= seen
    # The same site through a consumer camera under cloud: the truth is the same, the photo darker in its
    # corners (vignetting) and noisier.
    fx = _render_small(tmp_path, "fx", "[camera_effects]\nvignetting = 0.6\nnoise = 4.0\nmotion_blur_px = 1.0\n"
                                       "haze = 0.05\novercast = 0.8\n")
    for name in ("0000", "0001"):
        for sub in ("labels", "instances"):
            np.testing.assert_array_equal(np.array(Image.open(out / "truth" / sub / f"{name}.png")),
                                          np.array(Image.open(fx / "truth" / sub / f"{name}.png")))  # fmt: skip

    def corner_share(site: Path) -> float:
        photo = np.asarray(Image.open(site / "images" / "0000.jpg").convert("L"), dtype=float)
        return photo[:20, :20].mean() / photo[50:70, 70:90].mean()

    assert corner_share(fx) < 0.8 * corner_share(out)


def _effects():
    _layout()
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import make_site
    finally:
        sys.path.pop(0)
    return importlib.import_module(f"{make_site.PACKAGE}.addon.site.effects")


def test_camera_effects_parse_default_off_and_keep_the_digest():
    data = _data(SCENES / "tiny.toml")
    spec = parse_spec(data, "tiny.toml")
    assert not spec.camera_effects.post and spec.camera_effects.overcast == 0
    data["camera_effects"] = {"vignetting": 0.0}
    assert parse_spec(data, "tiny.toml").digest() == spec.digest()
    data["camera_effects"] = {"vignetting": 0.4, "noise": 3.0, "motion_blur_px": 1.5, "haze": 0.1, "overcast": 0.8}
    fx = parse_spec(data, "tiny.toml")
    assert fx.camera_effects.post and fx.digest() != spec.digest()
    for bad, key in (({"vignette": 0.3}, "'camera_effects.vignette'"), ({"haze": 2.0}, "'camera_effects.haze'")):
        data["camera_effects"] = bad
        with pytest.raises(InputError, match=key):
            parse_spec(data, "tiny.toml")


def test_the_ground_texture_is_a_spec_key_that_leaves_old_digests_alone():
    data = _data(SCENES / "tiny.toml")
    spec = parse_spec(data, "tiny.toml")
    assert spec.ground.texture == "procedural"
    data["ground"]["texture"] = "procedural"
    assert parse_spec(data, "tiny.toml").digest() == spec.digest()
    data["ground"]["texture"] = "photo"
    assert parse_spec(data, "tiny.toml").digest() != spec.digest()
    data["ground"]["texture"] = "satellite"
    with pytest.raises(InputError, match="'ground.texture'"):
        parse_spec(data, "tiny.toml")
    # The tiles ship with the add-on, small, beside the notice that says where they come from.
    textures = ROOT / "addon" / "site" / "textures"
    tiles = sorted(textures.glob("*.jpg"))
    assert {t.stem for t in tiles} == {"asphalt", "grass", "gravel"}
    assert sum(t.stat().st_size for t in tiles) < 1.5e6
    assert all(max(Image.open(t).size) <= 512 for t in tiles)
    notice = (textures / "NOTICE.md").read_text()
    assert all(t.name in notice for t in tiles) and "Toffanin" in (textures / "LICENSE").read_text()


def test_camera_effects_on_a_flat_grey_photo():
    effects = _effects()
    from debris_twin.synth.site_extras import CameraEffects

    grey = np.full((120, 160, 3), 0.5)
    rng = np.random.default_rng(0)
    v = effects.apply(grey, CameraEffects(vignetting=0.5), rng)
    assert v[60, 80].mean() == pytest.approx(0.5, abs=0.01) and v[0, 0].mean() < 0.4
    n = effects.apply(grey, CameraEffects(noise=4.0), rng)
    assert (n - 0.5).std() * 255 == pytest.approx(4.0, rel=0.15)
    haze = effects.apply(np.zeros((4, 4, 3)), CameraEffects(haze=0.3), rng)
    assert (haze > 0.3).all()
    # Motion blur along x spreads a vertical edge over the blur length and leaves a horizontal one sharp.
    edge = np.zeros((40, 40, 3))
    edge[:, 20:] = 1.0
    blurred = effects.apply(edge, CameraEffects(motion_blur_px=6.0), rng, (1.0, 0.0))
    assert 0.05 < blurred[10, 19].mean() < 0.95 and blurred[10, 10].mean() == 0.0
    across = effects.apply(edge, CameraEffects(motion_blur_px=6.0), rng, (0.0, 1.0))
    np.testing.assert_allclose(across, edge, atol=1e-9)


def test_the_extension_zip_carries_the_texture_tiles(tmp_path):
    import zipfile

    cli = Path(sys.executable).parent.parent / "lib" / "python3.11" / "site-packages" / "bpy" / "5.0" / "scripts" / \
        "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"
    if not cli.is_file():
        pytest.skip("Blender's extension CLI is not in this environment")
    build = subprocess.run([sys.executable, str(cli), "build", "--source-dir", str(ROOT), "--output-dir",
                            str(tmp_path)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert build.returncode == 0, build.stdout + build.stderr
    (zip_path,) = tmp_path.glob("debris_twin-*.zip")
    names = set(zipfile.ZipFile(zip_path).namelist())
    tiles = ("asphalt.jpg", "grass.jpg", "gravel.jpg", "NOTICE.md", "LICENSE")
    assert {f"addon/site/textures/{n}" for n in tiles} <= names
    assert {"addon/io/site/negatives.py", "addon/site/effects.py", "core/synth/site_extras.py"} <= names


def test_training_sites_with_hard_negatives_parse_lay_out_and_keep_their_own_seeds():
    """scripts/make_training_sites.py --hard-negatives: the drawn specs are valid, lay out with their debris,
    carry every kind across a few seeds, and never reuse a seed of the first training set or of a test site."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        training = importlib.import_module("make_training_sites")
    finally:
        sys.path.pop(0)
    layout = _layout()
    seen, debris_kinds = set(), set()
    for seed in range(training.HARD_NEGATIVE_SEEDS["train"], training.HARD_NEGATIVE_SEEDS["train"] + 4):
        data = training.add_hard_negatives(training.site_spec(seed, 16, (640, 480)), np.random.default_rng([seed, 17]))
        spec = parse_spec(tomllib.loads(training.dump_toml(data)), f"train_{seed}.toml")
        assert spec.seed == seed
        try:
            site = layout.build_site(spec)
        except InputError as error:  # a draw that does not fit is skipped by the script, as before
            assert "leaves no room" in str(error)
            continue
        names = {o.name.rsplit("_", 1)[0] for o in site.objects if o.class_id == 0}
        seen |= names & set(KINDS)
        debris_kinds |= {o.class_id for o in site.objects if o.class_id != 0}
    assert debris_kinds == {1, 2, 3, 4, 5}  # the debris of the demo's distribution is still there
    assert len(seen) >= 8, seen  # most kinds, in four draws
    first, hard = training.SEEDS, training.HARD_NEGATIVE_SEEDS
    assert hard["train"] > first["train"] + 100 and hard["val"] > first["val"] + 100
    seeds = training.site_seeds(hard["train"], 40) + training.site_seeds(hard["val"], 5)
    scene_seeds = {_data(scene).get("seed") for scene in SCENES.glob("*.toml")}
    assert 2024 in scene_seeds and len(set(seeds)) == 45 and not set(seeds) & scene_seeds
