"""Triangle meshes of jobsite objects in numpy (no bpy), in each object's own ground frame.

Frame: x along the object's length, y across, z up from the plane it rests on (z = 0), centred on
its plan footprint. Every mesh is closed and faces outward (unions of closed parts that touch but do
not overlap), so its solid volume follows from the divergence theorem and its 2.5D envelope from
rasterising it from above (core/geo/envelope.py). Per face: a material slot, smooth shading or not, and
`part`, a number in [0, 1) per part (one sheet, one pipe) that the materials use to vary tint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_BOX_QUADS = np.array([(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)])
_BOX_TRIS = np.concatenate([_BOX_QUADS[:, [0, 1, 2]], _BOX_QUADS[:, [0, 2, 3]]])


@dataclass
class Mesh:
    vertices: np.ndarray  # (N, 3) float64
    faces: np.ndarray  # (M, 3) int64
    material: np.ndarray = field(default=None)  # (M,) int slot
    smooth: np.ndarray = field(default=None)  # (M,) bool
    part: np.ndarray = field(default=None)  # (M,) float32 in [0, 1)

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        m = len(self.faces)
        self.material = (np.zeros(m, np.int16) if self.material is None
                         else np.broadcast_to(self.material, m).astype(np.int16))  # fmt: skip
        self.smooth = np.zeros(m, bool) if self.smooth is None else np.broadcast_to(self.smooth, m).astype(bool)
        self.part = np.zeros(m, np.float32) if self.part is None else np.broadcast_to(self.part, m).astype(np.float32)

    def with_(self, *, material: int | None = None, smooth: bool | None = None, part: float | None = None) -> Mesh:
        return Mesh(
            self.vertices, self.faces,
            self.material if material is None else material,
            self.smooth if smooth is None else smooth,
            self.part if part is None else part,
        )  # fmt: skip

    def transformed(self, rotation: np.ndarray, offset: np.ndarray) -> Mesh:
        return Mesh(self.vertices @ np.asarray(rotation).T + offset, self.faces, self.material, self.smooth, self.part)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def merge(meshes: list[Mesh]) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
        np.concatenate([m.material for m in meshes]),
        np.concatenate([m.smooth for m in meshes]),
        np.concatenate([m.part for m in meshes]),
    )


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box(lo: tuple[float, float, float], hi: tuple[float, float, float], material: int = 0) -> Mesh:
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])  # fmt: skip
    return Mesh(v, _BOX_TRIS, material)


def tube(
    outer_r: float, inner_r: float, length: float, segments: int = 32, material: int = 0,
    inner_material: int | None = None,
) -> Mesh:
    """A pipe along x from -L/2 to L/2, axis at y = 0, z = outer_r (resting on the ground); inner_r 0: solid."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ca, sa = np.cos(a), np.sin(a)
    i = np.arange(segments)
    j = (i + 1) % segments
    x0, x1 = -length / 2, length / 2

    def ring(r: float, x: float) -> np.ndarray:
        return np.column_stack([np.full(segments, x), r * ca, outer_r + r * sa])

    if inner_r <= 0:
        v = np.concatenate([ring(outer_r, x0), ring(outer_r, x1), [[x0, 0, outer_r], [x1, 0, outer_r]]])
        n = segments
        side = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
        c0, c1 = np.full(n, 2 * n), np.full(n, 2 * n + 1)
        caps = np.concatenate([np.stack([c0, j, i], 1), np.stack([c1, n + i, n + j], 1)])
        faces = np.concatenate([side, caps])
        smooth = np.concatenate([np.ones(len(side), bool), np.zeros(len(caps), bool)])
        return Mesh(v, faces, material, smooth)
    n = segments
    # Vertex blocks: outer at x0, outer at x1, inner at x0, inner at x1.
    v = np.concatenate([ring(outer_r, x0), ring(outer_r, x1), ring(inner_r, x0), ring(inner_r, x1)])
    o0, o1, n0, n1 = 0, n, 2 * n, 3 * n
    outer = np.concatenate([np.stack([o0 + i, o0 + j, o1 + j], 1), np.stack([o0 + i, o1 + j, o1 + i], 1)])
    inner = np.concatenate([np.stack([n0 + i, n1 + j, n0 + j], 1), np.stack([n0 + i, n1 + i, n1 + j], 1)])
    cap0 = np.concatenate([np.stack([o0 + i, n0 + j, o0 + j], 1), np.stack([o0 + i, n0 + i, n0 + j], 1)])
    cap1 = np.concatenate([np.stack([o1 + i, o1 + j, n1 + j], 1), np.stack([o1 + i, n1 + j, n1 + i], 1)])
    faces = np.concatenate([outer, inner, cap0, cap1])
    inner_mat = material if inner_material is None else inner_material
    mats = np.concatenate([np.full(len(outer), material), np.full(len(inner), inner_mat),
                           np.full(len(cap0) + len(cap1), material)])  # fmt: skip
    smooth = np.concatenate([np.ones(len(outer) + len(inner), bool), np.zeros(len(cap0) + len(cap1), bool)])
    return Mesh(v, faces, mats, smooth)


def plywood_stack(
    sheets: int, length: float, width: float, thickness: float, rng: np.random.Generator
) -> tuple[Mesh, dict]:
    """Sheets laid one on another, each a little offset and turned, as a stack is on site."""
    parts = []
    offsets = rng.normal(0.0, 0.008, size=(sheets, 2)).clip(-0.025, 0.025)
    turns = np.radians(rng.normal(0.0, 0.4, size=sheets).clip(-1.0, 1.0))
    tints = rng.random(sheets)
    for k in range(sheets):
        sheet = box((-length / 2, -width / 2, k * thickness), (length / 2, width / 2, (k + 1) * thickness))
        sheet = sheet.transformed(rot_z(turns[k]), np.array([offsets[k, 0], offsets[k, 1], 0.0]))
        parts.append(sheet.with_(part=float(tints[k])))
    mesh = merge(parts)
    mesh.vertices[:, :2] -= (mesh.vertices[:, :2].min(axis=0) + mesh.vertices[:, :2].max(axis=0)) / 2
    return mesh, {"sheets": sheets, "sheet_length_m": length, "sheet_width_m": width, "sheet_thickness_m": thickness}


def ibeam(depth: float, flange: float, tf: float, tw: float, length: float) -> Mesh:
    """An I-section along x standing on its bottom flange (web vertical): three touching boxes."""
    hl, hb = length / 2, flange / 2
    return merge([
        box((-hl, -hb, 0.0), (hl, hb, tf)),
        box((-hl, -tw / 2, tf), (hl, tw / 2, depth - tf)),
        box((-hl, -hb, depth - tf), (hl, hb, depth)),
    ])  # fmt: skip


def bundle_layout(count: int, diameter: float) -> np.ndarray:
    """(count, 2) pipe axis positions (y, z) of a pile: rows nested in the grooves of the row below."""
    bottom = max(1, math.ceil((math.sqrt(8 * count + 1) - 1) / 2))  # a full triangle holds bottom*(bottom+1)/2
    bottom = max(bottom, min(count, 2))
    centres = []
    row = 0
    while len(centres) < count:
        n = min(bottom - row, count - len(centres))
        if n <= 0:
            bottom += 1
            row = 0
            centres = []
            continue
        y0 = -(bottom - row - 1) * diameter / 2
        z = diameter / 2 + row * diameter * math.sqrt(3) / 2
        centres.extend((y0 + k * diameter, z) for k in range(n))
        row += 1
    out = np.array(centres)
    out[:, 0] -= (out[:, 0].min() + out[:, 0].max()) / 2
    return out


def pipe_bundle(
    count: int, outer_d: float, wall: float, length: float, rng: np.random.Generator, segments: int = 24
) -> tuple[Mesh, dict]:
    """One pipe (count 1) or a pile of them, each a hollow tube with its bore visible at the ends."""
    # Tubes sit 1 mm apart so no two surfaces of the pile coincide (the renderer would flicker between
    # them); on site they touch, and 1 mm is far below a pixel at any drone height.
    gap = 0.001 if count > 1 else 0.0
    layout = bundle_layout(count, outer_d + gap)
    parts = []
    shifts = rng.normal(0.0, 0.03, size=count).clip(-0.08, 0.08) if count > 1 else np.zeros(1)
    for k, (y, z) in enumerate(layout):
        pipe = tube(outer_d / 2, outer_d / 2 - wall, length, segments, material=0, inner_material=1)
        pipe = pipe.transformed(np.eye(3), np.array([shifts[k], y, z - outer_d / 2]))
        parts.append(pipe.with_(part=float(rng.random())))
    mesh = merge(parts)
    mesh.vertices[:, 2] -= mesh.vertices[:, 2].min()
    return mesh, {"pipes": count, "outside_diameter_m": outer_d, "wall_m": wall, "pipe_length_m": length}


def portable_toilet(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """A portable toilet: a moulded body, an overhanging roof and a door panel on the front."""
    w, d, h, roof = 1.12, 1.22, 2.29, 0.12
    body = box((-d / 2, -w / 2, 0.0), (d / 2, w / 2, h - roof), material=0)
    lid = box((-d / 2 - 0.03, -w / 2 - 0.03, h - roof), (d / 2 + 0.03, w / 2 + 0.03, h), material=1)
    door = box((d / 2, -0.36, 0.08), (d / 2 + 0.025, 0.36, h - roof - 0.1), material=2)
    return merge([body, lid, door]), {"body_m": [d, w, h]}


def container(length: float) -> tuple[Mesh, dict]:
    """An ISO shipping container (20 or 40 ft) on its corner castings."""
    w, h = 2.438, 2.591
    return box((-length / 2, -w / 2, 0.0), (length / 2, w / 2, h)), {"length_m": length}


def vehicle(rng: np.random.Generator) -> tuple[Mesh, dict]:
    """A pickup truck: body, cab, bed walls and four wheels (wheels touch the ground)."""
    length, width = 5.4, 2.0
    r, tw = 0.4, 0.3
    parts = [
        box((-length / 2, -width / 2, 0.5), (length / 2, width / 2, 1.15), material=0),
        box((-0.2, -width / 2 + 0.05, 1.15), (1.6, width / 2 - 0.05, 1.9), material=0),
        box((1.6, -width / 2 + 0.1, 1.15), (1.75, width / 2 - 0.1, 1.7), material=2),  # windscreen
        box((-length / 2, -width / 2, 1.15), (-0.2, -width / 2 + 0.08, 1.6), material=0),
        box((-length / 2, width / 2 - 0.08, 1.15), (-0.2, width / 2, 1.6), material=0),
    ]
    for x in (-1.7, 1.7):
        for side in (-1, 1):
            wheel = tube(r, 0.0, tw, 20, material=1)
            # Turn the tube's x axis to y: a wheel's axle runs across the truck.
            turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
            parts.append(wheel.transformed(turn, np.array([x, side * (width / 2 - tw / 2 - 0.02), 0.0])))
    return merge(parts), {"kind": "pickup"}


def building_frame(length: float, width: float, storeys: int, rng: np.random.Generator) -> tuple[Mesh, dict]:
    """A frame under construction: slab, columns on a grid, beams around every level, part of a deck."""
    slab_t, storey, col, beam_d, beam_w = 0.25, 3.6, 0.3, 0.4, 0.25
    parts = [box((-length / 2, -width / 2, 0.0), (length / 2, width / 2, slab_t), material=0)]
    nx = max(2, round(length / 6.0) + 1)
    ny = max(2, round(width / 6.0) + 1)
    xs = np.linspace(-length / 2 + col, length / 2 - col, nx)
    ys = np.linspace(-width / 2 + col, width / 2 - col, ny)
    for level in range(storeys):
        z0 = slab_t + level * storey
        z1 = z0 + storey - beam_d
        for x in xs:
            for y in ys:
                parts.append(box((x - col / 2, y - col / 2, z0), (x + col / 2, y + col / 2, z1), material=1))
        # Beams sit on the columns; along x they run between columns, along y they are cut at the x-beams.
        for y in ys:
            parts.append(box((xs[0] - col / 2, y - beam_w / 2, z1), (xs[-1] + col / 2, y + beam_w / 2, z1 + beam_d),
                             material=1))  # fmt: skip
        for x in xs:
            for y_lo, y_hi in zip(ys[:-1], ys[1:], strict=True):
                parts.append(box((x - beam_w / 2, y_lo + beam_w / 2, z1), (x + beam_w / 2, y_hi - beam_w / 2,
                                                                           z1 + beam_d), material=1))  # fmt: skip
        if level < storeys - 1:
            # A deck over one bay, on top of the beams.
            i = int(rng.integers(0, nx - 1))
            zd = z1 + beam_d
            parts.append(box((xs[i] - col / 2, ys[0] - col / 2, zd), (xs[i + 1] + col / 2, ys[-1] + col / 2, zd + 0.2),
                             material=0))  # fmt: skip
    return merge(parts), {"storeys": storeys, "bays": [nx - 1, ny - 1]}


def soil_pile(radius: float, height: float, rng: np.random.Generator, rings: int = 12, segments: int = 40) -> Mesh:
    """A mound of soil, lumpy in outline, its base 10 cm below z = 0 so no gap shows on uneven ground."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    k = np.arange(1, 4)
    wobble = 1.0 + (rng.normal(0, 0.08, (3, 1)) * np.cos(k[:, None] * a + rng.uniform(0, 2 * np.pi, (3, 1)))).sum(0)
    s = np.linspace(0.0, 1.0, rings + 1)[1:]  # fraction of the radius, outer ring last
    r = radius * s[:, None] * wobble[None, :]
    z = height * (1.0 - s[:, None] ** 2) ** 1.2 * np.ones_like(r)
    z[-1] = -0.1
    top = np.column_stack([(r * np.cos(a)).ravel(), (r * np.sin(a)).ravel(), z.ravel()])
    v = np.concatenate([[[0.0, 0.0, height]], top, [[0.0, 0.0, -0.1]]])
    return Mesh(v, closed_ring_faces(rings, segments), 0, True)


def closed_ring_faces(rings: int, segments: int) -> np.ndarray:
    """Triangles of a closed lump whose vertices are a top apex (0), `rings` rings of `segments` from the
    top down, and a bottom point (last): a fan at each end, quads split in two between the rings."""
    bottom = 1 + rings * segments
    i = np.arange(segments)
    j = (i + 1) % segments
    faces = [np.stack([np.zeros(segments, dtype=i.dtype), 1 + i, 1 + j], 1)]
    for ring in range(rings - 1):
        a0, a1 = 1 + ring * segments, 1 + (ring + 1) * segments
        faces += [np.stack([a0 + i, a1 + i, a1 + j], 1), np.stack([a0 + i, a1 + j, a0 + j], 1)]
    outer = 1 + (rings - 1) * segments
    faces.append(np.stack([np.full(segments, bottom), outer + j, outer + i], 1))
    return np.concatenate(faces)


def fence_run(points: np.ndarray, heights: np.ndarray) -> Mesh:
    """A fence with a windscreen along a polyline of post positions (world x, y) and ground heights."""
    post_w, tall, screen_t = 0.06, 1.9, 0.02
    parts = []
    for (x, y), z in zip(points, heights, strict=True):
        parts.append(box((x - post_w / 2, y - post_w / 2, z - 0.15), (x + post_w / 2, y + post_w / 2, z + tall),
                         material=0))  # fmt: skip
    for k in range(len(points) - 1):
        p0, p1 = points[k], points[k + 1]
        d = p1 - p0
        span = float(np.hypot(*d))
        u = d / span
        n = np.array([-u[1], u[0]])
        # A screen panel between two posts, following the ground between their heights.
        a0 = p0 + u * post_w / 2
        a1 = p1 - u * post_w / 2
        z0, z1 = heights[k] + 0.05, heights[k + 1] + 0.05
        quad = np.array([
            [*(a0 - n * screen_t / 2), z0], [*(a1 - n * screen_t / 2), z1], [*(a1 + n * screen_t / 2), z1],
            [*(a0 + n * screen_t / 2), z0],
        ])  # fmt: skip
        v = np.concatenate([quad, quad + [0.0, 0.0, tall - 0.15]])
        parts.append(Mesh(v, _BOX_TRIS, 1))
    return merge(parts)


def heightfield(xs: np.ndarray, ys: np.ndarray, z: np.ndarray) -> Mesh:
    """A grid mesh over rectilinear xs (columns) and ys (rows) with heights z (rows, cols), faces up."""
    ny, nx = z.shape
    gx, gy = np.meshgrid(xs, ys)
    v = np.column_stack([gx.ravel(), gy.ravel(), z.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return Mesh(v, faces, 0, True)
