"""io/geotiff.py: a raster with known values, read back with rasterio (place, values, bands, layout)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio

from debris_twin.errors import InputError
from debris_twin.geo.crs import parse_crs
from debris_twin.io import atomic
from debris_twin.io.geotiff import write_geotiff

ROWS, COLS = 260, 300
X0, Y0 = 581_000.0, 2_851_000.0  # WGS 84 / UTM 17N, a Miami jobsite's north-west corner
PX = 0.5
NAMES = [f"ke_cat{k}" for k in range(1, 6)]


def known_bands():
    """Band k at (row, col): k * 100000 + row * 1000 + col (exact in float32); NaN in one block."""
    r, c = np.mgrid[0:ROWS, 0:COLS]
    bands = {}
    for k, name in enumerate(NAMES, start=1):
        values = (k * 100_000 + r * 1000 + c).astype(np.float64)
        values[10:20, 30:40] = np.nan  # no debris there
        bands[name] = values
    return bands


@pytest.fixture()
def written(tmp_path):
    path = write_geotiff(tmp_path / "ke.tif", known_bands(), origin=(X0, Y0), pixel_size=PX, crs="EPSG:32617",
                         units="J", tags={"wind_speeds": "cat1..cat5"}, blocksize=128)  # fmt: skip
    return path


def test_place_crs_and_bounds(written):
    with rasterio.open(written) as ds:
        assert parse_crs(ds.crs.to_wkt(), "t") == parse_crs("EPSG:32617", "t")
        assert ds.crs.to_epsg() == 32617
        tol = 1e-6 * PX
        assert ds.bounds.left == pytest.approx(X0, abs=tol) and ds.bounds.top == pytest.approx(Y0, abs=tol)
        assert ds.bounds.right == pytest.approx(X0 + COLS * PX, abs=tol)
        assert ds.bounds.bottom == pytest.approx(Y0 - ROWS * PX, abs=tol)
        assert (ds.width, ds.height) == (COLS, ROWS)
        assert ds.transform.a == pytest.approx(PX) and ds.transform.e == pytest.approx(-PX)  # north-up
        assert ds.transform.b == 0 and ds.transform.d == 0
        assert ds.tags().get("AREA_OR_POINT") == "Area"


def test_a_pixel_at_a_known_coordinate_holds_its_value(written):
    bands = known_bands()
    with rasterio.open(written) as ds:
        # A quarter of a cell in from its corner: a half-pixel shift of the grid would change the cell.
        for row, col in [(0, 0), (37, 121), (ROWS - 1, COLS - 1), (15, 35)]:
            x, y = X0 + (col + 0.25) * PX, Y0 - (row + 0.25) * PX
            assert ds.index(x, y) == (row, col)
            sample = next(ds.sample([(x, y)]))
            expected = np.array([bands[n][row, col] for n in NAMES])
            np.testing.assert_array_equal(sample, expected.astype(np.float32))
        assert next(ds.sample([(X0 + 121.25 * PX, Y0 - 37.25 * PX)]))[0] == 100_000 + 37_000 + 121
        assert math.isnan(ds.nodata) and np.isnan(ds.read(1)[15, 35])
        for k in range(1, 6):
            np.testing.assert_array_equal(ds.read(k), bands[NAMES[k - 1]].astype(np.float32))


def test_bands_layout_and_overviews(written):
    with rasterio.open(written) as ds:
        assert ds.count == 5 and ds.descriptions == tuple(NAMES)
        assert ds.dtypes == ("float32",) * 5 and ds.units == ("J",) * 5
        assert ds.tags()["wind_speeds"] == "cat1..cat5"
        structure = ds.tags(ns="IMAGE_STRUCTURE")
        assert structure["LAYOUT"] == "COG" and structure["COMPRESSION"] == "DEFLATE"
        assert structure["PREDICTOR"] == "3"
        assert ds.block_shapes == [(128, 128)] * 5
        for band in range(1, 6):
            assert ds.overviews(band) == [2, 4]  # 150 x 130, 75 x 65: the last fits in one 128 tile
        # The first overview averages 2 x 2 cells (NaN cells left out).
        half = ds.read(2, out_shape=(ROWS // 2, COLS // 2))
        r, c = 30, 70
        assert half[r, c] == pytest.approx(200_000 + (2 * r + 0.5) * 1000 + 2 * c + 0.5)


def test_crs_in_us_survey_feet_and_compound(tmp_path):
    feet = write_geotiff(tmp_path / "ft.tif", {"ke_cat3": np.ones((40, 30))}, origin=(922_000.0, 523_000.0),
                         pixel_size=(2.0, 3.0), crs="EPSG:2236", nodata=None)  # fmt: skip
    with rasterio.open(feet) as ds:
        assert ds.crs.to_epsg() == 2236 and ds.crs.linear_units_factor[1] == pytest.approx(1200 / 3937, rel=1e-12)
        assert ds.bounds == pytest.approx((922_000.0, 523_000.0 - 120.0, 922_060.0, 523_000.0))
        assert ds.nodata is None and ds.descriptions == ("ke_cat3",)
    compound = write_geotiff(tmp_path / "c.tif", {"a": np.zeros((16, 16))}, origin=(5e5, 3e6), pixel_size=1.0,
                             crs=parse_crs("EPSG:6346+5703", "t"))  # fmt: skip
    with rasterio.open(compound) as ds:
        assert ds.crs.to_epsg() == 6346  # the horizontal part, not NAVD88 (5703)


def test_written_atomically(tmp_path, written, monkeypatch):
    before = written.read_bytes()
    with pytest.raises(InputError, match="one non-empty shape"):
        write_geotiff(written, {"a": np.zeros((4, 4)), "b": np.zeros((4, 5))}, origin=(0, 0), pixel_size=1,
                      crs=32617)  # fmt: skip
    with pytest.raises(ValueError, match="overview_resampling"):  # GDAL 3.10 would fail only on closing
        write_geotiff(written, known_bands(), origin=(X0, Y0), pixel_size=PX, crs=32617, overview_resampling="MAX")

    def full_disk(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", full_disk)  # the last step of the write fails
    with pytest.raises(OSError, match="No space"):
        write_geotiff(written, {"a": np.zeros((16, 16))}, origin=(X0, Y0), pixel_size=PX, crs=32617)
    monkeypatch.undo()
    assert written.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ke.tif"]  # no temporary file left behind
    # A good write replaces the file whole.
    write_geotiff(written, {"only": np.full((16, 16), 7.0)}, origin=(X0, Y0), pixel_size=PX, crs=32617)
    with rasterio.open(written) as ds:
        assert ds.count == 1 and ds.descriptions == ("only",) and ds.read(1)[3, 3] == 7.0


@pytest.mark.parametrize(
    ("bands", "kwargs", "match"),
    [({}, {}, "no bands"), ({"a": np.zeros(5)}, {}, "2-D"), ({"a": np.zeros((0, 3))}, {}, "non-empty"),
     ({"a": np.zeros((3, 3))}, {"pixel_size": -1.0}, "positive"),
     ({"a": np.zeros((3, 3))}, {"origin": (math.nan, 0.0)}, "finite"),
     ({"a": np.zeros((3, 3))}, {"crs": "EPSG:5703"}, "vertical CRS only")],
)  # fmt: skip
def test_bad_input(tmp_path, bands, kwargs, match):
    args = {"origin": (0.0, 0.0), "pixel_size": 1.0, "crs": 32617, **kwargs}
    with pytest.raises(InputError, match=match):
        write_geotiff(tmp_path / "x.tif", bands, **args)
    assert not (tmp_path / "x.tif").exists()
