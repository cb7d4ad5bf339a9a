"""Correct a segmentation model's class priors on held-out sites: per-class offsets added to its logits.

    python scripts/calibrate_segmenter.py MODEL.onnx --sites SITEDIR... -o CALIBRATED.onnx

Training weights the rare debris classes up (inverse square root of their pixel share), so the
network learns inflated priors for them and labels a rim of background around every object, and
shadows and clutter, as debris. On the held-out images of --sites (other seeds than the training
sites), `segment.fit_logit_bias` finds the offsets that maximise the debris mean IoU; they are
baked into the graph as one Add after the logits, so every consumer of the model (the CLI, the
add-on, a user's own runtime) gets the corrected labels. The metadata records the offsets, the
sites and the IoU per class before and after on those sites. Needs the `dev` or `train` extra (onnx).
Judge the result on sites not used here (`bench_segment.py --sites scenes/demo`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
from onnx import helper, numpy_helper
from tqdm import tqdm

from debris_twin.io.tables import load_classes
from debris_twin.stages.segment import (
    METADATA_KEY,
    fit_logit_bias,
    iou_per_class,
    list_images,
    load_segmenter,
    read_rgb,
    segment_image,
)


def held_out_images(sites: list[Path]) -> list[tuple[Path, Path]]:
    pairs = []
    for site in sites:
        for path in list_images(site / "images"):
            label = site / "truth" / "labels" / f"{path.stem}.png"
            if not label.is_file():
                raise SystemExit(f"{label}: missing true labels")
            pairs.append((path, label))
    if not pairs:
        raise SystemExit(f"no images under {', '.join(str(s) for s in sites)}")
    return pairs


def _bias_name(proto: onnx.ModelProto) -> str:
    return f"{proto.graph.output[0].name}_class_bias"


def logit_bias(proto: onnx.ModelProto) -> np.ndarray | None:
    """The per-class offsets the model adds to its logits, or None for a model without them."""
    for init in proto.graph.initializer:
        if init.name == _bias_name(proto):
            return numpy_helper.to_array(init).astype(np.float32).ravel()
    return None


def with_logit_bias(model_path: Path, bias: np.ndarray, metadata: dict) -> onnx.ModelProto:
    """The model with `logits + bias` as its output, same output name, and the given metadata.

    A model that already adds offsets keeps its one Add node, with `bias` added to its constant.
    """
    proto = onnx.load(str(model_path))
    graph = proto.graph
    output = graph.output[0].name
    constant = _bias_name(proto)
    present = logit_bias(proto)
    if present is None:
        raw = f"{output}_before_bias"
        for node in graph.node:
            node.output[:] = [raw if name == output else name for name in node.output]
        graph.initializer.append(numpy_helper.from_array(bias.astype(np.float32).reshape(1, -1, 1, 1), constant))
        graph.node.append(helper.make_node("Add", [raw, constant], [output], name="class_prior_correction"))
    else:
        (k,) = [i for i, init in enumerate(graph.initializer) if init.name == constant]
        total = (present + bias.astype(np.float32).ravel()).reshape(1, -1, 1, 1)
        graph.initializer[k].CopyFrom(numpy_helper.from_array(total, constant))
    del proto.metadata_props[:]
    helper.set_model_props(proto, {METADATA_KEY: json.dumps(metadata)})
    onnx.checker.check_model(proto)
    return proto


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path)
    parser.add_argument("--sites", type=Path, nargs="+", required=True, help="held-out synthetic sites")
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--max-bias", type=float, default=3.0)
    args = parser.parse_args()
    classes = load_classes()
    model = load_segmenter(args.model, classes)
    class_ids = model.class_ids.tolist()
    pairs = held_out_images(args.sites)
    log_probs, truths, before = [], [], []
    for image_path, label_path in tqdm(pairs, desc="held-out images", unit="image"):
        labels, probs = segment_image(model, read_rgb(image_path))
        log_probs.append(np.log(np.maximum(probs, 1e-8)))
        truths.append(cv2.imread(str(label_path), cv2.IMREAD_UNCHANGED))
        before.append(labels.ravel())
    truth_all = np.concatenate([t.ravel() for t in truths])
    iou_before = iou_per_class(np.concatenate(before), truth_all, class_ids)
    bias, _ = fit_logit_bias(log_probs, truths, class_ids, max_bias=args.max_bias)
    after = [model.class_ids[np.argmax(lp + bias[:, None, None], axis=0)].ravel() for lp in log_probs]
    iou_after = iou_per_class(np.concatenate(after), truth_all, class_ids)
    names = [classes[i].name for i in class_ids]
    debris = [i for i in class_ids if i != 0]
    metadata = dict(model.metadata)
    previous = np.asarray(metadata.get("logit_bias", np.zeros(len(class_ids))), dtype=np.float32)
    metadata["logit_bias"] = (previous + bias).round(4).tolist()
    metadata["calibration"] = {
        "sites": [s.name for s in args.sites],  # the seeds, not this machine's paths
        "images": len(pairs),
        "iou_before": {classes[i].name: round(v, 4) for i, v in iou_before.items()},
        "iou_after": {classes[i].name: round(v, 4) for i, v in iou_after.items()},
        "miou_debris_before": round(float(np.nanmean([iou_before[i] for i in debris])), 4),
        "miou_debris_after": round(float(np.nanmean([iou_after[i] for i in debris])), 4),
    }
    proto = with_logit_bias(args.model, bias, metadata)
    tmp = args.out.with_name(args.out.name + ".tmp")
    onnx.save(proto, str(tmp))
    os.replace(tmp, args.out)
    cal = metadata["calibration"]
    print(f"offsets {dict(zip(names, bias.round(2).tolist(), strict=True))}")
    print(f"debris mean IoU on the calibration sites {cal['miou_debris_before']:.3f} -> {cal['miou_debris_after']:.3f}")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
