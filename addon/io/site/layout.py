"""The site a spec and its seed describe (no bpy): ground, objects with poses and meshes, sun, flight.

Everything random comes from numpy generators seeded by (seed, stream), one stream per purpose,
so the same spec and seed give the same site, bit for bit.

Ground: a plane (slope, azimuth) plus smooth relief (random Fourier modes of the given
wavelength), as a grid mesh, fine over the site and coarser out to the edge of every view. Each
object rests on the plane fitted to the ground under it, and the ground under it and around it is
flattened to that plane (a pad, as on a graded site), so objects neither float nor sink and their
2.5D envelope is measured from the ground they stand on.

Ids (the render's pass index): 1 is the ground, then debris, then background clutter, then the hard
negatives (negatives.py, background too); 0 is nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ....core.errors import InputError
from ....core.synth.site_spec import SCHEDULE_40, W_SHAPES, SiteSpec
from . import flight as flightmod
from . import geometry as geo
from . import negatives as negmod

STREAM_LAYOUT, STREAM_SHAPES, STREAM_GROUND, STREAM_LIGHT = 1, 2, 3, 4
GROUND_ID = 1
CLASS_IDS = {"plywood": 4, "metal_girder": 1, "pvc_pipe": 3, "metal_pipe": 5, "portable_toilet": 2}


@dataclass
class Placed:
    """One object: its mesh in its own ground frame and where that frame is in the site."""

    id: int
    name: str
    class_id: int
    kind: str
    mesh: geo.Mesh
    materials: tuple[str, ...]  # material preset per slot
    matrix: np.ndarray  # (4, 4) object frame to site (ENU metres)
    details: dict = field(default_factory=dict)
    tint: float = 0.0  # per-object variation the materials use

    @property
    def world_vertices(self) -> np.ndarray:
        return self.mesh.vertices @ self.matrix[:3, :3].T + self.matrix[:3, 3]


@dataclass
class GroundGrid:
    xs: np.ndarray
    ys: np.ndarray
    z: np.ndarray  # (len(ys), len(xs))
    gravel: np.ndarray
    grass: np.ndarray

    def mesh(self) -> geo.Mesh:
        return geo.heightfield(self.xs, self.ys, self.z)


@dataclass(frozen=True)
class Lighting:
    sun_elevation_deg: float
    sun_azimuth_deg: float  # compass: 0 north, 90 east
    sun_strength: float
    sun_color: tuple[float, float, float]
    sky_color: tuple[float, float, float]
    sky_strength: float
    sun_angle_deg: float


@dataclass
class Site:
    spec: SiteSpec
    objects: list[Placed]  # debris and clutter (the ground is `ground`)
    ground: GroundGrid
    lighting: Lighting
    shots: list[flightmod.Shot]
    intrinsics: flightmod.Intrinsics

    def by_id(self) -> dict[int, Placed]:
        return {o.id: o for o in self.objects}

    def class_lut(self) -> np.ndarray:
        """uint8 class id by pass index (0..max id)."""
        lut = np.zeros(max([GROUND_ID] + [o.id for o in self.objects]) + 1, dtype=np.uint8)
        for o in self.objects:
            lut[o.id] = o.class_id
        return lut


class Relief:
    """Ground height z(x, y): the slope plane plus smooth random relief."""

    def __init__(self, spec: SiteSpec) -> None:
        g = spec.ground
        rng = np.random.default_rng([spec.seed, STREAM_GROUND])
        slope = math.tan(math.radians(g.slope_deg))
        az = math.radians(g.azimuth_deg)
        self.gradient = np.array([slope * math.cos(az), slope * math.sin(az)])
        n = 24
        angle = rng.uniform(0, 2 * np.pi, n)
        k = 2 * np.pi / g.relief_wavelength_m * rng.uniform(0.6, 1.6, n)
        self.k = np.column_stack([k * np.cos(angle), k * np.sin(angle)])
        self.phase = rng.uniform(0, 2 * np.pi, n)
        # Sum of n unit cosines has variance n/2: scale so the relief's standard deviation is relief_m.
        self.amp = g.relief_m / math.sqrt(n / 2)
        self.zone_k = self.k * 0.4
        self.zone_phase = rng.uniform(0, 2 * np.pi, (2, n))

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        waves = np.cos(x[..., None] * self.k[:, 0] + y[..., None] * self.k[:, 1] + self.phase).sum(-1)
        return self.gradient[0] * x + self.gradient[1] * y + self.amp * waves

    def zones(self, x: np.ndarray, y: np.ndarray, which: int) -> np.ndarray:
        """A smooth field of unit variance that decides where gravel (0) or grass (1) lies."""
        w = np.cos(x[..., None] * self.zone_k[:, 0] + y[..., None] * self.zone_k[:, 1] + self.zone_phase[which])
        return w.sum(-1) / math.sqrt(len(self.phase) / 2)


def _plane_under(relief: Relief, x: float, y: float, yaw: float, length: float, width: float) -> tuple:
    """(origin, R) of the frame of an object resting on the plane fitted to the ground under it."""
    u = np.linspace(-length / 2, length / 2, 7)
    v = np.linspace(-width / 2, width / 2, 7)
    gu, gv = np.meshgrid(u, v)
    c, s = math.cos(yaw), math.sin(yaw)
    px, py = x + gu * c - gv * s, y + gu * s + gv * c
    pz = relief(px, py)
    a = np.column_stack([np.ones(px.size), px.ravel() - x, py.ravel() - y])
    z0, gx, gy = np.linalg.lstsq(a, pz.ravel(), rcond=None)[0]
    w = np.array([-gx, -gy, 1.0])
    w /= np.linalg.norm(w)
    heading = np.array([c, s, 0.0])
    ux = heading - w * (heading @ w)
    ux /= np.linalg.norm(ux)
    return np.array([x, y, z0]), np.column_stack([ux, np.cross(w, ux), w])


class _Occupancy:
    """Plan cells taken by placed objects, for rejection sampling without overlaps."""

    def __init__(self, extent: tuple[float, float, float, float], cell: float = 0.1) -> None:
        self.x0, self.y0 = extent[0], extent[2]
        self.cell = cell
        self.grid = np.zeros((math.ceil((extent[3] - extent[2]) / cell), math.ceil((extent[1] - extent[0]) / cell)),
                             dtype=bool)  # fmt: skip

    def cells(self, x: float, y: float, yaw: float, hl: float, hw: float) -> tuple[np.ndarray, np.ndarray]:
        r = math.hypot(hl, hw)
        rows, cols = self.grid.shape
        c0 = max(int(math.floor((x - r - self.x0) / self.cell)), 0)
        c1 = min(int(math.ceil((x + r - self.x0) / self.cell)), cols)
        r0 = max(int(math.floor((y - r - self.y0) / self.cell)), 0)
        r1 = min(int(math.ceil((y + r - self.y0) / self.cell)), rows)
        cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
        px = self.x0 + (cc + 0.5) * self.cell - x
        py = self.y0 + (rr + 0.5) * self.cell - y
        u = px * math.cos(yaw) + py * math.sin(yaw)
        v = -px * math.sin(yaw) + py * math.cos(yaw)
        inside = (np.abs(u) <= hl) & (np.abs(v) <= hw)
        return rr[inside], cc[inside]

    def try_place(self, x: float, y: float, yaw: float, hl: float, hw: float) -> bool:
        cells = self.cells(x, y, yaw, hl, hw)
        if self.grid[cells].any():
            return False
        self.grid[cells] = True
        return True


@dataclass
class _Item:
    name: str
    class_id: int
    kind: str
    mesh: geo.Mesh
    materials: tuple[str, ...]
    details: dict


def _debris_items(spec: SiteSpec, rng: np.random.Generator) -> list[_Item]:
    items: list[_Item] = []
    p = spec.plywood
    for _ in range(p.count):
        sheets = int(rng.integers(p.sheets[0], p.sheets[1] + 1))
        thickness = float(rng.uniform(*p.thickness_mm)) / 1000.0
        mesh, details = geo.plywood_stack(sheets, p.sheet_m[0], p.sheet_m[1], thickness, rng)
        items.append(_Item("plywood", 4, "plywood_stack", mesh, ("plywood",), details))
    g = spec.metal_girder
    for _ in range(g.count):
        section = g.sections[int(rng.integers(len(g.sections)))]
        d, bf, tf, tw = W_SHAPES[section]
        length = float(rng.uniform(*g.length_m))
        mesh = geo.ibeam(d, bf, tf, tw, length)
        items.append(_Item("metal_girder", 1, "girder", mesh, ("steel_painted",),
                           {"section": section, "length_m": length}))  # fmt: skip
    for key, class_id, materials in (("pvc_pipe", 3, ("pvc", "pvc_inside")), ("metal_pipe", 5, ("steel_pipe", "rust"))):
        pipes = getattr(spec, key)
        sizes = [1] * pipes.singles + [int(rng.integers(pipes.bundle_size[0], pipes.bundle_size[1] + 1))
                                       for _ in range(pipes.bundles)]  # fmt: skip
        for n in sizes:
            nominal = pipes.nominal_in[int(rng.integers(len(pipes.nominal_in)))]
            od, wall = SCHEDULE_40[nominal]
            length = float(rng.uniform(*pipes.length_m))
            mesh, details = geo.pipe_bundle(n, od, wall, length, rng)
            details["nominal_in"] = nominal
            items.append(_Item(key, class_id, "pipe" if n == 1 else "pipe_bundle", mesh, materials, details))
    for _ in range(spec.portable_toilet.count):
        mesh, details = geo.portable_toilet(rng)
        items.append(_Item("portable_toilet", 2, "portable_toilet", mesh,
                           ("toilet_body", "toilet_roof", "toilet_door"), details))  # fmt: skip
    return items


def _clutter_items(spec: SiteSpec, rng: np.random.Generator) -> list[_Item]:
    items: list[_Item] = []
    w, h = spec.size_m
    c = spec.clutter
    for _ in range(c.building_frames):
        length = float(min(rng.uniform(8.0, 14.0), 0.45 * max(w, h)))
        width = float(min(rng.uniform(6.0, 10.0), 0.45 * min(w, h)))
        storeys = int(rng.integers(1, 3))
        mesh, details = geo.building_frame(length, width, storeys, rng)
        items.append(_Item("building_frame", 0, "building_frame", mesh, ("concrete", "steel_frame"), details))
    for _ in range(c.containers):
        length = 12.192 if (rng.random() < 0.3 and max(w, h) > 30) else 6.058
        mesh, details = geo.container(length)
        items.append(_Item("container", 0, "container", mesh, ("container",), details))
    for _ in range(c.vehicles):
        mesh, details = geo.vehicle(rng)
        items.append(_Item("vehicle", 0, "vehicle", mesh, ("car_paint", "tyre", "glass"), details))
    for _ in range(c.soil_piles):
        radius = float(rng.uniform(1.2, 2.8))
        mesh = geo.soil_pile(radius, float(rng.uniform(0.6, 1.6)), rng)
        items.append(_Item("soil_pile", 0, "soil_pile", mesh, ("soil",), {"radius_m": radius}))
    return items


def _fences(spec: SiteSpec, relief: Relief, occupancy: _Occupancy, rng: np.random.Generator) -> list[_Item]:
    """Fences along the site's edges (south, east, north, west), 1 m inside, posts every 2.5 m."""
    xmin, xmax, ymin, ymax = spec.extent
    sides = [((xmin + 1, ymin + 1), (xmax - 1, ymin + 1)), ((xmax - 1, ymin + 1), (xmax - 1, ymax - 1)),
             ((xmax - 1, ymax - 1), (xmin + 1, ymax - 1)), ((xmin + 1, ymax - 1), (xmin + 1, ymin + 1))]  # fmt: skip
    items = []
    for k in range(spec.clutter.fences):
        a, b = np.array(sides[k][0]), np.array(sides[k][1])
        fraction = float(rng.uniform(0.6, 0.95))
        start = float(rng.uniform(0.0, 1.0 - fraction))
        p0, p1 = a + (b - a) * start, a + (b - a) * (start + fraction)
        n_posts = max(2, math.ceil(np.hypot(*(p1 - p0)) / 2.5) + 1)
        posts = p0 + (p1 - p0) * np.linspace(0.0, 1.0, n_posts)[:, None]
        mesh = geo.fence_run(posts, relief(posts[:, 0], posts[:, 1]))
        mid = (p0 + p1) / 2
        d = p1 - p0
        occupancy.try_place(float(mid[0]), float(mid[1]), math.atan2(d[1], d[0]), float(np.hypot(*d)) / 2 + 0.3, 0.4)
        items.append(_Item("fence", 0, "fence", mesh, ("fence_post", "fence_screen"), {"posts": n_posts}))
    return items


def _ground_grid(spec: SiteSpec, relief: Relief, bounds: tuple[float, float, float, float]) -> GroundGrid:
    """Fine grid over the site (plus pads' reach), coarser out to `bounds`."""
    s = spec.ground.mesh_spacing_m
    coarse = min(4 * s, 2.0)
    xmin, xmax, ymin, ymax = spec.extent

    def axis(lo: float, hi: float, out_lo: float, out_hi: float) -> np.ndarray:
        lo, hi = lo - 2.0, hi + 2.0
        fine = np.arange(lo, hi + s / 2, s)
        left = np.arange(fine[0] - coarse, min(out_lo, fine[0]) - coarse, -coarse)[::-1]
        right = np.arange(fine[-1] + coarse, max(out_hi, fine[-1]) + coarse, coarse)
        return np.concatenate([left, fine, right])

    xs = axis(xmin, xmax, bounds[0], bounds[1])
    ys = axis(ymin, ymax, bounds[2], bounds[3])
    gx, gy = np.meshgrid(xs, ys)
    z = relief(gx, gy)
    g = spec.ground

    def share(field_: np.ndarray, fraction: float) -> np.ndarray:
        if fraction <= 0:
            return np.zeros_like(field_)
        if fraction >= 1:
            return np.ones_like(field_)
        threshold = np.quantile(field_, 1.0 - fraction)
        return np.clip((field_ - threshold) / 0.3 + 0.5, 0.0, 1.0)

    gravel = share(relief.zones(gx, gy, 0), g.gravel)
    grass = share(relief.zones(gx, gy, 1), g.grass) * (1.0 - gravel)
    return GroundGrid(xs, ys, z, gravel, grass)


def _flatten(ground: GroundGrid, obj: Placed, half_l: float, half_w: float, margin: float) -> None:
    """Set the ground under an object and `margin` around it to the plane the object rests on."""
    rot, origin = obj.matrix[:3, :3], obj.matrix[:3, 3]
    r = math.hypot(half_l, half_w) + margin
    ci = np.flatnonzero((ground.xs >= origin[0] - r) & (ground.xs <= origin[0] + r))
    ri = np.flatnonzero((ground.ys >= origin[1] - r) & (ground.ys <= origin[1] + r))
    if ci.size == 0 or ri.size == 0:
        return
    gx, gy = np.meshgrid(ground.xs[ci], ground.ys[ri])
    d = np.stack([gx - origin[0], gy - origin[1]], -1)
    u_axis = rot[:2, 0] / np.linalg.norm(rot[:2, 0])
    v_axis = np.array([-u_axis[1], u_axis[0]])
    u, v = d @ u_axis, d @ v_axis
    inside = (np.abs(u) <= half_l + margin) & (np.abs(v) <= half_w + margin)
    normal = rot[:, 2]
    # z on the object's base plane: normal . (p - origin) = 0.
    plane_z = origin[2] - (normal[0] * d[..., 0] + normal[1] * d[..., 1]) / normal[2]
    sub = ground.z[np.ix_(ri, ci)]
    ground.z[np.ix_(ri, ci)] = np.where(inside, plane_z, sub)


def _kelvin_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body, normalised to green = 1 (Tanner Helland's fit)."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    srgb = np.clip(np.array([r, g, b]) / 255.0, 0, 1)
    lin = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
    return tuple(float(c) for c in lin / max(lin[1], 1e-6))  # type: ignore[return-value]


def _lighting(spec: SiteSpec) -> Lighting:
    rng = np.random.default_rng([spec.seed, STREAM_LIGHT])
    r = spec.render
    elevation = float(rng.uniform(*r.sun_elevation_deg))
    azimuth = float(rng.uniform(*r.sun_azimuth_deg)) % 360.0
    # Lower sun is warmer and weaker through more air; the sky fills shadows a little more then.
    warm = 1.0 - (elevation - 5.0) / 85.0
    sun_k = 5800.0 - 1800.0 * warm + rng.uniform(-300, 300)
    sky = np.array([0.45, 0.62, 1.0]) * rng.uniform(0.9, 1.1, 3)
    return Lighting(
        sun_elevation_deg=elevation,
        sun_azimuth_deg=azimuth,
        sun_strength=float(rng.uniform(3.2, 4.5) * (0.75 + 0.25 * math.sin(math.radians(elevation)))),
        sun_color=_kelvin_rgb(sun_k),
        sky_color=tuple(float(c) for c in sky),  # type: ignore[arg-type]
        sky_strength=float(rng.uniform(0.6, 1.1)),
        sun_angle_deg=float(rng.uniform(0.5, 2.0)),
    )


def _place_negatives(spec: SiteSpec, relief: Relief, occupancy: _Occupancy, clearance: float,
                     objects: list[Placed]) -> list[tuple[negmod.Negative, Placed, np.ndarray]]:  # fmt: skip
    """Place the hard negatives after everything else, from their own streams; appended to `objects`."""
    shapes = np.random.default_rng([spec.seed, negmod.STREAM_NEGATIVE_SHAPES])
    items = negmod.negative_items(spec, shapes)
    if not items:
        return []
    light = _lighting(spec)
    spots = negmod.place(spec, items, lambda x, y, yaw, hl, hw: occupancy.try_place(x, y, yaw, hl + clearance,
                                                                                     hw + clearance),
                         (light.sun_elevation_deg, light.sun_azimuth_deg),
                         np.random.default_rng([spec.seed, negmod.STREAM_NEGATIVES]))  # fmt: skip
    out = []
    for item, x, y, yaw in spots:
        matrix = np.eye(4)
        if item.airborne:
            matrix[:3, :3], matrix[:3, 3] = geo.rot_z(yaw), (x, y, float(relief(np.array(x), np.array(y))))
        elif item.drape is None:
            origin, rot = _plane_under(relief, x, y, yaw, 2 * item.hl, 2 * item.hw)
            matrix[:3, :3], matrix[:3, 3] = rot, origin
        mesh = item.mesh if item.mesh is not None else geo.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
        details = {**item.details, "footprint": {"x": x, "y": y, "yaw_deg": math.degrees(yaw),
                                                 "half_length_m": item.hl, "half_width_m": item.hw}}  # fmt: skip
        obj = Placed(GROUND_ID + 1 + len(objects), item.name, 0, item.kind, mesh, item.materials, matrix, details,
                     float(shapes.random()))  # fmt: skip
        objects.append(obj)
        plan = np.array([[math.cos(yaw), -math.sin(yaw), x], [math.sin(yaw), math.cos(yaw), y], [0.0, 0.0, 1.0]])
        out.append((item, obj, plan))
    return out


def _finish_negatives(negatives: list[tuple[negmod.Negative, Placed, np.ndarray]], ground: GroundGrid,
                      pad: float) -> None:  # fmt: skip
    """Pads under the solid hard negatives, then the flat ones draped over the finished ground."""
    for item, obj, _plan in negatives:
        if item.drape is None and not item.airborne:
            _flatten(ground, obj, item.hl, item.hw, pad)
    height = negmod.ground_sampler(ground.xs, ground.ys, ground.z)
    for item, obj, plan in negatives:
        if item.drape is not None:
            obj.mesh = item.drape(height, plan)


def build_site(spec: SiteSpec) -> Site:
    """Lay out the site of a spec: deterministic in the spec and its seed."""
    relief = Relief(spec)
    rng = np.random.default_rng([spec.seed, STREAM_LAYOUT])
    shapes = np.random.default_rng([spec.seed, STREAM_SHAPES])
    xmin, xmax, ymin, ymax = spec.extent
    occupancy = _Occupancy(spec.extent)
    pad = 2.2 * spec.ground.mesh_spacing_m  # reaches every grid vertex of a triangle the footprint touches
    # Each object keeps this much free around it, so neighbours stand at least a pad's reach apart.
    clearance = (pad + 0.3) / 2

    fences = _fences(spec, relief, occupancy, shapes)
    clutter = _clutter_items(spec, shapes)
    debris = _debris_items(spec, shapes)
    # Big things first: they are the hardest to fit.
    order = sorted(clutter, key=lambda it: -np.ptp(it.mesh.vertices[:, 0]) * np.ptp(it.mesh.vertices[:, 1]))
    order += sorted(debris, key=lambda it: -np.ptp(it.mesh.vertices[:, 0]) * np.ptp(it.mesh.vertices[:, 1]))
    placed: list[tuple[_Item, Placed, float, float]] = []
    for item in order:
        lo, hi = item.mesh.bounds
        hl, hw = (hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2
        for _ in range(4000):
            yaw = float(rng.uniform(0, 2 * np.pi))
            # The turned footprint's half extents in x and y: it must lie inside the site.
            ex = abs(hl * math.cos(yaw)) + abs(hw * math.sin(yaw))
            ey = abs(hl * math.sin(yaw)) + abs(hw * math.cos(yaw))
            if xmax - xmin <= 2 * ex or ymax - ymin <= 2 * ey:
                continue
            x = float(rng.uniform(xmin + ex, xmax - ex))
            y = float(rng.uniform(ymin + ey, ymax - ey))
            if occupancy.try_place(x, y, yaw, hl + clearance, hw + clearance):
                origin, rot = _plane_under(relief, x, y, yaw, 2 * hl, 2 * hw)
                matrix = np.eye(4)
                matrix[:3, :3], matrix[:3, 3] = rot, origin
                obj = Placed(0, item.name, item.class_id, item.kind, item.mesh, item.materials, matrix,
                             item.details, float(shapes.random()))  # fmt: skip
                placed.append((item, obj, hl, hw))
                break
        else:
            raise InputError(
                f"{spec.source}: key 'site.size_m' {list(spec.size_m)} leaves no room for a {item.name} "
                f"of {2 * hl:.1f} x {2 * hw:.1f} m among the other objects (enlarge the site or place fewer)"
            )
    objects: list[Placed] = []
    debris_first = [p for p in placed if p[1].class_id != 0] + [p for p in placed if p[1].class_id == 0]
    for _item, obj, _hl, _hw in debris_first:
        obj.id = GROUND_ID + 1 + len(objects)
        objects.append(obj)
    for item in fences:
        objects.append(Placed(GROUND_ID + 1 + len(objects), item.name, 0, item.kind, item.mesh, item.materials,
                              np.eye(4), item.details, float(shapes.random())))  # fmt: skip
    negatives = _place_negatives(spec, relief, occupancy, clearance, objects)
    counts: dict[str, int] = {}
    for obj in objects:
        counts[obj.name] = counts.get(obj.name, 0) + 1
        obj.name = f"{obj.name}_{counts[obj.name]:02d}"

    intrinsics = flightmod.Intrinsics.of(spec)
    centre_z = float(relief(np.array((xmin + xmax) / 2), np.array((ymin + ymax) / 2)))
    shots = flightmod.plan(spec, centre_z)
    low = centre_z - spec.ground.relief_m * 4 - 1.0
    bounds = flightmod.ground_footprint(shots, intrinsics, low)
    # Slope lowers the ground outward, so the views reach further there: grow by the drop over the span.
    span = max(bounds[1] - bounds[0], bounds[3] - bounds[2])
    grow = 5.0 + span * 0.1 + float(np.hypot(*relief.gradient)) * span
    bounds = (bounds[0] - grow, bounds[1] + grow, bounds[2] - grow, bounds[3] + grow)
    ground = _ground_grid(spec, relief, bounds)
    for _item, obj, hl, hw in placed:
        _flatten(ground, obj, hl, hw, pad)
    _finish_negatives(negatives, ground, pad)
    return Site(spec, objects, ground, _lighting(spec), shots, intrinsics)
