"""Benchmark the whole run on a synthetic site: per-stage times, peak memory and the evaluation.

    python scripts/bench_run.py                                  # the 186-image case study
    python scripts/bench_run.py --spec scenes/demo.toml --site scenes/demo
    python scripts/bench_run.py --spec scenes/tiny.toml --truth-labels

Renders the site from its spec when --site holds no rendered site yet (the case study takes about
36 min at 1600 x 1200 on 2 cores; a rerun resumes the render), then `debris-twin run` (the shipped
network, or the true masks with --truth-labels) and `debris-twin evaluate`. Reports each stage's
time beside the seed paper's (GTX 1080 Ti), the peak memory, and the targets of the end-to-end
issue: the whole run under 25 min, median volume error under 5 % for objects of 0.5 m3 or more,
every object over 0.1 m3 found.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from debris_twin.cli.main import main as cli
from debris_twin.errors import InputError
from debris_twin.pipeline.workdir import WorkDir
from debris_twin.synth.site_spec import site_render_complete

ROOT = Path(__file__).resolve().parents[1]
# The seed paper's timings on a GTX 1080 Ti, minutes (its case study, 186 images).
PAPER_MIN = {"reconstruct": 14, "segment": 2, "depth maps": 9, "project": 16}


def _rendered(site: Path) -> bool:
    """Whether every view of the site is rendered; anything else (partial, no record, unreadable) renders."""
    try:
        return site_render_complete(site) is True
    except InputError:
        return False


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", type=Path, default=ROOT / "scenes" / "case_study.toml")
    parser.add_argument("--site", type=Path, default=None, help="rendered site folder (default: out/SPEC_NAME)")
    parser.add_argument("--workdir", type=Path, default=None, help="run folder (default: SITE/../SPEC_NAME_run)")
    parser.add_argument("--truth-labels", action="store_true", help="the site's true masks instead of the network")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()
    site = args.site or ROOT / "out" / args.spec.stem
    work = args.workdir or site.parent / f"{site.name}_run{'_truth' if args.truth_labels else ''}"
    out: dict = {"spec": str(args.spec), "site": str(site), "workdir": str(work)}
    if not _rendered(site):
        began = time.perf_counter()
        code = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_site.py"), str(args.spec), "-o",
                               str(site)]).returncode  # fmt: skip
        if code != 0:
            print(f"bench_run: rendering {args.spec} failed (exit {code})", file=sys.stderr)
            return code
        out["render_s"] = round(time.perf_counter() - began, 1)
    run = ["run", str(site / "images"), "-o", str(work), "--no-render"]
    if args.truth_labels:
        run += ["--truth-labels", str(site / "truth" / "labels")]
    began = time.perf_counter()
    if cli(run) != 0 or cli(["evaluate", str(work), str(site)]) != 0:
        return 1
    wall = time.perf_counter() - began
    folder = WorkDir(work)
    state = json.loads(folder.run_record.read_text())
    result = json.loads(folder.evaluation.read_text())
    reconstruction = json.loads(folder.reconstruction.read_text())
    timings = state["timings"]
    dense = {k: reconstruction["stages"][k]["seconds"] for k in ("stereo", "fusion") if k in reconstruction["stages"]}
    large = [o for o in result["objects"] if o["true_volume_m3"] >= 0.5]
    truth = json.loads((site / "truth" / "objects.json").read_text())
    over_01 = {o["name"] for o in truth["objects"] if o["is_debris"] and o["envelope_volume_m3"] > 0.1}
    out.update(
        images=len(state["input_checksums"]), labels=state["labels"], stages_s=timings, dense_s=dense,
        total_s=round(sum(timings.values()), 1), wall_s=round(wall, 1), peak_memory_mib=state["peak_memory_mib"],
        points=reconstruction.get("dense", {}).get("points"), summary=result["summary"],
        median_abs_volume_error_large=float(np.median([abs(o["volume_error"]) for o in large])) if large else None,
        missed_over_0_1_m3=sorted(over_01 & set(result["missed"])), scale_error=result.get("scale_error"),
        label_accuracy=result.get("label_accuracy"),
        ranking_pairs_in_order=result.get("ranking", {}).get("pairs_in_order"),
    )  # fmt: skip
    print(f"\n{site}: {out['images']} images, {out['points']} dense points, labels: {out['labels']}")
    print(f"{'stage':<12} {'here s':>8} {'paper (GTX 1080 Ti)':>20}")
    for name, seconds in timings.items():
        paper = f"{PAPER_MIN[name]} min" if name in PAPER_MIN else ""
        print(f"{name:<12} {seconds:>8.1f} {paper:>20}")
    if dense:
        print(f"{'(dense)':<12} {sum(dense.values()):>8.1f} {str(PAPER_MIN['depth maps']) + ' min':>20}  "
              "(stereo and fusion, inside reconstruct)")  # fmt: skip
    print(f"total {out['total_s']:.0f} s ({out['total_s'] / 60:.1f} min; target < 25 min), peak "
          f"{out['peak_memory_mib']:.0f} MiB")  # fmt: skip
    s = result["summary"]
    medium = out["median_abs_volume_error_large"]
    print(f"objects: {s['matched']} matched, {s['missed']} missed, {s['false']} false; median volume error "
          f"{'n/a' if medium is None else f'{medium:.1%}'} for >= 0.5 m3 (target < 5 %); missed over 0.1 m3: "
          f"{out['missed_over_0_1_m3'] or 'none'}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
