"""Benchmark: segmentation speed at 1600 x 1200 on this machine (target: 186 images in under 2 min).

    python scripts/bench_segment.py [--model core/models/segmenter.onnx] [--images 24] [--size PX]
        [--negatives DIR] [--sites SITEDIR...]

Times `segment_image` (resize, normalise, network, probabilities back to full size, argmax) on
synthetic 1600 x 1200 images, reports images per second and the projected time for the seed
paper's 186 images. Optionally measures false alarms on a real image folder with no debris
(`--negatives ../shared/data/brighton_beach/images`: the share of pixels labelled as debris), and
accuracy on held-out synthetic sites (`--sites scenes/demo ...`: IoU per class over all their
pixels against truth/labels, and the mean over the five debris classes; target >= 0.80).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from debris_twin.segment import DEFAULT_MODEL, list_images, load_segmenter, read_rgb, segment_image
from debris_twin.tables import load_classes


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
        confusion = np.zeros((len(ids), len(ids)), np.int64)
        n_images = 0
        for site in args.sites:
            for path in list_images(site / "images"):
                truth = cv2.imread(str(site / "truth" / "labels" / f"{path.stem}.png"), cv2.IMREAD_UNCHANGED)
                if truth is None:
                    raise SystemExit(f"{site / 'truth' / 'labels' / (path.stem + '.png')}: missing true labels")
                labels, _ = segment_image(model, read_rgb(path), args.size, args.tile)
                confusion += np.bincount(np.searchsorted(ids, truth.ravel()) * len(ids)
                                         + np.searchsorted(ids, labels.ravel()),
                                         minlength=len(ids) ** 2).reshape(len(ids), len(ids))  # fmt: skip
                n_images += 1
        ious = iou_per_class_from_confusion(confusion)
        debris = [ious[k] for k, i in enumerate(ids) if i != 0]
        print(f"held-out sites {', '.join(map(str, args.sites))} ({n_images} images):")
        print("  IoU " + ", ".join(f"{classes[i].name} {ious[k]:.3f}" for k, i in enumerate(ids))
              + f"; debris mean {np.nanmean(debris):.3f} (target >= 0.80)")


def iou_per_class_from_confusion(confusion: np.ndarray) -> np.ndarray:
    """Rows truth, columns prediction; NaN for a class in neither."""
    hit = np.diag(confusion).astype(float)
    union = confusion.sum(0) + confusion.sum(1) - hit
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, hit / union, np.nan)


if __name__ == "__main__":
    main()
