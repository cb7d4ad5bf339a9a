"""The add-on imports LAS and LAZ (a debris-twin export, or another tool's classified cloud) as it imports
the PLY: the same points, attributes and values, and the same place on Earth, without pyproj (which
Blender's Python has not), with laspy and lazrs from the extension's own wheels."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from debris_twin.io import lasio, plyio, tables  # noqa: E402
from debris_twin.stages.export import write_las  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
from blender_entry import PACKAGE, load_extension  # noqa: E402

load_extension()
cloudmod = importlib.import_module(f"{PACKAGE}.addon.cloud")
cloudprep = importlib.import_module(f"{PACKAGE}.addon.io.cloudprep")
InputError = importlib.import_module(f"{PACKAGE}.core.errors").InputError
BLENDER_EXT = Path(bpy.utils.system_resource("SCRIPTS")) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"

CLASSES = tables.load_classes()
UTM_OFFSET = (581_000.0, 2_849_500.0, 2.0)  # WGS 84 / UTM 17N, Miami


def risk_cloud(geo: plyio.GeoOrigin, seed: int = 0) -> plyio.PointCloud:
    """A small risk cloud: ground and one 2 m square of each debris class, with every property a risk
    PLY has (colour, class, confidence, views, instance, volume, energies per category)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(np.arange(0, 20, 0.25), np.arange(0, 12, 0.25)), -1).reshape(-1, 2)
    xyz, cls, inst = [np.column_stack([g, rng.normal(0, 0.02, len(g))])], [np.zeros(len(g), np.uint8)], [
        np.full(len(g), -1, np.int32)]  # fmt: skip
    for k, debris in enumerate(CLASSES.debris):
        s = np.arange(-1, 1, 0.1) + 0.05
        top = np.stack(np.meshgrid(s + 2 + 3.5 * k, s + 6), -1).reshape(-1, 2)
        xyz.append(np.column_stack([top, np.full(len(top), 0.8)]))
        cls.append(np.full(len(top), debris.id, np.uint8))
        inst.append(np.full(len(top), k + 1, np.int32))
    xyz = np.concatenate(xyz)
    n = len(xyz)
    instance = np.concatenate(inst)
    fields = {c: rng.integers(0, 256, n).astype(np.uint8) for c in ("red", "green", "blue")}
    fields.update({
        "class": np.concatenate(cls), "confidence": rng.uniform(0.3, 1.0, n).astype(np.float32),
        "n_views": rng.integers(0, 40, n).astype(np.uint16), "instance": instance,
        "volume": np.where(instance > 0, 0.5 * instance, 0.0).astype(np.float32),
    })  # fmt: skip
    for c in range(1, 6):
        fields[f"ke_cat{c}"] = np.where(instance > 0, 1e3 * c * instance, 0.0).astype(np.float32)
    return plyio.PointCloud(plyio.make_points(xyz, **fields), geo, {"stage": "risk"})


def attributes(obj) -> dict[str, np.ndarray]:
    out = {}
    for a in json.loads(obj["dt_attributes"]):
        layer = obj.data.attributes[a["name"]]
        if a["type"] == "BYTE_COLOR":
            values = np.empty(4 * len(layer.data), np.float32)
            layer.data.foreach_get("color_srgb", values)
        else:
            values = np.empty(len(layer.data), np.float32 if a["type"] == "FLOAT" else np.int32)
            layer.data.foreach_get("value", values)
        out[a["name"]] = values
    return out


def positions(obj) -> np.ndarray:
    pos = np.empty(3 * len(obj.data.vertices), np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", pos)
    return pos.reshape(-1, 3).astype(np.float64) + np.array(obj["dt_local_shift"])


@pytest.fixture
def fresh():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_import_gives_the_ply_imports_points_and_attributes(fresh, tmp_path, suffix):
    cloud = risk_cloud(plyio.GeoOrigin(epsg=32617, offset=UTM_OFFSET))
    plyio.write_ply(tmp_path / "risk.ply", cloud)
    summary = write_las(tmp_path / f"site{suffix}", cloud, CLASSES)
    assert summary["points"] == len(cloud)
    ply, ply_warnings = cloudmod.import_cloud(tmp_path / "risk.ply")
    las, las_warnings = cloudmod.import_cloud(tmp_path / f"site{suffix}")
    assert ply_warnings == [] and las_warnings == []
    assert len(las.data.vertices) == len(ply.data.vertices) == len(cloud) == las["dt_points_in_file"]
    got, want = attributes(las), attributes(ply)
    # Every property the export carries comes back under its name and Blender type, with its values: the
    # class through its ASPRS code, colour through 16 bits, the extra bytes as they were.
    spec = {a["name"]: a["type"] for a in json.loads(ply["dt_attributes"])}
    assert {a["name"]: a["type"] for a in json.loads(las["dt_attributes"])} == spec
    for name in spec:
        if name == cloudprep.SPACING_ATTRIBUTE:
            # derived from the positions, which the LAS holds to a millimetre: the voxels near a border differ
            assert np.mean(got[name] == want[name]) > 0.95, name
            continue
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    # The same place: local + the origin's offset is the UTM position, to the LAS file's millimetre.
    ply_geo = plyio.GeoOrigin.from_json(ply["geo_origin"], "ply")
    las_geo = plyio.GeoOrigin.from_json(las["geo_origin"], "las")
    assert las_geo.epsg == ply_geo.epsg == 32617 and las_geo.crs is None
    placed = positions(las) + np.array(las_geo.offset)
    np.testing.assert_allclose(placed, positions(ply) + np.array(ply_geo.offset), rtol=0, atol=6e-4)
    # The modifier starts as the PLY's does: energy colouring on the same scale.
    nodes = importlib.import_module(f"{PACKAGE}.addon.nodes")
    for key in ("Mode", "KE min", "KE max", "Volume max", "Wind speed"):
        assert nodes.get_input(las, key) == pytest.approx(nodes.get_input(ply, key)), key


def test_las_from_a_geographic_origin_keeps_every_value(fresh, tmp_path):
    """A cloud around a WGS84 origin is exported in its UTM zone: the values are the same, the positions
    those of the UTM export (another frame: the add-on draws where the file says)."""
    cloud = risk_cloud(plyio.GeoOrigin(lat=46.78312345678901, lon=-92.10612345678901, alt=183.25), seed=1)
    plyio.write_ply(tmp_path / "risk.ply", cloud)
    write_las(tmp_path / "site.las", cloud, CLASSES)
    las, _ = cloudmod.import_cloud(tmp_path / "site.las")
    got = attributes(las)
    for name in cloud.names:
        if name not in "xyz":
            np.testing.assert_array_equal(got[name], np.asarray(cloud.points[name]), err_msg=name)
    engine = lasio.las_to_cloud(tmp_path / "site.las")
    assert plyio.GeoOrigin.from_json(las["geo_origin"], "las") == engine.geo
    np.testing.assert_allclose(positions(las), engine.xyz, rtol=0, atol=1e-5)


def _write_las(path: Path, xyz: np.ndarray, *, wkt: str | None = None, geokeys: dict[int, int] | None = None,
               codes: np.ndarray | None = None) -> None:  # fmt: skip
    """A LAS as other tools write one: coordinates in the CRS's own units, its WKT or GeoTIFF keys."""
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")  # 6 and up: 8-bit classes (debris codes are 64-68)
    header.offsets = np.floor(xyz.min(axis=0))
    geographic = xyz[:, 0].max() - xyz[:, 0].min() < 1  # degrees: a hundred-millionth is a millimetre
    header.scales = np.array([1e-8, 1e-8, 0.001] if geographic else [0.001, 0.001, 0.001])
    if wkt:
        header.global_encoding.wkt = True
        header.vlrs.append(laspy.vlrs.known.WktCoordinateSystemVlr(wkt))
    if geokeys:
        vlr = laspy.vlrs.known.GeoKeyDirectoryVlr()
        vlr.geo_keys = [laspy.vlrs.known.GeoKeyEntryStruct(id=k, tiff_tag_location=0, count=1, value_offset=v)
                        for k, v in sorted(geokeys.items())]  # fmt: skip
        vlr.geo_keys_header.number_of_keys = len(vlr.geo_keys)
        header.vlrs.append(vlr)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if codes is None:  # ground, and one point of the first debris class
        codes = np.full(len(xyz), 2, np.uint8)
        codes[0] = CLASSES.debris[0].asprs_code
    las.classification = codes
    las.write(str(path))


@pytest.mark.parametrize("spec", ["EPSG:32617", "EPSG:6346+5703", "EPSG:2236", "EPSG:2236+6360", "EPSG:4326"])
@pytest.mark.parametrize("form", ["WKT1_GDAL", "WKT2_2019"])
def test_crs_read_without_pyproj_is_the_engines(tmp_path, monkeypatch, spec, form):
    """The add-on's own reading of the file's CRS (no pyproj in Blender) places the cloud where the engine's
    lasio.las_to_cloud does: the same local metres (feet scaled), code, offset and compound CRS."""
    import pyproj

    crs = pyproj.CRS.from_user_input(spec)
    rng = np.random.default_rng(3)
    if spec == "EPSG:4326":
        xyz = np.column_stack([-80.1918 + rng.uniform(0, 2e-4, 500), 25.7617 + rng.uniform(0, 2e-4, 500),
                               rng.uniform(0, 3, 500)])  # fmt: skip
    else:
        base = (920_000.0, 512_000.0, 10.0) if "2236" in spec else (581_000.0, 2_849_500.0, 2.0)
        xyz = np.array(base) + rng.uniform(0, 30, (500, 3))
    path = tmp_path / "other.las"
    _write_las(path, xyz, wkt=crs.to_wkt(form))
    engine = lasio.las_to_cloud(path)
    monkeypatch.setitem(sys.modules, "pyproj", None)  # as in Blender: any import of pyproj fails
    cloud, warnings = cloudprep.read_las(path, CLASSES)
    monkeypatch.undo()
    assert warnings == []
    np.testing.assert_allclose(cloud.xyz, engine.xyz, rtol=0, atol=1e-6)
    if engine.geo.offset is None:
        assert cloud.geo.to_json() == engine.geo.to_json()  # WGS84 lat, lon, alt about the centroid
    else:
        assert (cloud.geo.epsg, cloud.geo.offset) == (engine.geo.epsg, engine.geo.offset)
        if "+" in spec:
            assert cloud.geo.crs == engine.geo.crs == spec
        else:
            assert cloud.geo.crs is None and engine.geo.crs is None
    assert cloud.points["class"][0] == CLASSES.debris[0].id and (cloud.points["class"][1:] == 0).all()


def test_crs_from_geotiff_keys_and_classes_from_codes(tmp_path):
    """An older LAS 1.2 names its CRS by GeoTIFF keys (with the unit key, US survey feet here) and its classes
    by code: debris at the class table's asprs_code, everything else background."""
    codes = np.array([d.asprs_code for d in CLASSES.debris] + [1, 2, 6, 9], np.uint8)
    xyz = np.array([920_000.0, 512_000.0, 10.0]) + np.arange(len(codes))[:, None] * np.array([1.0, 2.0, 0.5])
    path = tmp_path / "old.las"
    _write_las(path, xyz, geokeys={3072: 2236, 3076: 9003}, codes=codes)
    cloud, warnings = cloudprep.read_las(path, CLASSES)
    assert warnings == []
    engine = lasio.las_to_cloud(path)
    np.testing.assert_allclose(cloud.xyz, engine.xyz, rtol=0, atol=1e-6)
    assert (cloud.geo.epsg, cloud.geo.offset) == (2236, engine.geo.offset)
    assert cloud.points["class"].tolist() == [d.id for d in CLASSES.debris] + [0, 0, 0, 0]
    # Without the unit key the file does not say: metres, and a warning that says so.
    _write_las(path, xyz, geokeys={3072: 2236})
    _, warnings = cloudprep.read_las(path, CLASSES)
    assert warnings and "without its unit" in warnings[0]


def test_laz_without_lazrs_says_so_in_one_line(fresh, tmp_path, monkeypatch):
    import laspy

    cloud = risk_cloud(plyio.GeoOrigin(epsg=32617, offset=UTM_OFFSET))
    write_las(tmp_path / "site.laz", cloud, CLASSES)
    monkeypatch.setattr(laspy.LazBackend, "detect_available", staticmethod(lambda: ()))
    with pytest.raises(InputError, match=r"site\.laz: LAZ needs the lazrs package") as err:
        cloudmod.import_cloud(tmp_path / "site.laz")
    assert "\n" not in str(err.value)
    with pytest.raises(InputError, match="unreadable LAS/LAZ"):
        (tmp_path / "broken.las").write_bytes(b"LASF" + bytes(200))
        cloudmod.import_cloud(tmp_path / "broken.las")


def test_installed_extension_imports_laz_with_its_own_wheels_and_no_pyproj(tmp_path):
    """Installed from its zip, the extension reads a LAZ through File > Import with the laspy and lazrs its
    manifest lists, pyproj blocked as Blender's Python lacks it. (Blender puts the extensions' site-packages
    first on sys.path; bpy as a module puts this environment's first, so the probe does what Blender does.)"""
    build = subprocess.run([sys.executable, str(BLENDER_EXT), "build", "--source-dir", str(ROOT), "--output-dir",
                            str(tmp_path)], capture_output=True, text=True, timeout=180)  # fmt: skip
    assert build.returncode == 0, build.stdout + build.stderr
    (zip_path,) = tmp_path.glob("debris_twin-*.zip")
    cloud = risk_cloud(plyio.GeoOrigin(epsg=32617, offset=UTM_OFFSET))
    laz = tmp_path / "site.laz"
    write_las(laz, cloud, CLASSES)
    probe = f"""
import sys
sys.modules["pyproj"] = None
import bpy, json
from pathlib import Path
r = bpy.ops.extensions.package_install_files(filepath={str(zip_path)!r}, repo="user_default",
                                             enable_on_install=True)
ext = Path(bpy.utils.user_resource("EXTENSIONS")).resolve()
(site,) = ext.glob(".local/lib/python*/site-packages")
out = {{"install": sorted(r), "installed": sorted(p.name for p in site.iterdir()),
        "not_loaded": "laspy" not in sys.modules and "lazrs" not in sys.modules}}
sys.path.insert(0, str(site))
out["import"] = sorted(bpy.ops.debris_twin.import_cloud(filepath={str(laz)!r}))
obj = bpy.context.active_object
out["points"] = len(obj.data.vertices)
out["epsg"] = obj["geo_epsg"]
import laspy, lazrs
out["laspy"] = Path(laspy.__file__).resolve().is_relative_to(site)
out["lazrs"] = Path(lazrs.__file__).resolve().is_relative_to(site)
print("RESULT" + json.dumps(out))
"""
    home = tmp_path / "home"
    home.mkdir()
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300,
                         env=dict(os.environ, HOME=str(home)))  # fmt: skip
    line = next((x for x in res.stdout.splitlines() if x.startswith("RESULT")), None)
    assert line is not None, res.stdout + res.stderr
    out = json.loads(line[len("RESULT") :])
    assert out["install"] == ["FINISHED"] and out["import"] == ["FINISHED"], out
    assert out["points"] == len(cloud) and out["epsg"] == 32617
    assert {"laspy", "lazrs", "plyfile.py"} <= set(out["installed"]) and out["not_loaded"], out
    assert out["laspy"] and out["lazrs"], out
