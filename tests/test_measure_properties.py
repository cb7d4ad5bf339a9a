"""Invariants of Eq. 2 on generated sites: cube scaling, rigid motions, additivity."""

import functools
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from debris_twin.io.plyio import PointCloud
from debris_twin.io.tables import load_classes
from debris_twin.stages.measure import measure_cloud
from debris_twin.synth.synthetic import GroundPlane, SiteObject, SyntheticSite, sample_site
from sites import FT

CLASSES = load_classes()
PROPERTY = settings(max_examples=6, deadline=None, derandomize=True)
STACK = SiteObject("box", 4, -1.2, 0.0, 8 * FT, 4 * FT, 30 * 0.018, yaw_deg=20)
TOILET = SiteObject("box", 2, 2.0, 0.3, 1.22, 1.12, 2.29, yaw_deg=-10)
EXTENT = (-4.0, 4.0, -3.0, 3.0)


@functools.lru_cache(maxsize=16)
def _cloud(objects: tuple[SiteObject, ...], seed: int = 3) -> PointCloud:
    site = SyntheticSite(EXTENT, [GroundPlane(4.0, 15.0)], list(objects))
    return sample_site(site, spacing=0.025, noise=0.01, seed=seed)


def _total_volume(cloud: PointCloud) -> float:
    return sum(o.volume_m3 for o in measure_cloud(cloud, CLASSES).objects)


def _moved(cloud: PointCloud, xyz: np.ndarray) -> PointCloud:
    points = cloud.points.copy()
    points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return PointCloud(points, cloud.geo)


BASE = _total_volume(_cloud((STACK, TOILET)))


@PROPERTY
@given(scale=st.floats(0.7, 1.6))
def test_volume_scales_with_the_cube_of_a_uniform_scale(scale):
    cloud = _cloud((STACK, TOILET))
    scaled = _total_volume(_moved(cloud, cloud.xyz * scale))
    assert abs(scaled / (BASE * scale**3) - 1) < 0.03


@PROPERTY
@given(
    yaw=st.floats(0, 360),
    tilt=st.floats(0, 8),
    tilt_axis=st.floats(0, 180),
    offset=st.tuples(st.floats(-1e6, 1e6), st.floats(-1e7, 1e7), st.floats(-100, 3000)),
)
def test_volume_is_unchanged_by_a_rigid_motion_of_the_site(yaw, tilt, tilt_axis, offset):
    cloud = _cloud((STACK, TOILET))
    a, t, b = math.radians(yaw), math.radians(tilt), math.radians(tilt_axis)
    rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    k = np.array([math.cos(b), math.sin(b), 0.0])  # tilt about a horizontal axis (Rodrigues)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    rt = np.eye(3) + math.sin(t) * kx + (1 - math.cos(t)) * kx @ kx
    moved = cloud.xyz @ (rt @ rz).T + np.array(offset)
    assert abs(_total_volume(_moved(cloud, moved)) / BASE - 1) < 0.02


@PROPERTY
@given(dx=st.floats(-0.5, 0.5), dy=st.floats(-1.0, 1.0), yaw=st.floats(0, 180))
def test_two_separate_objects_sum_to_their_union(dx, dy, yaw):
    stack = SiteObject("box", 4, -1.5 + dx, dy, 8 * FT, 4 * FT, 20 * 0.018, yaw_deg=yaw)
    pipe = SiteObject("pipe", 5, 2.3, -dy, 3.0, 0.1143, 0.1143, yaw_deg=90 + yaw / 4)
    separately = _total_volume(_cloud((stack,))) + _total_volume(_cloud((pipe,)))
    together = _total_volume(_cloud((stack, pipe)))
    assert abs(together / separately - 1) < 0.005
