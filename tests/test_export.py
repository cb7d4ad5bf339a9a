"""LAS/LAZ and GeoJSON exports read back with laspy and json to the right values."""

import json

import laspy
import numpy as np
import pytest

from debris_twin.cli.main import main
from debris_twin.geo.crs import utm_crs
from debris_twin.geo.georef import LocalFrame, utm_from_geodetic
from debris_twin.io.debris_table import read_table
from debris_twin.io.plyio import GeoOrigin, PointCloud, read_ply, write_ply
from debris_twin.io.tables import load_classes
from debris_twin.stages.export import FAST_MIN_POINTS, to_lon_lat, to_output_crs, write_geojson, write_las
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site
from sites import FT

CLASSES = load_classes()
ORIGIN = GeoOrigin(lat=29.7604, lon=-95.3698, alt=15.0)


@pytest.fixture(scope="module")
def risk_dir(tmp_path_factory):
    objects = [SiteObject("box", 4, -2.0, 0.0, 8 * FT, 4 * FT, 20 * 0.018, yaw_deg=30),
               SiteObject("pipe", 5, 2.5, 1.0, 3.0, 0.1143, 0.1143, yaw_deg=80)]  # fmt: skip
    container = SiteObject("box", 0, 1.0, -2.8, 6.06, 2.44, 2.59, yaw_deg=0)
    site = SyntheticSite((-5.0, 5.0, -5.0, 4.0), [GroundPlane(4.0, 20.0)], objects, geo=ORIGIN)
    cloud = sample_site(site, spacing=0.03, noise=0.01, seed=4, clutter=[container])
    root = tmp_path_factory.mktemp("export")
    write_ply(root / "labelled.ply", cloud)
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root / "out")]) == 0
    assert main(["risk", str(root / "out"), "--no-heatmaps"]) == 0
    return root / "out", cloud


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_round_trip(tmp_path, risk_dir, suffix):
    out, truth = risk_dir
    cloud = read_ply(out / "risk.ply")
    summary = write_las(tmp_path / f"site{suffix}", cloud, CLASSES)
    assert summary["epsg"] == 32615
    las = laspy.read(tmp_path / f"site{suffix}")
    assert las.header.point_count == len(cloud)
    # Coordinates: local ENU -> WGS84 -> UTM 15N, to the millimetre of the LAS scale.
    lat, lon, h = LocalFrame.from_geo_origin(ORIGIN).geodetic_from_enu(cloud.xyz)
    easting, northing = utm_from_geodetic(lat, lon, 15, False)
    assert np.abs(np.asarray(las.x) - easting).max() < 0.0011
    assert np.abs(np.asarray(las.y) - northing).max() < 0.0011
    assert np.abs(np.asarray(las.z) - h).max() < 0.0011
    wkt = [v for v in las.header.vlrs if v.record_id == 2112][0].string
    assert 'AUTHORITY["EPSG","32615"]' in wkt
    # Classes: debris at the table's codes, background split into ground and the rest.
    cls = cloud.points["class"]
    code = np.asarray(las.classification)
    for c in CLASSES.debris:
        assert np.all(code[cls == c.id] == c.asprs_code)
    on_container = (truth.points["class"] == 0) & (truth.points["true_instance"] == -1) & (truth.xyz[:, 2] > 1.0)
    assert np.mean(code[on_container] == 1) > 0.99  # the container's roof is not ground
    ground_truth = (cls == 0) & ~on_container & (truth.xyz[:, 2] < truth.xyz[:, 0] * 0.07 + 0.6)
    assert np.mean(code[ground_truth] == 2) > 0.97
    for name in ("instance", "volume", "ke_cat1", "ke_cat5"):
        np.testing.assert_array_equal(np.asarray(las[name]), cloud.points[name])
    np.testing.assert_array_equal(np.asarray(las.red), cloud.points["red"].astype(np.uint16) * 257)


def test_geojson_footprints_and_properties(tmp_path, risk_dir):
    out, _ = risk_dir
    cloud = read_ply(out / "risk.ply")
    rows = read_table(out / "debris.csv")
    assert write_geojson(tmp_path / "o.geojson", rows, cloud) == 2
    data = json.loads((tmp_path / "o.geojson").read_text())
    assert data["type"] == "FeatureCollection"
    for feature, row in zip(data["features"], rows, strict=True):
        ring = np.array(feature["geometry"]["coordinates"][0])
        assert np.array_equal(ring[0], ring[-1])
        props = feature["properties"]
        assert props["id"] == row["id"] and props["class"] == row["class"]
        assert props["mass_kg"] == pytest.approx(row["mass_kg"])
        assert props["ke_cat3_J"] > 0 and props["flies_from_cat"] in (0, 1, 2, 3, 4, 5)
        assert props["unsurveyed_share"] == 0.0  # the whole site is sampled around both objects
        # The object's centroid lies inside its footprint polygon, in lon/lat.
        centre = to_lon_lat(cloud.geo, np.array([[row["x"], row["y"]]]), "t")[0]
        from matplotlib.path import Path as Polygon

        assert Polygon(ring).contains_point(centre)
        assert abs(centre[1] - ORIGIN.lat) < 1e-4 and abs(centre[0] - ORIGIN.lon) < 1e-4


def test_export_needs_a_georeference(tmp_path, risk_dir):
    out, _ = risk_dir
    cloud = read_ply(out / "risk.ply")
    from debris_twin.errors import InputError

    with pytest.raises(InputError, match="no geographic origin"):
        write_las(tmp_path / "x.las", PointCloud(cloud.points, None), CLASSES, "risk.ply")


@pytest.mark.parametrize("size_m, fast", [(400.0, True), (20000.0, False)])
def test_utm_of_a_large_cloud_equals_the_exact_transform(size_m, fast, monkeypatch):
    import debris_twin.stages.export as export

    rng = np.random.default_rng(5)
    n = FAST_MIN_POINTS + 1000
    xyz = np.column_stack([rng.uniform(-size_m / 2, size_m / 2, (n, 2)), rng.uniform(-5, 40, n)])
    geo = GeoOrigin(lat=-33.9, lon=151.2, alt=20.0)  # southern hemisphere, zone 56
    calls = []
    real = export._by_polynomial
    monkeypatch.setattr(export, "_by_polynomial", lambda *a: calls.append(r := real(*a)) or r)
    crs = utm_crs(geo.lon, geo.lat)
    utm, zone, south = to_output_crs(geo, xyz, crs, "cloud"), 56, True
    assert crs.to_epsg() == 32756 and (calls[0] is not None) == fast
    frame = LocalFrame.from_geo_origin(geo)
    lat, lon, h = frame.geodetic_from_enu(xyz)
    easting, northing = utm_from_geodetic(lat, lon, zone, south)
    assert np.abs(utm - np.column_stack([easting, northing, h])).max() < 1e-6
