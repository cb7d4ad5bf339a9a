"""Inference with onnxruntime on tiny models built here with onnx's helper, and the model contract."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from debris_twin.cli.main import main  # noqa: E402
from debris_twin.errors import InputError  # noqa: E402
from debris_twin.io.tables import load_classes  # noqa: E402
from debris_twin.stages.segment import (  # noqa: E402
    fit_logit_bias,
    iou_per_class,
    load_segmenter,
    long_side_for_ground,
    segment_folder,
    segment_image,
)

CLASSES = load_classes()
ROOT = Path(__file__).resolve().parents[1]


def _model(path, layers, in_channels=3, out_channels=6, metadata=None, in_type=TensorProto.FLOAT, fixed=None,
           extra_input=False):  # fmt: skip
    """A chain of conv layers [(weight (O, I, k, k), bias)], ReLU between, dynamic N, H, W unless fixed."""
    nodes, inits = [], []
    name = "image"
    if in_type != TensorProto.FLOAT:  # a model that wants another input type, and says so
        nodes.append(helper.make_node("Cast", ["image"], ["image_f"], to=TensorProto.FLOAT))
        name = "image_f"
    for index, (weight, bias) in enumerate(layers):
        k = weight.shape[-1]
        inits += [numpy_helper.from_array(weight.astype(np.float32), f"w{index}"),
                  numpy_helper.from_array(bias.astype(np.float32), f"b{index}")]  # fmt: skip
        out = "logits" if index == len(layers) - 1 else f"h{index}"
        nodes.append(helper.make_node("Conv", [name, f"w{index}", f"b{index}"], [out], pads=[k // 2] * 4))
        if out != "logits":
            nodes.append(helper.make_node("Relu", [out], [out + "r"]))
            out += "r"
        name = out
    h, w = fixed or ("h", "w")
    inputs = [helper.make_tensor_value_info("image", in_type, ["n", in_channels, h, w])]
    if extra_input:
        inputs.append(helper.make_tensor_value_info("other", TensorProto.FLOAT, [1]))
    graph = helper.make_graph(nodes, "tiny", inputs,
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["n", out_channels, h, w])],
                              inits)  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if metadata is not None:
        helper.set_model_props(model, {"debris_twin": json.dumps(metadata)})
    onnx.save(model, path)
    return path


IDENTITY_META = {"mean": [0, 0, 0], "std": [1, 1, 1], "input_size": 64, "stride": 1}
# Logit k = w_k . rgb + b_k: pixels pick the class whose colour direction they match best.
COLOUR_W = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1]], np.float32)
COLOUR_B = np.array([0.3, -0.5, -0.5, -0.5, -1.2, -1.2], np.float32)


def _linear_model(tmp_path, **kw):
    return _model(tmp_path / "lin.onnx", [(COLOUR_W[:, :, None, None], COLOUR_B)], **kw)


def _blocks():
    image = np.zeros((64, 96, 3), np.uint8)
    colours = [(30, 30, 30), (230, 20, 20), (20, 230, 20), (20, 20, 230), (230, 230, 20), (20, 230, 230)]
    for k, colour in enumerate(colours):
        image[:, 16 * k : 16 * (k + 1)] = colour
    return image


def test_tiny_model_gives_the_expected_masks(tmp_path):
    model = load_segmenter(_linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96}), CLASSES)
    labels, probs = segment_image(model, _blocks())
    assert labels.shape == (64, 96) and labels.dtype == np.uint8
    assert probs.shape == (6, 64, 96)
    np.testing.assert_allclose(probs.sum(axis=0), 1, atol=1e-5)
    x = _blocks()[0, 8::16].astype(np.float32) / 255  # one pixel per block
    expected = np.argmax(x @ COLOUR_W.T + COLOUR_B, axis=1)
    assert expected.tolist() == [0, 1, 2, 3, 4, 5]
    for k in range(6):
        assert np.all(labels[:, 16 * k + 2 : 16 * (k + 1) - 2] == expected[k])


def test_resized_run_labels_the_full_image(tmp_path):
    model = load_segmenter(_linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 48}), CLASSES)
    big = cv2.resize(_blocks(), (384, 256), interpolation=cv2.INTER_NEAREST)
    labels, _ = segment_image(model, big)
    assert labels.shape == (256, 384)
    for k in range(6):
        assert np.all(labels[:, 64 * k + 8 : 64 * (k + 1) - 8] == k)


def test_masks_are_in_the_stored_pixel_grid_whatever_the_exif_orientation(tmp_path):
    """COLMAP's cameras see a photo's pixels as stored; a photo tagged 'rotate 90' (EXIF orientation 6) must
    get the mask of those pixels, not of the turned picture a viewer shows."""
    from PIL import Image

    model = _linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96})
    photos = tmp_path / "photos"
    photos.mkdir()
    picture = Image.fromarray(_blocks())  # 96 wide, 64 high, six coloured bands across
    picture.save(photos / "plain.png")
    exif = Image.Exif()
    exif[274] = 6
    picture.save(photos / "tagged.png", exif=exif)
    assert main(["segment", str(photos), "-o", str(tmp_path / "masks"), "--model", str(model)]) == 0
    plain = cv2.imread(str(tmp_path / "masks" / "plain.png"), cv2.IMREAD_UNCHANGED)
    tagged = cv2.imread(str(tmp_path / "masks" / "tagged.png"), cv2.IMREAD_UNCHANGED)
    assert plain.shape == tagged.shape == (64, 96)
    assert np.array_equal(plain, tagged)


def test_class_ids_from_metadata_map_the_channels(tmp_path):
    weight = COLOUR_W[[0, 1, 3]][:, :, None, None]
    path = _model(tmp_path / "m.onnx", [(weight, COLOUR_B[[0, 1, 3]])], out_channels=3,
                  metadata={**IDENTITY_META, "input_size": 96, "class_ids": [0, 4, 5]})  # fmt: skip
    labels, probs = segment_image(load_segmenter(path, CLASSES), _blocks())
    assert probs.shape[0] == 3
    assert labels[32, 24] == 4 and labels[32, 56] == 5 and labels[32, 8] == 0


def test_tiles_and_whole_image_agree_away_from_seams(tmp_path):
    rng = np.random.default_rng(0)
    layers = [(rng.normal(0, 0.5, (8, 3, 3, 3)), rng.normal(0, 0.1, 8)),
              (rng.normal(0, 0.5, (6, 8, 3, 3)), rng.normal(0, 0.1, 6))]  # fmt: skip
    meta = {"mean": [0.5] * 3, "std": [0.1] * 3, "input_size": 200, "stride": 1}
    model = load_segmenter(_model(tmp_path / "c.onnx", layers, metadata=meta), CLASSES)
    image = cv2.GaussianBlur(rng.integers(0, 256, (150, 200, 3), dtype=np.uint8), (5, 5), 1.5)
    whole, _ = segment_image(model, image)
    tiled, _ = segment_image(model, image, tile=64)
    # Tiles of 64 with an overlap of 16 start at 0, 48, 96, 136 (x) and 0, 48, 86 (y).
    away = np.ones(image.shape[:2], bool)
    for seam in (48, 64, 96, 112, 136, 160):
        away[:, max(seam - 3, 0) : seam + 3] = False
    for seam in (48, 64, 86, 96, 112):
        away[max(seam - 3, 0) : seam + 3, :] = False
    assert np.array_equal(whole[away], tiled[away])
    assert np.mean(whole == tiled) > 0.995
    assert len(np.unique(whole)) >= 4  # the comparison is not trivially one class


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"out_channels": 5}, "outputs 5 classes but the class table"),
        ({"in_channels": 1}, "input shape is"),
        ({"in_type": TensorProto.DOUBLE}, "the contract is float32"),
        ({"extra_input": True}, "model has 2 inputs"),
        ({"metadata": {"class_ids": [0, 1, 2, 3, 4, 9]}}, "model class ids [9] are not in the class table"),
        ({"metadata": {"class_names": ["background", "plywood"]}}, "model calls class 1 'plywood'"),
    ],
)
def test_contract_check_names_what_differs(tmp_path, kwargs, message):
    in_channels = kwargs.get("in_channels", 3)
    out_channels = kwargs.get("out_channels", 6)
    weight = np.zeros((out_channels, in_channels, 1, 1), np.float32)
    path = _model(tmp_path / "bad.onnx", [(weight, np.zeros(out_channels))], **kwargs)
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]")) as info:
        load_segmenter(path, CLASSES)
    assert str(path) in str(info.value)


def test_not_a_model(tmp_path):
    (tmp_path / "x.onnx").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a loadable ONNX model"):
        load_segmenter(tmp_path / "x.onnx", CLASSES)


def test_cli_writes_masks_and_probabilities_and_resumes(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    for k in range(3):
        cv2.imwrite(str(images / f"{k:04d}.jpg"), cv2.cvtColor(np.roll(_blocks(), 16 * k, axis=1), cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_JPEG_QUALITY, 100])  # fmt: skip
    (images / "broken.jpg").write_bytes(b"not a jpeg")
    model = _linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96})
    args = ["segment", str(images), "-o", str(tmp_path / "masks"), "--model", str(model), "--probs"]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "skipped 1 unreadable images: broken.jpg" in err
    mask = cv2.imread(str(tmp_path / "masks" / "0001.png"), cv2.IMREAD_UNCHANGED)
    assert mask.dtype == np.uint8 and mask.shape == (64, 96)
    assert mask[32, 16 * 2 + 8] == 1  # the red block, rolled by one block
    with np.load(tmp_path / "masks" / "0001.npz") as data:
        assert data["probs"].dtype == np.float16 and data["probs"].shape == (6, 64, 96)
        assert np.array_equal(np.argmax(data["probs"], axis=0).astype(np.uint8), mask)
    before = (tmp_path / "masks" / "0000.png").stat().st_mtime_ns
    assert main(args) == 0
    assert "reused 3" in capsys.readouterr().out
    assert (tmp_path / "masks" / "0000.png").stat().st_mtime_ns == before
    # What the report needs to say how fine the network saw the ground: the long side it ran at, and the
    # ground per network pixel its volume calibration assumed (this model states none).
    summary = json.loads((tmp_path / "masks" / "segment.json").read_text())
    assert summary["network_long_side"] == 96 and summary["calibrated_network_pixel_m"] is None
    # A photo replaced under the same name (a second flight) gets a new mask; the others are kept.
    shutil.copyfile(images / "0002.jpg", images / "0001.jpg")
    assert main(args) == 0
    assert "segmented 1 images, reused 2" in capsys.readouterr().out
    assert np.array_equal(cv2.imread(str(tmp_path / "masks" / "0001.png"), cv2.IMREAD_UNCHANGED),
                          cv2.imread(str(tmp_path / "masks" / "0002.png"), cv2.IMREAD_UNCHANGED))  # fmt: skip
    # One that no longer reads loses the mask made from the photo it replaced.
    (images / "0000.jpg").write_bytes(b"broken in transit")
    assert main(args) == 0
    assert not (tmp_path / "masks" / "0000.png").exists() and not (tmp_path / "masks" / "0000.npz").exists()


def test_an_interrupted_segment_run_resumes_after_the_last_mask(tmp_path, monkeypatch):
    import debris_twin.stages.segment as segment

    images = tmp_path / "images"
    images.mkdir()
    for k in range(4):
        cv2.imwrite(str(images / f"{k:04d}.png"), cv2.cvtColor(np.roll(_blocks(), 16 * k, axis=1), cv2.COLOR_RGB2BGR))
    model = load_segmenter(_linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96}), CLASSES)
    real, calls = segment.segment_image, []

    def stops_at_the_third(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(segment, "segment_image", stops_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        segment_folder(images, tmp_path / "m", model)
    monkeypatch.setattr(segment, "segment_image", real)
    summary = segment_folder(images, tmp_path / "m", model)
    assert (summary["segmented"], summary["reused"]) == (2, 2)
    assert summary["complete"] and sorted(summary["made_from"]) == ["0000", "0001", "0002", "0003"]


def test_ground_sample_sets_the_scale_the_volume_calibration_was_fitted_at(tmp_path, capsys):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "0000.png"), cv2.cvtColor(_blocks(), cv2.COLOR_RGB2BGR))
    meta = {**IDENTITY_META, "input_size": 96, "chain_calibration": {"network_pixel_m": 0.02}}
    model = load_segmenter(_model(tmp_path / "cal.onnx", [(COLOUR_W[:, :, None, None], COLOUR_B)], metadata=meta),
                           CLASSES)  # fmt: skip
    # 96 px photos at 1 cm a pixel: 48 px give 2 cm a network pixel; 3 cm photos would need 144 px.
    assert long_side_for_ground(model, 0.01, 96) == 48 and long_side_for_ground(model, 0.03, 96) == 144
    assert long_side_for_ground(model, 0.2, 96) == 192  # at most twice the input size it was trained at
    plain = load_segmenter(_linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96}), CLASSES)
    assert long_side_for_ground(plain, 0.01, 96) is None
    summary = segment_folder(images, tmp_path / "m", model, ground_sample=0.03)
    assert summary["network_long_side"] == 144 and summary["calibrated_network_pixel_m"] == 0.02
    assert segment_folder(images, tmp_path / "m", model, ground_sample=0.03)["reused"] == 1
    assert segment_folder(images, tmp_path / "m", model, ground_sample=0.01)["segmented"] == 1  # a new scale
    assert segment_folder(images, tmp_path / "m", model, size=80, ground_sample=0.01)["network_long_side"] == 80
    summary = segment_folder(images, tmp_path / "p", plain, ground_sample=0.03)
    assert summary["network_long_side"] == 96 and "states no calibrated ground" in capsys.readouterr().err


def test_cli_bad_input(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    model = _linear_model(tmp_path)
    assert main(["segment", str(tmp_path / "empty"), "-o", str(tmp_path / "m"), "--model", str(model)]) == 2
    assert "no images" in capsys.readouterr().err
    assert main(["segment", str(tmp_path / "empty"), "-o", str(tmp_path / "m"), "--model", str(tmp_path / "no")]) == 2
    assert "no such model file" in capsys.readouterr().err


def _prior_shifted_log_probs(rng, shift):
    """Log-probabilities of a noisy classifier whose rare classes got `shift` too much prior."""
    truth = np.zeros((4, 60, 80), np.uint8)
    for k, (r, c) in enumerate([(5, 5), (5, 45), (35, 5), (35, 45), (20, 25)], start=1):
        truth[:, r : r + 12, c : c + 20] = k  # five rare classes, 240 of 4800 pixels each
    logits = rng.normal(0, 1.0, (4, 6, 60, 80)) + 2.5 * (np.arange(6)[None, :, None, None] == truth[:, None])
    logits[:, 1:] += shift
    log_probs = logits - np.log(np.exp(logits).sum(axis=1, keepdims=True))
    return list(log_probs.astype(np.float32)), list(truth)


def _debris_miou(log_probs, truths, bias):
    predicted = np.concatenate([np.argmax(lp + bias[:, None, None], axis=0).ravel() for lp in log_probs])
    ious = iou_per_class(predicted, np.concatenate([t.ravel() for t in truths]), list(range(6)))
    return np.mean([ious[k] for k in range(1, 6)])


def test_logit_offsets_undo_an_inflated_prior():
    log_probs, truths = _prior_shifted_log_probs(np.random.default_rng(1), shift=1.5)
    before = _debris_miou(log_probs, truths, np.zeros(6))
    bias, fitted = fit_logit_bias(log_probs, truths, list(range(6)))
    assert bias[0] == 0 and bias.shape == (6,)
    assert fitted == pytest.approx(_debris_miou(log_probs, truths, bias), abs=1e-9)
    assert fitted > before + 0.05
    assert fitted >= _debris_miou(log_probs, truths, np.array([0] + [-1.5] * 5)) - 1e-9  # beats the prior alone
    # The same classifier without the inflated prior: its offsets are those less the 1.5.
    fair, _ = _prior_shifted_log_probs(np.random.default_rng(1), shift=0.0)
    fair_bias, fair_fitted = fit_logit_bias(fair, truths, list(range(6)))
    assert np.all(np.abs(bias[1:] - fair_bias[1:] + 1.5) <= 0.5), (bias, fair_bias)
    assert fair_fitted == pytest.approx(fitted, abs=0.01)


def _script(name):
    from importlib.util import module_from_spec, spec_from_file_location

    spec = spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    module = module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_calibrated_model_adds_its_offsets_to_the_logits(tmp_path):
    calibrate = _script("calibrate_segmenter")
    path = _linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96})
    bias = np.array([0, 0.4, -0.3, 0, 1.0, -2.0], np.float32)
    proto = calibrate.with_logit_bias(path, bias, {**IDENTITY_META, "input_size": 96, "logit_bias": bias.tolist()})
    onnx.save(proto, tmp_path / "cal.onnx")
    plain, shifted = load_segmenter(path, CLASSES), load_segmenter(tmp_path / "cal.onnx", CLASSES)
    assert shifted.metadata["logit_bias"] == pytest.approx(bias.tolist())
    x = np.random.default_rng(0).random((1, 3, 8, 8), np.float32)
    run = lambda m: m.session.run(None, {m.input_name: x})[0]  # noqa: E731
    np.testing.assert_allclose(run(shifted), run(plain) + bias[None, :, None, None], atol=1e-6)


def test_chain_calibration_never_moves_a_class_the_wrong_way_to_make_room_for_another():
    chain = _script("calibrate_chain")
    # Median volume errors per shift, as on the four calibration sites: both classes do best at +0.5.
    errors = {"portable_toilet": {-0.5: 0.119, 0.0: 0.102, 0.5: 0.085, 1.0: 0.133},
              "plywood": {-0.5: 0.046, 0.0: 0.031, 0.5: 0.029, 1.0: 0.032}}  # fmt: skip
    table = {f"{s:+g}": {c: {"median_abs_volume_error": e[s], "label_iou": 0.7} for c, e in errors.items()}
             for s in (-0.5, 0.0, 0.5, 1.0)}  # fmt: skip
    classes, shifts = list(errors), [-0.5, 0.0, 0.5, 1.0]
    chosen, checked = chain.choose_shifts(table, classes, shifts, "volume", None, 0.01)
    assert chosen == {"portable_toilet": 0.5, "plywood": 0.5} and checked == []
    # Toilets pushed up raise the park's false alarms and plywood pulled down lowers them: the pair
    # (+0.5, -0.5) would pass the bar, but plywood would pay for the toilets with its own error.
    share = lambda v: 0.009 + 0.003 * v["portable_toilet"] + 0.004 * v["plywood"]  # noqa: E731
    chosen, checked = chain.choose_shifts(table, classes, shifts, "volume", share, 0.01)
    assert chosen == {"portable_toilet": 0.0, "plywood": 0.0}
    assert all(v["shifts"]["plywood"] >= 0 and v["shifts"]["portable_toilet"] >= 0 for v in checked)
    assert [v["false_share"] > 0.01 for v in checked] == [True] * (len(checked) - 1) + [False]
    # Under a looser bar the best pair passes at once.
    assert chain.choose_shifts(table, classes, shifts, "volume", share, 0.02)[0] == {"portable_toilet": 0.5,
                                                                                   "plywood": 0.5}  # fmt: skip


def test_chain_calibration_adds_its_shifts_to_the_offsets_already_there(tmp_path):
    calibrate, chain = _script("calibrate_segmenter"), _script("calibrate_chain")
    path = _linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96})
    first = np.array([0, 0.4, -0.3, 0, 1.0, -2.0], np.float32)
    calibrated = calibrate.with_logit_bias(path, first, {**IDENTITY_META, "logit_bias": first.tolist()})
    onnx.save(calibrated, tmp_path / "a.onnx")
    shift = np.array([0, 0, 1.5, 0, -0.5, 0], np.float32)
    proto = chain.with_added_bias(tmp_path / "a.onnx", shift, {**IDENTITY_META, "logit_bias": (first + shift).tolist()})
    onnx.save(proto, tmp_path / "b.onnx")
    # One offset node, not a second one stacked on it: the graph keeps its shape.
    assert [n.op_type for n in proto.graph.node] == [n.op_type for n in onnx.load(tmp_path / "a.onnx").graph.node]
    plain, shifted = load_segmenter(path, CLASSES), load_segmenter(tmp_path / "b.onnx", CLASSES)
    x = np.random.default_rng(1).random((1, 3, 8, 8), np.float32)
    run = lambda m: m.session.run(None, {m.input_name: x})[0]  # noqa: E731
    np.testing.assert_allclose(run(shifted), run(plain) + (first + shift)[None, :, None, None], atol=1e-6)
    with pytest.raises(SystemExit, match="no output offsets"):
        chain.with_added_bias(path, shift, IDENTITY_META)


def test_chain_calibration_records_the_ground_a_network_pixel_covered(tmp_path):
    chain = _script("calibrate_chain")
    runs = []
    for name, per_pixel in (("a", 0.024), ("b", 0.022)):
        (tmp_path / name).mkdir()
        georef = {"gsd": {"per_pixel": per_pixel, "image_size": 1600}}
        (tmp_path / name / "reconstruction.json").write_text(json.dumps({"georef": georef}))
        runs.append((tmp_path, tmp_path / name))
    # 2.3 cm photo pixels at 1600 px, seen at 1024 px: 3.6 cm of ground per network pixel.
    assert chain.network_pixel_m(runs, 1024) == pytest.approx(0.0359, abs=1e-4)
    assert chain.network_pixel_m([(tmp_path, tmp_path / "none")], 1024) is None


def test_chain_calibration_masks_take_the_shift_in_log_probability(tmp_path):
    chain = _script("calibrate_chain")
    probs = np.zeros((3, 2, 2), np.float16)
    # A pixel at p(toilet) = 0.3 against background 0.7 turns toilet under a shift of log(0.7/0.3) + a bit.
    probs[:, 0, 0], probs[:, 0, 1] = (0.7, 0.3, 0), (0.2, 0.8, 0)
    probs[:, 1, 0], probs[:, 1, 1] = (0.5, 0, 0.5), (1, 0, 0)
    np.savez(tmp_path / "v.npz", probs=probs, class_ids=np.array([0, 2, 4], np.uint8))
    shift = np.zeros(256, np.float32)
    chain.write_masks(tmp_path, shift, tmp_path / "m0")
    shift[2] = np.log(0.7 / 0.3) + 0.05
    chain.write_masks(tmp_path, shift, tmp_path / "m1")
    read = lambda d: cv2.imread(str(tmp_path / d / "v.png"), cv2.IMREAD_UNCHANGED)  # noqa: E731
    np.testing.assert_array_equal(read("m0"), [[0, 2], [0, 0]])  # the tie at (1, 0) goes to the first channel
    np.testing.assert_array_equal(read("m1"), [[2, 2], [0, 0]])


def test_eight_bit_model_labels_as_the_float_one_and_keeps_its_offsets(tmp_path, monkeypatch):
    quantize, calibrate = _script("quantize_segmenter"), _script("calibrate_segmenter")
    rng = np.random.default_rng(4)
    # Two layers: a 3x3 feature conv (quantized) and the colour classifier (the logits, kept in float).
    features = rng.normal(0, 0.3, (8, 3, 3, 3)).astype(np.float32)
    features[:3, :, 1, 1] += np.eye(3, dtype=np.float32)  # three channels carry the colour through
    head = np.zeros((6, 8, 1, 1), np.float32)
    head[:, :3, 0, 0] = COLOUR_W
    path = _model(tmp_path / "float.onnx", [(features, np.zeros(8, np.float32)), (head, COLOUR_B)],
                  metadata={**IDENTITY_META, "input_size": 96})  # fmt: skip
    offsets = np.array([0, -0.2, 0.1, 0, 0.3, 0], np.float32)
    meta = {**IDENTITY_META, "input_size": 96, "logit_bias": offsets.tolist()}
    proto = calibrate.with_logit_bias(path, offsets, meta)
    for i, node in enumerate(proto.graph.node):
        node.name = node.name or f"node{i}"
    onnx.save(proto, tmp_path / "calibrated.onnx")
    site = tmp_path / "calibration_site"
    (site / "images").mkdir(parents=True)
    for k in range(4):
        noisy = np.clip(_blocks().astype(np.int16) + rng.integers(-40, 40, (64, 96, 3)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(site / "images" / f"{k}.png"), np.roll(noisy, 7 * k, axis=1)[..., ::-1])
    out = tmp_path / "int8.onnx"
    argv = ["quantize_segmenter.py", str(tmp_path / "calibrated.onnx"), "--sites", str(site), "-o", str(out),
            "--every", "1"]  # fmt: skip
    monkeypatch.setattr("sys.argv", argv)
    assert quantize.main() == 0
    meta = load_segmenter(out, CLASSES).metadata
    assert meta["quantization"]["calibration_images"] == 4 and meta["quantization"]["label_agreement"] >= 0.99
    assert meta["logit_bias"] == pytest.approx(offsets.tolist())
    graph = onnx.load(out).graph
    # The feature conv now reads 8-bit weights; the logits conv and the offset Add are as they were.
    assert any(n.op_type == "DequantizeLinear" and n.output[0].startswith("w0") for n in graph.node)
    assert not any(n.op_type == "DequantizeLinear" and n.output[0].startswith(("w1", "logits")) for n in graph.node)
    np.testing.assert_allclose(calibrate.logit_bias(onnx.load(out)), offsets)
    flt, int8 = load_segmenter(tmp_path / "calibrated.onnx", CLASSES), load_segmenter(out, CLASSES)
    image = np.clip(_blocks().astype(np.int16) + rng.integers(-40, 40, (64, 96, 3)), 0, 255).astype(np.uint8)
    assert np.mean(segment_image(flt, image)[0] == segment_image(int8, image)[0]) > 0.99
    # Quantizing twice would stack a second set of ranges on rounded weights.
    monkeypatch.setattr("sys.argv", [*argv[:1], str(out), *argv[2:5], str(tmp_path / "again.onnx")])
    with pytest.raises(SystemExit, match="already quantized"):
        quantize.main()
    assert not (tmp_path / "again.onnx").exists()


def test_photos_in_subfolders_get_masks_where_project_finds_them(tmp_path, capsys):
    """reconstruct takes the photos of every subfolder (COLMAP names them north/0000.png), and so does segment:
    their masks keep the photo's relative path, which project looks up first for that view, so two flights
    with the same photo names in two folders label the cloud each with its own masks."""
    from debris_twin.io.cameras import Camera, View, look_at
    from debris_twin.stages.project import project_labels

    images = tmp_path / "images"
    for folder, colour in (("north", (230, 20, 20)), ("south", (20, 230, 20))):  # class 1, class 2
        (images / folder).mkdir(parents=True)
        cv2.imwrite(str(images / folder / "0000.png"), np.full((64, 96, 3), colour[::-1], np.uint8))
    cv2.imwrite(str(images / "top.png"), cv2.cvtColor(_blocks(), cv2.COLOR_RGB2BGR))
    model = _linear_model(tmp_path, metadata={**IDENTITY_META, "input_size": 96})
    masks = tmp_path / "masks"
    assert main(["segment", str(images), "-o", str(masks), "--model", str(model)]) == 0
    assert "segmented 3 images" in capsys.readouterr().out
    assert sorted(p.relative_to(masks).as_posix() for p in masks.rglob("*.png")) == [
        "north/0000.png", "south/0000.png", "top.png"]  # fmt: skip
    assert sorted(json.loads((masks / "segment.json").read_text())["made_from"]) == ["north/0000", "south/0000", "top"]
    assert main(["segment", str(images), "-o", str(masks), "--model", str(model)]) == 0
    assert "segmented 0 images, reused 3" in capsys.readouterr().out

    camera = Camera("SIMPLE_PINHOLE", 96, 64, (80.0, 48.0, 32.0))
    R, t = look_at((0.0, 0.0, 10.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    xy = np.stack(np.meshgrid(np.linspace(-2, 2, 9), np.linspace(-1, 1, 5)), axis=-1).reshape(-1, 2)
    xyz = np.column_stack([xy, np.zeros(len(xy))])
    for name, expected in (("north/0000.png", 1), ("south/0000.png", 2)):
        projection = project_labels(xyz, [View(name, camera, R, t)], masks, occlusion="none")
        assert projection.views_used == [name] and set(projection.labels.tolist()) == {expected}
