import numpy as np
import pytest

from debris_twin.errors import InputError
from debris_twin.io.plyio import GeoOrigin, PointCloud, make_points, read_ply, write_ply


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    # UTM-sized coordinates: float32 would lose the centimetres.
    xyz = rng.uniform(0, 100, size=(n, 3)) + np.array([576700.123456, 5188150.654321, 160.0])
    pts = make_points(
        xyz,
        red=rng.integers(0, 256, n).astype(np.uint8),
        confidence=rng.random(n).astype(np.float32),
        instance=rng.integers(-1, 9, n).astype(np.int32),
        **{"class": rng.integers(0, 6, n).astype(np.uint8)},
    )
    return PointCloud(pts, GeoOrigin(epsg=32615, offset=(576700.0, 5188150.0, 160.0)), {"stage": "test"})


def test_round_trip_keeps_every_property_float64_and_georeference(tmp_path):
    cloud = _cloud()
    write_ply(tmp_path / "c.ply", cloud)
    back = read_ply(tmp_path / "c.ply")
    assert back.names == cloud.names
    for name in cloud.names:
        assert back.points[name].dtype == cloud.points[name].dtype
        np.testing.assert_array_equal(back.points[name], cloud.points[name])
    assert back.geo == cloud.geo
    assert back.meta == {"stage": "test"}


def test_wgs84_origin_round_trip(tmp_path):
    cloud = PointCloud(make_points(np.zeros((3, 3))), GeoOrigin(lat=46.8427, lon=-92.0889, alt=183.25))
    write_ply(tmp_path / "g.ply", cloud)
    assert read_ply(tmp_path / "g.ply").geo == GeoOrigin(lat=46.8427, lon=-92.0889, alt=183.25)


def test_reads_ascii_ply_from_other_tools(tmp_path):
    path = tmp_path / "a.ply"
    path.write_text(
        "ply\nformat ascii 1.0\ncomment made elsewhere\nelement vertex 2\n"
        "property float x\nproperty float y\nproperty float z\nproperty uchar class\nend_header\n"
        "1 2 3 4\n5 6 7 0\n"
    )
    cloud = read_ply(path)
    np.testing.assert_array_equal(cloud.xyz, [[1, 2, 3], [5, 6, 7]])
    assert cloud.points["class"].tolist() == [4, 0]
    assert cloud.geo is None


def test_truncated_binary_file_is_a_clear_error(tmp_path):
    write_ply(tmp_path / "c.ply", _cloud())
    data = (tmp_path / "c.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-100])
    with pytest.raises(InputError, match=r"t\.ply: header declares 500 vertex .* only \d+ bytes follow"):
        read_ply(tmp_path / "t.ply")


def test_lying_vertex_count_does_not_allocate(tmp_path):
    write_ply(tmp_path / "c.ply", _cloud(10))
    data = (tmp_path / "c.ply").read_bytes().replace(b"element vertex 10", b"element vertex 999999999999")
    (tmp_path / "l.ply").write_bytes(data)
    with pytest.raises(InputError, match="999999999999 vertex"):
        read_ply(tmp_path / "l.ply")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"hello world", "not a PLY file"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n", "no end_header"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex x\nend_header\n", "malformed PLY header"),
        (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "malformed"),
        (b"ply\nformat weird 1.0\nelement vertex 0\nend_header\n", "unknown PLY format"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\nend_header\n1\n", "'x' is missing"),
        (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\nzz\n", "unreadable PLY data"),
    ],
)
def test_malformed_files(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as info:
        read_ply(path)
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    import plyfile

    path = tmp_path / "c.ply"
    write_ply(path, _cloud(20))
    before = path.read_bytes()

    def crash_half_way(self, stream):
        stream.write(b"ply\npartial")
        raise OSError("disk full")

    monkeypatch.setattr(plyfile.PlyData, "write", crash_half_way)
    with pytest.raises(OSError, match="disk full"):
        write_ply(path, _cloud(30))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["c.ply"]
