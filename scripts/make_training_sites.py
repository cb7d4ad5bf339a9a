"""Render the synthetic sites the segmenter is trained and validated on.

    python scripts/make_training_sites.py -o WORK [--train 10] [--val 3] [--images 16] [--resolution 640x480]
                                          [--hard-negatives]

Each site is scenes/demo.toml with its seed and the things a model must not learn by heart drawn
at random: slope, relief, flying height, oblique passes, the number of objects of each class, the
sun, JPEG quality. Training and held-out sites come from disjoint seeds. Specs go to WORK/specs/,
sites to WORK/train/NN and WORK/val/NN; rerunning resumes unfinished sites.

`--hard-negatives` adds what real jobsites are full of that is not debris (labelled background), drawn
at random from the kinds and ranges of scenes/hard_negatives.toml: culverts and their stacks, precast
boxes, manholes, rocks, rubble, roads with kerbs and dropped edges, tyre tracks, puddles, tree shadows,
litter; half the sites take the ground's photo texture, and each a consumer camera's flaws (vignetting,
noise, motion blur, haze, overcast) at random strengths. Those sites draw from their own seeds
(HARD_NEGATIVE_SEEDS), so the first set's sites stay as they were.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SEEDS = {"train": 1000, "val": 5000}
HARD_NEGATIVE_SEEDS = {"train": 2000, "val": 6000}


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def dump_toml(data: dict, prefix: str = "") -> str:
    """TOML for nested tables of scalars and lists; `origin` stays an inline table, as in the specs."""

    def is_table(key: str, value: object) -> bool:
        return isinstance(value, dict) and key != "origin"

    out = "".join(f"{k} = {_toml_value(v)}\n" for k, v in data.items() if not is_table(k, v))
    for key, value in data.items():
        if is_table(key, value):
            name = f"{prefix}.{key}" if prefix else key
            out += f"\n[{name}]\n" + dump_toml(value, name)
    return out


def site_spec(seed: int, images: int, resolution: tuple[int, int]) -> dict:
    rng = np.random.default_rng(seed)
    spec = tomllib.loads((REPO / "scenes" / "demo.toml").read_text())
    spec["name"] = f"train-{seed}"
    spec["seed"] = seed
    spec["site"]["size_m"] = [float(rng.uniform(24, 36)), float(rng.uniform(20, 30))]
    g = spec["ground"]
    g["slope_deg"] = float(rng.uniform(0, 8))
    g["azimuth_deg"] = float(rng.uniform(0, 360))
    g["relief_m"] = float(rng.uniform(0.02, 0.3))
    g["gravel"] = float(rng.uniform(0.1, 0.6))
    g["grass"] = float(rng.uniform(0.0, 0.4))
    d = spec["debris"]
    d["plywood"]["count"] = int(rng.integers(2, 6))
    d["metal_girder"]["count"] = int(rng.integers(2, 5))
    d["pvc_pipe"]["singles"] = int(rng.integers(1, 4))
    d["pvc_pipe"]["bundles"] = int(rng.integers(0, 3))
    d["metal_pipe"]["singles"] = int(rng.integers(1, 4))
    d["metal_pipe"]["bundles"] = int(rng.integers(0, 3))
    d["portable_toilet"]["count"] = int(rng.integers(1, 4))
    c = spec["clutter"]
    for key in ("building_frames", "containers", "vehicles", "fences", "soil_piles"):
        c[key] = int(rng.integers(0, 3))
    f = spec["flight"]
    f["altitude_m"] = float(rng.uniform(12, 30))
    f["images"] = images
    f["heading_deg"] = float(rng.choice([0.0, 90.0, float(rng.uniform(0, 180))]))
    f["oblique"]["passes"] = int(rng.integers(0, 3))
    f["oblique"]["tilt_deg"] = float(rng.uniform(20, 30))  # the spec refuses views that reach the horizon
    spec["camera"]["resolution"] = list(resolution)
    r = spec["render"]
    r["jpeg_quality"] = int(rng.integers(70, 95))
    low = float(rng.uniform(25, 60))
    r["sun_elevation_deg"] = [low, min(low + 20, 80)]
    spec["output"]["depth"] = False
    return spec


def scene_seeds() -> set[int]:
    """Seeds of the shipped scenes (demo, case study, calibration and test sites): never a training seed."""
    return {int(tomllib.loads(p.read_text()).get("seed", -1)) for p in (REPO / "scenes").glob("*.toml")}


def site_seeds(first: int, count: int) -> list[int]:
    """`count` seeds from `first` on, skipping the scenes' (the case study's 2024 is in the second set's range)."""
    taken, seeds, seed = scene_seeds(), [], first
    while len(seeds) < count:
        if seed not in taken:
            seeds.append(seed)
        seed += 1
    return seeds


def add_hard_negatives(spec: dict, rng: np.random.Generator) -> dict:
    """The spec with hard negatives, a photo ground texture (half the time) and camera flaws drawn at random.

    Counts are kept low (0-6 of each kind, one road and one tyre track at most) and the site a fifth larger
    each way, so that it still lays out with its debris; the ranges are those of scenes/hard_negatives.toml."""
    spec["site"]["size_m"] = [1.2 * side for side in spec["site"]["size_m"]]
    kinds = tomllib.loads((REPO / "scenes" / "hard_negatives.toml").read_text())["hard_negatives"]
    negatives = {}
    for kind, table in kinds.items():
        table = dict(table)
        # Roads and tyre tracks are long: more than one rarely fits beside the demo's clutter.
        most = {"rock": 6, "litter": 3, "puddle": 3, "road": 1, "tyre_track": 1}.get(kind, 2)
        table["count"] = int(rng.integers(0, most + 1))
        if "stacks" in table:
            table["stacks"] = int(rng.integers(0, 2))
        negatives[kind] = table
    spec["hard_negatives"] = negatives
    if rng.random() < 0.5:
        spec["ground"]["texture"] = "photo"
    spec["camera_effects"] = {
        "vignetting": float(rng.uniform(0, 0.5)),
        "noise": float(rng.uniform(0, 8)),
        "motion_blur_px": float(rng.choice([0.0, rng.uniform(0, 3)])),
        "haze": float(rng.choice([0.0, rng.uniform(0, 0.25)])),
        "overcast": float(rng.choice([0.0, rng.uniform(0.3, 1.0)])),
    }
    return spec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--train", type=int, default=10)
    parser.add_argument("--val", type=int, default=3)
    parser.add_argument("--images", type=int, default=16)
    parser.add_argument("--resolution", default="640x480")
    parser.add_argument("--hard-negatives", action="store_true",
                        help="add hard negatives, photo textures and camera flaws (their own seeds)")  # fmt: skip
    args = parser.parse_args()
    width, height = (int(v) for v in args.resolution.lower().split("x"))
    (args.out / "specs").mkdir(parents=True, exist_ok=True)
    first = HARD_NEGATIVE_SEEDS if args.hard_negatives else SEEDS
    jobs = ([("train", seed) for seed in site_seeds(first["train"], args.train)]
            + [("val", seed) for seed in site_seeds(first["val"], args.val)])  # fmt: skip
    failed = 0
    for split, seed in jobs:
        spec_path = args.out / "specs" / f"{split}_{seed}.toml"
        if not spec_path.is_file():  # a spec already there is the record of a site rendered from it
            spec = site_spec(seed, args.images, (width, height))
            if args.hard_negatives:
                spec = add_hard_negatives(spec, np.random.default_rng([seed, 17]))
            spec_path.write_text(dump_toml(spec))
        site = args.out / split / str(seed)
        if (site / "truth" / "site.json").is_file() and (site / "scene.blend").is_file():
            print(f"{split} site {seed}: done", flush=True)
            continue
        print(f"{split} site {seed} -> {site}", flush=True)
        done = subprocess.run([sys.executable, str(REPO / "scripts" / "make_site.py"), str(spec_path), "-o", str(site),
                               "--quiet"], capture_output=True, text=True)  # fmt: skip
        if done.returncode != 0:
            # A random draw can be unplaceable (too many large objects for the site); the next seed serves.
            message = (done.stderr.strip().splitlines() or ["no message"])[-1]
            print(f"{split} site {seed}: skipped: {message}", flush=True)
            failed += 1
    if failed:
        print(f"{failed} of {len(jobs)} sites skipped")


if __name__ == "__main__":
    main()
