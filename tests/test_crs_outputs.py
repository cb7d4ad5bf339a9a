"""Outputs in the user's CRS (issue #30): debris.csv's map columns, the LAS in any projected CRS and its
units, and the heatmaps as a GeoTIFF north-up in the output CRS, each read back and checked against an
independent conversion of the local coordinates."""

from __future__ import annotations

import csv
import json
import shutil

import laspy
import numpy as np
import pytest
import rasterio
from test_work_consistency import _fails_in_one_line

from debris_twin.cli.main import main
from debris_twin.geo import crs as C
from debris_twin.geo.georef import LocalFrame
from debris_twin.io.debris_table import GEO_COLUMNS, MEASURE_COLUMNS, read_table
from debris_twin.io.lasio import las_crs
from debris_twin.io.plyio import GeoOrigin, PointCloud, read_ply, write_ply
from debris_twin.stages.export import to_lon_lat, to_output_crs
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site
from sites import standard_site

MIAMI = GeoOrigin(lat=25.7617, lon=-80.1918, alt=2.0)  # UTM 17N, and inside Florida East (EPSG:2236)
US_FT = 1200.0 / 3937.0


def _with_origin(cloud: PointCloud, geo: GeoOrigin | None) -> PointCloud:
    return PointCloud(cloud.points, geo, dict(cloud.meta))


@pytest.fixture(scope="module")
def miami_dir(tmp_path_factory):
    """tests/sites.py's standard site (six objects, 12 x 11 m) placed in Miami, measured and rated, with heatmaps."""
    _, cloud = standard_site(0.0)
    root = tmp_path_factory.mktemp("miami")
    write_ply(root / "labelled.ply", _with_origin(cloud, MIAMI))
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root / "out")]) == 0
    assert main(["risk", str(root / "out")]) == 0
    return root / "out"


def _small_cloud(geo: GeoOrigin | None) -> PointCloud:
    site = SyntheticSite((-3.0, 3.0, -2.0, 2.0), [GroundPlane(2.0, 10.0)], [
        SiteObject("box", 4, -1.0, 0.0, 2.44, 1.22, 0.18, yaw_deg=-10.0),
        SiteObject("pipe", 5, 1.8, 0.5, 2.0, 0.1143, 0.1143, yaw_deg=70.0),
    ])  # fmt: skip
    return _with_origin(sample_site(site, spacing=0.03, noise=0.01, seed=2), geo)


def _measured(root, cloud, *risk):
    root.mkdir(parents=True)
    write_ply(root / "labelled.ply", cloud)
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root)]) == 0
    if risk:
        assert main(["risk", str(root), *risk]) == 0
    return root


def test_debris_csv_gives_each_object_in_wgs84_and_in_the_utm_zone(miami_dir):
    rows = read_table(miami_dir / "debris.csv")
    header = next(csv.reader(open(miami_dir / "debris.csv")))  # noqa: SIM115 (a one-line read)
    assert header[3:11] == ["x", "y", "z", "latitude", "longitude", "easting", "northing", "crs"]
    assert tuple(GEO_COLUMNS) == MEASURE_COLUMNS[6:11]
    assert len(rows) == 6 and {r["crs"] for r in rows} == {"EPSG:32617"}
    text = list(csv.DictReader(open(miami_dir / "debris.csv")))  # noqa: SIM115
    assert all(len(t["latitude"].split(".")[1]) >= 7 and len(t["longitude"].split(".")[1]) >= 7 for t in text)
    local = np.array([[r["x"], r["y"], r["z"]] for r in rows])
    lat = np.array([r["latitude"] for r in rows])
    lon = np.array([r["longitude"] for r in rows])
    # Against the local frame's own geodesy (no pyproj): the centroid's WGS84 position.
    true_lat, true_lon, _ = LocalFrame.from_geo_origin(MIAMI).geodetic_from_enu(local)
    np.testing.assert_allclose(lat, true_lat, atol=1e-7, rtol=0)
    np.testing.assert_allclose(lon, true_lon, atol=1e-7, rtol=0)
    # Easting and northing name the same places, through PROJ.
    easting, northing = np.array([r["easting"] for r in rows]), np.array([r["northing"] for r in rows])
    back_lon, back_lat = C.to_lonlat(32617, easting, northing)
    np.testing.assert_allclose(back_lat, lat, atol=1e-7, rtol=0)
    np.testing.assert_allclose(back_lon, lon, atol=1e-7, rtol=0)


def test_geojson_stays_wgs84_and_carries_the_map_columns(miami_dir, tmp_path):
    from matplotlib.path import Path as Polygon

    assert main(["export", str(miami_dir), "--crs", "EPSG:2236", "--las", str(tmp_path / "s.laz"),
                 "--geojson", str(tmp_path / "o.geojson")]) == 0  # fmt: skip
    rows = {r["id"]: r for r in read_table(miami_dir / "debris.csv")}
    data = json.loads((tmp_path / "o.geojson").read_text())
    assert "crs" not in data  # RFC 7946: WGS84 longitude, latitude, and no crs member
    cloud = read_ply(miami_dir / "risk.ply")
    for feature in data["features"]:
        props = feature["properties"]
        row = rows[props["id"]]
        assert props["latitude"] == pytest.approx(row["latitude"], abs=1e-9)
        assert props["longitude"] == pytest.approx(row["longitude"], abs=1e-9)
        assert props["easting"] == pytest.approx(row["easting"]) and props["crs"] == "EPSG:32617"
        ring = np.array(feature["geometry"]["coordinates"][0])
        assert Polygon(ring).contains_point((row["longitude"], row["latitude"]))  # the centroid on its footprint
        # The footprint's vertices and the table's centroid by the same conversion.
        centre = to_lon_lat(cloud.geo, np.array([[row["x"], row["y"]]]), "t")[0]
        assert np.abs(centre - [row["longitude"], row["latitude"]]).max() < 1e-7


def test_export_in_us_survey_feet_lands_on_the_utm_export(miami_dir, tmp_path):
    assert main(["export", str(miami_dir), "--las", str(tmp_path / "utm.laz"),
                 "--geojson", str(tmp_path / "a.geojson")]) == 0  # fmt: skip
    assert main(["export", str(miami_dir), "--crs", "EPSG:2236", "--las", str(tmp_path / "ft.laz"),
                 "--geojson", str(tmp_path / "b.geojson")]) == 0  # fmt: skip
    utm, ft = laspy.read(tmp_path / "utm.laz"), laspy.read(tmp_path / "ft.laz")
    assert C.epsg_code(las_crs(utm, "utm")) == 32617
    ft_crs = las_crs(ft, "ft")
    assert C.epsg_code(ft_crs) == 2236 and C.linear_unit(ft_crs) == ("US survey foot", US_FT)
    assert ft.header.version.minor == 4 and ft.header.point_count == utm.header.point_count
    x_ft, y_ft, z_ft = (np.asarray(v, np.float64) for v in (ft.x, ft.y, ft.z))
    assert 900_000 < x_ft.min() < 950_000 and 500_000 < y_ft.min() < 550_000  # Florida East's feet, not metres
    # Back to UTM 17N: within a millimetre of the UTM export, point for point.
    e, n, z = C.transform(2236, 32617, x_ft, y_ft, z_ft)
    assert np.abs(e - np.asarray(utm.x)).max() < 0.001
    assert np.abs(n - np.asarray(utm.y)).max() < 0.001
    assert np.abs(z - np.asarray(utm.z)).max() < 0.001
    np.testing.assert_allclose(z_ft * US_FT, np.asarray(utm.z), atol=0.001)
    np.testing.assert_array_equal(np.asarray(ft.classification), np.asarray(utm.classification))
    # The GeoJSON does not follow --crs: the same WGS84 footprints.
    assert json.loads((tmp_path / "a.geojson").read_text()) == json.loads((tmp_path / "b.geojson").read_text())


def test_geotiff_is_a_north_up_cog_over_the_heatmaps_extent(miami_dir):
    cloud = read_ply(miami_dir / "risk.ply")
    placed = to_output_crs(cloud.geo, cloud.xyz, C.parse_crs("EPSG:32617", "t"), "t")
    with rasterio.open(miami_dir / "heatmaps.tif") as ds:
        assert ds.crs.to_epsg() == 32617
        assert ds.descriptions == ("ke_cat1", "ke_cat2", "ke_cat3", "ke_cat4", "ke_cat5")
        assert set(ds.dtypes) == {"float32"} and set(ds.units) == {"J"} and np.isnan(ds.nodata)
        assert ds.tags(ns="IMAGE_STRUCTURE")["LAYOUT"] == "COG" and ds.overviews(1)
        assert ds.transform.b == 0 and ds.transform.d == 0 and ds.transform.e < 0  # north-up, no rotation
        cell = ds.res[0]
        assert ds.res[1] == pytest.approx(cell)
        left, bottom, right, top = ds.bounds
    # The corners are the points' extent in the CRS (the top-left exactly, the others within a cell).
    assert left == pytest.approx(placed[:, 0].min(), abs=1e-6)
    assert top == pytest.approx(placed[:, 1].max(), abs=1e-6)
    assert 0 <= right - placed[:, 0].max() < cell and 0 <= placed[:, 1].min() - bottom < cell
    # The cell is the PNGs' (about twice the points' spacing of 2 cm).
    assert 0.02 < cell < 0.06


def _cells(ds, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols = rasterio.transform.rowcol(ds.transform, xy[:, 0], xy[:, 1])
    return np.clip(np.asarray(rows), 0, ds.height - 1), np.clip(np.asarray(cols), 0, ds.width - 1)


def test_geotiff_pixels_under_an_object_hold_its_energy(miami_dir):
    rows = read_table(miami_dir / "debris.csv")
    cloud = read_ply(miami_dir / "risk.ply")
    instance = np.asarray(cloud.points["instance"])
    placed = to_output_crs(cloud.geo, cloud.xyz, C.parse_crs("EPSG:32617", "t"), "t")
    with rasterio.open(miami_dir / "heatmaps.tif") as ds:
        bands = ds.read()
        for row in rows:
            for n in range(1, 6):
                ke = float(row[f"ke_cat{n}_J"])
                band = bands[n - 1]
                r, c = ds.index(row["easting"], row["northing"])
                assert band[r, c] == pytest.approx(ke, rel=1e-6, abs=0.05), (row["id"], n)
                # Every cell that one of the object's points falls in shows its energy (the objects are apart).
                rr, cc = _cells(ds, placed[instance == row["id"]])
                np.testing.assert_allclose(band[rr, cc], ke, rtol=1e-6, atol=0.05)
        rr, cc = _cells(ds, placed[instance == -1])
    on_ground = bands[2][rr, cc]
    assert np.mean(on_ground == 0) > 0.9  # surveyed, nothing that flies (cells at an outline show the object)
    # No data only where no point falls: beyond the site's box, which the meridian convergence (0.35 degrees
    # here) turns against the grid, and in gaps between the points.
    assert 0 < np.isnan(bands[2]).mean() < 0.05


def test_geotiff_of_one_wind_and_in_feet(miami_dir, tmp_path):
    work = tmp_path / "w"
    shutil.copytree(miami_dir, work)
    assert main(["risk", str(work), "--wind", "100mph", "--crs", "EPSG:2236"]) == 0
    rows = read_table(work / "debris.csv")
    with rasterio.open(work / "heatmaps.tif") as ds:
        assert ds.descriptions == ("ke",) and ds.crs.to_epsg() == 2236
        with rasterio.open(miami_dir / "heatmaps.tif") as utm:
            assert ds.res[0] == pytest.approx(utm.res[0] / US_FT)  # the same cell, in feet
        for row in rows:
            x, y = C.transform(32617, 2236, np.array([row["easting"]]), np.array([row["northing"]]))
            value = next(ds.sample([(float(x[0]), float(y[0]))]))[0]
            assert value == pytest.approx(float(row["ke_J"]), rel=1e-6, abs=0.05)
    # Without heatmaps there is no GeoTIFF either, and an old one goes.
    assert main(["risk", str(work), "--no-heatmaps"]) == 0
    assert not (work / "heatmaps.tif").exists() and not list(work.glob("heatmap_*.png"))


def test_a_bad_crs_is_refused_before_any_work(miami_dir, tmp_path, capsys):
    work = tmp_path / "w"
    shutil.copytree(miami_dir, work)
    before = {p.name: p.read_bytes() for p in work.iterdir() if p.is_file()}
    for argv in (["export", str(work), "--crs", "EPSG:99999"], ["risk", str(work), "--crs", "not a crs"]):
        _fails_in_one_line(capsys, argv, "--crs", "not a CRS pyproj can read")
    _fails_in_one_line(capsys, ["export", str(work), "--crs", "EPSG:4326"], "--crs", "geographic",
                       "projected CRS")  # fmt: skip
    _fails_in_one_line(capsys, ["export", str(work / "nowhere"), "--crs", "EPSG:5703"], "vertical CRS only")
    assert {p.name: p.read_bytes() for p in work.iterdir() if p.is_file()} == before


def test_a_table_without_the_map_columns_is_refused_as_older(miami_dir, tmp_path, capsys):
    work = tmp_path / "w"
    shutil.copytree(miami_dir, work)
    with open(work / "debris.csv", newline="") as handle:
        table = list(csv.reader(handle))
    keep = [i for i, name in enumerate(table[0]) if name not in GEO_COLUMNS]
    with open(work / "debris.csv", "w", newline="") as handle:
        csv.writer(handle, lineterminator="\n").writerows([[line[i] for i in keep] for line in table])
    for reader in ("risk", "export", "report"):
        _fails_in_one_line(capsys, [reader, str(work)], "missing columns latitude, longitude, easting, northing, crs",
                           "made by an older measure? run `debris-twin measure` again")  # fmt: skip


def test_a_cloud_without_georeference_leaves_the_map_columns_empty(tmp_path, capsys):
    work = _measured(tmp_path / "w", _small_cloud(None), "--wind", "3")
    text = list(csv.DictReader(open(work / "debris.csv")))  # noqa: SIM115
    assert len(text) == 2 and all(t[c] == "" for t in text for c in GEO_COLUMNS)
    assert all(r[c] is None for r in read_table(work / "debris.csv") for c in GEO_COLUMNS[:4])
    assert (work / "heatmap_cat3.png").is_file() and not (work / "heatmaps.tif").exists()
    assert "no GeoTIFF: the cloud has no georeference" in capsys.readouterr().out
    _fails_in_one_line(capsys, ["export", str(work)], "no geographic origin")


def test_a_cloud_in_state_plane_feet_keeps_its_crs_by_default(tmp_path):
    offset = (922_000.0, 520_000.0, 10.0)  # US survey feet, Florida East
    geo = GeoOrigin.of_crs("EPSG:2236", offset)
    work = _measured(tmp_path / "w", _small_cloud(geo), "--wind", "3")
    rows = read_table(work / "debris.csv")
    assert {r["crs"] for r in rows} == {"EPSG:2236"}
    for r in rows:
        assert r["easting"] == pytest.approx(offset[0] + r["x"] / US_FT, abs=0.002)
        assert r["northing"] == pytest.approx(offset[1] + r["y"] / US_FT, abs=0.002)
        lon, lat = C.to_lonlat(2236, np.array([r["easting"]]), np.array([r["northing"]]))
        assert abs(lat[0] - r["latitude"]) < 1e-7 and abs(lon[0] - r["longitude"]) < 1e-7
    with rasterio.open(work / "heatmaps.tif") as ds:
        assert ds.crs.to_epsg() == 2236 and ds.descriptions == ("ke_cat3",)
    assert main(["export", str(work)]) == 0
    las = laspy.read(work / "site.laz")
    assert C.epsg_code(las_crs(las, "site.laz")) == 2236
    cloud = read_ply(work / "risk.ply")
    np.testing.assert_allclose(np.asarray(las.x), offset[0] + cloud.xyz[:, 0] / US_FT, atol=0.0011)
    # Asked for UTM instead: the same points, in metres.
    assert main(["export", str(work), "--crs", "EPSG:32617", "--las", str(tmp_path / "m.las")]) == 0
    metres = laspy.read(tmp_path / "m.las")
    e, n = C.transform(2236, 32617, np.asarray(las.x), np.asarray(las.y))
    assert np.abs(e - np.asarray(metres.x)).max() < 0.001 and np.abs(n - np.asarray(metres.y)).max() < 0.001


@pytest.mark.parametrize("origin", ["utm", "lat/lon"])
def test_a_large_cloud_into_feet_by_the_fitted_cubic_equals_the_exact_transform(origin, monkeypatch):
    import debris_twin.stages.export as export

    rng = np.random.default_rng(8)
    n = export.FAST_MIN_POINTS + 1000
    xyz = np.column_stack([rng.uniform(-200, 200, (n, 2)), rng.uniform(-5, 40, n)])
    geo = GeoOrigin.of_crs(32617, (581_000.0, 2_849_500.0, 2.0)) if origin == "utm" else MIAMI
    calls = []
    real = export._by_polynomial
    monkeypatch.setattr(export, "_by_polynomial", lambda *a: calls.append(r := real(*a)) or r)
    ft = C.parse_crs("EPSG:2236", "t")
    fast = to_output_crs(geo, xyz, ft, "t")
    assert calls and calls[0] is not None  # the cubic was used
    monkeypatch.setattr(export, "FAST_MIN_POINTS", n + 1)
    exact = to_output_crs(geo, xyz, ft, "t")
    assert np.abs(fast - exact).max() * US_FT < 1e-4


def test_the_crs_named_at_reconstruct_travels_with_the_cloud_to_the_table(tmp_path, capsys):
    """reconstruct --crs puts the output CRS in the cloud's metadata; measure's table is then in it without
    being told, and a --crs given to measure still wins."""
    cloud = _small_cloud(MIAMI)
    cloud.meta["output_crs"] = "EPSG:2236"
    root = _measured(tmp_path / "named", cloud)
    rows = read_table(root / "debris.csv")
    assert {r["crs"] for r in rows} == {"EPSG:2236"}
    back_lon, back_lat = C.to_lonlat(2236, np.array([r["easting"] for r in rows]),
                                     np.array([r["northing"] for r in rows]))  # fmt: skip
    np.testing.assert_allclose(back_lat, [r["latitude"] for r in rows], atol=1e-7, rtol=0)
    np.testing.assert_allclose(back_lon, [r["longitude"] for r in rows], atol=1e-7, rtol=0)
    assert main(["measure", str(root / "labelled.ply"), "-o", str(root), "--crs", "EPSG:6346"]) == 0
    assert {r["crs"] for r in read_table(root / "debris.csv")} == {"EPSG:6346"}
    # Checked before the first photo is read: an empty folder is not what it says.
    (tmp_path / "photos").mkdir()
    capsys.readouterr()
    assert main(["reconstruct", str(tmp_path / "photos"), "-o", str(tmp_path / "w"), "--crs", "EPSG:5703"]) == 2
    err = capsys.readouterr().err.strip()
    assert "vertical CRS only" in err and len(err.splitlines()) == 1
