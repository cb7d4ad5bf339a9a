"""Benchmark a 12 MP survey as a laptop runs it: the whole run with the defaults and with --memory 8.

    python scripts/bench_survey.py                       # scenes/survey_12mp.toml: 60 photos, 4000 x 3000
    python scripts/bench_survey.py --memory 8 --memory 6 # other budgets beside the defaults
    python scripts/bench_survey.py --json out/survey.json

Renders the site from its spec when --site holds no complete render (about 70 s a view on 2 cores;
a rerun resumes it), then `debris-twin run` once with the defaults and once per --memory, renders
included, each in its own work folder (emptied first) and process, and `debris-twin evaluate` on each. Prints per
run the time and memory peak of each stage (run.json's own record, worker processes included), the
dense size chosen, and the objects; then each budgeted run against the defaults: the objects found
in both, and the largest volume difference of the objects of 0.1 m3 or more. The targets: a peak
under 16 GB with the defaults and under 8 GB with --memory 8, the same objects, volumes within 2 %.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

from debris_twin.errors import InputError
from debris_twin.pipeline.workdir import WorkDir
from debris_twin.synth.site_spec import site_render_complete

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("reconstruct", "segment", "project", "measure", "risk", "render", "export", "report")
MATCH_M = 0.5  # objects of one class this close in two runs are the same object
LARGE_M3 = 0.1


def _rendered(site: Path) -> bool:
    try:
        return site_render_complete(site) is True
    except InputError:
        return False


def _cli() -> list[str]:
    return [sys.executable, "-c", "import sys; from debris_twin.cli.main import main; sys.exit(main())"]


def _objects(work: Path) -> list[dict]:
    with WorkDir(work).debris_table.open(newline="") as handle:
        return [{"class": r["class"], "x": float(r["x"]), "y": float(r["y"]), "volume": float(r["volume_m3"]),
                 "method": r["volume_method"]} for r in csv.DictReader(handle)]  # fmt: skip


def _run(site: Path, work: Path, memory: float | None) -> dict:
    if work.exists():  # the benchmark's own folder: a fresh run each time, not a resume of the last one
        shutil.rmtree(work)
    command = _cli() + ["run", str(site / "images"), "-o", str(work)]
    if memory is not None:
        command += ["--memory", f"{memory:g}"]
    began = time.perf_counter()
    code = subprocess.run(command).returncode
    wall = time.perf_counter() - began
    if code != 0:
        raise SystemExit(f"bench_survey: {' '.join(command[3:])} failed (exit {code})")
    if subprocess.run(_cli() + ["evaluate", str(work), str(site)], stdout=subprocess.DEVNULL).returncode != 0:
        raise SystemExit(f"bench_survey: evaluate {work} failed")
    folder = WorkDir(work)
    state = json.loads(folder.run_record.read_text())
    reconstruction = json.loads(folder.reconstruction.read_text())
    evaluation = json.loads(folder.evaluation.read_text())
    dense = reconstruction.get("dense", {})
    memory_by_stage = {k: v.get("peak_memory_gb") for k, v in state.get("stage_memory", {}).items()}
    return {
        "memory": memory, "workdir": str(work), "wall_s": round(wall, 1), "stages_s": state["timings"],
        "total_s": state["total_s"], "stage_peak_gb": memory_by_stage,
        "peak_gb": max((v for v in memory_by_stage.values() if v is not None), default=None),
        "renders_missing": state.get("renders_missing"), "dense_size": dense.get("size"),
        "dense_reason": dense.get("size_chosen", {}).get("reason"), "points": dense.get("points"),
        "fusion_tiles": dense.get("fusion_tiles"), "summary": evaluation["summary"], "objects": _objects(work),
    }  # fmt: skip


def compare(reference: list[dict], other: list[dict]) -> dict:
    """Objects of `other` matched to `reference` (one class, nearest within MATCH_M), and their volume differences."""
    unmatched = list(range(len(other)))
    pairs = []
    for a in reference:
        near = [(math.hypot(a["x"] - other[j]["x"], a["y"] - other[j]["y"]), j) for j in unmatched
                if other[j]["class"] == a["class"]]  # fmt: skip
        if near and min(near)[0] <= MATCH_M:
            j = min(near)[1]
            unmatched.remove(j)
            pairs.append((a, other[j]))
    large = [b["volume"] / a["volume"] - 1 for a, b in pairs if a["volume"] >= LARGE_M3]
    return {
        "in_both": len(pairs), "only_reference": len(reference) - len(pairs), "only_other": len(unmatched),
        "max_abs_volume_change_large": max((abs(d) for d in large), default=0.0), "large_objects": len(large),
    }  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spec", type=Path, default=ROOT / "scenes" / "survey_12mp.toml")
    parser.add_argument("--site", type=Path, default=None, help="rendered site folder (default: out/SPEC_NAME)")
    parser.add_argument("--memory", type=float, action="append", default=None, metavar="GB",
                        help="a budgeted run beside the defaults (default: 8); repeat for more")  # fmt: skip
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args()
    site = args.site or ROOT / "out" / args.spec.stem
    out: dict = {"spec": str(args.spec), "site": str(site), "runs": []}
    if not _rendered(site):
        began = time.perf_counter()
        if subprocess.run([sys.executable, str(ROOT / "scripts" / "make_site.py"), str(args.spec), "-o", str(site),
                           "--quiet"]).returncode != 0:  # fmt: skip
            print(f"bench_survey: rendering {args.spec} failed", file=sys.stderr)
            return 1
        out["render_s"] = round(time.perf_counter() - began, 1)
    for memory in [None] + (args.memory or [8.0]):
        label = "defaults" if memory is None else f"memory{memory:g}"
        out["runs"].append(_run(site, site.parent / f"{site.name}_run_{label}", memory))
        if args.json:  # after each run, so that a long benchmark interrupted keeps what it measured
            args.json.write_text(json.dumps(out, indent=1))
    reference = out["runs"][0]
    for run in out["runs"][1:]:
        run["against_defaults"] = compare(reference["objects"], run["objects"])
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    print(f"\n{site}: {len(list((site / 'images').iterdir()))} photos")
    print("| run | total | " + " | ".join(STAGES) + " | peak | dense | objects | same as defaults |")
    print("|---" * (len(STAGES) + 6) + "|")
    for run in out["runs"]:
        name = "defaults" if run["memory"] is None else f"--memory {run['memory']:g}"
        cells = [f"{run['stages_s'].get(s, 0):.0f} s, {run['stage_peak_gb'].get(s) or 0:.1f} GB" for s in STAGES]
        s = run["summary"]
        found = f"{s['matched']} of truth, {s['false']} false, {s.get('unclassified', 0)} unclassified"
        same = "—"
        if "against_defaults" in run:
            c = run["against_defaults"]
            same = (f"{c['in_both']} in both, {c['only_reference'] + c['only_other']} not; volumes of "
                    f"{c['large_objects']} over {LARGE_M3:g} m3 within {100 * c['max_abs_volume_change_large']:.1f} %")
        print(f"| {name} | {run['total_s'] / 60:.1f} min | " + " | ".join(cells)
              + f" | {run['peak_gb']:.1f} GB | {run['dense_size']}, {run['points'] or 0:,} points | {found} | {same} |")
        if run["renders_missing"]:
            print(f"  {name}: no renders: {run['renders_missing']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
