"""geo/crs.py against numbers worked out here independently: Krueger's transverse Mercator series (sixth
order, nanometres within a zone) with each CRS's own ellipsoid, origin, scale and unit from its
published definition, so a wrong ellipsoid, false easting, latitude of origin or foot shows."""

from __future__ import annotations

import re

import numpy as np
import pyproj
import pyproj.network
import pytest

from debris_twin.errors import InputError
from debris_twin.geo import crs as C
from debris_twin.geo.georef import geodetic_from_utm, utm_from_geodetic

WGS84 = (6378137.0, 1 / 298.257223563)
GRS80 = (6378137.0, 1 / 298.257222101)
US_FT = 1200 / 3937


def krueger_tm(lon, lat, ellipsoid, lat0, lon0, k0, fe_m, fn_m):
    """Transverse Mercator (Krueger n-series to n^6): easting, northing in metres."""
    a, f = ellipsoid
    n = f / (2 - f)
    big_a = a / (1 + n) * (1 + n**2 / 4 + n**4 / 64 + n**6 / 256)
    alpha = (
        n / 2 - 2 * n**2 / 3 + 5 * n**3 / 16 + 41 * n**4 / 180 - 127 * n**5 / 288 + 7891 * n**6 / 37800,
        13 * n**2 / 48 - 3 * n**3 / 5 + 557 * n**4 / 1440 + 281 * n**5 / 630 - 1983433 * n**6 / 1935360,
        61 * n**3 / 240 - 103 * n**4 / 140 + 15061 * n**5 / 26880 + 167603 * n**6 / 181440,
        49561 * n**4 / 161280 - 179 * n**5 / 168 + 6601661 * n**6 / 7257600,
        34729 * n**5 / 80640 - 3418889 * n**6 / 1995840,
        212378941 * n**6 / 319334400,
    )
    e = np.sqrt(f * (2 - f))

    def xy(phi, lam):
        t = np.sinh(np.arctanh(np.sin(phi)) - e * np.arctanh(e * np.sin(phi)))
        xi, eta = np.arctan2(t, np.cos(lam)), np.arctanh(np.sin(lam) / np.sqrt(1 + t * t))
        x, y = eta.copy(), xi.copy()
        for j, c in enumerate(alpha, start=1):
            x = x + c * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
            y = y + c * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
        return x, y

    x, y = xy(np.radians(np.asarray(lat, float)), np.radians(np.asarray(lon, float) - lon0))
    _, y0 = xy(np.radians(np.array(lat0, float)), np.zeros(()))
    return fe_m + k0 * big_a * x, fn_m + k0 * big_a * (y - y0)


# Points over eastern Florida (a Miami jobsite, and others across the Florida East zone and UTM 17N).
LON = np.array([-80.19170, -80.19105, -80.13, -80.61, -81.38, -80.05, -81.0])
LAT = np.array([25.77420, 25.77481, 26.12, 28.08, 28.54, 26.71, 24.6])
H = np.array([3.0, 12.5, -20.0, 0.0, 150.0, 7.25, 1.0])


def ground_error_m(lon, lat, lon_ref, lat_ref):
    """Largest ground distance (m) between two sets of lon/lat, by the local radii of curvature."""
    lat_r = np.radians(lat_ref)
    dn = np.radians(lat - lat_ref) * 6.3674e6
    de = np.radians(lon - lon_ref) * 6.3781e6 * np.cos(lat_r)
    return float(np.max(np.hypot(de, dn)))


def expected(code):
    """Easting, northing of the points in the CRS's own units, from its published parameters."""
    utm17 = (0.0, -81.0, 0.9996, 500000.0, 0.0)
    if code in (32617,):
        return krueger_tm(LON, LAT, WGS84, *utm17)
    if code in (6346, "6346+5703"):
        return krueger_tm(LON, LAT, GRS80, *utm17)
    if code == 2236:  # SPCS83 Florida East: lat0 24 deg 20', lon0 81 W, k0 = 1 - 1/17000, FE 200 000 m
        e, n = krueger_tm(LON, LAT, GRS80, 24 + 20 / 60, -81.0, 0.999941177, 200000.0, 0.0)
        return e / US_FT, n / US_FT
    raise AssertionError(code)


def test_network_is_off_and_stays_off():
    C.parse_crs("EPSG:6346", "t")  # the first use sets it
    assert pyproj.network.is_network_enabled() is False


@pytest.mark.parametrize(
    ("text", "code", "unit_m"),
    [("EPSG:32617", 32617, 1.0), ("EPSG:6346", 6346, 1.0), ("EPSG:2236", 2236, US_FT),
     ("EPSG:6346+5703", "6346+5703", 1.0)],
)  # fmt: skip
def test_same_ground_points_to_the_same_wgs84_lonlat(text, code, unit_m):
    crs = C.parse_crs(text, "t")
    x_ref, y_ref = expected(code)
    # Into the CRS: the published projection's numbers within 1 mm (1 mm = 0.00328 ft).
    x, y = C.from_lonlat(crs, LON, LAT)
    assert np.max(np.abs(x - x_ref)) * unit_m < 1e-3 and np.max(np.abs(y - y_ref)) * unit_m < 1e-3
    # Back from those coordinates: the same WGS84 lon/lat within 1 mm on the ground.
    lon, lat = C.to_lonlat(crs, x_ref, y_ref)
    assert ground_error_m(lon, lat, LON, LAT) < 1e-3
    # In metres: the same numbers times the unit.
    xm, ym = C.from_lonlat(crs, LON, LAT, units="m")
    np.testing.assert_allclose(xm, x * unit_m, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ym, y * unit_m, rtol=0, atol=1e-6)


def test_one_site_in_four_crss_is_one_place():
    """A jobsite's control points as a surveyor has them in each CRS, converted between the CRSs."""
    sources = {"EPSG:32617": 32617, "EPSG:6346": 6346, "EPSG:2236": 2236, "EPSG:6346+5703": "6346+5703"}
    coords = {text: expected(code) for text, code in sources.items()}
    lonlat = [C.to_lonlat(text, *xy) for text, xy in coords.items()]
    for lon, lat in lonlat[1:]:
        assert ground_error_m(lon, lat, *lonlat[0]) < 1e-3
    # Florida East (ftUS) to NAD83(2011) / UTM 17N directly, in metres.
    x_ft, y_ft = coords["EPSG:2236"]
    e, n = C.transform("EPSG:2236", "EPSG:6346", x_ft * US_FT, y_ft * US_FT, units="m")
    assert np.max(np.hypot(e - coords["EPSG:6346"][0], n - coords["EPSG:6346"][1])) < 1e-3


def test_offline_transformation_nad83_2011_to_wgs84_is_epsg_null():
    """NAD83(2011) -> WGS 84 offline is EPSG:9774 'NAD83(2011) to WGS 84 (1)', a null transformation
    stated good to 2 m: the two datums' coordinates are taken as equal (they differ by about 1-2 m)."""
    op = C.operation("EPSG:6346+5703", 4326)
    assert "NAD83(2011) to WGS 84 (1)" in op.description and op.accuracy_m == 2.0 and op.best_available
    # So NAD83(2011) and WGS84 UTM numbers give one lon/lat, up to GRS80 vs WGS84 (0.1 mm).
    e, n = expected(6346)
    assert ground_error_m(*C.to_lonlat(6346, e, n), *C.to_lonlat(32617, e, n)) < 2e-4
    # NAD83 (1986) in Florida: EPSG:1188, null, 4 m; the better grid (us_noaa_FL.tif) is not installed.
    op = C.operation("EPSG:2236", "EPSG:4326")
    assert "NAD83 to WGS 84 (1)" in op.description and op.accuracy_m == 4.0 and not op.best_available
    assert pyproj.network.is_network_enabled() is False


def test_heights_go_through_in_each_crs_unit():
    h_ft = C.from_lonlat("EPSG:2236", LON, LAT, H)[2]
    np.testing.assert_allclose(h_ft, H / US_FT, rtol=1e-15)  # 3 m = 9.8425 ftUS, not 9.8425 international
    assert C.from_lonlat("EPSG:6346+5703", LON, LAT, H)[2] == pytest.approx(H)  # no geoid: NAVD88 as given
    ft_compound = C.parse_crs("EPSG:6438+6360", "t")  # NAD83(2011) Florida East (ftUS) + NAVD88 (ftUS)
    assert C.vertical_unit(ft_compound) == ("US survey foot", US_FT)
    np.testing.assert_allclose(C.to_lonlat(ft_compound, *expected(2236), H / US_FT)[2], H, rtol=1e-15)
    _, _, h_m = C.transform("EPSG:2236", 32617, *expected(2236), H, units="m")
    np.testing.assert_allclose(h_m, H)


def test_parse_forms():
    for text in ("EPSG:6346", "6346", " epsg:6346 ", "urn:ogc:def:crs:EPSG::6346"):
        assert C.epsg_code(C.parse_crs(text, "t")) == 6346
    assert C.epsg_code(C.parse_crs("WGS84 UTM 17N", "t")) == 32617
    assert C.epsg_code(C.parse_crs("WGS84 UTM 33S", "t")) == 32733
    compound = C.parse_crs("EPSG:26917+5703", "t")
    assert compound.is_compound and C.epsg_code(C.horizontal_crs(compound)) == 26917
    assert C.epsg_code(C.vertical_crs(compound)) == 5703
    assert C.epsg_code(C.horizontal_crs(C.parse_crs("26917 + 5703", "t"))) == 26917
    # The compound's WKT (both versions): the horizontal part is 6346, though 5703 is the last code in it.
    for version in ("WKT1_GDAL", "WKT2_2019"):
        wkt = C.parse_crs("EPSG:6346+5703", "t").to_wkt(version, pretty=True)
        assert re.findall(r'(?:AUTHORITY|ID)\["EPSG",\s*"?(\d+)"?\]', wkt)[-1] == "5703"  # io/lasio.py's way
        parsed = C.parse_crs(wkt, "t")
        s = C.summary(parsed)
        assert (s.horizontal_epsg, s.vertical_epsg, s.projected, s.unit) == (6346, 5703, True, "metre")
        assert C.is_projected(parsed) and C.wgs84_utm_zone(parsed) is None
    assert not C.is_projected(C.parse_crs("EPSG:4326", "t"))
    assert C.summary(C.parse_crs("EPSG:4326", "t")).metres_per_unit is None


def test_units_of_feet():
    assert C.linear_unit(C.parse_crs("EPSG:2236", "t")) == ("US survey foot", 1200 / 3937)
    assert C.linear_unit(C.parse_crs("EPSG:2913", "t")) == ("foot", 0.3048)  # Oregon North: international ft
    assert C.linear_unit(C.parse_crs("+proj=tmerc +lon_0=-81 +ellps=GRS80 +units=us-ft", "t"))[1] == US_FT
    with pytest.raises(InputError, match="geographic"):
        C.linear_unit(C.parse_crs("EPSG:4326", "t"))
    # Wrong foot = 2 ppm: 1.3 ft at Florida East's 656 166.667 ft false easting.
    x, _ = C.from_lonlat("EPSG:2236", np.array([-81.0]), np.array([26.0]))
    assert x[0] == pytest.approx(656166.667, abs=1e-3)


def test_grs80_proj_string_is_grs80_not_wgs84():
    grs = C.parse_crs("+proj=utm +zone=17 +ellps=GRS80 +units=m +no_defs", "t")
    assert grs.ellipsoid.inverse_flattening == pytest.approx(298.257222101, abs=1e-9)
    assert grs.ellipsoid.semi_major_metre == 6378137.0 and "WGS" not in grs.datum.name
    wgs = C.parse_crs("+proj=utm +zone=17 +datum=WGS84 +units=m +no_defs", "t")
    assert wgs.ellipsoid.inverse_flattening == pytest.approx(298.257223563, abs=1e-9)
    # The ellipsoids differ by 0.09 mm in northing here; the series agrees with PROJ to nanometres.
    utm17 = (0.0, -81.0, 0.9996, 500000.0, 0.0)
    _, n_grs = C.from_lonlat(grs, LON, LAT)
    _, n_wgs = C.from_lonlat(wgs, LON, LAT)
    np.testing.assert_allclose(n_grs, krueger_tm(LON, LAT, GRS80, *utm17)[1], rtol=0, atol=1e-5)
    np.testing.assert_allclose(n_wgs, krueger_tm(LON, LAT, WGS84, *utm17)[1], rtol=0, atol=1e-5)
    assert np.min(np.abs(n_wgs - n_grs)[LAT > 25]) > 5e-5
    assert C.operation(grs, 4326).accuracy_m is None  # an unnamed datum: PROJ's ballpark, said so


@pytest.mark.parametrize("bad", ["nonsense", "EPSG:99999", "EPSG:5703", "+proj=foo +zone=17", "", "DJI_0001.JPG 1 2 3"])
def test_bad_crs_is_one_line_input_error(bad):
    with pytest.raises(InputError) as info:
        C.parse_crs(bad, "gcp_list.txt")
    message = str(info.value)
    assert "\n" not in message and message.startswith("gcp_list.txt: ")
    assert repr(" ".join(bad.split()))[1:-1] in message or not bad


def test_utm_zone_default_output_crs():
    assert C.utm_zone(-80.1917, 25.7742) == (17, False)
    assert C.epsg_code(C.utm_crs(-80.1917, 25.7742)) == 32617
    assert C.epsg_code(C.utm_crs(151.21, -33.87)) == 32756  # Sydney
    assert C.utm_zone(180.0, 0.0) == (1, False) and C.utm_zone(-180.0, 0.0) == (1, False)
    assert C.wgs84_utm_zone(C.parse_crs("EPSG:32733", "t")) == (33, True)
    assert C.wgs84_utm_zone(C.parse_crs("EPSG:6346", "t")) is None
    with pytest.raises(InputError):
        C.utm_zone(float("nan"), 0.0)


def test_georef_utm_helpers_delegate_with_the_same_numbers():
    e, n = utm_from_geodetic(LAT, LON, 17, False)
    e_ref, n_ref = krueger_tm(LON, LAT, WGS84, 0.0, -81.0, 0.9996, 500000.0, 0.0)
    assert np.max(np.abs(e - e_ref)) < 1e-6 and np.max(np.abs(n - n_ref)) < 1e-6
    lat, lon = geodetic_from_utm(e_ref, 10_000_000.0 - n_ref, 17, True)  # the mirror image, south zone
    assert ground_error_m(lon, -lat, LON, LAT) < 1e-6
    lat, lon = geodetic_from_utm(e_ref, n_ref, 17, False)
    assert ground_error_m(lon, lat, LON, LAT) < 1e-6


def test_vectorised_shapes_and_failures():
    grid_lon, grid_lat = np.meshgrid(LON[:3], LAT[:2])
    x, y = C.from_lonlat(32617, grid_lon, grid_lat)
    assert x.shape == grid_lon.shape and x.dtype == np.float64
    lon, lat = C.to_lonlat(32617, np.array([500000.0, 1e30]), np.array([0.0, 1e30]))
    assert lon[0] == pytest.approx(-81.0) and lat[0] == pytest.approx(0.0, abs=1e-12)
    assert np.isnan(lon[1]) and np.isnan(lat[1])  # PROJ's failure (inf) comes back as NaN
    # One point keeps its shape (pyproj alone would answer floats), and none is none.
    one = C.from_lonlat(32617, np.array([-80.19]), np.array([25.77]), np.array([1.0]))
    assert [a.shape for a in one] == [(1,), (1,), (1,)]
    assert C.from_lonlat(32617, -80.19, 25.77)[0].shape == ()
    assert C.to_lonlat(2236, np.zeros(0), np.zeros(0))[0].shape == (0,)
