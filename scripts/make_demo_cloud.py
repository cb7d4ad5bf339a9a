"""Write the shipped demo cloud, scenes/demo_labelled.ply: a labelled jobsite with known truth.

    python scripts/make_demo_cloud.py [-o scenes/demo_labelled.ply]

It stands in for the output of the projection stage until the end-to-end pipeline exists; the true
envelope volume of every object goes to scenes/demo_labelled_truth.csv beside it.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from debris_twin.io.plyio import write_ply
from debris_twin.io.tables import load_classes
from debris_twin.synth.synthetic import demo_site, sample_site


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=Path("scenes/demo_labelled.ply"))
    args = parser.parse_args()
    site, clutter = demo_site()
    cloud = sample_site(site, spacing=0.04, noise=0.01, seed=7, clutter=clutter)
    write_ply(args.output, cloud)
    classes = load_classes()
    truth = args.output.with_name(args.output.stem + "_truth.csv")
    with open(truth, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["true_instance", "class", "x", "y", "envelope_volume_m3", "solid_volume_m3"])
        for index, obj in enumerate(site.objects):
            writer.writerow([index, classes[obj.class_id].name, obj.x, obj.y,
                             f"{obj.envelope_volume:.5f}", f"{obj.solid_volume:.5f}"])  # fmt: skip
    print(f"wrote {args.output} ({len(cloud)} points) and {truth}")


if __name__ == "__main__":
    main()
