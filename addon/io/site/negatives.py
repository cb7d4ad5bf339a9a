"""Hard negatives (no bpy): things on a site that are not debris but look like it from the air.

Concrete culvert pipes (singly, in rows and pyramids), precast boxes and vaults (closed, open-topped
or with a lid), manhole rings, rocks, rubble piles, road strips with kerbs or a dropped edge, tyre
ruts, puddles, litter and tree shadows (a canopy over the site that the camera does not see but
the sun does). All are class 0 (background) and come after every other object, from their own
random streams, so a spec without them gives the site it gave before, bit for bit.

Solid kinds are meshes in their own ground frame, placed like debris and standing on a flattened
pad. Flat kinds (roads, ruts, puddles, litter) are draped over the finished ground in site
coordinates (identity matrix), a few millimetres above it, once the ground grid is known.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ....core.errors import InputError
from ....core.synth.site_spec import SiteSpec
from . import geometry as geo

STREAM_NEGATIVES, STREAM_NEGATIVE_SHAPES = 11, 12
Sampler = Callable[[np.ndarray, np.ndarray], np.ndarray]  # ground height z(x, y)
# Turns a tube along x into one standing on its end (axis along z), keeping faces outward.
_STAND_UP = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


@dataclass
class Negative:
    """One hard negative before placement: a solid mesh, or a drape made once the ground is known."""

    name: str
    kind: str
    hl: float  # half length and half width of the plan footprint
    hw: float
    materials: tuple[str, ...]
    details: dict
    mesh: geo.Mesh | None = None  # solid kinds, in their own ground frame
    drape: Callable[[Sampler, np.ndarray], geo.Mesh] | None = None  # (ground, 3x3 plan frame) -> site mesh
    airborne: bool = False  # the tree canopy: no footprint on the ground


def ground_sampler(xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> Sampler:
    """Bilinear height of a ground grid (rows ys, columns xs) at any (x, y) inside it."""

    def at(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        ix = np.clip(np.searchsorted(xs, x) - 1, 0, len(xs) - 2)
        iy = np.clip(np.searchsorted(ys, y) - 1, 0, len(ys) - 2)
        fx = np.clip((x - xs[ix]) / (xs[ix + 1] - xs[ix]), 0, 1)
        fy = np.clip((y - ys[iy]) / (ys[iy + 1] - ys[iy]), 0, 1)
        return (z[iy, ix] * (1 - fx) * (1 - fy) + z[iy, ix + 1] * fx * (1 - fy)
                + z[iy + 1, ix] * (1 - fx) * fy + z[iy + 1, ix + 1] * fx * fy)  # fmt: skip

    return at


def blob(rx: float, ry: float, rz: float, rng: np.random.Generator, rough: float = 0.2, rings: int = 8,
         segments: int = 14, sink: float = 0.1) -> geo.Mesh:  # fmt: skip
    """An irregular closed lump (a rock): an ellipsoid with radial noise, its base `sink` x height below z = 0."""
    theta = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    k = np.arange(1, 4)
    noise = 1.0 + rough * (rng.normal(0, 0.5, (3, 1, 1)) * np.cos(k[:, None, None] * p + rng.uniform(0, 6.3, (3, 1, 1)))
                           * np.sin(k[:, None, None] * t + rng.uniform(0, 6.3, (3, 1, 1)))).sum(0)  # fmt: skip
    noise = noise * (1.0 + rough * 0.4 * rng.uniform(-1, 1, noise.shape))
    noise = np.clip(noise, 0.5, 1.6)
    v = np.column_stack([(rx * noise * np.sin(t) * np.cos(p)).ravel(), (ry * noise * np.sin(t) * np.sin(p)).ravel(),
                         (rz * noise * np.cos(t)).ravel()])  # fmt: skip
    v = np.concatenate([[[0.0, 0.0, rz]], v, [[0.0, 0.0, -rz]]])
    v[:, 2] = np.maximum(v[:, 2], -0.55 * rz)  # a flatter underside, as a rock lies
    v[:, 2] -= v[:, 2].min() + sink * (v[:, 2].max() - v[:, 2].min())
    return geo.Mesh(v, geo.closed_ring_faces(rings - 1, segments), 0, True)


def _culverts(n: int, d: float, length: float, stacked: bool, rng: np.random.Generator) -> geo.Mesh:
    """Concrete pipes side by side (a row) or nested in a pyramid; walls about a twelfth of the bore."""
    wall = 0.05 + d / 12
    centres = geo.bundle_layout(n, d + 0.002) if stacked else np.column_stack([
        (np.arange(n) - (n - 1) / 2) * (d + 0.05), np.full(n, d / 2)])  # fmt: skip
    parts = []
    for y, z in centres:
        pipe = geo.tube(d / 2, d / 2 - wall, length, 32, material=0, inner_material=1)
        parts.append(pipe.transformed(np.eye(3), np.array([rng.normal(0, 0.04), y, z - d / 2])).with_(
            part=float(rng.random())))  # fmt: skip
    mesh = geo.merge(parts)
    mesh.vertices[:, 2] -= mesh.vertices[:, 2].min()
    return mesh


def _precast_box(a: float, b: float, h: float, top: str) -> geo.Mesh:
    """A precast box: closed, open-topped (floor and four walls, the inside in shade) or closed under a lid."""
    if top != "open":
        parts = [geo.box((-a / 2, -b / 2, 0.0), (a / 2, b / 2, h), 0)]
        if top == "lid":
            parts.append(geo.box((-a / 2 - 0.03, -b / 2 - 0.03, h), (a / 2 + 0.03, b / 2 + 0.03, h + 0.1), 0))
        return geo.merge(parts)
    t = 0.12
    return geo.merge([
        geo.box((-a / 2, -b / 2, 0.0), (a / 2, b / 2, t), 1),
        geo.box((-a / 2, -b / 2, t), (a / 2, -b / 2 + t, h), 0),
        geo.box((-a / 2, b / 2 - t, t), (a / 2, b / 2, h), 0),
        geo.box((-a / 2, -b / 2 + t, t), (-a / 2 + t, b / 2 - t, h), 0),
        geo.box((a / 2 - t, -b / 2 + t, t), (a / 2, b / 2 - t, h), 0),
    ])  # fmt: skip


def _manhole(d: float, h: float, cover: bool) -> geo.Mesh:
    """A manhole ring standing on end; with a cover, a cast-iron disc on top."""
    ring = geo.tube(d / 2, d / 2 - 0.1, h, 40, material=0, inner_material=1)
    ring = ring.transformed(_STAND_UP, np.array([d / 2, 0.0, h / 2]))
    if not cover:
        return ring
    disc = geo.tube(d / 2 - 0.12, 0.0, 0.03, 40, material=2)
    disc = disc.transformed(_STAND_UP, np.array([d / 2 - 0.12, 0.0, h + 0.015]))
    return geo.merge([ring, disc])


def _rubble(radius: float, height: float, rng: np.random.Generator) -> geo.Mesh:
    """A low mound of crushed concrete with broken blocks and lumps on it."""
    parts = [geo.soil_pile(radius, height, rng).with_(material=0)]
    for _ in range(int(rng.integers(6, 14))):
        s = float(rng.uniform(0.1, 0.4))
        r = float(rng.uniform(0.0, 0.8)) * radius
        a = float(rng.uniform(0, 2 * np.pi))
        z = height * max(1.0 - (r / radius) ** 2, 0.0) ** 1.2
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        chunk = geo.box((-s / 2, -s / 3, -s / 4), (s / 2, s / 3, s / 4), 1) if rng.random() < 0.6 else \
            blob(s / 2, s / 2.5, s / 3, rng, sink=0.5).with_(material=1)
        parts.append(chunk.transformed(q, np.array([r * math.cos(a), r * math.sin(a), z - 0.02])).with_(
            part=float(rng.random())))  # fmt: skip
    return geo.merge(parts)


def _plan(frame: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Site x, y of plan-frame points (u along, v across) of a frame [[cos, -sin, x], [sin, cos, y], ...]."""
    return frame[0, 2] + u * frame[0, 0] + v * frame[0, 1], frame[1, 2] + u * frame[1, 0] + v * frame[1, 1]


def draped_slab(ground: Sampler, frame: np.ndarray, u: np.ndarray, v: np.ndarray, top: float,
                material: int = 0, bend: Callable[[np.ndarray], np.ndarray] | None = None) -> geo.Mesh:  # fmt: skip
    """A slab over the ground on the plan grid u x v: its top `top` above the ground, skirts 5 cm into it."""
    gu, gv = np.meshgrid(u, v, indexing="ij")
    if bend is not None:
        gv = gv + bend(gu)
    x, y = _plan(frame, gu, gv)
    z = ground(x, y)
    nu, nv = gu.shape
    verts = [np.column_stack([x.ravel(), y.ravel(), (z + top).ravel()])]
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    # The rim, counter-clockwise seen from above, and skirts down from it.
    rim = np.concatenate([idx[:, 0], idx[-1, 1:], idx[-2::-1, -1], idx[0, -2:0:-1]])
    top_v = verts[0][rim]
    low = top_v.copy()
    low[:, 2] -= top + 0.05
    base = nu * nv
    verts.append(low)
    k = np.arange(len(rim))
    k1 = (k + 1) % len(rim)
    faces += [np.stack([rim[k], base + k, base + k1], 1), np.stack([rim[k], base + k1, rim[k1]], 1)]
    return geo.Mesh(np.concatenate(verts), np.concatenate(faces), material, False)


def _road(length: float, width: float, surface: str, edge: str, h: float) -> Callable:
    def drape(ground: Sampler, frame: np.ndarray) -> geo.Mesh:
        u = np.linspace(-length / 2, length / 2, max(2, math.ceil(length / 0.25) + 1))
        m = 0 if surface == "asphalt" else 1
        if edge == "drop":
            return draped_slab(ground, frame, u, np.linspace(-width / 2, width / 2, max(2, math.ceil(width / 0.25))),
                               h, m)  # fmt: skip
        kerb = 0.15
        inner = width / 2 - kerb
        across = np.linspace(-inner, inner, max(2, math.ceil(2 * inner / 0.25)))
        parts = [draped_slab(ground, frame, u, across, 0.01, m)]
        for side in (-1, 1):
            parts.append(draped_slab(ground, frame, u, np.sort([side * inner, side * (inner + kerb)]), h, 2))
        return geo.merge(parts)

    return drape


def _ruts(length: float, gauge: float, rut: float, rng: np.random.Generator) -> Callable:
    amp, wave, phase = float(rng.uniform(0.0, 0.6)), float(rng.uniform(8.0, 25.0)), float(rng.uniform(0, 6.3))

    def drape(ground: Sampler, frame: np.ndarray) -> geo.Mesh:
        u = np.linspace(-length / 2, length / 2, max(2, math.ceil(length / 0.2) + 1))

        def bend(gu: np.ndarray) -> np.ndarray:
            return amp * np.sin(2 * np.pi * gu / wave + phase)

        return geo.merge([draped_slab(ground, frame, u, np.array([s * gauge / 2 - rut / 2, s * gauge / 2 + rut / 2]),
                                      0.004, 0, bend) for s in (-1, 1)])  # fmt: skip

    return drape


def _puddle(radius: float, rng: np.random.Generator) -> Callable:
    segments = 32
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    k = np.arange(1, 4)
    wobble = 1.0 + (rng.normal(0, 0.12, (3, 1)) * np.cos(k[:, None] * a + rng.uniform(0, 6.3, (3, 1)))).sum(0)
    squash = float(rng.uniform(0.5, 1.0))

    def drape(ground: Sampler, frame: np.ndarray) -> geo.Mesh:
        s = np.linspace(0.0, 1.0, 6)[1:]
        r = radius * s[:, None] * np.clip(wobble, 0.6, 1.4)[None, :]
        x, y = _plan(frame, r * np.cos(a), squash * r * np.sin(a))
        cx, cy = _plan(frame, np.zeros(1), np.zeros(1))
        px, py = np.concatenate([cx, x.ravel()]), np.concatenate([cy, y.ravel()])
        v = np.column_stack([px, py, ground(px, py) + 0.006])
        i = np.arange(segments)
        j = (i + 1) % segments
        faces = [np.stack([np.zeros(segments, int), 1 + i, 1 + j], 1)]
        for ring in range(len(s) - 1):
            p, q = 1 + ring * segments, 1 + (ring + 1) * segments
            faces += [np.stack([p + i, q + i, q + j], 1), np.stack([p + i, q + j, p + j], 1)]
        return geo.Mesh(v, np.concatenate(faces), 0, True)

    return drape


def _litter(n: int, size: tuple[float, float], spread: float, rng: np.random.Generator) -> Callable:
    r = spread * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    dims = np.column_stack([rng.uniform(*size, n), rng.uniform(*size, n) * rng.uniform(0.2, 1.0, n),
                            rng.uniform(0.005, 0.04, n)])  # fmt: skip
    dims[:, 2] = np.minimum(dims[:, 2], dims[:, 1])
    yaw = rng.uniform(0, 2 * np.pi, n)
    tint = rng.random(n)

    def drape(ground: Sampler, frame: np.ndarray) -> geo.Mesh:
        x, y = _plan(frame, r * np.cos(a), r * np.sin(a))
        z = ground(x, y)
        parts = []
        for k in range(n):
            lx, ly, lz = dims[k] / 2
            piece = geo.box((-lx, -ly, -0.01), (lx, ly, 2 * lz), 0).with_(part=float(tint[k]))
            parts.append(piece.transformed(geo.rot_z(float(yaw[k])), np.array([x[k], y[k], z[k]])))
        return geo.merge(parts)

    return drape


def _canopy(diameter: float, height: float, rng: np.random.Generator) -> geo.Mesh:
    """A tree's crown as a cluster of lumps (gaps between them let sun through) on a trunk."""
    parts = [geo.box((-0.15, -0.15, 0.0), (0.15, 0.15, height), 1)]
    for _ in range(int(rng.integers(5, 10))):
        r = diameter / 2 * float(rng.uniform(0.0, 0.7))
        a = float(rng.uniform(0, 2 * np.pi))
        s = diameter / 2 * float(rng.uniform(0.35, 0.6))
        lump = blob(s, s * float(rng.uniform(0.7, 1.0)), s * 0.7, rng, rough=0.3, sink=0.0)
        parts.append(lump.transformed(np.eye(3), np.array([r * math.cos(a), r * math.sin(a),
                                                           height + float(rng.uniform(-0.3, 0.3)) * s])))  # fmt: skip
    return geo.merge(parts)


def negative_items(spec: SiteSpec, rng: np.random.Generator) -> list[Negative]:
    """Every hard negative of a spec, sizes drawn in its ranges, before placement."""
    hn = spec.hard_negatives
    items: list[Negative] = []
    c = hn.culvert
    for stacked in [False] * c.count + [True] * c.stacks:
        n = int(rng.integers(c.stack_size[0], c.stack_size[1] + 1)) if stacked else 1
        d, length = float(rng.uniform(*c.diameter_m)), float(rng.uniform(*c.length_m))
        pyramid = stacked and rng.random() < 0.6
        mesh = _culverts(n, d, length, pyramid, rng)
        lo, hi = mesh.bounds
        items.append(Negative("culvert", "culvert_stack" if stacked else "culvert", (hi[0] - lo[0]) / 2,
                              (hi[1] - lo[1]) / 2, ("precast", "precast_inside"),
                              {"pipes": n, "diameter_m": d, "length_m": length,
                               "arrangement": "pyramid" if pyramid else "row"}, mesh))  # fmt: skip
    b = hn.precast_box
    for _ in range(b.count):
        a, w, h = float(rng.uniform(*b.side_m)), float(rng.uniform(*b.side_m)), float(rng.uniform(*b.height_m))
        draw = rng.random()
        top = "open" if draw < b.open_top else ("lid" if draw < b.open_top + b.lid else "closed")
        items.append(Negative("precast_box", "precast_box", a / 2 + 0.03, w / 2 + 0.03, ("precast", "precast_inside"),
                              {"side_m": [a, w], "height_m": h, "top": top}, _precast_box(a, w, h, top)))  # fmt: skip
    m = hn.manhole
    for _ in range(m.count):
        d, h = float(rng.uniform(*m.diameter_m)), float(rng.uniform(*m.height_m))
        cover = bool(rng.random() < m.cover)
        items.append(Negative("manhole", "manhole_ring", d / 2, d / 2, ("precast", "precast_inside", "iron"),
                              {"diameter_m": d, "height_m": h, "cover": cover}, _manhole(d, h, cover)))  # fmt: skip
    for _ in range(hn.rock.count):
        s = float(rng.uniform(*hn.rock.size_m))
        rx, ry, rz = s / 2, s / 2 * float(rng.uniform(0.6, 1.0)), s / 2 * float(rng.uniform(0.45, 0.8))
        mesh = blob(rx, ry, rz, rng)
        lo, hi = mesh.bounds
        scale = s / max(hi[0] - lo[0], hi[1] - lo[1])  # the longest plan extent is the drawn size
        mesh.vertices *= scale
        lo, hi = mesh.bounds
        items.append(Negative("rock", "rock", float(max(-lo[0], hi[0])), float(max(-lo[1], hi[1])), ("rock",),
                              {"size_m": s}, mesh))  # fmt: skip
    rp = hn.rubble_pile
    for _ in range(rp.count):
        radius, h = float(rng.uniform(*rp.radius_m)), float(rng.uniform(*rp.height_m))
        mesh = _rubble(radius, h, rng)
        lo, hi = mesh.bounds
        items.append(Negative("rubble_pile", "rubble_pile", float(max(-lo[0], hi[0])), float(max(-lo[1], hi[1])),
                              ("rubble", "precast"), {"radius_m": radius, "height_m": h}, mesh))  # fmt: skip
    rd = hn.road
    for k in range(rd.count):
        length, width = float(rng.uniform(*rd.length_m)), float(rng.uniform(*rd.width_m))
        # Mixed alternates, so that two roads show both: asphalt with kerbs first, then dirt with a dropped edge.
        surface = rd.surface if rd.surface != "mixed" else ("asphalt", "dirt")[k % 2]
        edge = rd.edge if rd.edge != "mixed" else ("curb", "drop")[k % 2]
        h = float(rng.uniform(*rd.edge_height_m))
        items.append(Negative("road", "road", length / 2, width / 2, ("asphalt", "dirt_road", "precast"),
                              {"length_m": length, "width_m": width, "surface": surface, "edge": edge,
                               "edge_height_m": h}, drape=_road(length, width, surface, edge, h)))  # fmt: skip
    tt = hn.tyre_track
    for _ in range(tt.count):
        length, gauge, rut = (float(rng.uniform(*tt.length_m)), float(rng.uniform(*tt.gauge_m)),
                              float(rng.uniform(*tt.rut_width_m)))  # fmt: skip
        items.append(Negative("tyre_track", "tyre_track", length / 2, gauge / 2 + rut / 2 + 0.6, ("mud",),
                              {"length_m": length, "gauge_m": gauge, "rut_width_m": rut},
                              drape=_ruts(length, gauge, rut, rng)))  # fmt: skip
    for _ in range(hn.puddle.count):
        radius = float(rng.uniform(*hn.puddle.radius_m))
        items.append(Negative("puddle", "puddle", radius * 1.4, radius * 1.4, ("water",), {"radius_m": radius},
                              drape=_puddle(radius, rng)))  # fmt: skip
    lt = hn.litter
    for _ in range(lt.count):
        n, spread = int(rng.integers(lt.pieces[0], lt.pieces[1] + 1)), float(rng.uniform(*lt.spread_m))
        reach = spread + lt.size_m[1] / 2
        items.append(Negative("litter", "litter", reach, reach, ("litter",), {"pieces": n, "spread_m": spread},
                              drape=_litter(n, lt.size_m, spread, rng)))  # fmt: skip
    ts = hn.tree_shadow
    for _ in range(ts.count):
        d, h = float(rng.uniform(*ts.canopy_m)), float(rng.uniform(*ts.height_m))
        items.append(Negative("tree_shadow", "tree_shadow", d / 2, d / 2, ("canopy", "canopy"),
                              {"canopy_m": d, "height_m": h, "seen_by_camera": False}, _canopy(d, h, rng),
                              airborne=True))  # fmt: skip
    return items


def place(
    spec: SiteSpec, items: list[Negative], try_place: Callable[[float, float, float, float, float], bool],
    sun: tuple[float, float], rng: np.random.Generator,
) -> list[tuple[Negative, float, float, float]]:
    """(item, x, y, yaw) per item, rejection-sampled into the free cells `try_place` keeps. A tree stands
    where its shadow (sun elevation, azimuth in degrees) falls on the site, the tree itself up-sun of it."""
    xmin, xmax, ymin, ymax = spec.extent
    out = []
    order = sorted(items, key=lambda it: -it.hl * it.hw)
    for item in order:
        if item.airborne:
            el, az = (math.radians(v) for v in sun)
            reach = item.details["height_m"] / max(math.tan(el), 0.2)
            x, y = float(rng.uniform(xmin, xmax)), float(rng.uniform(ymin, ymax))
            out.append((item, x + reach * math.sin(az), y + reach * math.cos(az), float(rng.uniform(0, 2 * np.pi))))
            continue
        for _ in range(4000):
            yaw = float(rng.uniform(0, 2 * np.pi))
            ex = abs(item.hl * math.cos(yaw)) + abs(item.hw * math.sin(yaw))
            ey = abs(item.hl * math.sin(yaw)) + abs(item.hw * math.cos(yaw))
            if xmax - xmin <= 2 * ex or ymax - ymin <= 2 * ey:
                continue
            x, y = float(rng.uniform(xmin + ex, xmax - ex)), float(rng.uniform(ymin + ey, ymax - ey))
            if try_place(x, y, yaw, item.hl, item.hw):
                out.append((item, x, y, yaw))
                break
        else:
            raise InputError(
                f"{spec.source}: key 'site.size_m' {list(spec.size_m)} leaves no room for a {item.name} "
                f"of {2 * item.hl:.1f} x {2 * item.hw:.1f} m among the other objects (enlarge the site or place fewer "
                "hard negatives)"
            )
    return out
