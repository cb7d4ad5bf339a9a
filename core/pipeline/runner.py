"""`debris-twin run`: drone images to the ranked debris list, heatmaps, exports and report, in one command.

The stages are the stage commands themselves, in order, each reading the files the previous one
wrote (the work-folder files each command documents), so a run can be inspected or continued stage
by stage. A stage is skipped when run.json says it finished with the same options, input contents and code, and
its outputs are still as it left them (the rule of pipeline/provenance.py, which reconstruct's own steps follow
too); a stage that runs makes every later one run too. Reconstruct and segment also resume inside themselves.
The keys hold no paths and no times, so a work folder moved or copied elsewhere (with its images, or a copy
of them) resumes where it was.
run.json records options, versions, per-stage times and peak memory and the checksums of the
input images. A work folder that `import-reconstruction` filled keeps that reconstruction: the run
starts at segment, refuses reconstruct's options, and runs the later stages again whenever what was
imported changes. One run at a time in a work folder: a second is refused (`_lock_workdir`).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

from .. import __version__
from ..errors import DebrisTwinError, InputError
from ..geo.georef import ground_sample
from ..io.atomic import atomic_write
from ..io.images import list_images
from ..pipeline.provenance import DictRecords, Steps, content_stamp, digest, file_digest, portable
from ..pipeline.runwatch import GB, LineProgress, MemoryWatch, describe_exit, line_progress_needed
from ..pipeline.workdir import WorkDir
from ..stages.segment import DEFAULT_MODEL

PACKAGE = Path(__file__).resolve().parents[1]  # the installed debris_twin
# The render stage runs the Blender extension's headless renderer, installed beside the engine.
RENDER_MODULE = "debris_twin_extension.addon.render_cli"


# What each stage leaves that nothing after it rewrites: a stage whose outputs were changed or removed
# since (by hand, or by running a stage command alone) runs again.
OUTPUTS: dict[str, Callable[[Path, Path], list[Path]]] = {
    "reconstruct": lambda work, masks: [WorkDir(work).fused, WorkDir(work).sparse],
    "segment": lambda work, masks: [masks],
    "project": lambda work, masks: [WorkDir(work).labelled],
    "measure": lambda work, masks: [WorkDir(work).measured],
    "risk": lambda work, masks: [WorkDir(work).risk, WorkDir(work).debris_table, *WorkDir(work).risk_maps()],
    "render": lambda work, masks: [WorkDir(work).renders],
    "export": lambda work, masks: [WorkDir(work).site_cloud, WorkDir(work).objects_geojson],
    "report": lambda work, masks: [WorkDir(work).report],
}


def _code_digest() -> str:
    """What the stages' code holds: after an upgrade, a rerun recomputes what the new code would change
    (reconstruct and segment still skip their own finished steps, keyed by their inputs)."""
    roots = [PACKAGE]
    extension = _extension_addon()
    if extension is not None:  # the render stage's code
        roots.append(extension)
    files = []
    for root in roots:
        for path in sorted({*root.rglob("*.py"), *(root / "data").glob("*.toml")}):
            files.append((f"{root.name}/{path.relative_to(root).as_posix()}", file_digest(path)))
    return digest(files)


def _extension_addon() -> Path | None:
    """The folder of the installed extension's add-on code, None where it is not installed."""
    import importlib.util

    try:
        spec = importlib.util.find_spec("debris_twin_extension.addon")
    except ImportError:
        return None
    return Path(spec.origin).parent if spec is not None and spec.origin else None


def _peak_mib() -> float:
    try:
        import resource
    except ImportError:  # not on Windows: the figure is left out, not the run
        return 0.0
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) / 1024


def _run_process(command: list[str]) -> tuple[int, str]:
    """Run a stage's process, its stderr passed on as it comes; returns its exit code (negative: the signal
    that ended it) and the last line it wrote to stderr, which says why it stopped where it says anything."""
    last = ""
    with subprocess.Popen(command, stderr=subprocess.PIPE, text=True, errors="replace") as process:
        for line in process.stderr or ():
            sys.stderr.write(line)
            last = line.strip() or last
        code = process.wait()
    sys.stderr.flush()
    return code, last


def _duration(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{int(seconds // 60)} min {int(seconds % 60):02d} s"


def _fusion_memory(args: argparse.Namespace) -> float:
    """reconstruct's --fusion-memory from --memory: the share it takes of the machine's, of that."""
    from ..stages.fusion import FUSION_MEMORY_SHARE

    return round(FUSION_MEMORY_SHARE * args.memory, 2)


def _ground_sample(work: Path) -> float | None:
    """The reconstruction's ground per photo pixel (m), None when it has none or is not metric."""
    try:
        georef = json.loads(WorkDir(work).reconstruction.read_text()).get("georef") or {}
    except (OSError, ValueError):
        return None
    sample = ground_sample(georef)
    return sample[0] if sample else None


def _lock_workdir(work: Path) -> IO[str]:
    """An exclusive lock on WORKDIR/.run.lock. Two runs in one folder would rewrite each other's files and
    run.json under each other; the second one is refused instead. The system drops the lock when the
    process ends, killed or not, so a stale lock file never blocks a rerun."""
    import os

    handle = open(WorkDir(work).run_lock, "a+")  # noqa: SIM115 (held open for the whole run)
    try:
        import fcntl
    except ImportError:  # Windows: no flock; the run goes on unguarded rather than not at all
        return handle
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "?"
        handle.close()
        raise InputError(f"{work}: another debris-twin run is working in this folder (process {holder}); wait for "
                         "it to finish, or use another work folder") from None  # fmt: skip
    except OSError:  # a file system without locks (some network mounts): unguarded, as before
        return handle
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    return handle


def _imported(work: Path) -> dict | None:
    """What import-reconstruction brought into WORKDIR (its record in reconstruction.json), None when the
    reconstruction there is the project's own or there is none yet."""
    path = WorkDir(work).reconstruction
    try:
        imported = json.loads(path.read_text()).get("imported") if path.is_file() else None
    except (OSError, ValueError, AttributeError):
        return None  # unreadable: reconstruct makes a new one
    return imported if isinstance(imported, dict) else None


def run(args: argparse.Namespace) -> int:
    images = list_images(args.images)  # a folder without photos is refused before the work folder is made
    if args.wind is not None:
        from ..io.tables import load_categories
        from ..stages.risk import wind_cases

        wind_cases(args.wind, load_categories())  # refused now, not after hours of reconstruction
    if args.crs is not None:
        from ..stages.export import parse_output_crs

        parse_output_crs(args.crs)  # the same
    args.workdir.mkdir(parents=True, exist_ok=True)
    lock = _lock_workdir(args.workdir)
    stderr = sys.stderr
    if line_progress_needed(stderr):
        # To a log file or pipe: the stages' progress bars as a line every few percent (runwatch).
        sys.stderr = LineProgress(stderr)
    try:
        return _run(args, images)
    finally:
        if isinstance(sys.stderr, LineProgress):
            sys.stderr.finish()
        sys.stderr = stderr
        lock.close()


def _labels(args: argparse.Namespace, images: list[Path], work: WorkDir) -> tuple[Path, Path]:
    """(the segmentation model, the folder of label images the project stage reads), checked before any stage
    runs: a missing model or labels that fit no photo are refused now, not after the reconstruction."""
    model = args.model or DEFAULT_MODEL
    if args.truth_labels is None and not model.is_file():
        raise InputError(f"{model}: no segmentation model (train one with scripts/train_segmenter.py, or pass "
                         "--truth-labels for a synthetic site)")  # fmt: skip
    if args.truth_labels is None:
        from ..io.tables import load_classes
        from ..stages.segment import load_segmenter

        # Checked against the contract now, not after the reconstruction's minutes (a second or so).
        load_segmenter(model, load_classes(), threads=1)
    if isinstance(args.segment_size, int) and args.segment_size < 32:
        raise InputError(f"--segment-size {args.segment_size}: too small (the network needs 32 px or more)")
    if args.truth_labels is not None and not args.truth_labels.is_dir():
        raise InputError(f"{args.truth_labels}: no such folder of label images")
    label_stems = {p.stem for p in args.truth_labels.glob("*.png")} if args.truth_labels is not None else None
    if label_stems is not None and not label_stems & {p.stem for p in images}:
        raise InputError(f"{args.truth_labels}: no label image for any of the {len(images)} photos (they are "
                         f"<photo stem>.png, such as {images[0].stem}.png)")  # fmt: skip
    return model, args.truth_labels or work.masks


def _reconstruct_command(args: argparse.Namespace, work: WorkDir, imported: dict | None) -> list[str]:
    """The reconstruct stage's command; with a reconstruction imported into WORKDIR, a refusal of reconstruct's
    options (they would be ignored) and of an import without its dense cloud."""
    reconstruct = ["reconstruct", str(args.images), "-o", str(work.root)]
    reconstruct_options = (("--geo", args.geo), ("--gcp", args.gcp), ("--max-image-size", args.max_image_size),
                           ("--dense-size", args.dense_size), ("--mapper", args.mapper), ("--workers", args.workers),
                           ("--fusion-memory", args.fusion_memory), ("--mvs-sources", args.mvs_sources),
                           ("--mvs-agree", args.mvs_agree), ("--mvs-edge-sources", args.mvs_edge_sources))  # fmt: skip
    for flag, value in reconstruct_options:
        if value is not None:
            reconstruct += [flag, str(value)]
    if args.fusion_memory is None and args.memory is not None:
        reconstruct += ["--fusion-memory", str(_fusion_memory(args))]
    if args.strict_georef:
        reconstruct.append("--strict-georef")
    if imported is not None:
        # The user's own reconstruction (OpenDroneMap, Metashape, COLMAP) is the input here: running
        # reconstruct would replace it with ours without a word.
        given = [flag for flag, value in reconstruct_options if value is not None]
        if given:
            raise InputError(f"{work.reconstruction}: this work folder holds a reconstruction brought in by "
                             f"import-reconstruction, and {' and '.join(given)} (reconstruct's options) would be "
                             "ignored; leave them out, give them to import-reconstruction, or run in a new work "
                             "folder")  # fmt: skip
        if not work.fused.is_file() or not work.sparse.is_dir():
            raise InputError(f"{work.fused}: the reconstruction imported here has no dense cloud (or its "
                             f"{WorkDir.SPARSE}/ is gone); import it again with --cloud DENSE.ply|.las|.laz, or run "
                             "in a new work folder to reconstruct from the images")  # fmt: skip
    return reconstruct


Stage = tuple[str, list[str] | None, list[Path]]  # name, command (None: not run), inputs


def _stages(args: argparse.Namespace, work: WorkDir, model: Path, masks: Path, reconstruct: list[str]) -> list[Stage]:
    segment_size = ["--size", str(args.segment_size)] if isinstance(args.segment_size, int) else []
    crs = ["--crs", args.crs] if args.crs is not None else []
    memory = ["--memory", str(args.memory)] if args.memory is not None else []  # only when given: resume keys
    return [
        ("reconstruct", reconstruct, [args.images] + [p for p in (args.geo, args.gcp) if p is not None]),
        ("segment", None if args.truth_labels else ["segment", str(args.images), "-o", str(masks), "--model",
                                                     str(model)] + segment_size, [args.images, model]),  # fmt: skip
        ("project", ["project", str(work.fused), "--model", str(work.sparse), "--labels", str(masks), "-o",
                     str(work.labelled)] + memory, [work.fused, masks]),  # fmt: skip
        ("measure", ["measure", str(work.labelled), "-o", str(work.root)] + crs + memory, [work.labelled]),
        ("risk", ["risk", str(work.root), "--model", args.risk_model] + (["--wind", args.wind] if args.wind else []),
         [work.measured]),  # fmt: skip
        ("render", [sys.executable, "-m", RENDER_MODULE, str(work.risk), "-o", str(work.renders), "--resolution",
                    "960x600", "--samples", "4"] if args.render else None, [work.risk]),  # fmt: skip
        ("export", ["export", str(work.root)] + crs, [work.risk]),
        # Only the report's command carries the units: the stages before it write SI files.
        ("report", ["report", str(work.root), "--units", args.units], [work.debris_table, work.renders]),
    ]


def _run_stage(name: str, command: list[str], tag: str, state: dict, timings: dict, memory: dict) -> bool:
    """Run one stage's command, watching its memory; whether it finished. A render that fails is no failure
    of the run: state says why (export and report go on without renders) and a rerun tries it again."""
    from ..cli.main import main as stage_main

    began = time.perf_counter()
    last_error = ""
    with MemoryWatch() as watch:
        if command[0] == sys.executable:
            code, last_error = _run_process(command)
        else:
            code = stage_main(command)
    if isinstance(sys.stderr, LineProgress):
        sys.stderr.reset()
    if code == 130 or code == -2:
        raise KeyboardInterrupt  # the stage was interrupted: stop the run the same way
    memory[name] = watch.record()
    if code != 0 and name == "render":
        # The renders are a view of the results, not a result: export and report go on without
        # them and say why; a rerun tries the render again.
        said = f" ({last_error})" if code > 0 and last_error else ""  # the script's own one-line error
        state["renders_missing"] = f"the render stage failed: {describe_exit(code, watch)}{said}"
        print(f"debris-twin run: warning: {state['renders_missing']}; going on to export and report without "
              "renders", file=sys.stderr, flush=True)  # fmt: skip
        timings[name] = round(time.perf_counter() - began, 2)
        return False
    if code != 0:
        raise DebrisTwinError(f"stage {name} failed: {describe_exit(code, watch)}; fix it and rerun: finished "
                              "stages are kept")  # fmt: skip
    if name == "render":
        state.pop("renders_missing", None)
    timings[name] = round(time.perf_counter() - began, 2)
    peak = f", {watch.stage_peak / GB:.1f} GB at most" if watch.stage_peak else ""
    print(f"{tag}: done in {_duration(timings[name])}{peak}", flush=True)
    return True


def _run(args: argparse.Namespace, images: list[Path]) -> int:
    """The stages in turn, each skipped when it is current (pipeline/provenance); one that runs makes every
    later one run too, since they read what it is about to rewrite (and risk rewrites measure's table)."""
    work = WorkDir(args.workdir)
    state = json.loads(work.run_record.read_text()) if work.run_record.is_file() else {}
    done: dict = state.get("stages", {})
    model, masks = _labels(args, images, work)
    imported = _imported(work.root)
    stages = _stages(args, work, model, masks, _reconstruct_command(args, work, imported))
    timings = state.get("timings", {})
    memory: dict = state.get("stage_memory", {})  # per stage: its processes' peak and the machine's, in GB
    digests: dict = state.get("input_digests", {})
    steps = Steps(DictRecords(done), digests)
    places = {"<workdir>": work.root, "<images>": args.images, "<model>": model, "<labels>": masks,
              "<python>": Path(sys.executable)}  # fmt: skip
    places.update({f"<{name}>": path for name, path in (("geo", args.geo), ("gcp", args.gcp)) if path is not None})
    code_digest = _code_digest()

    def save_state() -> None:  # after every stage, so that an interrupted run resumes after the last one
        state.update(stages=done, timings=timings, stage_memory=memory, input_digests=digests)
        with atomic_write(work.run_record, "w") as handle:
            json.dump(state, handle, indent=2)

    # Known before any stage runs, so that the report stage can say what labelled the images.
    state["labels"] = "truth" if args.truth_labels else f"network {model.name}"
    for number, (name, command, inputs) in enumerate(stages, start=1):
        if command is None:
            if name == "render" and state.pop("renders_missing", None) is not None:
                save_state()  # not asked for: nothing to explain, also to the export and report that read it
            continue
        outputs = OUTPUTS[name](work.root, masks)
        tag = f"[{number}/{len(stages)}] {name}"
        if name == "reconstruct" and imported is not None:
            # Its key is what was imported: importing again (another cloud) makes the later stages run.
            key = digest("imported", content_stamp(outputs + [work.reconstruction], digests))
            if steps.current(name, key) is not None:
                print(f"{tag}: up to date (imported)", flush=True)
                continue
            for later, *_ in stages[number - 1 :]:
                steps.forget(later)
            print(f"{tag}: the reconstruction imported from {imported.get('model')} is used as it is", flush=True)
            timings[name] = 0.0
            steps.record(name, key, outputs, check_outputs=True, imported=True)
            save_state()
            continue
        if name == "segment" and args.segment_size == "auto":
            # Known only once the reconstruction has run; the key holds the value, so a rerun of
            # reconstruct that leaves the ground sample alone does not segment again.
            ground = _ground_sample(work.root)
            command = command + (["--ground-sample", f"{ground:.5f}"] if ground else [])
        # The key as checked before the stage runs: a stage does not write its own inputs.
        key = digest(portable(command, places), content_stamp([p for p in inputs if p.exists()], digests), code_digest)
        if steps.current(name, key, outputs, check_outputs=True) is not None:
            print(f"{tag}: up to date", flush=True)
            continue
        for later, *_ in stages[number - 1 :]:
            steps.forget(later)
        print(tag, flush=True)
        if _run_stage(name, command, tag, state, timings, memory):
            # Listed again: which heatmaps risk writes is known once it has written them.
            steps.record(name, key, OUTPUTS[name](work.root, masks), check_outputs=True)
        save_state()
    return _finish(args, images, work, state, timings, digests)


def _finish(args: argparse.Namespace, images: list[Path], work: WorkDir, state: dict, timings: dict,
            digests: dict) -> int:  # fmt: skip
    """run.json's record of the whole run (options, versions, totals, the images' checksums), and the last word."""
    versions = {"debris-twin": __version__}
    for package in ("numpy", "pycolmap", "onnxruntime", "scipy", "plyfile", "laspy", "bpy"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            pass
    state.update(
        options={k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items() if k != "func"},
        versions=versions,
        peak_memory_mib=round(_peak_mib(), 1),
        total_s=round(sum(timings.values()), 1),
        # By the path below the images folder: photos of one name in two subfolders are two photos.
        input_checksums={p.relative_to(args.images).as_posix(): file_digest(p, digests) for p in images},
        input_digests={k: v for k, v in digests.items() if Path(k).exists()},  # not files since moved away
    )
    with atomic_write(work.run_record, "w") as handle:
        json.dump(state, handle, indent=2)
    print(f"done in {state['total_s']} s: {work.report}, {work.debris_table}, {work.site_cloud}, "
          f"{work.objects_geojson}")  # fmt: skip
    if state.get("renders_missing"):
        print(f"debris-twin run: warning: no renders: {state['renders_missing']} (the report says so)",
              file=sys.stderr)  # fmt: skip
    return 0
