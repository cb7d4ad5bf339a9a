"""2D semantic segmentation of drone images with an ONNX model run by onnxruntime.

The model contract (checked on load, a mismatch is an error naming what differs):
  input  1 x 3 x H x W float32 (N, H and W may be dynamic), RGB normalised as (x / 255 - mean) / std
  output 1 x C x H x W float32 logits, C = the class table's size, or the length of `class_ids`
         in the model's metadata (then channel i is class class_ids[i])
Metadata (ONNX metadata_props, key "debris_twin", JSON): class_ids, class_names, mean, std,
input_size (the long side the model was trained at), stride (sides must divide by it), version,
training data. Models without it are run with ImageNet normalisation and identity class ids.

Images are resized so that their long side is `size` pixels (the model's preferred size unless
given), run whole, and the class probabilities are resized back to the full image. With `tile`,
the resized image is cut into tiles of that size with overlap, and the tiles' logits are blended
with weights that fall to zero at tile edges, so labels away from seams equal a whole-image run.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write
from ..io.images import list_images  # the one listing of a survey's photos (also importable from here)
from ..io.tables import ClassTable
from ..pipeline.provenance import file_digest
from ..pipeline.workdir import WorkDir

METADATA_KEY = "debris_twin"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "models" / "segmenter.onnx"


@dataclass
class Segmenter:
    """A loaded, contract-checked model."""

    path: Path
    session: object
    input_name: str
    class_ids: np.ndarray  # class id of each output channel
    mean: np.ndarray
    std: np.ndarray
    input_size: int
    stride: int
    fixed_hw: tuple[int, int] | None  # when the model only takes one input size
    dynamic_batch: bool
    metadata: dict = field(default_factory=dict)

    @property
    def sha256(self) -> str:
        return file_digest(self.path)


def load_segmenter(path: str | os.PathLike[str], classes: ClassTable, threads: int | None = None) -> Segmenter:
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such model file")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or os.cpu_count() or 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own types for unreadable models
        raise InputError(f"{path}: not a loadable ONNX model ({type(exc).__name__})") from None
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1:
        raise InputError(f"{path}: model has {len(inputs)} inputs, the contract is one image 1x3xHxW")
    shape = inputs[0].shape
    if inputs[0].type != "tensor(float)":
        raise InputError(f"{path}: input is {inputs[0].type}, the contract is float32")
    if len(shape) != 4 or shape[1] != 3:
        raise InputError(f"{path}: input shape is {shape}, the contract is 1x3xHxW")
    if not outputs or len(outputs[0].shape) != 4:
        raise InputError(f"{path}: output shape is {outputs[0].shape if outputs else None}, the contract is 1xCxHxW")
    raw = session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
    try:
        metadata = json.loads(raw) if raw else {}
    except ValueError:
        raise InputError(f"{path}: metadata '{METADATA_KEY}' is not JSON") from None
    table_ids = [c.id for c in classes.classes]
    class_ids = metadata.get("class_ids", table_ids)
    channels = outputs[0].shape[1]
    if isinstance(channels, int) and channels != len(class_ids):
        where = "its metadata's class_ids" if "class_ids" in metadata else f"the class table ({classes.source})"
        raise InputError(f"{path}: model outputs {channels} classes but {where} has {len(class_ids)}")
    unknown = sorted(set(class_ids) - set(table_ids))
    if unknown:
        raise InputError(f"{path}: model class ids {unknown} are not in the class table ({classes.source})")
    names = metadata.get("class_names")
    if names is not None:
        for class_id, name in zip(class_ids, names, strict=False):
            expected = classes[class_id].name
            if expected != name:
                raise InputError(f"{path}: model calls class {class_id} '{name}', the class table '{expected}'")
    fixed = None
    if isinstance(shape[2], int) and isinstance(shape[3], int):
        fixed = (shape[2], shape[3])
    return Segmenter(
        path=path,
        session=session,
        input_name=inputs[0].name,
        class_ids=np.asarray(class_ids, dtype=np.uint8),
        mean=np.asarray(metadata.get("mean", IMAGENET_MEAN), dtype=np.float32),
        std=np.asarray(metadata.get("std", IMAGENET_STD), dtype=np.float32),
        input_size=int(metadata.get("input_size", 800)),
        stride=int(metadata.get("stride", 32)),
        fixed_hw=fixed,
        dynamic_batch=not isinstance(shape[0], int),
        metadata=metadata,
    )


def _working_size(height: int, width: int, size: int, stride: int) -> tuple[int, int]:
    """(h, w) with the long side near `size`, aspect kept, both multiples of stride."""
    scale = size / max(height, width)
    h = max(stride, int(round(height * scale / stride)) * stride)
    w = max(stride, int(round(width * scale / stride)) * stride)
    return h, w


def _normalise(model: Segmenter, rgb: np.ndarray) -> np.ndarray:
    x = rgb.astype(np.float32) / 255.0
    x = (x - model.mean) / model.std
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def _softmax(logits: np.ndarray) -> np.ndarray:
    shifted = logits - logits.max(axis=0, keepdims=True)
    e = np.exp(shifted)
    return e / e.sum(axis=0, keepdims=True)


def _run(model: Segmenter, batch: np.ndarray) -> np.ndarray:
    if model.dynamic_batch or len(batch) == 1:
        return model.session.run(None, {model.input_name: batch})[0]
    return np.concatenate([model.session.run(None, {model.input_name: b[None]})[0] for b in batch])


def _tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    if length <= tile:
        return [0]
    step = tile - overlap
    starts = list(range(0, length - tile, step)) + [length - tile]
    return sorted(set(starts))


def _ramp(length: int, overlap: int, at_start: bool, at_end: bool) -> np.ndarray:
    """Blending weight along a tile: falls to 0 at edges shared with another tile, 1 elsewhere."""
    ramp = np.ones(length, dtype=np.float32)
    width = min(max(overlap // 2, 1), length // 2)
    edge = (np.arange(width, dtype=np.float32) + 0.5) / width
    if not at_start:
        ramp[:width] = edge
    if not at_end:
        ramp[length - width :] = edge[::-1]
    return ramp


def logits_tiled(model: Segmenter, x: np.ndarray, tile: tuple[int, int], overlap: int) -> np.ndarray:
    """Logits (C, h, w) of a normalised image (3, h, w) from overlapping tiles, blended."""
    _, h, w = x.shape
    th, tw = min(tile[0], h), min(tile[1], w)
    total = None
    norm = np.zeros((h, w), dtype=np.float32)
    for r in _tile_starts(h, th, overlap):
        weight_r = _ramp(th, overlap, r == 0, r + th == h)
        for c in _tile_starts(w, tw, overlap):
            window = weight_r[:, None] * _ramp(tw, overlap, c == 0, c + tw == w)[None, :]
            out = _run(model, x[None, :, r : r + th, c : c + tw])[0]
            if total is None:
                total = np.zeros((out.shape[0], h, w), dtype=np.float32)
            total[:, r : r + th, c : c + tw] += out * window
            norm[r : r + th, c : c + tw] += window
    return total / np.maximum(norm, 1e-6)


def network_input(model: Segmenter, rgb: np.ndarray, size: int | None = None) -> np.ndarray:
    """The normalised image (3 x h x w float32) the network sees: long side `size` (default: the
    model's input size), both sides multiples of its stride."""
    import cv2

    height, width = rgb.shape[:2]
    h, w = _working_size(height, width, size or model.input_size, model.stride)
    resized = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if h < height else cv2.INTER_LINEAR)
    return _normalise(model, resized)


def segment_image(
    model: Segmenter, rgb: np.ndarray, size: int | None = None, tile: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(class ids uint8 H x W, probabilities float32 C x H x W) at the image's own resolution."""
    import cv2

    height, width = rgb.shape[:2]
    if model.fixed_hw is not None and tile is None and size is None:
        tile = max(model.fixed_hw)
    x = network_input(model, rgb, size)
    if tile is not None:
        tile_hw = model.fixed_hw or (tile, tile)
        logits = logits_tiled(model, x, tile_hw, overlap=max(model.stride, min(tile_hw) // 4))
    else:
        logits = _run(model, x[None])[0]
    probs_small = _softmax(logits)
    # cv2 resizes up to 512 channels at once, in H x W x C layout.
    probs = cv2.resize(probs_small.transpose(1, 2, 0), (width, height), interpolation=cv2.INTER_LINEAR)
    probs = probs.reshape(height, width, -1).transpose(2, 0, 1)
    labels = model.class_ids[np.argmax(probs, axis=0)]
    return labels, probs


def stated_accuracy(metadata: dict) -> dict | None:
    """The held-out IoU a model's metadata states: after its calibration when it has one, else as trained.

    {"miou_debris": float, "iou": {class name: float}, "sites": [...]} or None when it states none
    (a user's model need not).
    """
    calibration = metadata.get("calibration") or {}
    held_out = metadata.get("held_out") or {}
    if "miou_debris_after" in calibration:
        return {"miou_debris": calibration["miou_debris_after"], "iou": calibration.get("iou_after", {}),
                "sites": calibration.get("sites", [])}  # fmt: skip
    if "miou_debris" in held_out:
        return {"miou_debris": held_out["miou_debris"], "iou": held_out.get("iou", {}),
                "sites": held_out.get("sites", [])}  # fmt: skip
    return None


def read_rgb(path: Path) -> np.ndarray | None:
    """The photo's pixels as stored. OpenCV would turn a photo by its EXIF orientation tag; COLMAP's
    cameras are in the stored pixel grid, and a turned mask would label the cloud through the wrong
    pixels (silently, for a square photo)."""
    from ..io.images import decode_rgb

    try:
        return decode_rgb(path)  # the reader reconstruct uses: a photo it rejects is not labelled here either
    except ValueError:
        return None


def calibrated_network_pixel(model: Segmenter) -> float | None:
    """Ground (m) one network pixel covered on the sites the model's volume calibration was fitted on."""
    value = (model.metadata.get("chain_calibration") or {}).get("network_pixel_m")
    return float(value) if value else None


def long_side_for_ground(model: Segmenter, ground_sample_m: float, long_side_px: int) -> int | None:
    """The network long side at which a photo of `long_side_px` px, `ground_sample_m` of ground per
    pixel, is seen at the ground per network pixel the model's volume calibration was fitted at.

    The calibration widens or narrows outlines at that scale; at another one (finer pixels give the
    edges more network pixels) the volumes drift, as the model card measures. None when the model
    states no calibrated scale. Kept within half to twice the model's input size: beyond, the
    network works outside what it was trained at.
    """
    target = calibrated_network_pixel(model)
    if target is None or not ground_sample_m or ground_sample_m <= 0:
        return None
    side = long_side_px * ground_sample_m / target
    side = min(max(side, model.input_size / 2), 2 * model.input_size)
    return max(model.stride, int(round(side / model.stride)) * model.stride)


def segment_with_model(images_dir: Path, out_dir: Path, model_path: Path | None, classes: ClassTable,
                       threads: int | None = None, **options: object) -> dict:  # fmt: skip
    """segment's stage: the model (the shipped one for None) loaded and checked against the class table, then
    `segment_folder` with `options`. Returns its summary."""
    if model_path is None and not DEFAULT_MODEL.is_file():
        raise InputError(f"{DEFAULT_MODEL}: the shipped model is missing; train it with scripts/train_segmenter.py")
    model = load_segmenter(model_path or DEFAULT_MODEL, classes, threads)
    return segment_folder(images_dir, out_dir, model, **options)  # type: ignore[arg-type]


def segment_folder(
    images_dir: Path,
    out_dir: Path,
    model: Segmenter,
    probs: bool = False,
    size: int | None = None,
    tile: int | None = None,
    ground_sample: float | None = None,
) -> dict:
    """Segment every image; skip those already done with the same model and options (resume).

    `size` fixes the network's long side; without it, `ground_sample` (m per photo pixel) picks it
    per image from the model's calibrated scale (`long_side_for_ground`), else the model's input size.
    The images are those reconstruct uses (io/images.py `list_images`, subfolders included); a photo's
    mask has its path relative to `images_dir`, with .png for its suffix (sub/0001.jpg: sub/0001.png),
    which is where project looks first for the view COLMAP names sub/0001.jpg.
    """
    from tqdm import tqdm

    images = list_images(images_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_key = {"model_sha256": model.sha256, "size": size, "tile": tile, "probs": probs}
    if ground_sample is not None and size is None:
        run_key["ground_sample_m"] = ground_sample
        if calibrated_network_pixel(model) is None:
            print(f"debris-twin segment: warning: {model.path.name} states no calibrated ground per network pixel; "
                  f"--ground-sample is ignored and it runs at its input size ({model.input_size} px)",
                  file=sys.stderr)  # fmt: skip
    state_path = out_dir / WorkDir.SEGMENT_RECORD
    previous = _read_record(state_path)
    # A mask is reused only for the photo it was made from: same run options and the same file
    # contents. A folder of photos replaced under the same names (a second flight) must not keep the
    # first flight's masks. Masks made before digests were kept have none and are made again.
    made_from: dict[str, str] = dict(previous.get("made_from", {})) if previous.get("run") == run_key else {}

    def save_journal() -> None:
        side = max(sides, key=sides.get) if sides else previous.get("network_long_side")
        state = {"run": run_key, "made_from": made_from, "complete": False, "network_long_side": side}
        with atomic_write(state_path, "w") as handle:
            json.dump(state, handle, indent=2)

    skipped_bad, done, reused = [], 0, 0
    sides: dict[int, int] = {}
    for path in tqdm(images, desc="segment", unit="img", disable=None):
        name = path.relative_to(images_dir).as_posix()
        stem = PurePosixPath(name).with_suffix("").as_posix()  # the key of its mask, in made_from too
        mask_path = out_dir / f"{stem}.png"
        probs_path = out_dir / f"{stem}.npz"
        digest = file_digest(path)  # run's rule of content digests (sha256; an older sha1 is made again)
        if made_from.get(stem) == digest and mask_path.is_file() and (not probs or probs_path.is_file()):
            reused += 1
            continue
        made_from.pop(stem, None)
        rgb = read_rgb(path)
        if rgb is None:
            skipped_bad.append(name)
            for stale in (mask_path, probs_path):  # made from another photo of that name
                stale.unlink(missing_ok=True)
            continue
        side = size
        if side is None and ground_sample is not None:
            side = long_side_for_ground(model, ground_sample, max(rgb.shape[:2]))
        shown = side or model.input_size
        sides[shown] = sides.get(shown, 0) + 1
        labels, p = segment_image(model, rgb, side, tile)
        _write_mask(mask_path, labels, probs_path if probs else None, p, model.class_ids)
        made_from[stem] = digest
        done += 1
        save_journal()  # an interrupted run resumes from here
    summary = {
        "run": run_key,
        "model": str(model.path),
        "model_version": model.metadata.get("version"),
        "model_accuracy": stated_accuracy(model.metadata),
        # The long side most images ran at (a resumed run keeps the first run's figure).
        "network_long_side": max(sides, key=sides.get) if sides else previous.get("network_long_side"),
        "ground_sample_m": ground_sample,
        "calibrated_network_pixel_m": calibrated_network_pixel(model),
        "images": len(images),
        "segmented": done,
        "reused": reused,
        "unreadable": skipped_bad,
        "made_from": made_from,
        "complete": True,
    }
    if done + reused == 0:  # before the summary: a folder of no photos leaves no record of a finished run
        raise InputError(f"{images_dir}: none of the {len(images)} images could be read")
    with atomic_write(state_path, "w") as handle:
        json.dump(summary, handle, indent=2)
    if skipped_bad:
        print(f"debris-twin segment: warning: skipped {len(skipped_bad)} unreadable images: "
              f"{', '.join(skipped_bad[:10])}{' ...' if len(skipped_bad) > 10 else ''}", file=sys.stderr)  # fmt: skip
    return summary


def _read_record(path: Path) -> dict:
    """What the last run in a mask folder recorded (segment.json), {} when there is none or it is unreadable."""
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except ValueError:
        return {}


def _write_mask(mask_path: Path, labels: np.ndarray, probs_path: Path | None, probs: np.ndarray,
                class_ids: np.ndarray) -> None:  # fmt: skip
    """One photo's mask (PNG of class ids) and, with `probs_path`, its probabilities (float16), the mask last."""
    import cv2

    ok, encoded = cv2.imencode(".png", labels)
    if not ok:
        raise InputError(f"{mask_path}: could not encode the mask")
    if probs_path is not None:
        with atomic_write(probs_path, "wb") as handle:
            np.savez_compressed(handle, probs=probs.astype(np.float16), class_ids=class_ids)
    with atomic_write(mask_path, "wb") as handle:
        handle.write(encoded.tobytes())


def iou_per_class(predicted: np.ndarray, truth: np.ndarray, class_ids: list[int]) -> dict[int, float]:
    """Intersection over union per class id over whole arrays (NaN where a class is absent in both)."""
    out = {}
    for class_id in class_ids:
        p, t = predicted == class_id, truth == class_id
        union = np.count_nonzero(p | t)
        out[class_id] = float(np.count_nonzero(p & t) / union) if union else math.nan
    return out


def fit_logit_bias(
    log_probs: list[np.ndarray],
    truths: list[np.ndarray],
    class_ids: list[int],
    max_bias: float = 3.0,
    steps: tuple[float, ...] = (1.0, 0.5, 0.25),
) -> tuple[np.ndarray, float]:
    """Per-class offsets to the logits that maximise the mean IoU of the non-background classes.

    A network trained with class-weighted loss learns the weighted class priors, so it labels too
    many pixels as the rare classes; adding log-prior offsets corrects that after training. The
    offsets are found by coordinate descent on held-out images (log_probs: C x H x W each, channel i
    is class_ids[i]; truths: class ids H x W), within +-max_bias. Returns (offsets, mean IoU).
    Pixels whose best class leads the second by more than 2 * max_bias cannot change and are
    counted once, which keeps each trial to the uncertain few per cent.
    """
    n = len(class_ids)
    lookup = np.full(256, -1, np.int64)
    lookup[np.asarray(class_ids)] = np.arange(n)
    fixed = np.zeros((n, n), np.int64)
    uncertain_lp, uncertain_truth = [], []
    for lp, truth in zip(log_probs, truths, strict=True):
        flat = lp.reshape(n, -1).astype(np.float32)
        t = lookup[truth.reshape(-1)]
        if np.any(t < 0):
            raise ValueError(f"truth holds class ids outside {class_ids}")
        top2 = np.partition(flat, n - 2, axis=0)[n - 2 :]
        sure = top2[1] - top2[0] > 2 * max_bias
        fixed += np.bincount(t[sure] * n + np.argmax(flat[:, sure], axis=0), minlength=n * n).reshape(n, n)
        uncertain_lp.append(flat[:, ~sure])
        uncertain_truth.append(t[~sure])
    lp_u = np.concatenate(uncertain_lp, axis=1)
    t_u = np.concatenate(uncertain_truth)
    scored = [k for k, c in enumerate(class_ids) if c != 0]

    def score(bias: np.ndarray) -> float:
        predicted = np.argmax(lp_u + bias[:, None], axis=0)
        cm = fixed + np.bincount(t_u * n + predicted, minlength=n * n).reshape(n, n)
        inter = np.diag(cm)
        union = cm.sum(0) + cm.sum(1) - inter
        iou = np.divide(inter, union, out=np.full(n, np.nan), where=union > 0)
        return float(np.nanmean(iou[scored]))

    bias = np.zeros(n)
    best = score(bias)
    for step in steps:
        improved = True
        while improved:
            improved = False
            for k in range(n):
                for sign in (1.0, -1.0):
                    trial = bias.copy()
                    trial[k] = np.clip(trial[k] + sign * step, -max_bias, max_bias)
                    value = score(trial)
                    if value > best + 1e-6:
                        best, bias, improved = value, trial, True
    # Only differences between offsets matter; anchor the background at zero.
    return (bias - bias[0]).astype(np.float32), best
