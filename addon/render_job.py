"""What to render for a cloud: heatmap stills or an animation, to PNG, MP4 and a renders.json.

Shared by scripts/render_heatmaps.py (headless) and the panel's Render button, so both give the
same files for the same options.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import bpy

from ..core.errors import InputError
from ..core.io.atomic import atomic_write
from ..core.pipeline.workdir import WorkDir
from . import animate, nodes, render_output, scene
from . import cloud as cloudmod
from .io import cloudprep, scales

VIEWS = ("TOP", "OBLIQUE")
ANIMATIONS = ("CATEGORIES", "CLASSES", "ORBIT")


@dataclass
class RenderJob:
    outdir: Path
    views: tuple[str, ...] = VIEWS
    animation: str | None = None
    color: str | None = None  # one of scales.MODES; None picks per the rules in stills()
    category: int | None = None
    highlight: str | None = None  # class name or label
    engine: str = "cycles"
    resolution: tuple[int, int] = (1280, 720)
    samples: int = 16
    fps: int = 24
    hold: float = 1.5  # seconds each category or class is shown in the video
    frames: int = 72  # orbit length
    video: bool = True
    device: str = "CPU"  # Cycles only; GPU needs Cycles' compute device set in the preferences
    outputs: list[dict] = field(default_factory=list)


def class_id(cloud: bpy.types.Object, name: str) -> int:
    """A class id from its name or label (case-insensitive), as the cloud's class table spells it."""
    classes = scene.cloud_info(cloud)["classes"]
    for c in classes:
        if name.lower() in (c["name"].lower(), c["label"].lower()):
            return int(c["id"])
    known = ", ".join(c["name"] for c in classes)
    raise InputError(f"unknown class {name!r} (known: {known})")


def _class_name(cloud: bpy.types.Object, class_id_: int) -> str:
    return next(c["name"] for c in scene.cloud_info(cloud)["classes"] if c["id"] == class_id_)


def _check(job: RenderJob) -> None:
    if job.category is not None and not 1 <= job.category <= 5:
        raise InputError(f"--category must be 1..5, got {job.category}")
    for view in job.views:
        if view not in VIEWS:
            raise InputError(f"unknown view {view!r} (views: {', '.join(VIEWS)})")
    if job.animation is not None and job.animation not in ANIMATIONS:
        raise InputError(f"unknown animation {job.animation!r}")
    if job.color is not None and job.color not in scales.MODES:
        raise InputError(f"unknown colouring {job.color!r}")
    w, h = job.resolution
    if not (16 <= w <= 16384 and 16 <= h <= 16384):
        raise InputError(f"resolution {w}x{h} is outside 16..16384")
    if job.animation is not None and job.video and (w % 2 or h % 2):
        raise InputError(f"H.264 needs an even width and height, got {w}x{h}")
    if job.samples < 1 or job.fps < 1 or job.hold <= 0:
        raise InputError("--samples and --fps must be >= 1 and --hold > 0")


def _still_plan(cloud: bpy.types.Object, job: RenderJob) -> list[tuple[str, int | None]]:
    """(mode, category) of each still. No --color: with --class and no --category, the class view;
    otherwise the KE heatmap of --category, or of every category plus the class view."""
    every = list(range(1, 6))
    if job.color is not None:
        cats = [job.category] if job.category else every
        return [("KE", c) for c in cats] if job.color == "KE" else [(job.color, None)]
    if job.highlight is not None and job.category is None:
        return [("CLASS", None)]
    if job.category is not None:
        return [("KE", job.category)]
    return [("CLASS", None)] + [("KE", c) for c in every]


def run(sc: bpy.types.Scene, cloud: bpy.types.Object, job: RenderJob,
        log: Callable[[str], None] = print) -> Path:  # fmt: skip
    """Render everything the job asks for into job.outdir; returns the path of renders.json."""
    _check(job)
    started = time.perf_counter()
    highlight = class_id(cloud, job.highlight) if job.highlight else -1
    render_output.configure(sc, engine=job.engine, samples=job.samples, resolution=job.resolution, device=job.device)
    if job.animation is None:
        plan = _still_plan(cloud, job)
        for mode in {m for m, _ in plan}:
            cloudmod.require(cloud, mode)
        for view in job.views:
            for mode, category in plan:
                _still(sc, cloud, job, view, mode, category, highlight, log)
    else:
        _animation(sc, cloud, job, highlight, log)
    manifest = {
        "source": cloud.get("dt_source"),
        "blender": bpy.app.version_string,
        "engine": sc.render.engine,
        "resolution": list(job.resolution),
        "samples": job.samples,
        "seconds": round(time.perf_counter() - started, 2),
        "outputs": job.outputs,
        "options": {k: v for k, v in asdict(job).items() if k not in ("outputs", "outdir")},
    }
    path = job.outdir / WorkDir.RENDERS_RECORD
    with atomic_write(path, "w") as handle:
        json.dump(manifest, handle, indent=2)
    return path


def _name(cloud: bpy.types.Object, view: str, mode: str, category: int | None, highlight: int) -> str:
    name = f"{view.lower()}_{mode.lower()}"
    if mode == "KE" and category is not None:
        name += f"_cat{category}"
    if highlight >= 0:
        name += f"_{_class_name(cloud, highlight)}"
    return name


def _still(sc: bpy.types.Scene, cloud: bpy.types.Object, job: RenderJob, view: str, mode: str,
           category: int | None, highlight: int, log: Callable[[str], None]) -> None:  # fmt: skip
    animate.clear_keys(cloud)
    nodes.set_input(cloud, "Mode", scales.MODES.index(mode))
    nodes.set_input(cloud, "Highlight class", highlight)
    if category is not None:
        cloudmod.set_category(cloud, category)
    cam = scene.frame_view(sc, cloud, view)
    scene.build_hud(sc, cam, [scene.hud_state(cloud, mode, category=cloudmod.category_of(cloud), highlight=highlight)])
    path = job.outdir / f"{_name(cloud, view, mode, category, highlight)}.png"
    seconds = render_output.render_still(sc, path)
    log(f"{path} ({seconds:.1f} s)")
    job.outputs.append({"file": path.name, "view": view, "mode": mode, "category": category,
                        "class": highlight, "seconds": round(seconds, 2)})  # fmt: skip


def default_mode(cloud: bpy.types.Object) -> str:
    """Kinetic energy where the cloud has it, classes otherwise."""
    return "KE" if not cloudprep.missing_for_mode(cloudmod.attribute_names(cloud), "KE") else "CLASS"


def _animation(sc: bpy.types.Scene, cloud: bpy.types.Object, job: RenderJob, highlight: int,
               log: Callable[[str], None]) -> None:  # fmt: skip
    if job.category is not None:
        cloudmod.set_category(cloud, job.category)
    if job.animation == "ORBIT":
        _, steps = animate.orbit(sc, cloud, job.frames, job.color or default_mode(cloud), highlight)
        _render_steps(sc, job, "orbit", steps, log)
        return
    hold = max(1, round(job.hold * job.fps))
    for view in job.views:
        cam = scene.frame_view(sc, cloud, view)
        if job.animation == "CATEGORIES":
            steps = animate.categories(sc, cloud, cam, hold, highlight)
        else:
            steps = animate.classes(sc, cloud, cam, hold, job.color or "CLASS")
        _render_steps(sc, job, f"{job.animation.lower()}_{view.lower()}", steps, log)


def _render_steps(sc: bpy.types.Scene, job: RenderJob, name: str, steps: list[animate.Step],
                  log: Callable[[str], None]) -> None:  # fmt: skip
    folder = job.outdir / name
    rendered: list[tuple[Path, int]] = []
    for step in steps:
        sc.frame_set(step.frame)
        path = folder / f"{step.label}.png"
        seconds = render_output.render_still(sc, path)
        log(f"{path} ({seconds:.1f} s)")
        rendered.append((path, step.length))
        job.outputs.append({"file": str(path.relative_to(job.outdir)), "frame": step.frame,
                            "frames_held": step.length, "seconds": round(seconds, 2)})  # fmt: skip
    if job.video:
        video = job.outdir / f"{name}.mp4"
        seconds = render_output.encode_video(sc, rendered, video, job.fps)
        log(f"{video} ({seconds:.1f} s)")
        job.outputs.append({"file": video.name, "frames": sum(n for _, n in rendered), "fps": job.fps,
                            "seconds": round(seconds, 2)})  # fmt: skip
