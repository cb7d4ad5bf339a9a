"""A jobsite built in code for the projection tests and benchmark: ground, boxes and cylinders.

Labels and depth maps are rendered exactly by ray casting the true geometry through every pixel
centre (vectorised over pixels, looping over the few objects), and point visibility per view by
casting the ray from the camera to the point. Loaded by path from test_project.py and
scripts/bench_project.py (tests are not a package); the tests at the bottom check the ray caster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from debris_twin.io.cameras import Camera, View, look_at


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    cls: int
    yaw_deg: float = 0.0
    on_ground: bool = True  # then its bottom face and the ground under it are never seen

    def _frame(self) -> np.ndarray:
        a = np.radians(self.yaw_deg)
        return np.array([[np.cos(a), np.sin(a), 0.0], [-np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter of the first hit (inf where missed), slab method in the box frame."""
        F = self._frame()
        o = F @ (np.asarray(origin) - self.center)
        d = dirs @ F.T
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        h = np.asarray(self.size) / 2
        t1 = (-h - o) / d
        t2 = (h - o) / d
        tmin = np.minimum(t1, t2).max(axis=1)
        tmax = np.maximum(t1, t2).min(axis=1)
        hit = (tmax >= tmin) & (tmin > 0)
        return np.where(hit, tmin, np.inf)

    def bound(self) -> float:
        return float(np.linalg.norm(self.size)) / 2

    def area(self) -> float:
        sx, sy, sz = self.size
        return 2 * (sx * sz + sy * sz) + sx * sy * (1 if self.on_ground else 2)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        sx, sy, sz = self.size
        faces = [(0, +1, sy * sz), (0, -1, sy * sz), (1, +1, sx * sz), (1, -1, sx * sz), (2, +1, sx * sy)]
        if not self.on_ground:
            faces.append((2, -1, sx * sy))
        weights = np.array([f[2] for f in faces])
        which = rng.choice(len(faces), size=n, p=weights / weights.sum())
        local = rng.uniform(-0.5, 0.5, size=(n, 3)) * np.asarray(self.size)
        axes = np.array([f[0] for f in faces])[which]
        signs = np.array([f[1] for f in faces])[which]
        local[np.arange(n), axes] = signs * np.asarray(self.size)[axes] / 2
        return local @ self._frame() + self.center

    def covers(self, xy: np.ndarray) -> np.ndarray:
        F = self._frame()[:2, :2]
        local = (xy - np.asarray(self.center[:2])) @ F.T
        return (np.abs(local) <= np.asarray(self.size[:2]) / 2).all(axis=1)


@dataclass(frozen=True)
class Cylinder:
    center: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    length: float
    cls: int

    def _axis(self) -> np.ndarray:
        a = np.asarray(self.axis, dtype=np.float64)
        return a / np.linalg.norm(a)

    def intersect(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        a = self._axis()
        w = np.asarray(origin) - self.center
        wa = w @ a
        da = dirs @ a
        w_perp = w - wa * a
        d_perp = dirs - da[:, None] * a
        A = (d_perp * d_perp).sum(axis=1)
        B = 2 * d_perp @ w_perp
        C = w_perp @ w_perp - self.radius**2
        disc = B * B - 4 * A * C
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-B - np.sqrt(disc)) / (2 * A)
            ok = (disc >= 0) & (t_side > 0) & (np.abs(wa + t_side * da) <= self.length / 2)
            best = np.where(ok, t_side, np.inf)
            for end in (-self.length / 2, self.length / 2):
                t_cap = (end - wa) / da
                radial = w_perp + t_cap[:, None] * d_perp
                ok = (t_cap > 0) & ((radial * radial).sum(axis=1) <= self.radius**2)
                best = np.where(ok & (t_cap < best), t_cap, best)
        return best

    def bound(self) -> float:
        return float(np.hypot(self.radius, self.length / 2))

    def area(self) -> float:
        return 2 * np.pi * self.radius * self.length + 2 * np.pi * self.radius**2

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        a = self._axis()
        e1 = np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        side = 2 * np.pi * self.radius * self.length
        on_side = rng.random(n) < side / self.area()
        phi = rng.uniform(0, 2 * np.pi, n)
        r = np.where(on_side, self.radius, self.radius * np.sqrt(rng.random(n)))
        s = np.where(on_side, rng.uniform(-0.5, 0.5, n), rng.choice([-0.5, 0.5], n)) * self.length
        return (
            np.asarray(self.center)
            + s[:, None] * a
            + (r * np.cos(phi))[:, None] * e1
            + (r * np.sin(phi))[:, None] * e2
        )


@dataclass(frozen=True)
class Scene:
    half: float  # the ground is the square [-half, half]^2 at z = 0, class 0
    objects: tuple

    def intersect(
        self, origin: np.ndarray, dirs: np.ndarray, objects: tuple | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """First-hit ray parameter and class of rays origin + t * dirs (inf and 0 where nothing is hit)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[2] / dirs[:, 2]
        ground = origin[:2] + t[:, None] * dirs[:, :2]
        best = np.where((t > 0) & (np.abs(ground) <= self.half).all(axis=1), t, np.inf)
        cls = np.zeros(len(dirs), dtype=np.uint8)
        for obj in self.objects if objects is None else objects:
            t_obj = obj.intersect(origin, dirs)
            nearer = t_obj < best
            best = np.where(nearer, t_obj, best)
            cls[nearer] = obj.cls
        return best, cls

    def sample(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """n points uniformly over every surface that can be seen, and their true class."""
        rng = np.random.default_rng(seed)
        ground_area = (2 * self.half) ** 2
        areas = np.array([ground_area] + [o.area() for o in self.objects])
        counts = rng.multinomial(n, areas / areas.sum())
        parts, classes = [], []
        # Oversample the ground, then drop what lies under boxes standing on it.
        g = rng.uniform(-self.half, self.half, size=(int(counts[0] * 1.3) + 100, 2))
        under = np.zeros(len(g), dtype=bool)
        for obj in self.objects:
            if isinstance(obj, Box) and obj.on_ground:
                under |= obj.covers(g)
        g = g[~under][: counts[0]]
        parts.append(np.column_stack([g, np.zeros(len(g))]))
        classes.append(np.zeros(len(g), dtype=np.uint8))
        for obj, k in zip(self.objects, counts[1:], strict=True):
            parts.append(obj.sample(int(k), rng))
            classes.append(np.full(int(k), obj.cls, dtype=np.uint8))
        return np.concatenate(parts), np.concatenate(classes)

    def render(self, view: View, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Exact class per pixel (uint8) and depth along the optical axis (float32, 0 where no hit).

        step > 1 casts one ray per step x step block and repeats it (for the benchmark's big images).
        """
        cam = view.camera
        rows = np.arange(0, cam.height, step) + step / 2
        cols = np.arange(0, cam.width, step) + step / 2
        cc, rr = np.meshgrid(cols, rows)
        rays = cam.cam_from_img(np.column_stack([cc.ravel(), rr.ravel()]))  # z = 1: t is the depth
        t, cls = self.intersect(view.center, rays @ view.R, self._in_view(view))
        depth = np.where(np.isfinite(t), t, 0).astype(np.float32).reshape(cc.shape)
        cls = cls.reshape(cc.shape)
        if step > 1:
            cls = np.repeat(np.repeat(cls, step, 0), step, 1)[: cam.height, : cam.width]
            depth = np.repeat(np.repeat(depth, step, 0), step, 1)[: cam.height, : cam.width]
        return np.ascontiguousarray(cls), np.ascontiguousarray(depth)

    def _in_view(self, view: View) -> tuple:
        """The objects whose bounding sphere can reach the image (a big site has most out of view)."""
        cam = view.camera
        half_w = max(cam.cx, cam.width - cam.cx) / cam.fx
        half_h = max(cam.cy, cam.height - cam.cy) / cam.fy
        kept = []
        for obj in self.objects:
            c = view.R @ np.asarray(obj.center) + view.t
            r = obj.bound()
            if c[2] + r <= 0:
                continue
            # Outside a side plane of the frustum (widened by a third for lens distortion)?
            kx, ky = 1.3 * half_w, 1.3 * half_h
            if (abs(c[0]) - kx * c[2]) / np.hypot(1, kx) > r or (abs(c[1]) - ky * c[2]) / np.hypot(1, ky) > r:
                continue
            kept.append(obj)
        return tuple(kept)

    def visible(self, view: View, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(in the image, in the image and not hidden by anything) per point, for one view."""
        uv, z = view.project(xyz)
        cam = view.camera
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        # Ray from the camera to the point: t = 1 at the point; anything hit before it hides it.
        t, _ = self.intersect(view.center, xyz - view.center)
        return inside, inside & (t >= 1 - 1e-5)


def jobsite() -> Scene:
    """16 x 16 m of ground with debris of every class, some under a canopy or behind a container or tank."""
    return Scene(
        half=8.0,
        objects=(
            Box((2.5, 2.5, 2.55), (3.2, 3.2, 0.1), 0, on_ground=False),  # canopy: hides what is under it
            Cylinder((2.5, 2.1, 0.1), (1, 0, 0), 0.1, 2.4, 3),  # PVC pipe under the canopy
            Box((2.5, 3.2, 0.15), (1.2, 0.8, 0.3), 4),  # plywood stack under the canopy
            Box((-3.0, -3.0, 1.3), (6.0, 2.4, 2.6), 0),  # site container
            Box((-3.0, -5.0, 1.15), (1.2, 1.2, 2.3), 2, yaw_deg=20),  # portable toilet south of it
            Box((-3.0, -1.2, 0.15), (4.0, 0.3, 0.3), 1),  # girder along its north wall
            Box((-2.5, 3.5, 0.15), (5.0, 0.3, 0.3), 1, yaw_deg=30),  # girder in the open
            Cylinder((4.8, -1.0, 0.15), (0, 1, 0), 0.15, 4.0, 5),  # steel pipe
            Cylinder((4.0, -5.0, 1.5), (0, 0, 1), 0.8, 3.0, 0),  # water tank
            Cylinder((5.4, -6.2, 0.1), (1, -1, 0), 0.1, 2.0, 3),  # PVC pipe behind the tank
            Box((-6.0, 0.5, 0.1), (2.4, 1.2, 0.2), 4, yaw_deg=15),  # plywood in the open
        ),
    )


def survey(camera: Camera, nadir_height: float = 14.0, ring_radius: float = 11.0, ring_height: float = 7.0):
    """3 x 3 straight-down views and 12 oblique ones on a ring, all looking at the site."""
    views = []
    for i, x in enumerate((-4.0, 0.0, 4.0)):
        for j, y in enumerate((-4.0, 0.0, 4.0)):
            R, t = look_at((x, y, nadir_height), (x, y, 0.0), up=(0.0, 1.0, 0.0))
            views.append(View(f"nadir_{i}{j}.jpg", camera, R, t))
    for k in range(12):
        a = 2 * np.pi * k / 12
        R, t = look_at((ring_radius * np.cos(a), ring_radius * np.sin(a), ring_height), (0.0, 0.0, 0.5))
        views.append(View(f"oblique_{k:02d}.jpg", camera, R, t))
    return views


# --- checks of the ray caster itself ---------------------------------------------------------------


def test_ray_caster_hits_ground_box_and_cylinder_at_their_depth():
    scene = jobsite()
    down = np.array([[0.0, 0.0, -1.0]])
    t, cls = scene.intersect(np.array([0.0, 0.0, 10.0]), down)  # open ground
    assert t[0] == 10.0 and cls[0] == 0
    t, cls = scene.intersect(np.array([-3.0, -3.0, 10.0]), down)  # container roof at 2.6 m
    assert np.isclose(t[0], 7.4) and cls[0] == 0
    t, cls = scene.intersect(np.array([4.8, -1.0, 10.0]), down)  # top of the steel pipe at 0.3 m
    assert np.isclose(t[0], 9.7) and cls[0] == 5
    t, cls = scene.intersect(np.array([2.5, 2.1, 10.0]), down)  # the pipe under the canopy is hidden
    assert np.isclose(t[0], 10.0 - 2.6) and cls[0] == 0
    t, cls = scene.intersect(np.array([2.5, 2.1, 1.0]), down)  # but below the canopy it is there
    assert np.isclose(t[0], 0.8) and cls[0] == 3


def test_sampled_points_lie_on_surfaces_and_are_seen_by_their_own_ray():
    scene = jobsite()
    xyz, cls = scene.sample(4000, seed=1)
    assert len(xyz) == 4000 and set(np.unique(cls)) == {0, 1, 2, 3, 4, 5}
    view = survey(Camera("SIMPLE_PINHOLE", 320, 240, (260.0, 160.0, 120.0)))[4]  # nadir, centre
    inside, visible = scene.visible(view, xyz)
    assert 0.8 < inside.mean() < 0.9  # the 17 x 13 m footprint misses the north and south strips
    # Roughly a tenth of the surface is hidden from straight above (walls, under the canopy).
    assert 0.6 < visible.sum() / inside.sum() < 0.95
