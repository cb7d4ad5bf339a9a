"""The shipped segmentation model: its contract, its accuracy on the held-out demo site, its false alarms."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from debris_twin.io.tables import load_classes
from debris_twin.stages.segment import (
    DEFAULT_MODEL,
    iou_per_class,
    list_images,
    load_segmenter,
    read_rgb,
    segment_image,
)
from sites import brighton_beach

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "scenes" / "demo"
BRIGHTON = brighton_beach()
CLASSES = load_classes()
# What the shipped model measures on the demo site (0.574, core/models/segmenter.md) less a margin:
# a guard against breaking its preprocessing or calibration. The project's bar is 0.80 and this
# model does not reach it; scripts/bench_segment.py reports against that bar.
DEMO_MIOU_FLOOR = 0.55

pytestmark = pytest.mark.skipif(
    not DEFAULT_MODEL.is_file(), reason="no shipped model yet: train one with scripts/train_segmenter.py"
)


@pytest.fixture(scope="module")
def model():
    return load_segmenter(DEFAULT_MODEL, CLASSES)


def test_shipped_model_meets_the_contract_and_describes_itself(model):
    assert DEFAULT_MODEL.stat().st_size <= 50e6
    assert model.class_ids.tolist() == [0, 1, 2, 3, 4, 5]
    meta = model.metadata
    assert meta["class_names"] == [c.name for c in CLASSES.classes]
    assert meta["input_size"] >= 512 and meta["stride"] == 32
    assert meta["held_out"]["miou_debris"] > 0
    # Calibrated on the held-out sites, never on the demo site this file judges it on.
    assert len(meta["logit_bias"]) == 6 and "demo" not in meta["calibration"]["sites"]
    assert meta["calibration"]["miou_debris_after"] > meta["calibration"]["miou_debris_before"]
    # The chain step: fitted on the survey sites of scenes/calibration_*.toml, not on the case study or
    # the demo. The first fit (1024 px, sites a and b) moved the toilets and lowered their volume error
    # there; the refits since (1280 px on those photos, the scale `run` uses; on the clouds of the stereo
    # that keeps depth edges in place; on four sites, c and d with taller stacks) kept the offsets.
    first = meta["chain_calibration_history"][0]
    assert first["shifts"]["portable_toilet"] == 1.0
    toilet_before, toilet_after = first["before"]["portable_toilet"], first["after"]["portable_toilet"]
    assert toilet_after["median_abs_volume_error"] < toilet_before["median_abs_volume_error"]
    chain = meta["chain_calibration"]
    assert [s["seed"] for s in first["sites"]] == [7001, 7002]
    assert [s["seed"] for s in chain["sites"]] == [7001, 7002, 7003, 7004]
    assert chain["network_long_side"] == 1280 and chain["network_pixel_m"] == pytest.approx(0.030, abs=0.001)
    # Each class's best trial comes first; the shifts taken are the first combination that keeps the
    # park's false alarms (Brighton Beach, at the model's input size) under the 1 % bar, with no class
    # at a shift that does worse for it than none.
    (*rejected, taken) = chain["negatives"]["checked"]
    for combo in chain["negatives"]["checked"]:
        for name, shift in combo["shifts"].items():
            figure = chain["trials"][f"{shift:+g}"][name]["median_abs_volume_error"]
            assert figure <= chain["trials"]["+0"][name]["median_abs_volume_error"]
    for name, shift in rejected[0]["shifts"].items() if rejected else taken["shifts"].items():
        errors = {float(k): v[name]["median_abs_volume_error"] for k, v in chain["trials"].items()}
        assert errors[shift] == min(errors.values())
    assert all(r["false_share"] > chain["negatives"]["max_false_share"] for r in rejected)
    assert taken["shifts"] == chain["shifts"] and taken["false_share"] <= chain["negatives"]["max_false_share"]
    shifts = np.array([chain["shifts"].get(c.name, 0.0) for c in CLASSES.classes])
    assert np.allclose(np.array(meta["logit_bias"]), np.array(chain["logit_bias_before"]) + shifts, atol=1e-4)
    # ... and the offsets the graph adds are the ones the metadata states.
    onnx = pytest.importorskip("onnx")
    graph = onnx.load(str(DEFAULT_MODEL)).graph
    (added,) = [i for i in graph.initializer if i.name == f"{graph.output[0].name}_class_bias"]
    np.testing.assert_allclose(onnx.numpy_helper.to_array(added).ravel(), meta["logit_bias"], atol=1e-4)
    assert "synthetic" in meta["training_data"]
    # 8 bits, with ranges from held-out sites only, and the logits and offsets left in float.
    quant = meta["quantization"]
    assert {s["seed"] for s in quant["sites"]} == {7001, 7002, 5000, 5001, 5002}
    assert quant["label_agreement"] >= 0.99 and "class_prior_correction" in quant["float_nodes"]
    assert DEFAULT_MODEL.stat().st_size < 15e6


def test_shipped_model_on_the_held_out_demo_site(model):
    # The demo site (seed 11) was never trained on; its renders and true labels ship in scenes/demo.
    predicted, truth = [], []
    for path in list_images(DEMO / "images"):
        labels, _ = segment_image(model, read_rgb(path))
        predicted.append(labels.ravel())
        truth.append(cv2.imread(str(DEMO / "truth" / "labels" / f"{path.stem}.png"), cv2.IMREAD_UNCHANGED).ravel())
    ious = iou_per_class(np.concatenate(predicted), np.concatenate(truth), [c.id for c in CLASSES.classes])
    debris = [ious[c.id] for c in CLASSES.debris]
    assert ious[0] > 0.98
    assert np.mean(debris) >= DEMO_MIOU_FLOOR, {CLASSES[c].name: round(v, 3) for c, v in ious.items()}


@pytest.mark.skipif(BRIGHTON is None, reason="the shared Brighton Beach survey is not beside the repo")
def test_few_false_alarms_on_a_real_park_without_debris(model):
    debris = total = 0
    for path in list_images(BRIGHTON / "images"):
        labels, _ = segment_image(model, read_rgb(path))
        debris += int(np.count_nonzero(labels))
        total += labels.size
    assert debris / total < 0.01
