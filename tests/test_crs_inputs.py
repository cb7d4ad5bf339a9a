"""Inputs in any CRS (issue #30): control points, geo.txt positions and LAS clouds in NAD83(2011) / UTM 17N
(EPSG:6346), Florida East in US survey feet (EPSG:2236), compound horizontal + vertical CRSs and PROJ
strings read to the same places as the same points in WGS84 UTM, and clouds in feet to the same volumes.

The coordinates in each CRS are made here with pyproj's own Transformer (not geo/crs.py, which the
readers use), heights converted to the CRS's vertical unit by hand; geo/crs.py itself is checked against
published projection formulas in tests/test_crs.py.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyproj
import pytest

from debris_twin.errors import InputError
from debris_twin.geo.georef import LocalFrame, parse_crs, read_gcp_file, read_geo_txt
from debris_twin.io import exif
from debris_twin.io.plyio import GeoOrigin, PointCloud, make_points, read_ply, write_ply

US_FT = 1200 / 3937
MM = 1e-3
SITE = Path(__file__).resolve().parents[1] / "scenes" / "demo"
# Miami: the demo site's origin, in UTM 17N and in the Florida East State Plane zone.
ORIGIN = LocalFrame(25.7617, -80.1918, 2.0)
# CRS line -> (metres per horizontal unit, metres per height unit).
CRSS = {
    "EPSG:32617": (1.0, 1.0),  # WGS 84 / UTM 17N: the reference
    "WGS84 UTM 17N": (1.0, 1.0),  # OpenDroneMap's way of naming it
    "EPSG:6346": (1.0, 1.0),  # NAD83(2011) / UTM 17N
    "EPSG:2236": (US_FT, US_FT),  # NAD83 / Florida East (ftUS), heights in the same feet
    "EPSG:6346+5703": (1.0, 1.0),  # NAD83(2011) / UTM 17N + NAVD88 height
    "EPSG:6438+6360": (US_FT, US_FT),  # NAD83(2011) / Florida East (ftUS) + NAVD88 height (ftUS)
    "+proj=utm +zone=17 +datum=NAD83 +units=m +no_defs": (1.0, 1.0),
}


def _compound_wkt() -> str:
    return pyproj.CRS("EPSG:6346+5703").to_wkt("WKT2_2019", pretty=False)


def _in_crs(text: str, lat: np.ndarray, lon: np.ndarray, h_m: np.ndarray) -> np.ndarray:
    """(N, 3) x, y, height in a CRS's own units, by pyproj directly (always x = easting)."""
    crs = pyproj.CRS.from_user_input("EPSG:32617" if text == "WGS84 UTM 17N" else text)
    horizontal = crs.sub_crs_list[0] if crs.is_compound else crs
    x, y = pyproj.Transformer.from_crs(4326, horizontal, always_xy=True).transform(lon, lat)
    h_unit = CRSS.get(text, (1.0, 1.0))[1]
    return np.column_stack([x, y, h_m / h_unit])


def _ground_points(n: int = 6, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(enu, lat, lon, h) of points over a 200 m site around ORIGIN."""
    rng = np.random.default_rng(seed)
    enu = np.column_stack([rng.uniform(-100, 100, n), rng.uniform(-100, 100, n), rng.uniform(-2, 15, n)])
    lat, lon, h = ORIGIN.geodetic_from_enu(enu)
    return enu, lat, lon, h


def _gcp_file(path: Path, header: str, xyz: np.ndarray) -> Path:
    lines = [header]
    for i, (x, y, z) in enumerate(xyz):
        for j, image in enumerate(("a.JPG", "b.JPG")):
            lines.append(f"{x:.5f} {y:.5f} {z:.5f} {100 + 10 * i + j:.2f} {200.5 + i:.2f} {image} gcp{i}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _geo_file(path: Path, header: str, xyz: np.ndarray) -> Path:
    lines = [header] + [f"img{i:02d}.jpg {x:.5f} {y:.5f} {z:.5f}" for i, (x, y, z) in enumerate(xyz)]
    path.write_text("\n".join(lines) + "\n")
    return path


def _enu_of(lat, lon, h) -> np.ndarray:
    return ORIGIN.enu_from_geodetic(np.asarray(lat), np.asarray(lon), np.asarray(h))


# --- Control points and image positions ------------------------------------------------------------


@pytest.mark.parametrize("header", [*CRSS, "compound WKT"])
def test_control_points_in_each_crs_land_where_the_wgs84_utm_ones_do(tmp_path, header):
    enu, lat, lon, h = _ground_points()
    line = _compound_wkt() if header == "compound WKT" else header
    crs_of_points = "EPSG:6346+5703" if header == "compound WKT" else header
    obs = read_gcp_file(_gcp_file(tmp_path / "gcp_list.txt", line, _in_crs(crs_of_points, lat, lon, h)))
    ref = read_gcp_file(_gcp_file(tmp_path / "utm.txt", "EPSG:32617", _in_crs("EPSG:32617", lat, lon, h)))
    assert [(o.name, o.image, o.x, o.y) for o in obs] == [(o.name, o.image, o.x, o.y) for o in ref]
    got = _enu_of([o.lat for o in obs], [o.lon for o in obs], [o.alt for o in obs])
    want = _enu_of([o.lat for o in ref], [o.lon for o in ref], [o.alt for o in ref])
    assert np.abs(got - want).max() < MM, np.abs(got - want).max()
    # And both where the points are, heights in metres whatever unit the file has them in.
    assert np.abs(got - np.repeat(enu, 2, axis=0)).max() < MM


@pytest.mark.parametrize("header", [*CRSS, "compound WKT"])
def test_geo_txt_in_each_crs_reads_to_the_same_lonlat_and_height(tmp_path, header):
    enu, lat, lon, h = _ground_points(12, seed=4)
    line = _compound_wkt() if header == "compound WKT" else header
    crs_of_points = "EPSG:6346+5703" if header == "compound WKT" else header
    path = _geo_file(tmp_path / "geo.txt", line, _in_crs(crs_of_points, lat, lon, h))
    # The engine's reader (georef) and the one of the synthetic-site tools (exif), which runs in Blender.
    by_georef = read_geo_txt(path)
    by_exif = exif.read_geo_txt(path)
    names = [f"img{i:02d}.jpg" for i in range(len(enu))]
    for got in (np.array([(by_georef[n].lat, by_georef[n].lon, by_georef[n].alt) for n in names]),
                np.array([by_exif[n] for n in names])):  # fmt: skip
        assert np.abs(_enu_of(*got.T) - enu).max() < MM


def test_geo_txt_without_heights_and_out_of_range(tmp_path):
    e, n = _in_crs("EPSG:2236", np.array([25.77, 25.78]), np.array([-80.19, -80.2]), np.zeros(2))[0, :2]
    p = tmp_path / "geo.txt"
    p.write_text(f"EPSG:2236\na.jpg {e:.4f} {n:.4f}\n")
    assert read_geo_txt(p)["a.jpg"].alt is None and read_geo_txt(p)["a.jpg"].lat == pytest.approx(25.77, abs=1e-9)
    # A projected CRS PROJ cannot take these through (lon/lat given under a UTM line, far outside).
    p.write_text("EPSG:32617\na.jpg 1e30 1e30 3\n")
    with pytest.raises(InputError, match="cannot be converted"):
        read_geo_txt(p)
    with pytest.raises(InputError, match="cannot be converted"):
        exif.read_geo_txt(p)


@pytest.mark.parametrize("line", ["EPSG:5703", "nonsense", "EPSG:99999", "DJI_0001.JPG 1 2 3"])
def test_a_crs_line_that_is_no_position_crs_is_one_line_error(tmp_path, line):
    p = _gcp_file(tmp_path / "gcp_list.txt", line, np.zeros((3, 3)))
    with pytest.raises(InputError) as info:
        read_gcp_file(p)
    assert str(info.value).startswith(f"{p}: first line must name the CRS") and "\n" not in str(info.value)
    with pytest.raises(InputError):
        exif.read_geo_txt(_geo_file(tmp_path / "geo.txt", line, np.zeros((3, 3))))


def test_crs_of_the_sidecar_files():
    """What used to be refused (6346, 2236, 26917, compound) is read; codes of the horizontal part."""
    assert parse_crs("EPSG:6346", "f").epsg == 6346 and parse_crs("EPSG:6346", "f").utm is None
    assert parse_crs("EPSG:2236", "f").epsg == 2236
    assert parse_crs("EPSG:26917", "f").epsg == 26917
    compound = parse_crs("EPSG:6346+5703", "f")
    assert compound.epsg == 6346 and compound.pyproj_crs.is_compound  # not NAVD88's 5703
    wkt = parse_crs(_compound_wkt(), "f")
    assert wkt.epsg == 6346 and wkt.pyproj_crs.is_compound and wkt == compound
    assert parse_crs("+proj=utm +zone=17 +datum=NAD83 +units=m +no_defs", "f").epsg == 26917
    assert parse_crs("EPSG:32617", "f").utm == (17, False) and parse_crs("WGS84 UTM 17N", "f").epsg == 32617


def test_grs80_proj_string_is_read_as_grs80_not_wgs84(tmp_path):
    """'+proj=utm +zone=17 +ellps=GRS80' names the GRS80 ellipsoid and no datum: not WGS 84 / UTM 17N
    (as it used to be read), nor NAD83 / UTM 17N (which is on GRS80 but names a datum)."""
    text = "+proj=utm +zone=17 +ellps=GRS80 +units=m +no_defs"
    crs = parse_crs(text, "f")
    assert crs.epsg is None and crs.utm is None
    assert crs.pyproj_crs.ellipsoid.inverse_flattening == pytest.approx(298.257222101, abs=1e-9)
    assert "WGS" not in crs.pyproj_crs.datum.name
    # Positions: the GRS80 projection inverted, ~0.1 mm from the WGS84 one at these northings.
    e, n = np.array([580000.0, 585000.0]), np.array([2850000.0, 2855000.0])
    lon_g, lat_g = pyproj.Transformer.from_crs(pyproj.CRS(text).geodetic_crs, 4326, always_xy=True).transform(
        *pyproj.Transformer.from_crs(text, pyproj.CRS(text).geodetic_crs, always_xy=True).transform(e, n)
    )
    lon_w, lat_w = pyproj.Transformer.from_crs(32617, 4326, always_xy=True).transform(e, n)
    gcp = tmp_path / "gcp.txt"
    gcp.write_text(
        f"{text}\n" + "".join(f"{x} {y} 1.0 10 10 a.jpg p{i}\n" for i, (x, y) in enumerate(zip(e, n, strict=True)))
    )
    obs = read_gcp_file(gcp)
    frame = LocalFrame(float(lat_w[0]), float(lon_w[0]), 1.0)
    got = frame.enu_from_geodetic(np.array([o.lat for o in obs]), np.array([o.lon for o in obs]), np.ones(2))
    grs80 = frame.enu_from_geodetic(np.asarray(lat_g), np.asarray(lon_g), np.ones(2))
    wgs84 = frame.enu_from_geodetic(np.asarray(lat_w), np.asarray(lon_w), np.ones(2))
    assert np.abs(got - grs80).max() < 1e-6
    assert np.abs(got - wgs84)[:, 1].min() > 5e-5  # read as WGS84 it would be here


# --- Clouds: GeoOrigin, the PLY header, LAS -----------------------------------------------------------


@pytest.mark.parametrize(
    ("crs", "epsg", "text", "units"),
    [("EPSG:32615", 32615, None, (1.0, 1.0)), (6346, 6346, None, (1.0, 1.0)),
     ("EPSG:2236", 2236, None, (US_FT, US_FT)), ("EPSG:6346+5703", 6346, "EPSG:6346+5703", (1.0, 1.0)),
     ("EPSG:6438+6360", 6438, "EPSG:6438+6360", (US_FT, US_FT)),
     ("+proj=utm +zone=17 +ellps=GRS80 +units=m +no_defs", None, "PROJCRS", (1.0, 1.0))],
)  # fmt: skip
def test_geo_origin_of_any_projected_crs_round_trips_through_the_ply_header(tmp_path, crs, epsg, text, units):
    offset = (920000.0, 512000.0, 10.0)
    geo = GeoOrigin.of_crs(crs, offset)
    assert geo.epsg == epsg and geo.offset == offset and geo.units_m() == units
    assert (geo.crs is None) if text is None else geo.crs.startswith(text)
    local = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 3.0]])
    # Local metres; in the CRS its own units around the offset.
    np.testing.assert_allclose(geo.to_crs(local), np.array(offset) + local / [units[0], units[0], units[1]],
                               rtol=0, atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(geo.from_crs(geo.to_crs(local)), local, rtol=0, atol=1e-9)
    write_ply(tmp_path / "c.ply", PointCloud(make_points(local), geo, {}))
    back = read_ply(tmp_path / "c.ply")
    assert back.geo == geo and back.geo.pyproj_crs() == geo.pyproj_crs()
    header = (tmp_path / "c.ply").read_bytes().split(b"end_header")[0].decode()
    assert header.count("debris_twin_geo") == 1 and ('"crs"' in header) == (text is not None)


def test_old_geo_origins_read_as_before():
    old = GeoOrigin.from_json('{"epsg": 32615, "offset": [576700.0, 5188150.0, 160.0]}', "f")
    assert old == GeoOrigin(epsg=32615, offset=(576700.0, 5188150.0, 160.0)) and old.crs is None
    assert old.crs_text == "EPSG:32615" and old.units_m() == (1.0, 1.0)
    assert GeoOrigin(25.76, -80.19, 2.0).crs_text is None and GeoOrigin(25.76, -80.19, 2.0).to_json() == (
        '{"lat": 25.76, "lon": -80.19, "alt": 2.0}')  # fmt: skip
    with pytest.raises(InputError, match="unreadable geographic origin"):
        GeoOrigin.from_json('{"epsg": 32615, "offset": [1, 2, 3], "crs": 5}', "f")
    with pytest.raises(InputError, match="geographic one"):
        GeoOrigin.of_crs("EPSG:4326", (0.0, 0.0, 0.0))


def _write_las(path: Path, xyz: np.ndarray, crs: pyproj.CRS | None, version: str = "1.4", point_format: int = 6,
               scale: tuple[float, ...] = (0.001, 0.001, 0.001), vertical_key: int | None = None) -> Path:  # fmt: skip
    import laspy

    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array(scale)
    header.offsets = np.floor(xyz.min(axis=0))
    if crs is not None:
        header.add_crs(crs)
    if vertical_key is not None:
        from laspy.vlrs.geotiff import GeoKeyEntryStruct

        directory = next(v for v in header.vlrs if hasattr(v, "geo_keys"))
        key = GeoKeyEntryStruct(id=4096, tiff_tag_location=0, count=1, value_offset=vertical_key)
        directory.geo_keys.append(key)
        directory.geo_keys_header.number_of_keys = len(directory.geo_keys)
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(str(path))
    return path


def test_las_in_us_feet_gives_the_same_volumes(tmp_path):
    from debris_twin.io.lasio import las_to_cloud
    from debris_twin.io.tables import load_classes
    from debris_twin.stages.measure import measure_cloud
    from sites import standard_site

    _, cloud = standard_site(0.0)
    classes = load_classes()
    metres = measure_cloud(cloud, classes)
    # The same site in Florida East, US survey feet (0.001 ft steps), horizontal and vertical.
    place = np.array([920_000.0, 512_000.0, 10.0])
    in_ft = cloud.xyz / US_FT + place
    path = _write_las(tmp_path / "ft.las", in_ft, pyproj.CRS("EPSG:2236"), version="1.2", point_format=1)
    read = las_to_cloud(path)
    assert read.geo.epsg == 2236 and read.geo.units_m() == (US_FT, US_FT) and read.geo.crs is None
    np.testing.assert_allclose(read.geo.to_crs(read.xyz), in_ft, rtol=0, atol=0.0006)  # the file's ft, to its steps
    spread = np.ptp(read.xyz, axis=0)
    np.testing.assert_allclose(spread, np.ptp(cloud.xyz, axis=0), rtol=0, atol=1e-3)  # metres, not feet
    feet = measure_cloud(read.with_fields(**{"class": np.asarray(cloud.points["class"])}), classes)
    assert len(feet.objects) == len(metres.objects)
    for a, b in zip(metres.objects, feet.objects, strict=True):
        assert b.volume_m3 == pytest.approx(a.volume_m3, rel=1e-3), (a.class_name, a.volume_m3, b.volume_m3)


@pytest.mark.parametrize("how", ["wkt", "geotiff keys"])
def test_compound_crs_las_is_read_as_its_horizontal_crs(tmp_path, how):
    from debris_twin.io.lasio import las_crs, las_epsg, las_to_cloud, read_las

    rng = np.random.default_rng(0)
    xyz = np.column_stack(
        [rng.uniform(580000, 580050, 500), rng.uniform(2850000, 2850040, 500), rng.uniform(1, 5, 500)]
    )
    if how == "wkt":
        path = _write_las(tmp_path / "c.las", xyz, pyproj.CRS("EPSG:6346+5703"))
    else:
        path = _write_las(tmp_path / "c.las", xyz, pyproj.CRS("EPSG:6346"), version="1.2", point_format=3,
                          vertical_key=5703)  # fmt: skip
    import laspy

    las = laspy.read(str(path))
    crs = las_crs(las)
    assert crs.is_compound and [c.to_epsg() for c in crs.sub_crs_list] == [6346, 5703]
    assert las_epsg(las) == 6346 and read_las(path)[2] == 6346  # the last code in the WKT is 5703's
    cloud = las_to_cloud(path)
    assert cloud.geo.epsg == 6346 and cloud.geo.crs == "EPSG:6346+5703"
    np.testing.assert_allclose(cloud.geo.to_crs(cloud.xyz), xyz, rtol=0, atol=0.0006)


def test_las_in_a_geographic_crs_is_read_as_local_metres(tmp_path):
    from debris_twin.io.lasio import las_to_cloud

    enu, lat, lon, h = _ground_points(50)
    path = _write_las(
        tmp_path / "g.las", np.column_stack([lon, lat, h]), pyproj.CRS("EPSG:4326"), scale=(1e-9, 1e-9, 1e-4)
    )
    cloud = las_to_cloud(path)
    assert cloud.geo.lat is not None and cloud.geo.epsg is None
    back = ORIGIN.enu_from_geodetic(*LocalFrame.from_geo_origin(cloud.geo).geodetic_from_enu(cloud.xyz))
    assert np.abs(back - enu).max() < 2 * MM  # 1e-9 degree steps: 0.1 mm


def test_las_without_a_crs_or_in_a_local_frame_keeps_its_coordinates(tmp_path):
    from debris_twin.io.lasio import las_to_cloud

    xyz = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]])
    assert las_to_cloud(_write_las(tmp_path / "n.las", xyz, None)).geo is None
    local = pyproj.CRS.from_wkt('LOCAL_CS["site",LOCAL_DATUM["x",0],UNIT["metre",1],AXIS["X",EAST],AXIS["Y",NORTH]]')
    cloud = las_to_cloud(_write_las(tmp_path / "l.las", xyz, local))
    assert cloud.geo is None and np.allclose(cloud.xyz, xyz)
    # An --epsg given for a file without one.
    given = las_to_cloud(tmp_path / "n.las", epsg=2236)
    assert given.geo.epsg == 2236 and np.allclose(np.ptp(given.xyz, axis=0), np.ptp(xyz, axis=0) * US_FT)


def test_to_epsg_between_any_crss():
    from debris_twin.synth.cloudcompare import to_epsg

    enu, lat, lon, h = _ground_points(20)
    utm = _in_crs("EPSG:32617", lat, lon, h)
    ft = _in_crs("EPSG:2236", lat, lon, h)
    # From a WGS84 origin, into a State Plane zone in feet and back to metres.
    np.testing.assert_allclose(to_epsg(enu, ORIGIN.geo_origin, 2236), ft, rtol=0, atol=MM / US_FT)
    np.testing.assert_allclose(to_epsg(enu, ORIGIN.geo_origin, "EPSG:2236", units="m"), ft * US_FT, rtol=0, atol=MM)
    # From a feet origin (local metres) into WGS84 UTM.
    geo = GeoOrigin.of_crs("EPSG:2236", tuple(np.round(ft.mean(axis=0))))
    np.testing.assert_allclose(to_epsg(geo.from_crs(ft), geo, 32617), utm, rtol=0, atol=MM)
    # A compound origin into its own horizontal CRS: the offset back, heights as they were.
    geo = GeoOrigin.of_crs("EPSG:6346+5703", (580000.0, 2850000.0, 0.0))
    np.testing.assert_allclose(to_epsg(enu, geo, 6346), enu + [580000.0, 2850000.0, 0.0], rtol=0, atol=1e-9)
    with pytest.raises(InputError, match="no usable geographic origin"):
        to_epsg(enu, GeoOrigin(epsg=32617), 32617)


# --- Blender's Python has no pyproj --------------------------------------------------------------------


def test_georef_and_exif_import_and_work_without_pyproj(tmp_path):
    """io/exif.py (and with it geo/georef.py and io/plyio.py) runs inside Blender's Python, which has no
    pyproj: importing them, the ECEF / east-north-up code, EXIF and an EPSG:4326 geo.txt need none."""
    code = f"""
import sys
sys.modules["pyproj"] = None  # import pyproj now raises ImportError
import numpy as np
from debris_twin.io import exif, plyio
from debris_twin.geo import georef
lla = exif.enu_to_wgs84(np.array([[100.0, -50.0, 3.0]]), 25.7617, -80.1918, 2.0)
assert np.abs(exif.wgs84_to_enu(lla, 25.7617, -80.1918, 2.0) - [100.0, -50.0, 3.0]).max() < 1e-6
exif.write_geo_txt({str(tmp_path / "geo.txt")!r}, ["a.jpg"], lla)
assert exif.read_geo_txt({str(tmp_path / "geo.txt")!r})["a.jpg"][0] == round(lla[0, 0], 9)
assert len(exif.exif_bytes(exif.PhotoMeta(25.76, -80.19, 30.0, 8.8, 13.2, 800, 600))) > 100
geo = georef.LocalFrame(25.7617, -80.1918, 2.0).geo_origin
plyio.write_ply({str(tmp_path / "c.ply")!r}, plyio.PointCloud(plyio.make_points(np.zeros((2, 3))), geo))
assert plyio.read_ply({str(tmp_path / "c.ply")!r}).geo == geo
assert "pyproj" not in [m for m in sys.modules if sys.modules[m] is not None]
try:
    georef.parse_crs("EPSG:6346", "f")
except ImportError:
    print("needs pyproj")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "needs pyproj"


# --- End to end: the demo site georeferenced by the same control points in four CRSs --------------------


def _demo_gcps(truth, truth_views) -> tuple[list[tuple[np.ndarray, list[tuple[str, float, float]]]], LocalFrame]:
    """Five open-ground targets of the demo site's true cloud, each with the true views that see it."""
    from scipy.spatial import cKDTree

    frame = LocalFrame.from_geo_origin(truth.geo)
    xyz, cls = truth.xyz, np.asarray(truth.points["class"])
    ground = np.flatnonzero(cls == 0)
    tree = cKDTree(xyz[:, :2])
    targets = []
    for target in [(-9, -7), (9, -7), (-9, 7), (9, 7), (0, 0)]:
        order = ground[np.argsort(np.linalg.norm(xyz[ground, :2] - target, axis=1))]
        i = next(i for i in order[:200] if np.all(xyz[tree.query_ball_point(xyz[i, :2], 1.5), 2] < xyz[i, 2] + 0.2))
        seen = []
        for v in truth_views:
            uv, z = v.project(np.vstack([xyz[i], xyz]))
            u = uv[0]
            if not (np.isfinite(u).all() and 20 < u[0] < v.camera.width - 20 and 20 < u[1] < v.camera.height - 20):
                continue
            if np.any(z[1:][np.linalg.norm(uv[1:] - u, axis=1) < 3] < z[0] - 0.2):
                continue  # hidden in this view
            seen.append((v.name, float(u[0]), float(u[1])))
        if len(seen) >= 2:
            targets.append((xyz[i], seen))
    return targets, frame


@pytest.mark.skipif(not (SITE / "images").is_dir() or not (SITE / "truth" / "cameras").is_dir(),
                    reason="scenes/demo is not rendered here")  # fmt: skip
def test_demo_site_georeferenced_by_gcps_in_four_crss_puts_the_cameras_in_one_place(tmp_path):
    from debris_twin.io.cameras import read_model
    from debris_twin.stages.reconstruct import ReconstructOptions, reconstruct, with_options

    truth = read_ply(SITE / "truth" / "cloud.ply")
    truth_views = read_model(SITE / "truth" / "cameras")
    targets, frame = _demo_gcps(truth, truth_views)
    assert len(targets) >= 4
    lat, lon, h = frame.geodetic_from_enu(np.array([p for p, _ in targets]))
    centres = {}
    # The last run, the UTM points 0.5 m further east, shows that each copy's georeference was redone.
    runs = ["EPSG:32617", "EPSG:6346", "EPSG:2236", "EPSG:6346+5703", "moved"]
    for k, header in enumerate(runs):
        coords = _in_crs(header, lat, lon, h) if header != "moved" else _in_crs("EPSG:32617", lat, lon, h) + [0.5, 0, 0]
        header = "EPSG:32617" if header == "moved" else header
        lines = [header] + [f"{x:.5f} {y:.5f} {z:.5f} {u:.3f} {v:.3f} {name} t{i}"
                            for i, ((x, y, z), (_, seen)) in enumerate(zip(coords, targets, strict=True))
                            for name, u, v in seen]  # fmt: skip
        gcp = tmp_path / f"gcp{k}.txt"
        gcp.write_text("\n".join(lines) + "\n")
        work = tmp_path / f"work{k}"
        if k:
            shutil.copytree(tmp_path / "work0", work, symlinks=True)  # SfM is reused; the georeference is redone
        options = with_options(ReconstructOptions(), geo=str(SITE / "geo.txt"), gcp=str(gcp), dense="off")
        result = reconstruct(SITE / "images", work, options)
        assert result.report["georef"]["source"] == "gcp" and result.report["georef"]["rms_m"] < 0.05
        ours = LocalFrame.from_geo_origin(result.geo)
        model = {v.name: v.center for v in read_model(work / "sparse")}
        names = sorted(model)
        centres[runs[k]] = frame.enu_from_geodetic(*ours.geodetic_from_enu(np.array([model[n] for n in names])))
    reference = centres.pop("EPSG:32617")
    moved = centres.pop("moved") - reference
    assert np.abs(moved - [0.5, 0.0, 0.0]).max() < 0.01, moved  # a rotation about the site is allowed for
    for header, c in centres.items():
        assert np.abs(c - reference).max() < MM, (header, np.abs(c - reference).max())
    truth_centres = {v.name: v.center for v in truth_views}
    assert np.abs(reference - np.array([truth_centres[n] for n in names])).max() < 0.1
