"""Quantize the segmentation model to 8 bits (ONNX QDQ), with ranges from held-out calibration sites.

    python scripts/quantize_segmenter.py FLOAT.onnx --sites SITEDIR... -o INT8.onnx [--every 5]

Weights become int8 per output channel, activations uint8, their ranges the minimum and maximum
the network reaches on every `--every`-th image of --sites, taken at the model's own input size.
The last convolution (the logits) and the class-offset Add stay in float: the probabilities keep
their resolution, and the offsets stay one constant that calibrate_segmenter.py and
calibrate_chain.py can still shift. Then it labels those images with both models and records the
share of pixels on which they agree; under --min-agreement it writes nothing and exits 1.
On this 2-core machine (AVX-512 VNNI) the 8-bit model runs in about half the time, at a quarter
of the size. Use sites that the model is not judged on (scenes/calibration_*.toml, the held-out
training seeds), never the demo or the case study. Needs the `dev` or `train` extra (onnx).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
from onnx import helper
from tqdm import tqdm

from debris_twin.io.tables import load_classes
from debris_twin.stages.segment import (
    METADATA_KEY,
    Segmenter,
    list_images,
    load_segmenter,
    network_input,
    read_rgb,
    segment_image,
)
from debris_twin.synth.site_spec import rendered_site_identity

OFFSET_NODE = "class_prior_correction"


def calibration_images(sites: list[Path], every: int) -> list[Path]:
    images = []
    for site in sites:
        found = list_images(site / "images")
        if not found:
            raise SystemExit(f"{site / 'images'}: no images")
        images += found[::every]
    return images


def float_nodes(proto: onnx.ModelProto) -> list[str]:
    """The nodes that stay in float: the offset Add, and the node that makes its input (the logits)."""
    names = [n.name for n in proto.graph.node]
    if not all(names):
        raise SystemExit("the model has unnamed nodes; re-export it")
    output = proto.graph.output[0].name
    (last,) = [n for n in proto.graph.node if output in n.output]
    keep = [last.name]
    if last.op_type == "Add" and last.name == OFFSET_NODE:
        keep += [n.name for n in proto.graph.node if last.input[0] in n.output]
    return keep


def quantize(float_path: Path, model: Segmenter, images: list[Path], out: Path) -> dict:
    """Write the 8-bit model of `float_path` (loaded as `model`) to `out`; returns what the metadata
    records of it."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    keep = float_nodes(onnx.load(str(float_path)))

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.queue = iter(tqdm(images, desc="ranges", unit="image"))

        def get_next(self) -> dict | None:
            path = next(self.queue, None)
            return None if path is None else {model.input_name: network_input(model, read_rgb(path))[None]}

    with tempfile.TemporaryDirectory() as tmp:
        # Shapes only: graph optimisation here would fold the offset Add into the last convolution.
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(float_path), str(prepared), skip_optimization=True, skip_symbolic_shape=True)
        quantize_static(str(prepared), str(out), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=keep)  # fmt: skip
    return {"format": "QDQ", "weights": "int8 per output channel", "activations": "uint8, min-max ranges",
            "float_nodes": keep, "calibration_images": len(images),
            "float_model_sha256": hashlib.sha256(float_path.read_bytes()).hexdigest()}  # fmt: skip


def agreement(a: Segmenter, int8_path: Path, images: list[Path]) -> float:
    """Share of pixels on which the float model `a` and the 8-bit one give the same class."""
    b = load_segmenter(int8_path, load_classes())
    same = total = 0
    for path in tqdm(images, desc="agreement", unit="image"):
        rgb = read_rgb(path)
        la, lb = segment_image(a, rgb)[0], segment_image(b, rgb)[0]
        same += int(np.count_nonzero(la == lb))
        total += la.size
    return same / max(total, 1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="the float model")
    parser.add_argument("--sites", type=Path, nargs="+", required=True, help="held-out calibration sites")
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--every", type=int, default=5, help="take every N-th image of each site")
    parser.add_argument("--min-agreement", type=float, default=0.99)
    args = parser.parse_args()
    if args.every < 1:
        raise SystemExit("--every must be 1 or more")
    images = calibration_images(args.sites, args.every)
    model = load_segmenter(args.model, load_classes())
    metadata = dict(model.metadata)
    if "quantization" in metadata:
        raise SystemExit(f"{args.model}: already quantized; give the float model")
    tmp = args.out.with_name(args.out.name + ".tmp")
    try:
        record = quantize(args.model, model, images, tmp)
        share = agreement(model, tmp, images)
        if share < args.min_agreement:
            raise SystemExit(f"{args.out}: not written: the 8-bit model agrees with the float one on "
                             f"{100 * share:.2f} % of the calibration pixels, under {100 * args.min_agreement:g} %")
        proto = onnx.load(str(tmp))
        sites = [rendered_site_identity(site) for site in args.sites]
        metadata["quantization"] = {**record, "sites": sites, "label_agreement": round(share, 5)}
        del proto.metadata_props[:]
        helper.set_model_props(proto, {METADATA_KEY: json.dumps(metadata)})
        onnx.save(proto, str(tmp))
        os.replace(tmp, args.out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"{len(images)} calibration images; labels agree on {100 * share:.2f} % of their pixels")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB, float {args.model.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
