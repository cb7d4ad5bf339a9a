"""make_site: a spec to a SITEDIR of drone photos with their truth, resumable image by image.

Order of work: the layout, cameras, objects and GPS (cheap, deterministic) are written first; then
each view is rendered and its files written, the photo last, each through a temporary file and a
rename, so a photo on disk means its view is complete; an interrupted run skips those views. The
cloud is merged at the end from per-view samples kept in SITEDIR/.work (removed when done).
SITEDIR/truth/site.json records the spec's digest: resuming with a changed spec is refused.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import bpy
import numpy as np

from ...core.errors import InputError
from ...core.io import exif
from ...core.io.atomic import atomic_write
from ...core.io.plyio import GeoOrigin, PointCloud, make_points
from ...core.io.tables import load_classes
from ...core.synth.site_spec import SiteSpec, load_spec
from ..io.site import flight, truth
from ..io.site.layout import Site, build_site
from . import build, effects, render_view

STREAM_GPS = 6
WORK = ".work"


def _progress(items: list, description: str, enabled: bool) -> Iterable:
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:  # Blender's own Python has no tqdm: print a line per item instead
        return _plain_progress(items, description)
    return tqdm(items, desc=description, unit="image", file=sys.stderr)


def _plain_progress(items: list, description: str) -> Iterable:
    start = time.perf_counter()
    for n, item in enumerate(items, start=1):
        yield item
        print(f"{description}: {n}/{len(items)} ({time.perf_counter() - start:.0f} s)", file=sys.stderr, flush=True)


def gps_positions(site: Site) -> tuple[np.ndarray, np.ndarray]:
    """(true camera centres (N, 3), GPS error (N, 3)) in local ENU metres; the spec's noise model is in
    flight.gps_errors."""
    centres = np.array([s.center for s in site.shots])
    return centres, flight.gps_errors(site.spec, len(centres), np.random.default_rng([site.spec.seed, STREAM_GPS]))


def _paths(sitedir: Path, name: str) -> dict[str, Path]:
    stem = Path(name).stem
    return {
        "image": sitedir / "images" / name,
        "label": sitedir / "truth" / "labels" / f"{stem}.png",
        "instance": sitedir / "truth" / "instances" / f"{stem}.png",
        "depth": sitedir / "truth" / "depth" / f"{stem}.npy",
        "cloud": sitedir / WORK / "cloud" / f"{stem}.npz",
    }


def _check_resume(sitedir: Path, spec: SiteSpec, overwrite: bool) -> None:
    marker = sitedir / "truth" / "site.json"
    if not marker.is_file():
        return
    try:
        digest = json.loads(marker.read_text(encoding="utf-8")).get("spec_digest")
    except ValueError:
        digest = None
    if digest == spec.digest():
        return
    if not overwrite:
        raise InputError(
            f"{sitedir}: holds a site made from another spec (digest {digest}, this one {spec.digest()}); "
            "use another directory or --overwrite"
        )
    for sub in ("images", "truth", WORK):
        shutil.rmtree(sitedir / sub, ignore_errors=True)
    for name in ("geo.txt", "scene.blend"):
        (sitedir / name).unlink(missing_ok=True)


def write_static_truth(site: Site, sitedir: Path) -> dict:
    """Cameras, objects, GPS sidecar and the site record: all known before any render."""
    spec = site.spec
    classes = load_classes()
    names = [s.name for s in site.shots]
    truth.write_colmap_text(sitedir / "truth" / "cameras", site.shots, site.intrinsics)
    centres, noise = gps_positions(site)
    o = spec.origin
    lla = exif.enu_to_wgs84(centres + noise, o.lat, o.lon, o.alt)
    exif.write_geo_txt(sitedir / "geo.txt", names, lla)
    record = {
        "name": spec.name,
        "spec": spec.source,
        "spec_digest": spec.digest(),
        "seed": spec.seed,
        "geo_origin": {"lat": o.lat, "lon": o.lon, "alt": o.alt},
        "images": len(site.shots),
        "resolution": list(spec.camera.resolution),
        "camera": {"focal_mm": spec.camera.focal_mm, "sensor_width_mm": spec.camera.sensor_width_mm,
                   "fx_px": site.intrinsics.fx},  # fmt: skip
        "lighting": site.lighting.__dict__,
        "gps_noise_m": spec.flight.gps_noise_m,
        **({"gps_vertical_noise_m": spec.flight.gps_vertical_noise_m} if spec.flight.gps_vertical_noise_m is not None
           else {}),
        **({"gps_altitude_drift_m": spec.flight.gps_altitude_drift_m} if spec.flight.gps_altitude_drift_m else {}),
        "shots": [
            {"name": s.name, "kind": s.kind, "line": s.line, "center_m": [float(v) for v in c],
             "gps_error_m": [float(v) for v in e]}
            for s, c, e in zip(site.shots, centres, noise, strict=True)
        ],  # fmt: skip
    }
    truth.write_objects_json(sitedir / "truth" / "objects.json", site, classes,
                             {"name": spec.name, "seed": spec.seed, "geo_origin": record["geo_origin"]})  # fmt: skip
    return record


def _write_record(sitedir: Path, record: dict) -> None:
    with atomic_write(sitedir / "truth" / "site.json", "w") as f:
        json.dump(record, f, indent=1)
        f.write("\n")


def _load_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 of a JPEG through Blender's image loader (works without Pillow)."""
    image = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = image.size
        px = np.empty(w * h * 4, np.float32)
        image.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(image)
    # Blender's rows start at the bottom of the image.
    return np.rint(px.reshape(h, w, 4)[::-1, :, :3] * 255).astype(np.uint8)


def _save_blend(path: Path, scene: bpy.types.Scene) -> None:
    tmp = path.with_name(f".{path.name}.tmp.blend")
    bpy.data.libraries.write(str(tmp), {scene}, fake_user=True, compress=True)
    tmp.replace(path)


def render_views(
    site: Site, sitedir: Path, scene: bpy.types.Scene, camera: bpy.types.Object, *, limit: int | None = None,
    progress: bool = True, on_view: Callable[[int, int], None] | None = None,
) -> list[float]:
    """Render every view not yet on disk; returns the seconds each rendered view took."""
    spec = site.spec
    k = site.intrinsics
    lut = site.class_lut()
    centres, noise = gps_positions(site)
    o = spec.origin
    lla = exif.enu_to_wgs84(centres + noise, o.lat, o.lon, o.alt)
    work = sitedir / WORK
    work.mkdir(parents=True, exist_ok=True)
    stride = spec.render.cloud_stride
    todo = [i for i, s in enumerate(site.shots) if not _paths(sitedir, s.name)["image"].is_file()]
    if limit is not None:
        todo = todo[:limit]
    times = []
    cloud_rng = np.random.default_rng([spec.seed, 7])
    offsets = cloud_rng.integers(0, stride, size=(len(site.shots), 2))
    for n, i in enumerate(_progress(todo, f"rendering {spec.name}", progress)):
        shot = site.shots[i]
        paths = _paths(sitedir, shot.name)
        start = time.perf_counter()
        build.pose_camera(camera, shot.R, shot.t)
        fx = spec.camera_effects
        jpg, depth, ids = render_view.render_view(scene, work, Path(shot.name).stem, spec.render.jpeg_quality, fx.post)
        if fx.post:
            # Along the flight: towards the next photo of the line, or from the one before at its end.
            j = i + 1 if i + 1 < len(site.shots) and site.shots[i + 1].line == shot.line else i - 1
            motion = (site.shots[j].center - shot.center) * (1 if j > i else -1) if j >= 0 else np.zeros(3)
            photo = jpg.with_suffix(".jpg")
            effects.finish_photo(jpg, photo, fx, np.random.default_rng([spec.seed, effects.STREAM_EFFECTS, i]),
                                 effects.image_direction(shot.R, motion), spec.render.jpeg_quality)  # fmt: skip
            jpg = photo
        if ids.max() >= len(lut):
            raise RuntimeError(f"{shot.name}: the render holds pass index {ids.max()}, beyond the site's objects")
        truth.write_png(paths["label"], lut[ids])
        truth.write_png(paths["instance"], ids.astype(np.uint16))
        if spec.output.depth:
            truth.write_npy(paths["depth"], depth)
        rgb = _load_rgb(jpg)
        xyz, rr, cc = truth.backproject(depth, shot, k, stride, tuple(int(v) for v in offsets[i]))
        paths["cloud"].parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(paths["cloud"], "wb") as f:
            np.savez(f, xyz=xyz, instance=ids[rr, cc].astype(np.int32), rgb=rgb[rr, cc])
        lat, lon, alt = lla[i]
        meta = exif.PhotoMeta(lat, lon, alt, spec.camera.focal_mm, spec.camera.sensor_width_mm, k.width, k.height,
                              spec.camera.make, spec.camera.model)  # fmt: skip
        exif.write_jpeg_with_exif(jpg, paths["image"], meta)
        jpg.unlink()
        times.append(time.perf_counter() - start)
        if on_view is not None:
            on_view(n + 1, len(todo))
    return times


def merge_cloud(site: Site, sitedir: Path) -> PointCloud | None:
    """truth/cloud.ply from the per-view samples, once every view is done.

    A view rendered by an earlier, completed run has no sample file any more: its points are taken
    from the cloud.ply that run wrote (the `view` field says which points are whose).
    """
    from ...core.io.plyio import read_ply

    old_path = sitedir / "truth" / "cloud.ply"
    old = read_ply(old_path).points if old_path.is_file() else None
    old_order = np.argsort(old["view"], kind="stable") if old is not None else None
    parts = []
    for view, shot in enumerate(site.shots):
        path = _paths(sitedir, shot.name)["cloud"]
        if path.is_file():
            with np.load(path) as data:
                keep = data["instance"] > 0
                parts.append((data["xyz"][keep], data["instance"][keep], data["rgb"][keep], view))
            continue
        if old is None:
            return None
        sorted_views = old["view"][old_order]
        rows = old_order[np.searchsorted(sorted_views, view, "left") : np.searchsorted(sorted_views, view, "right")]
        if rows.size == 0:
            return None
        p = old[rows]
        parts.append((np.column_stack([p["x"], p["y"], p["z"]]), p["instance"].astype(np.int32),
                      np.column_stack([p["red"], p["green"], p["blue"]]), view))  # fmt: skip
    xyz = np.concatenate([p[0] for p in parts])
    inst = np.concatenate([p[1] for p in parts])
    rgb = np.concatenate([p[2] for p in parts])
    views = np.concatenate([np.full(len(p[0]), p[3], np.uint16) for p in parts])
    o = site.spec.origin
    points = make_points(
        xyz, red=rgb[:, 0], green=rgb[:, 1], blue=rgb[:, 2],
        **{"class": site.class_lut()[inst], "instance": inst, "view": views},
    )  # fmt: skip
    meta = {"synthetic": True, "source": "rendered depth maps back-projected",
            "stride_px": site.spec.render.cloud_stride}  # fmt: skip
    cloud = PointCloud(points, GeoOrigin(lat=o.lat, lon=o.lon, alt=o.alt), meta)
    truth.write_cloud(sitedir / "truth" / "cloud.ply", cloud)
    return cloud


def make_site(
    spec_path: str | Path, sitedir: str | Path, *, fresh: bool = True, overwrite: bool = False,
    limit: int | None = None, progress: bool = True, on_view: Callable[[int, int], None] | None = None,
) -> dict:
    """Build, render and write a whole site. fresh: start from an empty Blender (headless scripts);
    otherwise the site goes into a new scene of the open file (the add-on's operator)."""
    t0 = time.perf_counter()
    spec = load_spec(spec_path)
    sitedir = Path(sitedir)
    _check_resume(sitedir, spec, overwrite)
    site = build_site(spec)
    for sub in ("images", "truth/labels", "truth/instances"):
        (sitedir / sub).mkdir(parents=True, exist_ok=True)
    if spec.output.depth:
        (sitedir / "truth" / "depth").mkdir(parents=True, exist_ok=True)
    record = write_static_truth(site, sitedir)
    _write_record(sitedir, record)
    t_layout = time.perf_counter() - t0

    if fresh:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        scene.name = spec.name
    else:
        scene = bpy.data.scenes.new(spec.name)
        if bpy.context.window is not None:
            bpy.context.window.scene = scene
    camera = build.build_scene(site, scene)
    render_view.configure(scene, spec.render, spec.seed)
    if spec.output.blend:
        _save_blend(sitedir / "scene.blend", scene)
    t_build = time.perf_counter() - t0 - t_layout
    times = render_views(site, sitedir, scene, camera, limit=limit, progress=progress, on_view=on_view)
    cloud = merge_cloud(site, sitedir)
    if cloud is not None:
        shutil.rmtree(sitedir / WORK, ignore_errors=True)
    record["timing"] = {
        "layout_s": t_layout,
        "build_s": t_build,
        "rendered_now": len(times),
        "seconds_per_image": float(np.mean(times)) if times else None,
        "render_total_s": float(np.sum(times)),
        "total_s": time.perf_counter() - t0,
    }
    record["complete"] = cloud is not None
    record["cloud_points"] = len(cloud) if cloud is not None else None
    _write_record(sitedir, record)
    return record
