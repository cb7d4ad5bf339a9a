"""Labelled point clouds of jobsites with exactly known debris volumes, without Blender.

Points are where rays from a drone hit the first surface: nadir rays on a jittered grid, plus
oblique rays that also see the sides of objects. So the cloud holds only what a camera sees
(no ground under objects, no bottoms), like a real reconstruction. Ground is one plane or the
upper envelope (max) of several, which models slopes and valleys; objects rest on it.

The truth is analytic: the 2.5D envelope of Eq. 2 in each object's own ground frame
(box: L W H; pipe lying: (2 + pi/2) r^2 L; I-beam on a flange: b d L).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..io.plyio import GeoOrigin, PointCloud, make_points
from ..io.tables import ClassTable, load_classes

KINDS = ("box", "pipe", "ibeam")


@dataclass(frozen=True)
class GroundPlane:
    """z = z0 + tan(slope) * (distance along azimuth); azimuth 0 = +x (east), counter-clockwise."""

    slope_deg: float = 0.0
    azimuth_deg: float = 0.0
    z0: float = 0.0

    @property
    def gradient(self) -> np.ndarray:
        g = math.tan(math.radians(self.slope_deg))
        a = math.radians(self.azimuth_deg)
        return np.array([g * math.cos(a), g * math.sin(a)])

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        gx, gy = self.gradient
        return self.z0 + gx * x + gy * y

    @property
    def normal(self) -> np.ndarray:
        gx, gy = self.gradient
        n = np.array([-gx, -gy, 1.0])
        return n / np.linalg.norm(n)


@dataclass(frozen=True)
class SiteObject:
    """One object resting on the ground. pipe: width = height = diameter; ibeam: width = flange, height = depth."""

    kind: str
    class_id: int
    x: float
    y: float
    length: float
    width: float
    height: float
    yaw_deg: float = 0.0
    flange_thickness: float = 0.0
    web_thickness: float = 0.0
    lift: float = 0.0  # the object's bottom over the ground: a pipe on the pipes under it in a bundle

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown object kind {self.kind!r}")

    @property
    def envelope_volume(self) -> float:
        if self.kind == "pipe":
            r = self.width / 2
            # The column under the upper half-circle and the box (2r wide, from the ground to the axis) under it.
            return (2 + math.pi / 2) * r * r * self.length + 2 * self.lift * r * self.length
        return self.length * self.width * self.height + self.length * self.width * self.lift

    @property
    def solid_volume(self) -> float:
        if self.kind == "pipe":
            return math.pi * (self.width / 2) ** 2 * self.length
        if self.kind == "ibeam":
            tf, tw = self.flange_thickness, self.web_thickness
            return self.length * (2 * self.width * tf + tw * (self.height - 2 * tf))
        return self.envelope_volume

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Axis-aligned boxes (lo, hi) in the object frame (u along length, v across, w up)."""
        half_l, half_w = self.length / 2, self.width / 2
        if self.kind == "box":
            return [(np.array([-half_l, -half_w, 0.0]), np.array([half_l, half_w, self.height]))]
        if self.kind == "ibeam":
            tf, tw, d = self.flange_thickness, self.web_thickness, self.height
            return [
                (np.array([-half_l, -half_w, 0.0]), np.array([half_l, half_w, tf])),
                (np.array([-half_l, -tw / 2, tf]), np.array([half_l, tw / 2, d - tf])),
                (np.array([-half_l, -half_w, d - tf]), np.array([half_l, half_w, d])),
            ]
        return []


@dataclass
class SyntheticSite:
    extent: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax (metres, local)
    ground: list[GroundPlane] = field(default_factory=lambda: [GroundPlane()])
    objects: list[SiteObject] = field(default_factory=list)
    geo: GeoOrigin | None = None

    def overlapping_pairs(self, margin: float = 0.3) -> list[tuple[int, int]]:
        """Pairs of objects whose plan rectangles, grown by margin, overlap (separating axis test)."""
        corners = [_plan_corners(o, margin) for o in self.objects]
        pairs = []
        for i in range(len(corners)):
            for j in range(i + 1, len(corners)):
                if not _separated(corners[i], corners[j]):
                    pairs.append((i, j))
        return pairs

    def ground_height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.max([g.height(x, y) for g in self.ground], axis=0)

    def active_plane(self, x: float, y: float) -> GroundPlane:
        return max(self.ground, key=lambda g: float(g.height(np.array(x), np.array(y))))

    def object_frame(self, obj: SiteObject) -> tuple[np.ndarray, np.ndarray]:
        """(origin, R) with R's columns the object's u, v, w axes in site coordinates."""
        plane = self.active_plane(obj.x, obj.y)
        w = plane.normal
        yaw = math.radians(obj.yaw_deg)
        heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        u = heading - w * (heading @ w)
        u /= np.linalg.norm(u)
        v = np.cross(w, u)
        origin = np.array([obj.x, obj.y, float(plane.height(np.array(obj.x), np.array(obj.y)))]) + obj.lift * w
        return origin, np.column_stack([u, v, w])


def _plan_corners(obj: SiteObject, margin: float) -> np.ndarray:
    yaw = math.radians(obj.yaw_deg)
    u = np.array([math.cos(yaw), math.sin(yaw)])
    v = np.array([-u[1], u[0]])
    hl, hw = obj.length / 2 + margin, obj.width / 2 + margin
    centre = np.array([obj.x, obj.y])
    return np.array([centre + a * hl * u + b * hw * v for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


def _separated(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return True
    return False


def _ray_box(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Entry distance of rays (N, 3) into an axis-aligned box, inf where they miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - o) * inv
        t2 = (hi - o) * inv
    # A ray parallel to a slab is inside it for all t, or never.
    parallel = d == 0
    inside = (o >= lo) & (o <= hi)
    t_lo = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    t_hi = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    t_near = t_lo.max(axis=1)
    t_far = t_hi.min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0)
    return np.where(hit, t_near, np.inf)


def _ray_lying_cylinder(o: np.ndarray, d: np.ndarray, length: float, radius: float) -> np.ndarray:
    """Entry distance into a cylinder along u, axis at (v=0, w=r), u in [-L/2, L/2]."""
    ov, ow = o[:, 1], o[:, 2] - radius
    dv, dw = d[:, 1], d[:, 2]
    a = dv * dv + dw * dw
    b = 2 * (ov * dv + ow * dw)
    c = ov * ov + ow * ow - radius * radius
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    u_side = o[:, 0] + t_side * d[:, 0]
    t_side = np.where((disc >= 0) & (a > 0) & (np.abs(u_side) <= length / 2) & (t_side > 0), t_side, np.inf)
    best = t_side
    for cap in (-length / 2, length / 2):
        with np.errstate(divide="ignore", invalid="ignore"):
            t_cap = (cap - o[:, 0]) / d[:, 0]
            pv = ov + t_cap * dv
            pw = ow + t_cap * dw
        ok = np.isfinite(t_cap) & (t_cap > 0) & (pv * pv + pw * pw <= radius * radius)
        best = np.minimum(best, np.where(ok, t_cap, np.inf))
    return best


def _ray_ground(site: SyntheticSite, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    # Above a max of planes is a convex region; a descending ray leaves it at the first plane it crosses.
    t_best = np.full(len(o), np.inf)
    for plane in site.ground:
        gx, gy = plane.gradient
        denom = d[:, 2] - gx * d[:, 0] - gy * d[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (plane.z0 + gx * o[:, 0] + gy * o[:, 1] - o[:, 2]) / denom
        t_best = np.minimum(t_best, np.where((denom < 0) & (t > 0), t, np.inf))
    return t_best


def _ray_object(site: SyntheticSite, obj: SiteObject, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    origin, rot = site.object_frame(obj)
    o_local = (o - origin) @ rot
    d_local = d @ rot
    if obj.kind == "pipe":
        return _ray_lying_cylinder(o_local, d_local, obj.length, obj.width / 2)
    t = np.full(len(o), np.inf)
    for lo, hi in obj.boxes():
        t = np.minimum(t, _ray_box(o_local, d_local, lo, hi))
    return t


def cast_rays(
    site: SyntheticSite, origins: np.ndarray, directions: np.ndarray, clutter: list[SiteObject] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hits: (points (N, 3), class id, instance index into site.objects or -1)."""
    t = _ray_ground(site, origins, directions)
    cls = np.zeros(len(origins), dtype=np.uint8)
    inst = np.full(len(origins), -1, dtype=np.int32)
    everything = [(obj, index) for index, obj in enumerate(site.objects)]
    everything += [(obj, -1) for obj in clutter or []]
    for obj, index in everything:
        t_obj = _ray_object(site, obj, origins, directions)
        nearer = t_obj < t
        t[nearer] = t_obj[nearer]
        cls[nearer] = obj.class_id if index >= 0 else 0
        inst[nearer] = index
    return origins + t[:, None] * directions, cls, inst


def _jittered_grid(extent: tuple[float, float, float, float], spacing: float, rng: np.random.Generator) -> np.ndarray:
    xmin, xmax, ymin, ymax = extent
    xs = np.arange(xmin + spacing / 2, xmax, spacing)
    ys = np.arange(ymin + spacing / 2, ymax, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    return pts + rng.uniform(-spacing / 2, spacing / 2, size=pts.shape)


def sample_site(
    site: SyntheticSite,
    spacing: float = 0.02,
    noise: float = 0.01,
    oblique_deg: float = 30.0,
    oblique_spacing: float | None = None,
    seed: int = 0,
    clutter: list[SiteObject] | None = None,
    classes: ClassTable | None = None,
) -> PointCloud:
    """The cloud a drone survey would give: true `class`, `true_instance` and class colours per point."""
    rng = np.random.default_rng(seed)
    ray_sets = []
    nadir = _jittered_grid(site.extent, spacing, rng)
    ray_sets.append((nadir, np.array([0.0, 0.0, -1.0])))
    if oblique_spacing is None:
        oblique_spacing = 2 * spacing  # four oblique passes then add as many points as the nadir one
    if oblique_spacing > 0:
        tilt = math.radians(oblique_deg)
        for azimuth in (0.0, 90.0, 180.0, 270.0):
            a = math.radians(azimuth)
            direction = np.array([math.sin(tilt) * math.cos(a), math.sin(tilt) * math.sin(a), -math.cos(tilt)])
            ray_sets.append((_jittered_grid(site.extent, oblique_spacing, rng), direction))
    points, cls, inst = [], [], []
    for targets, direction in ray_sets:
        base = site.ground_height(targets[:, 0], targets[:, 1])
        through = np.column_stack([targets, base])
        origins = through - direction * 60.0  # far enough above anything on a jobsite
        directions = np.broadcast_to(direction, origins.shape).copy()
        p, c, i = cast_rays(site, origins, directions, clutter)
        points.append(p)
        cls.append(c)
        inst.append(i)
    xyz = np.concatenate(points)
    cls_all = np.concatenate(cls)
    inst_all = np.concatenate(inst)
    keep = np.all(np.isfinite(xyz), axis=1)
    xyz, cls_all, inst_all = xyz[keep], cls_all[keep], inst_all[keep]
    xyz = xyz + rng.normal(0.0, noise, size=xyz.shape) if noise > 0 else xyz
    table = classes or load_classes()
    shade = rng.uniform(0.8, 1.0, size=len(xyz))[:, None]
    rgb = (table.color_lut()[cls_all].astype(np.float64) * shade).astype(np.uint8)
    pts = make_points(
        xyz,
        red=rgb[:, 0],
        green=rgb[:, 1],
        blue=rgb[:, 2],
        **{"class": cls_all, "true_instance": inst_all},
    )
    return PointCloud(pts, site.geo, {"synthetic": True})


def pipe_bundle(class_id: int, x: float, y: float, length: float, diameter: float, layers: list[int],
                yaw_deg: float = 0.0, ground: GroundPlane | None = None) -> list[SiteObject]:  # fmt: skip
    """Pipes of one diameter in layers (layers[0] on the ground), each layer centred on the one below.

    A layer with an odd number fewer pipes than the one below nests in its hollows (axes d sqrt(3)/2
    higher); otherwise its pipes sit on top of those below (d higher). Every pipe lies in the ground
    plane's frame at (x, y), so on a slope the pipes of a layer touch as on the flat.
    """
    plane = ground or GroundPlane()
    probe = SyntheticSite((x - 1, x + 1, y - 1, y + 1), [plane])
    origin, rot = probe.object_frame(SiteObject("pipe", class_id, x, y, length, diameter, diameter, yaw_deg))
    pipes, lift = [], 0.0
    for k, n in enumerate(layers):
        if k:
            lift += diameter * (math.sqrt(3) / 2 if (layers[k - 1] - n) % 2 else 1.0)
        for i in range(n):
            at = origin + (i - (n - 1) / 2) * diameter * rot[:, 1]
            pipes.append(SiteObject("pipe", class_id, float(at[0]), float(at[1]), length, diameter, diameter,
                                    yaw_deg, lift=lift))  # fmt: skip
    return pipes


def bundle_envelope_volume(site: SyntheticSite, pipes: list[SiteObject], samples: int = 20001) -> float:
    """The 2.5D envelope of parallel pipes of one length: L times the area under their upper outline
    across the axis (the column from the ground to the highest pipe over each point of the plan)."""
    origin0, rot = site.object_frame(pipes[0])
    across = np.array([(site.object_frame(p)[0] - origin0) @ rot[:, 1] for p in pipes])
    radius = np.array([p.width / 2 for p in pipes])
    lift = np.array([p.lift for p in pipes])
    v = np.linspace((across - radius).min(), (across + radius).max(), samples)
    inside = np.maximum(radius[:, None] ** 2 - (v[None, :] - across[:, None]) ** 2, 0.0)
    top = np.where(np.abs(v[None, :] - across[:, None]) <= radius[:, None],
                   (lift + radius)[:, None] + np.sqrt(inside), 0.0).max(axis=0)  # fmt: skip
    return float(np.sum(0.5 * (top[1:] + top[:-1]) * np.diff(v))) * pipes[0].length


def demo_site() -> tuple[SyntheticSite, list[SiteObject]]:
    """A small jobsite on a gentle slope with every debris class and non-debris clutter."""
    ft = 0.3048
    objects = [
        SiteObject("box", 4, -6.0, 4.5, 8 * ft, 4 * ft, 40 * 0.018, yaw_deg=10),  # 40 sheets of plywood
        SiteObject("box", 4, -2.5, 4.5, 8 * ft, 4 * ft, 12 * 0.018, yaw_deg=-20),  # 12 sheets
        SiteObject("box", 4, 1.0, -4.0, 8 * ft, 4 * ft, 3 * 0.018, yaw_deg=80),  # 3 sheets
        SiteObject("box", 2, 1.5, 4.8, 1.22, 1.12, 2.29, yaw_deg=5),  # portable toilets
        SiteObject("box", 2, 3.4, 4.8, 1.22, 1.12, 2.29, yaw_deg=5),
        SiteObject("ibeam", 1, -5.0, -3.0, 6.0, 0.165, 0.310, yaw_deg=30, flange_thickness=0.011,
                   web_thickness=0.0066),  # W12x26 girders
        SiteObject("ibeam", 1, -4.2, -4.2, 6.0, 0.165, 0.310, yaw_deg=30, flange_thickness=0.011,
                   web_thickness=0.0066),
        SiteObject("pipe", 3, 2.5, 1.6, 6.1, 0.1143, 0.1143, yaw_deg=0),  # 4 in PVC, 20 ft
        SiteObject("pipe", 3, 2.5, 2.4, 6.1, 0.1143, 0.1143, yaw_deg=0),
        SiteObject("pipe", 5, -4.5, 0.8, 6.1, 0.1143, 0.1143, yaw_deg=5),  # 4 in steel
        SiteObject("pipe", 5, 6.5, 4.5, 3.0, 0.1683, 0.1683, yaw_deg=100),  # 6 in steel
    ]  # fmt: skip
    site = SyntheticSite(
        extent=(-9.0, 9.0, -7.0, 7.0),
        ground=[GroundPlane(slope_deg=4.0, azimuth_deg=30.0, z0=0.0)],
        objects=objects,
        geo=GeoOrigin(lat=25.7617, lon=-80.1918, alt=2.0),
    )
    clutter = [SiteObject("box", 0, 6.5, -3.0, 6.06, 2.44, 2.59, yaw_deg=90)]  # a 20 ft container
    return site, clutter
