"""Blender-free parts of the synthetic sites: mesh volumes and envelopes, geodesy, EXIF, geo.txt."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from debris_twin.geo import envelope
from debris_twin.io import exif


def box_mesh(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    v = np.array(  # fmt: skip
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]],
        dtype=float,
    )
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    faces = [(a, b, c) for a, b, c, _ in quads] + [(a, c, d) for a, _, c, d in quads]
    return v, np.array(faces)


def lying_cylinder(radius, length, n=96):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.zeros(n), radius * np.cos(a), radius + radius * np.sin(a)], 1)
    v = np.concatenate([ring + [-length / 2, 0, 0], ring + [length / 2, 0, 0], [[-length / 2, 0, radius]],
                        [[length / 2, 0, radius]]])  # fmt: skip
    i = np.arange(n)
    j = (i + 1) % n
    c0, c1 = np.full(n, 2 * n), np.full(n, 2 * n + 1)
    faces = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1),
                            np.stack([c0, j, i], 1), np.stack([c1, n + i, n + j], 1)])  # fmt: skip
    return v, faces


def rotate(v, yaw_deg, tilt_deg=0.0):
    y, t = math.radians(yaw_deg), math.radians(tilt_deg)
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    return v @ (rz @ rx).T


def test_box_envelope_equals_solid_volume():
    v, f = box_mesh((-1.2, -0.6, 0.0), (1.3, 0.7, 0.72))
    assert envelope.is_closed(f)
    solid = envelope.closed_mesh_volume(v, f)
    assert solid == pytest.approx(2.5 * 1.3 * 0.72, rel=1e-12)
    assert envelope.envelope_volume(v, f) == pytest.approx(solid, rel=1e-9)


def test_lying_cylinder_envelope_is_2_plus_half_pi_r2_l():
    r, length = 0.05715, 6.1
    v, f = lying_cylinder(r, length)
    assert envelope.is_closed(f)
    expected = (2 + math.pi / 2) * r * r * length
    assert envelope.envelope_volume(v, f) == pytest.approx(expected, rel=0.01)
    # The solid is the circle's area times the length (a 96-gon is 0.07 % short of it).
    assert envelope.closed_mesh_volume(v, f) == pytest.approx(math.pi * r * r * length, rel=0.001)
    # Not the solid volume: the test can tell the two apart.
    assert abs(envelope.envelope_volume(v, f) / envelope.closed_mesh_volume(v, f) - 1) > 0.1


def test_envelope_of_overhang_counts_the_column_under_it():
    # A table: slab on one leg. Envelope = slab's plan area x top height; solid much less.
    top_v, top_f = box_mesh((-1, -1, 0.9), (1, 1, 1.0))
    leg_v, leg_f = box_mesh((-0.1, -0.1, 0.0), (0.1, 0.1, 0.9))
    v = np.concatenate([top_v, leg_v])
    f = np.concatenate([top_f, leg_f + len(top_v)])
    assert envelope.closed_mesh_volume(v, f) == pytest.approx(4 * 0.1 + 0.04 * 0.9)
    assert envelope.envelope_volume(v, f) == pytest.approx(4.0, rel=1e-6)


def test_open_or_flipped_meshes_are_not_closed():
    v, f = box_mesh((0, 0, 0), (1, 1, 1))
    assert not envelope.is_closed(f[:-1])
    flipped = f.copy()
    flipped[0] = flipped[0][::-1]
    assert not envelope.is_closed(flipped)
    assert envelope.closed_mesh_volume(v, f[:, ::-1]) == pytest.approx(-1.0)


def test_rasterize_min_and_winner_and_chunks(monkeypatch):
    # Two overlapping triangles at different depths over a 4 x 4 grid; chunking must not change results.
    uv = np.array([[[0, 0], [4, 0], [0, 4]], [[4, 4], [0, 4], [4, 0]], [[0, 0], [4, 0], [4, 4]]], dtype=float)
    val = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3]], dtype=float)
    z, win = envelope.rasterize(uv, val, (4, 4), mode="min")
    monkeypatch.setattr(envelope, "_PAIR_BUDGET", 3)
    z2, win2 = envelope.rasterize(uv, val, (4, 4), mode="min")
    np.testing.assert_array_equal(z, z2)
    np.testing.assert_array_equal(win, win2)
    assert not np.isnan(z).any()
    assert z[0, 0] == 1 and win[0, 0] == 0  # row 0, col 0: triangles 0 and 2 cover it; 0 is nearer
    assert z[3, 3] == 2 and win[3, 3] == 1
    zmax, _ = envelope.rasterize(uv, val, (4, 4), mode="max")
    assert zmax[0, 3] == 3


def test_envelope_is_invariant_to_the_grid_orientation_of_a_tilted_box():
    # A box rotated about z in its own frame: the axis-aligned grid still gives the volume within 1 %.
    v, f = box_mesh((-1.2, -0.6, 0.0), (1.2, 0.6, 0.3))
    rv = rotate(v, 33.0)
    assert envelope.envelope_volume(rv, f) == pytest.approx(2.4 * 1.2 * 0.3, rel=0.01)


def test_enu_wgs84_round_trip_and_scale():
    origin = (29.7604, -95.3698, 15.0)
    enu = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [-350.5, 812.25, 60.0]])
    lla = exif.enu_to_wgs84(enu, *origin)
    np.testing.assert_allclose(exif.wgs84_to_enu(lla, *origin), enu, atol=1e-6)
    # 100 m north is 100 / 110,800-ish m per degree of latitude at 30 degrees.
    assert lla[2, 0] - origin[0] == pytest.approx(100 / 110_852.4, rel=1e-3)
    assert lla[0, 2] == pytest.approx(15.0, abs=1e-9)


def test_exif_gps_and_focal_read_back(tmp_path):
    origin = (-33.8688, 151.2093, 30.0)  # southern and eastern hemispheres
    enu = np.array([[12.34, -56.78, 40.5]])
    lat, lon, alt = exif.enu_to_wgs84(enu, *origin)[0]
    src = tmp_path / "plain.jpg"
    Image.new("RGB", (320, 240), (90, 120, 60)).save(src, quality=90)
    meta = exif.PhotoMeta(lat, lon, alt, focal_mm=8.8, sensor_width_mm=13.2, width=320, height=240)
    out = tmp_path / "gps.jpg"
    exif.write_jpeg_with_exif(src, out, meta)
    back = exif.read_exif(out)
    np.testing.assert_allclose(exif.wgs84_to_enu([[back.lat, back.lon, back.alt]], *origin)[0], enu[0], atol=1e-3)
    assert back.focal_mm == pytest.approx(8.8)
    assert back.focal_35mm == 24
    assert back.focal_px == pytest.approx(8.8 / 13.2 * 320)
    # Pixels are copied, not re-encoded.
    assert np.array_equal(np.asarray(Image.open(src)), np.asarray(Image.open(out)))
    # Writing again replaces the EXIF block instead of adding a second one.
    exif.write_jpeg_with_exif(out, out, meta)
    assert out.read_bytes().count(b"Exif\x00\x00") == 1


def test_geo_txt_round_trip(tmp_path):
    lla = np.array([[29.76, -95.37, 40.0], [29.7601, -95.3699, 41.5]])
    exif.write_geo_txt(tmp_path / "geo.txt", ["0000.jpg", "0001.jpg"], lla)
    lines = (tmp_path / "geo.txt").read_text().splitlines()
    assert lines[0] == "EPSG:4326"
    assert lines[1].split()[0] == "0000.jpg" and float(lines[1].split()[1]) == pytest.approx(-95.37)
    back = exif.read_geo_txt(tmp_path / "geo.txt")
    np.testing.assert_allclose(back["0001.jpg"], lla[1], atol=1e-8)


def test_the_addons_io_imports_no_blender_module():
    """addon/io/ is the add-on's Blender-free half (numbers and file formats); the glue is beside it."""
    blender = {"bpy", "bpy_extras", "mathutils", "bmesh", "gpu", "gpu_extras"}
    modules = sorted((Path(__file__).resolve().parents[1] / "addon" / "io").rglob("*.py"))
    assert len(modules) >= 10
    found = []
    for path in modules:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            found += [f"{path.name}:{node.lineno}: {n}" for n in names if n.split(".")[0] in blender]
    assert not found, found
