"""Benchmark: segmentation speed at 1600 x 1200 on this machine (target: 186 images in under 2 min).

    python scripts/bench_segment.py [--model core/models/segmenter.onnx] [--images 24] [--size PX]
        [--negatives DIR] [--sites SITEDIR...]

Times `segment_image` (resize, normalise, network, probabilities back to full size, argmax) on
synthetic 1600 x 1200 images, reports images per second and the projected time for the seed
paper's 186 images. Optionally measures false alarms on a real image folder with no debris
(`--negatives BRIGHTON_BEACH/images`, a folder of photos without debris: the share of pixels labelled as debris), and
accuracy on held-out synthetic sites (`--sites scenes/demo ...`: IoU per class over all their
pixels against truth/labels, and the mean over the five debris classes; target >= 0.80).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from debris_twin.io.tables import load_classes
from debris_twin.stages.segment import (
    DEFAULT_MODEL,
    iou_per_class,
    list_images,
    load_segmenter,
    read_rgb,
    segment_image,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--images", type=int, default=24)
    parser.add_argument("--size", type=int, default=None)
    parser.add_argument("--tile", type=int, default=None)
    parser.add_argument("--negatives", type=Path, default=None, help="real images without debris")
    parser.add_argument("--sites", type=Path, nargs="*", default=[], help="held-out synthetic sites")
    args = parser.parse_args()
    classes = load_classes()
    model = load_segmenter(args.model, classes)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (1200, 1600, 3), dtype=np.uint8)
    segment_image(model, image, args.size, args.tile)  # warm-up: onnxruntime plans on the first run
    start = time.perf_counter()
    for _ in range(args.images):
        segment_image(model, image, args.size, args.tile)
    per_image = (time.perf_counter() - start) / args.images
    size = args.size or model.input_size
    print(f"model {args.model.name}, network input long side {size} px{f', tiles {args.tile}' if args.tile else ''}")
    print(f"1600 x 1200: {per_image:.3f} s per image, {1 / per_image:.2f} images/s; "
          f"186 images: {186 * per_image:.0f} s (target < 120 s)")  # fmt: skip
    if args.negatives:
        debris = total = 0
        for path in list_images(args.negatives):
            rgb = read_rgb(path)
            labels, _ = segment_image(model, rgb, args.size, args.tile)
            debris += int(np.count_nonzero(labels))
            total += labels.size
        print(f"false alarms on {args.negatives}: {100 * debris / total:.3f} % of pixels labelled as debris "
              f"(target < 1 %)")  # fmt: skip
    if args.sites:
        ids = [c.id for c in classes.classes]
        predicted, truth = [], []
        for site in args.sites:
            for path in list_images(site / "images"):
                label_path = site / "truth" / "labels" / f"{path.stem}.png"
                true_labels = cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED)
                if true_labels is None:
                    raise SystemExit(f"{label_path}: missing true labels")
                labels, _ = segment_image(model, read_rgb(path), args.size, args.tile)
                predicted.append(labels.ravel())
                truth.append(true_labels.ravel())
        ious = iou_per_class(np.concatenate(predicted), np.concatenate(truth), ids)
        debris = [ious[i] for i in ids if i != 0]
        print(f"held-out sites {', '.join(map(str, args.sites))} ({len(truth)} images):")
        print("  IoU " + ", ".join(f"{classes[i].name} {ious[i]:.3f}" for i in ids)
              + f"; debris mean {np.nanmean(debris):.3f} (target >= 0.80)")


if __name__ == "__main__":
    main()
