"""Fit how far off an object's outline is, for honest stated volume errors, on held-out survey sites.

    python scripts/calibrate_uncertainty.py --site SITEDIR RUNDIR [--site ...] [--check SITEDIR RUNDIR ...]
        [--min-volume 0.1] [--work DIR] [-o FIT.json]

The measuring stage states one sigma per object (`volume_err_m3`). Its edge term is the outline's
length times the mean height times how far the outline may sit from the truth, and on a stereo
cloud labelled by a network that is not the third of a grid cell the rasterisation alone gives:
stereo smears depth edges outward, and the network's edges sit a pixel or two in or out, all along
the outline at once. `measure` takes that distance as `outline_sigma_spacings` times the spacing of
the debris points (about the photos' ground sample).

For each --site (a synthetic site with truth and a run folder holding its `labelled.ply`, `sparse/`
and `reconstruction.json`), this measures the labelled cloud twice, with an outline sigma of 0 and of
one point spacing, and pairs the objects with the truth (`evaluate`). A stated sigma is then
sigma(k)^2 = sigma_0^2 + k^2 (sigma_1^2 - sigma_0^2) for k spacings, and the fit is the smallest k at
which 95 % of the objects of --min-volume or more are within two sigmas (one gross miss does not widen
every other object's error, as a root mean square of one would). The --check
sites are only judged at the fitted k: the shares of their objects within one and two sigma (0.68
and 0.95 for honest errors). Nothing in the repository changes; put the k into
`debris_twin.stages.measure.OUTLINE_SIGMA_SPACINGS` by hand, with the figures, when it should ship.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np

from debris_twin.cli.main import main as cli
from debris_twin.io.atomic import atomic_write
from debris_twin.io.plyio import read_ply
from debris_twin.pipeline.workdir import WorkDir
from debris_twin.stages.measure import debris_spacing
from debris_twin.synth.evaluate import evaluate

LINKED = (WorkDir.LABELLED, WorkDir.SPARSE, WorkDir.RECONSTRUCTION)


def labelled_spacing(labelled: Path) -> float:
    """The debris-point spacing `measure` scales its outline sigma by, for this labelled cloud."""
    cloud = read_ply(labelled)
    return debris_spacing(cloud.xyz, np.asarray(cloud.points["class"]) == 0)


def measured_errors(site: Path, run: Path, sigma_m: float, work: Path) -> list[dict]:
    """Objects of `run`'s labelled cloud measured with an outline sigma of `sigma_m`, paired with the truth."""
    work.mkdir(parents=True, exist_ok=True)
    for name in LINKED:
        link = work / name
        if not link.exists():
            link.symlink_to((run / name).resolve())
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer), contextlib.redirect_stderr(buffer):
        code = cli(["measure", str(WorkDir(work).labelled), "-o", str(work), "--outline-sigma", f"{sigma_m:.6f}"])
    if code != 0:
        raise SystemExit(f"{run}: measure failed ({code}): {buffer.getvalue().strip()[-500:]}")
    return evaluate(work, site)["objects"]


def site_terms(site: Path, run: Path, work: Path, min_volume: float) -> dict:
    """Per object of --min-volume or more: error, sigma_0 and sigma_1 (m^3), and the spacing used."""
    spacing = labelled_spacing(WorkDir(run).labelled)
    at_0 = measured_errors(site, run, 0.0, work / "sigma_0")
    at_1 = {o["truth"]: o for o in measured_errors(site, run, spacing, work / "sigma_1")}
    objects = []
    for o in at_0:
        if o["true_volume_m3"] >= min_volume and o["truth"] in at_1:
            objects.append({"truth": o["truth"], "class": o["class"],
                            "error_m3": o["volume_m3"] - o["true_volume_m3"],
                            "sigma_0": o["volume_err_m3"], "sigma_1": at_1[o["truth"]]["volume_err_m3"]})  # fmt: skip
    return {"site": str(site), "run": str(run), "spacing_m": spacing, "per_object": objects}


def z_scores(objects: list[dict], k: float) -> np.ndarray:
    s0 = np.array([o["sigma_0"] for o in objects])
    s1 = np.array([o["sigma_1"] for o in objects])
    sigma = np.sqrt(s0**2 + k * k * np.maximum(s1**2 - s0**2, 0.0))
    return np.array([o["error_m3"] for o in objects]) / np.maximum(sigma, 1e-12)


def fit_k(objects: list[dict], k_max: float = 50.0, share: float = 0.95) -> float:
    """The smallest k at which `share` of the objects are within two stated sigmas (0 when they are already).

    Two sigmas holding 95 % is what `evaluate` judges. A root mean square of one, the fit before this,
    is ruled by the worst object: on four sites one stack the network nearly missed (-79 %, z = 11)
    took k from 1.3 to 2.4 and left 94 % of the others within one sigma. No outline error explains
    such a miss, so it should not widen every other object's error.
    """

    def within_two(k: float) -> float:
        return coverage(objects, k)["within_2_sigma"]

    if not objects:
        raise SystemExit("no objects of --min-volume or more were matched on the --site sites")
    if within_two(0.0) >= share:
        return 0.0
    lo, hi = 0.0, k_max
    if within_two(hi) < share:
        raise SystemExit(f"even {k_max} spacings leave fewer than {share:.0%} of the errors within two sigmas: "
                         "is the run the site's?")  # fmt: skip
    for _ in range(60):  # the share grows with k
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if within_two(mid) < share else (lo, mid)
    return hi


def coverage(objects: list[dict], k: float) -> dict:
    z = np.abs(z_scores(objects, k))
    return {"objects": len(objects), "within_1_sigma": float(np.mean(z <= 1)), "within_2_sigma": float(np.mean(z <= 2)),
            "median_abs_z": float(np.median(z))}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--site", nargs=2, action="append", type=Path, required=True, metavar=("SITEDIR", "RUNDIR"))
    parser.add_argument("--check", nargs=2, action="append", type=Path, default=[], metavar=("SITEDIR", "RUNDIR"))
    parser.add_argument("--min-volume", type=float, default=0.1, metavar="M3")
    parser.add_argument("--work", type=Path, default=Path("calibrate_uncertainty"))
    parser.add_argument("-o", "--out", type=Path, default=None, help="write the fit and figures as JSON")
    args = parser.parse_args()
    for site, run in [*args.site, *args.check]:
        labelled = WorkDir(run).labelled
        if not labelled.is_file():
            raise SystemExit(f"{labelled}: no such file (RUNDIR must hold a labelled cloud)")
        if not (site / "truth" / "objects.json").is_file():
            raise SystemExit(f"{site / 'truth' / 'objects.json'}: no such file (not a synthetic site)")

    def terms(pairs: list[list[Path]], kind: str) -> list[dict]:
        return [site_terms(site, run, args.work / kind / f"{i}_{run.name}", args.min_volume)
                for i, (site, run) in enumerate(pairs)]  # fmt: skip

    fitted = terms(args.site, "fit")
    k = fit_k([o for s in fitted for o in s["per_object"]])
    checked = terms(args.check, "check")
    result = {
        "outline_sigma_spacings": round(k, 3),
        "min_volume_m3": args.min_volume,
        "fit": {"pooled_at_0": coverage([o for s in fitted for o in s["per_object"]], 0.0),
                "pooled": coverage([o for s in fitted for o in s["per_object"]], k),
                "sites": [{**s, **coverage(s["per_object"], k)} for s in fitted]},
        "check": [{**s, "at_0": coverage(s["per_object"], 0.0), **coverage(s["per_object"], k)} for s in checked],
    }  # fmt: skip
    print(f"outline sigma: {k:.2f} debris-point spacings")
    for label, entries in (("fit", result["fit"]["sites"]), ("check", result["check"])):
        for s in entries:
            before = f"; {s['at_0']['within_2_sigma']:.0%} before" if "at_0" in s else ""
            print(f"  {label} {s['run']}: spacing {100 * s['spacing_m']:.2f} cm, {s['objects']} objects, "
                  f"{s['within_1_sigma']:.0%} within 1 sigma, {s['within_2_sigma']:.0%} within 2{before}")  # fmt: skip
    if args.out:
        with atomic_write(args.out, "w") as handle:
            json.dump(result, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
