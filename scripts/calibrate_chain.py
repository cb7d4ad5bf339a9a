"""Fit the segmenter's class offsets for what the chain measures: volumes on held-out survey sites.

    python scripts/calibrate_chain.py MODEL.onnx --site SITEDIR RUNDIR [--site ...] -o OUT.onnx
        [--classes portable_toilet plywood] [--shifts -1 -0.5 0 0.5 1 1.5 2 2.5 3]
        [--objective volume|iou] [--min-volume 0.1] [--size PX] [--work DIR]
        [--negatives DIR] [--max-false-share 0.01]

`calibrate_segmenter.py` fits offsets for per-pixel IoU on small renders. The chain asks something
else of the labels: the projection gives a point the class most views give it, and the volume of an
object is the sum of heights over the cells its points label. A class whose edges the network
calls with less confidence than its middle loses every cell along its outline in most views, and
with it a share of the volume that grows as the object shrinks in the image. Per-pixel IoU
hardly sees that loss.

For each SITEDIR (a synthetic site never used in training, rendered at survey resolution) and
RUNDIR (a `debris-twin run` of its images; only its reconstruction is used), this script runs
`segment --probs` once, then for every shift s in --shifts and every class of --classes adds s to
that class's log-probability, writes the masks, and projects, measures and evaluates them against
the site's truth. The classes are shifted together in one trial: their objects lie apart, so a
trial scores each class on its own objects and points. Per class it keeps the shift that gives the
smallest median absolute volume error of its objects of --min-volume or more (--objective volume),
or the largest 3D label IoU (--objective iou); ties go to the smaller shift. A last run with the
chosen shifts together is reported, and the shifts are added to the model's output offsets. The
metadata records the sites, the objective and the figures per trial (an earlier fit moves to
`chain_calibration_history`), and the ground one network
pixel covered there (`network_pixel_m`, from the runs' ground sample and --size, default the model's
input size): the shifts hold at that scale, and `segment --ground-sample` sizes photos to it.

Shifts towards a class also make the network call it where there is none. With --negatives DIR
(photos with no debris, e.g. Brighton Beach's park), the shifts chosen must keep the share of their
pixels called debris at the model's input size under --max-false-share (default 1 %, the project's
bar): the combinations of per-class shifts are tried from the best volume figures down, and the
first that stays under it is taken (no shift at all is always allowed). A class is only offered the
shifts that do at least as well for its own objects as no shift, so one class is never moved the
wrong way to make room for another. The metadata lists every combination tried and its share.

Judge the result on a site not used here (the case study, `scripts/bench_run.py`). Needs the `dev`
or `train` extra (onnx). Every trial writes its masks and its measurement under --work
(default: OUT's folder / calibrate_chain), so an interrupted calibration resumes where it stopped.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import onnx
from tqdm import tqdm

from debris_twin.cli.main import main as cli
from debris_twin.errors import DebrisTwinError
from debris_twin.geo.georef import ground_sample
from debris_twin.io.atomic import atomic_write
from debris_twin.io.tables import load_classes
from debris_twin.pipeline.workdir import WorkDir
from debris_twin.stages.segment import load_segmenter
from debris_twin.synth.site_spec import rendered_site_identity

sys.path.insert(0, str(Path(__file__).resolve().parent))
import calibrate_segmenter  # noqa: E402

DEFAULT_SHIFTS = (-1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


def _quiet_cli(argv: list[str]) -> None:
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer), contextlib.redirect_stderr(buffer):
        code = cli(argv)
    if code != 0:
        raise SystemExit(f"debris-twin {' '.join(argv)} failed ({code}):\n{buffer.getvalue()[-2000:]}")


def read_log_probs(npz: Path) -> tuple[np.ndarray, np.ndarray]:
    """A `segment --probs` file as (log-probabilities C x H x W, the class id of each channel)."""
    with np.load(npz) as data:
        return np.log(np.maximum(data["probs"].astype(np.float32), 1e-8)), data["class_ids"]


def shifted_labels(log_probs: np.ndarray, ids: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """Class ids per pixel with `shift` (indexed by class id) added to the log-probabilities."""
    return ids[np.argmax(log_probs + shift[ids][:, None, None].astype(log_probs.dtype), axis=0)]


def write_masks(probs_dir: Path, shift: np.ndarray, out_dir: Path) -> None:
    """Label images from `segment --probs` files with `shift` (indexed by class id) added to the log-probabilities."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for npz in sorted(probs_dir.glob("*.npz")):
        ok, encoded = cv2.imencode(".png", shifted_labels(*read_log_probs(npz), shift).astype(np.uint8))
        if not ok:
            raise SystemExit(f"{out_dir / npz.stem}.png: could not encode the mask")
        with atomic_write(out_dir / f"{npz.stem}.png", "wb") as handle:
            handle.write(encoded.tobytes())


def trial(site: Path, run: Path, probs: Path, shift: np.ndarray, work: Path) -> dict:
    """Project, measure and evaluate one shift on one site; resumes from work/evaluation.json."""
    folder, source = WorkDir(work), WorkDir(run)
    done = folder.evaluation
    if done.is_file():
        return json.loads(done.read_text())
    work.mkdir(parents=True, exist_ok=True)
    for name in (WorkDir.RUN_RECORD, WorkDir.RECONSTRUCTION):
        if (run / name).is_file():
            shutil.copy(run / name, work / name)
    if not folder.sparse.exists():
        folder.sparse.symlink_to(source.sparse.resolve())
    write_masks(probs, shift, folder.masks)
    _quiet_cli(["project", str(source.fused), "--model", str(source.sparse),
                "--labels", str(folder.masks), "-o", str(folder.labelled)])  # fmt: skip
    _quiet_cli(["measure", str(folder.labelled), "-o", str(work)])
    _quiet_cli(["risk", str(work)])
    _quiet_cli(["evaluate", str(work), str(site)])  # writes evaluation.json last
    shutil.rmtree(folder.masks)
    for bulky in (folder.labelled, folder.measured, folder.risk):
        bulky.unlink(missing_ok=True)
    return json.loads(done.read_text())


def debris_share(log_probs: list[tuple[np.ndarray, np.ndarray]], shift: np.ndarray) -> float:
    """Share of the pixels of these photos called debris with `shift` (by class id) added."""
    debris = total = 0
    for lp, ids in log_probs:
        labels = shifted_labels(lp, ids, shift)
        debris += int(np.count_nonzero(labels))
        total += labels.size
    return debris / max(total, 1)


def pooled(per_site: list[dict], class_name: str, min_volume: float) -> dict:
    """One class's figures over all sites: the median over all their objects, the mean IoU."""
    errors = [
        abs(o["volume_error"]) for ev in per_site for o in ev["objects"]
        if o["class"] == class_name and o["true_volume_m3"] >= min_volume
    ]  # fmt: skip
    ious = [ev["label_iou"][class_name] for ev in per_site if ev.get("label_iou", {}).get(class_name) is not None]
    return {
        "median_abs_volume_error": round(float(np.median(errors)), 4) if errors else None,
        "objects": len(errors),
        "label_iou": round(float(np.mean(ious)), 4) if ious else None,
        "false_objects": int(sum(len(ev.get("false_objects", [])) for ev in per_site)),
    }


def network_pixel_m(sites: list[tuple[Path, Path]], long_side: int) -> float | None:
    """Mean over the sites of ground sample distance x image size / network long side (m)."""
    values = []
    for _, run in sites:
        path = WorkDir(run).reconstruction
        sample = ground_sample(json.loads(path.read_text()).get("georef") or {}) if path.is_file() else None
        if sample:
            values.append(sample[0] * sample[1] / long_side)
    return round(float(np.mean(values)), 4) if values else None


def with_added_bias(model_path: Path, extra: np.ndarray, metadata: dict) -> onnx.ModelProto:
    """The model with `extra` (per output channel) added to the offsets of the first calibration step."""
    if calibrate_segmenter.logit_bias(onnx.load(str(model_path))) is None:
        raise SystemExit(f"{model_path}: no output offsets; run scripts/calibrate_segmenter.py first")
    return calibrate_segmenter.with_logit_bias(model_path, extra, metadata)


def badness(figures: dict, shift: float, objective: str) -> tuple[float, float]:
    """Smaller is better: the objective's figure, then the size of the shift (ties go to the smaller)."""
    if objective == "iou":
        value = -(figures["label_iou"] if figures["label_iou"] is not None else -1.0)
    else:
        value = figures["median_abs_volume_error"] if figures["median_abs_volume_error"] is not None else 1e9
    return (round(value, 4), abs(shift))


def choose_shifts(
    table: dict[str, dict[str, dict]],
    classes: list[str],
    shifts: list[float],
    objective: str,
    false_share: Callable[[dict[str, float]], float] | None,
    max_false_share: float,
) -> tuple[dict[str, float], list[dict]]:
    """The per-class shifts to take from the trials' figures (table[f"{shift:+g}"][class]).

    Every combination of per-class shifts is ranked by its summed figures, best first: without a
    false-alarm bar the first is each class's own best trial, as the classes' objects lie apart.
    With `false_share` (the negatives' debris share for a combination), the first combination under
    `max_false_share` is taken; no shift at all always is. A class is only offered the shifts that do
    at least as well for its own objects as no shift: the bar is shared, and without this rule a class
    could be pushed the wrong way to make room for another (on four sites: plywood -0.5, 3.1 -> 4.6 %,
    to let the toilets take +0.5; judged on the case study the pair did worse, 9.8 % against 7.4 %).
    Returns the shifts and the combinations checked against the bar with their shares.
    """

    def combo_badness(combo: tuple[float, ...]) -> tuple[float, float]:
        parts = [badness(table[f"{s:+g}"][c], s, objective) for c, s in zip(classes, combo, strict=True)]
        return (round(sum(p[0] for p in parts), 4), sum(p[1] for p in parts))

    allowed = [[s for s in shifts
                if badness(table[f"{s:+g}"][c], 0.0, objective)[0] <= badness(table["+0"][c], 0.0, objective)[0]]
               for c in classes]  # fmt: skip
    combos = sorted(itertools.product(*allowed), key=combo_badness)
    if false_share is None:
        return dict(zip(classes, combos[0], strict=True)), []
    checked = []
    for combo in combos:
        values = dict(zip(classes, combo, strict=True))
        share = false_share(values)
        checked.append({"shifts": values, "false_share": round(share, 5)})
        if share <= max_false_share or not any(combo):
            return values, checked
    raise AssertionError("no shift at all is always among the combinations")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path)
    parser.add_argument("--site", nargs=2, action="append", type=Path, required=True, metavar=("SITEDIR", "RUNDIR"))
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--classes", nargs="+", default=["portable_toilet", "plywood"])
    parser.add_argument("--shifts", nargs="+", type=float, default=list(DEFAULT_SHIFTS))
    parser.add_argument("--objective", choices=("volume", "iou"), default="volume")
    parser.add_argument("--min-volume", type=float, default=0.1, metavar="M3")
    parser.add_argument("--size", type=int, default=None, metavar="PX", help="network long side (default: the model's)")
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--negatives", type=Path, default=None, metavar="DIR", help="photos with no debris")
    parser.add_argument("--max-false-share", type=float, default=0.01, metavar="SHARE")
    args = parser.parse_args()

    classes = load_classes()
    try:
        model = load_segmenter(args.model, classes)
    except DebrisTwinError as error:
        raise SystemExit(str(error)) from None
    by_name = {classes[i].name: i for i in model.class_ids.tolist()}
    unknown = [c for c in args.classes if c not in by_name or by_name[c] == 0]
    if unknown:
        raise SystemExit(f"--classes: not debris classes of {args.model}: {', '.join(unknown)}")
    for site, run in args.site:
        for need in (site / "images", site / "truth" / "objects.json", WorkDir(run).fused, WorkDir(run).sparse):
            if not need.exists():
                raise SystemExit(f"{need}: missing (SITEDIR must be a synthetic site, RUNDIR a debris-twin run of it)")
    if args.negatives is not None and not any(args.negatives.glob("*")):
        raise SystemExit(f"{args.negatives}: no photos (--negatives must be a folder of photos with no debris)")
    work = args.work or args.out.parent / "calibrate_chain"
    shifts = sorted(set(args.shifts) | {0.0})

    probs_dirs = []
    for site, _ in args.site:
        probs_dir = work / site.name / "probs"
        # segment skips the images it has done with this model and options, so a rerun costs little.
        _quiet_cli(["segment", str(site / "images"), "-o", str(probs_dir), "--model", str(args.model), "--probs"]
                   + (["--size", str(args.size)] if args.size else []))  # fmt: skip
        probs_dirs.append(probs_dir)

    def shift_vector(values: dict[str, float]) -> np.ndarray:
        vector = np.zeros(256, np.float32)
        for name, value in values.items():
            vector[by_name[name]] = value
        return vector

    table: dict[str, dict[str, dict]] = {}
    for s in tqdm(shifts, desc="shifts", unit="shift"):
        runs = [
            trial(site, run, probs, shift_vector({c: s for c in args.classes}), work / site.name / f"shift_{s:+g}")
            for (site, run), probs in zip(args.site, probs_dirs, strict=True)
        ]
        table[f"{s:+g}"] = {c: pooled(runs, c, args.min_volume) for c in args.classes}

    negatives = None
    check: Callable[[dict[str, float]], float] | None = None
    if args.negatives is not None:
        neg_dir = work / "negatives" / "probs"
        _quiet_cli(["segment", str(args.negatives), "-o", str(neg_dir), "--model", str(args.model), "--probs"])
        neg = [read_log_probs(npz) for npz in sorted(neg_dir.glob("*.npz"))]

        def check(values: dict[str, float]) -> float:
            return debris_share(neg, shift_vector(values))

    chosen, checked = choose_shifts(table, args.classes, shifts, args.objective, check, args.max_false_share)
    if args.negatives is not None:
        negatives = {"images": args.negatives.name, "photos": len(neg), "network_long_side": model.input_size,
                     "max_false_share": args.max_false_share, "checked": checked}  # fmt: skip
    chosen_name = "chosen_" + "_".join(f"{chosen[c]:+g}" for c in args.classes)
    final_runs = [
        trial(site, run, probs, shift_vector(chosen), work / site.name / chosen_name)
        for (site, run), probs in zip(args.site, probs_dirs, strict=True)
    ]
    final = {c: pooled(final_runs, c, args.min_volume) for c in args.classes}

    extra = np.array([chosen.get(classes[i].name, 0.0) for i in model.class_ids.tolist()], np.float32)
    metadata = dict(model.metadata)
    previous = np.asarray(metadata.get("logit_bias", np.zeros(len(extra))), np.float32)
    metadata["logit_bias"] = (previous + extra).round(4).tolist()
    if "chain_calibration" in metadata:  # an earlier fit (another scale, other sites): kept, oldest first
        metadata["chain_calibration_history"] = [*metadata.get("chain_calibration_history", []),
                                                 metadata["chain_calibration"]]  # fmt: skip
    metadata["chain_calibration"] = {
        "sites": [rendered_site_identity(site) for site, _ in args.site],
        # The ground one network pixel covers on these sites' photos: the fit holds near it (see the card).
        "network_pixel_m": network_pixel_m(args.site, args.size or model.input_size),
        "network_long_side": args.size or model.input_size,
        "objective": args.objective,
        "min_volume_m3": args.min_volume,
        "shifts": {c: chosen[c] for c in args.classes},
        "logit_bias_before": previous.round(4).tolist(),
        "before": table["+0"],
        "after": final,
        "trials": table,
        **({"negatives": negatives} if negatives else {}),
    }
    proto = with_added_bias(args.model, extra, metadata)
    with atomic_write(args.out, "wb") as handle:
        handle.write(proto.SerializeToString())
    for c in args.classes:
        b, a = table["+0"][c], final[c]
        print(f"{c}: shift {chosen[c]:+g}; median |volume error| {b['median_abs_volume_error']} -> "
              f"{a['median_abs_volume_error']} over {a['objects']} objects; "
              f"3D IoU {b['label_iou']} -> {a['label_iou']}")  # fmt: skip
    if negatives:
        print(f"false alarms on {negatives['photos']} photos of {args.negatives}: "
              + ", ".join(f"{c['shifts']} {100 * c['false_share']:.2f} %" for c in negatives["checked"]))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
