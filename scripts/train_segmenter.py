"""Train the debris segmentation network on rendered synthetic sites and export it to ONNX.

    pip install -e '.[train]'
    python scripts/train_segmenter.py --train SITEDIR... --val SITEDIR... -o WORKDIR [--minutes 40] [--resume]
    python scripts/train_segmenter.py --export WORKDIR/best.pt -o core/models/segmenter.onnx
    python scripts/train_segmenter.py --init FLOAT.onnx --train ... --val ... -o WORKDIR   (fine-tune)

A SITEDIR is what scripts/make_site.py writes: images/NNNN.jpg and truth/labels/NNNN.png. The
validation sites must be other sites (other seeds) than the training ones; the log reports IoU per
class on them after every epoch. Domain randomisation (scale, crop, flips, 90-degree turns, colour,
gamma, blur, noise, JPEG, and tree-like canopy blobs over a quarter of the crops, which real
surveys have and the rendered sites do not) keeps the network from learning the renderer. The loss
is class-weighted cross-entropy plus a soft Dice term over the debris classes; the learning rate
warms up, then follows a cosine over whichever runs out first, the epochs or `--minutes`. Steps run
in bfloat16 autocast (about 3x faster on CPUs with AMX), evaluation and export in float32.
Checkpoints are written every epoch (atomically), so `--resume` continues an interrupted run.
`--init FLOAT.onnx` starts from an exported float model of this network instead of random weights
(segnet.load_folded_onnx), with its batch norms frozen: that is how a shipped model is fine-tuned on
new sites without its checkpoint.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from segnet import SegNet, freeze_batch_norm, load_folded_onnx  # scripts/segnet.py, beside this file
from torch.nn import functional as F  # noqa: N812

try:
    from debris_twin.io.tables import load_classes
    from debris_twin.stages.segment import METADATA_KEY, iou_per_class
except ImportError:  # run from a checkout without the package installed
    raise SystemExit("install the project first: pip install -e '.[train]'") from None

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)
STRIDE = 32


def site_pairs(sites: list[Path]) -> list[tuple[Path, Path]]:
    pairs = []
    for site in sites:
        labels = site / "truth" / "labels"
        for image in sorted((site / "images").glob("*.jpg")):
            label = labels / f"{image.stem}.png"
            if label.is_file():
                pairs.append((image, label))
    if not pairs:
        raise SystemExit(f"no image/label pairs under {', '.join(map(str, sites))}")
    return pairs


def load_pair(pair: tuple[Path, Path], long_side: int) -> tuple[np.ndarray, np.ndarray]:
    image = cv2.cvtColor(cv2.imread(str(pair[0]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    label = cv2.imread(str(pair[1]), cv2.IMREAD_UNCHANGED)
    scale = long_side / max(image.shape[:2])
    size = (int(round(image.shape[1] * scale)), int(round(image.shape[0] * scale)))
    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image, cv2.resize(label, size, interpolation=cv2.INTER_NEAREST)


def fractal_noise(shape: tuple[int, int], rng: np.random.Generator, finest: int = 3) -> np.ndarray:
    """Multi-octave value noise in [0, 1]: leaf clumps, shadows between them, twigs."""
    h, w = shape
    total = np.zeros(shape, np.float32)
    weight_sum = 0.0
    cell = finest
    while cell < max(h, w):
        grid = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
        total += cell**0.5 * cv2.resize(grid, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[:h, :w]
        weight_sum += cell**0.5
        cell *= 2
    total /= weight_sum
    return (total - total.min()) / max(float(np.ptp(total)), 1e-6)


def paste_canopy(image: np.ndarray, label: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Cover part of a view with a tree-like textured blob, labelled background.

    The rendered sites have no trees, but real surveys do, and a canopy's mix of bright leaves and
    dark gaps is what a network trained on bare ground mistakes for pipes and girders. A canopy
    over debris hides it, so the pixels it covers become background.
    """
    h, w = label.shape
    blob = cv2.GaussianBlur(fractal_noise((h, w), rng, finest=16), (0, 0), 4)
    mask = blob > np.quantile(blob, rng.uniform(0.35, 0.9))
    texture = fractal_noise((h, w), rng, finest=int(rng.integers(2, 5)))
    hue = rng.uniform(60, 140)  # yellow-green to blue-green, in OpenCV's 0-360 float HSV
    hsv = np.stack([np.full((h, w), hue, np.float32) + 20 * (texture - 0.5),
                    np.clip(rng.uniform(0.3, 0.8) + 0.2 * (texture - 0.5), 0, 1),
                    np.clip(rng.uniform(0.15, 0.45) + rng.uniform(0.3, 0.7) * (texture - 0.5), 0, 1)], -1)  # fmt: skip
    canopy = (cv2.cvtColor(hsv.astype(np.float32), cv2.COLOR_HSV2RGB) * 255).astype(np.uint8)
    image = np.where(mask[..., None], canopy, image)
    return image, np.where(mask, 0, label).astype(label.dtype)


def augment(
    image: np.ndarray, label: np.ndarray, crop: int, rng: np.random.Generator, canopy_share: float = 0.25
) -> tuple[np.ndarray, np.ndarray]:
    """One randomised view of a training pair: geometry, then photometry (never the labels' values)."""
    # The window is cut at the source scale and only it is resized: resizing whole images cost
    # more than the network's step on two cores.
    scale = float(np.exp(rng.uniform(np.log(0.6), np.log(1.6))))
    h, w = image.shape[:2]
    window = min(int(round(crop / scale)), h, w)
    # Windows centred on debris most of the time: debris is a few per cent of the pixels.
    debris = np.argwhere(label > 0)
    if len(debris) and rng.random() < 0.6:
        cy, cx = debris[rng.integers(len(debris))]
        jitter = window // 4
        y0 = int(np.clip(cy - window // 2 + rng.integers(-jitter, jitter + 1), 0, h - window))
        x0 = int(np.clip(cx - window // 2 + rng.integers(-jitter, jitter + 1), 0, w - window))
    else:
        y0 = int(rng.integers(0, h - window + 1))
        x0 = int(rng.integers(0, w - window + 1))
    image = cv2.resize(image[y0 : y0 + window, x0 : x0 + window], (crop, crop), interpolation=cv2.INTER_LINEAR)
    label = cv2.resize(label[y0 : y0 + window, x0 : x0 + window], (crop, crop), interpolation=cv2.INTER_NEAREST)
    if rng.random() < canopy_share:
        image, label = paste_canopy(image, label, rng)
    turns = int(rng.integers(4))
    image, label = np.rot90(image, turns), np.rot90(label, turns)
    if rng.random() < 0.5:
        image, label = image[:, ::-1], label[:, ::-1]
    x = image.astype(np.float32) / 255.0
    hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-18, 18)) % 360
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.6, 1.4), 0, 1)
    x = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    x = x * rng.uniform(0.6, 1.4) + rng.uniform(-0.12, 0.12)  # exposure and offset
    x = np.clip(x, 0, 1) ** rng.uniform(0.7, 1.4)  # gamma
    x = x * rng.uniform(0.85, 1.15, size=3)  # white balance
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.8))
    if rng.random() < 0.5:
        x = x + rng.normal(0, rng.uniform(0.005, 0.04), size=x.shape)
    x = np.clip(x, 0, 1)
    if rng.random() < 0.5:
        quality = [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(35, 95))]
        _, data = cv2.imencode(".jpg", (x * 255).astype(np.uint8), quality)
        x = cv2.imdecode(data, cv2.IMREAD_UNCHANGED).astype(np.float32) / 255.0
    return np.ascontiguousarray(x, dtype=np.float32), np.ascontiguousarray(label)


def to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    """NCHW in channels-last memory, which oneDNN's CPU convolutions run about 20 % faster."""
    batch = (np.stack(images).astype(np.float32) - MEAN) / STD
    return torch.from_numpy(np.ascontiguousarray(batch, dtype=np.float32)).permute(0, 3, 1, 2)


def dice_loss(logits: torch.Tensor, target: torch.Tensor, debris_ids: list[int]) -> torch.Tensor:
    """Soft Dice over the debris classes: IoU is what is judged, and thin pipes are a tiny share of the pixels."""
    probs = logits.softmax(1)
    losses = []
    for index in debris_ids:
        p = probs[:, index]
        t = (target == index).to(p.dtype)
        losses.append(1 - (2 * (p * t).sum() + 1) / (p.sum() + t.sum() + 1))
    return torch.stack(losses).mean()


def evaluate(
    model: SegNet, pairs: list[tuple[Path, Path]], long_side: int, class_ids: list[int], device: str = "cpu"
) -> dict[int, float]:
    """IoU per class over all validation pixels, at the size the model will run at."""
    modes = [(module, module.training) for module in model.modules()]  # frozen batch norms stay frozen after
    model.eval()
    predicted, truth = [], []
    with torch.no_grad():
        for pair in pairs:
            image, label = load_pair(pair, long_side)
            h, w = image.shape[:2]
            ph, pw = (-h) % STRIDE, (-w) % STRIDE
            padded = np.pad(image, ((0, ph), (0, pw), (0, 0)), mode="reflect").astype(np.float32) / 255
            logits = model(to_tensor([padded]).to(device))[0, :, :h, :w]
            predicted.append(np.asarray(class_ids, np.uint8)[logits.argmax(0).cpu().numpy()])
            truth.append(label)
    for module, training in modes:
        module.training = training
    return iou_per_class(np.concatenate([p.ravel() for p in predicted]), np.concatenate([t.ravel() for t in truth]),
                         class_ids)  # fmt: skip


def debris_miou(ious: dict[int, float], class_ids: list[int]) -> float:
    """Mean IoU over the debris classes present in the held-out images (0 when none is)."""
    debris = [ious[i] for i in class_ids if i != 0 and not math.isnan(ious[i])]
    return float(np.mean(debris)) if debris else 0.0


def save_atomic(obj: object, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def train(args: argparse.Namespace) -> None:
    classes = load_classes()
    class_ids = [c.id for c in classes.classes]
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    torch.set_num_threads(os.cpu_count() or 1)
    train_pairs = site_pairs(args.train)
    val_pairs = site_pairs(args.val)
    overlap = {p[0].resolve().parent.parent for p in train_pairs} & {p[0].resolve().parent.parent for p in val_pairs}
    if overlap:
        raise SystemExit(f"validation sites are also training sites: {sorted(map(str, overlap))}")
    print(f"{len(train_pairs)} training images, {len(val_pairs)} held-out images")
    cache = [load_pair(p, args.long_side) for p in train_pairs]
    pixel_counts = np.bincount(np.concatenate([lab.ravel() for _, lab in cache]), minlength=len(class_ids))
    # Inverse square-root frequency: rare debris classes count without swamping the background.
    weights = 1.0 / np.sqrt(np.maximum(pixel_counts / pixel_counts.sum(), 1e-4))
    weights = torch.tensor(weights / weights.mean(), dtype=torch.float32).to(args.device)

    model = SegNet(len(class_ids))
    if args.init:
        load_folded_onnx(model, str(args.init))
        freeze_batch_norm(model)
        print(f"starting from {args.init} (batch norms frozen)")
    model = model.to(args.device, memory_format=torch.channels_last)
    debris_indices = [k for k, i in enumerate(class_ids) if i != 0]
    monitor_pairs = val_pairs[:: max(1, args.val_stride)]
    optimiser = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    args.out.mkdir(parents=True, exist_ok=True)
    last, best_path, log_path = args.out / "last.pt", args.out / "best.pt", args.out / "log.csv"
    start_epoch, best, spent = 0, -1.0, 0.0
    if args.resume and last.is_file():
        state = torch.load(last, weights_only=False, map_location=args.device)
        model.load_state_dict(state["model"])
        optimiser.load_state_dict(state["optimiser"])
        start_epoch, best, spent = state["epoch"] + 1, state["best"], state["seconds"]
        rng = np.random.default_rng(args.seed + start_epoch)
        print(f"resumed after epoch {state['epoch']} ({spent / 60:.1f} min so far)")
    budget = args.minutes * 60
    total_steps = max(1, args.epochs * args.steps)
    for epoch in range(start_epoch, args.epochs):
        if spent >= budget:
            print(f"time budget of {args.minutes} min spent")
            break
        began = time.perf_counter()
        losses = []
        for step in range(args.steps):
            done = epoch * args.steps + step
            # The cosine follows whichever runs out first, steps or minutes, so a time-capped run still anneals.
            progress = min(1.0, max(done / total_steps, (spent + time.perf_counter() - began) / budget))
            lr = args.lr * 0.5 * (1 + math.cos(math.pi * progress)) * min(1.0, (done + 1) / 200)
            for group in optimiser.param_groups:
                group["lr"] = lr
            picks = rng.integers(0, len(cache), size=args.batch)
            views = [augment(*cache[i], args.crop, rng, args.canopy) for i in picks]
            x = to_tensor([v[0] for v in views]).to(args.device)
            y = torch.from_numpy(np.stack([v[1] for v in views]).astype(np.int64)).to(args.device)
            # bfloat16 autocast: on CPUs with AMX (and on GPUs) the convolutions run about 3x faster;
            # the weights, the batch norm statistics and the loss stay in float32.
            with torch.autocast(args.device.split(":")[0], dtype=torch.bfloat16, enabled=args.precision == "bf16"):
                logits = model(x)
            logits = logits.float()
            loss = F.cross_entropy(logits, y, weight=weights) + args.dice * dice_loss(logits, y, debris_indices)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            losses.append(loss.item())
        ious = evaluate(model, monitor_pairs, args.long_side, class_ids, args.device)
        miou = debris_miou(ious, class_ids)
        spent += time.perf_counter() - began
        row = {"epoch": epoch, "loss": float(np.mean(losses)), "lr": lr, "miou_debris": miou, "minutes": spent / 60,
               **{f"iou_{classes[i].name}": ious[i] for i in class_ids}}  # fmt: skip
        new_log = not log_path.is_file() or epoch == 0
        with open(log_path, "w" if new_log else "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(row))
            if new_log:
                writer.writeheader()
            writer.writerow(row)
        print(f"epoch {epoch}: loss {row['loss']:.3f}, debris mIoU {miou:.3f} "
              + " ".join(f"{classes[i].name}={ious[i]:.2f}" for i in class_ids) + f" ({spent / 60:.1f} min)")
        if miou > best:
            best = miou
            save_atomic({"model": model.state_dict(), "epoch": epoch, "miou": miou, "ious": ious,
                         "long_side": args.long_side, "train_sites": [str(s) for s in args.train],
                         "val_sites": [str(s) for s in args.val], "images": len(train_pairs),
                         "init": str(args.init.name) if args.init else None,
                         "minutes": spent / 60}, best_path)  # fmt: skip
        save_atomic({"model": model.state_dict(), "optimiser": optimiser.state_dict(), "epoch": epoch, "best": best,
                     "seconds": spent}, last)  # fmt: skip
    if best_path.is_file() and len(monitor_pairs) < len(val_pairs):
        # Epochs are judged on a subset of the held-out images; the figure kept is over all of them.
        state = torch.load(best_path, weights_only=False, map_location=args.device)
        model.load_state_dict(state["model"])
        ious = evaluate(model, val_pairs, args.long_side, class_ids, args.device)
        state["ious"] = ious
        state["miou"] = best = debris_miou(ious, class_ids)
        save_atomic(state, best_path)
    print(f"best held-out debris mIoU {best:.3f} over {len(val_pairs)} images; checkpoint {best_path}")


def site_names(folders: list[str] | None) -> list[str]:
    """Site folder names (their seeds), not the paths of the machine that trained."""
    return [Path(f).name for f in folders or []]


def export(checkpoint: Path, out: Path) -> None:
    import onnx

    classes = load_classes()
    class_ids = [c.id for c in classes.classes]
    state = torch.load(checkpoint, weights_only=False, map_location="cpu")
    model = SegNet(len(class_ids))
    model.load_state_dict(state["model"])
    model.eval()
    size = int(state.get("long_side", 800))
    dummy = torch.zeros(1, 3, STRIDE * 8, STRIDE * 10)
    buffer = io.BytesIO()
    torch.onnx.export(model, (dummy,), buffer, input_names=["image"], output_names=["logits"], opset_version=17,
                      dynamic_axes={"image": {0: "n", 2: "h", 3: "w"}, "logits": {0: "n", 2: "h", 3: "w"}},
                      dynamo=False)  # fmt: skip
    proto = onnx.load_from_string(buffer.getvalue())
    metadata = {
        "class_ids": class_ids,
        "class_names": [classes[i].name for i in class_ids],
        "mean": MEAN.tolist(),
        "std": STD.tolist(),
        "input_size": size,
        "stride": STRIDE,
        "version": f"debris-twin segnet r18-fpn-unet {time.strftime('%Y-%m-%d')}",
        "architecture": "ResNet-18 encoder (torch.nn), FPN decoder width 96 to stride 4, "
        "two U-Net steps to full resolution (stride-2 stem features, then the image)",
        "training_data": f"{state.get('images')} rendered images of synthetic sites (scripts/make_training_sites.py), "
        f"seeds {site_names(state.get('train_sites'))}",
        "fine_tuned_from": state.get("init"),
        "training_minutes_this_run": state.get("minutes"),
        "held_out": {
            "sites": site_names(state.get("val_sites")),
            "iou": {classes[int(k)].name: v for k, v in state["ious"].items()},
            "miou_debris": state["miou"],
        },
    }
    onnx.helper.set_model_props(proto, {METADATA_KEY: json.dumps(metadata)})
    tmp = out.with_suffix(".tmp")
    onnx.save(proto, tmp)
    os.replace(tmp, out)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB), held-out debris mIoU {state['miou']:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=Path, nargs="+", help="training site folders")
    parser.add_argument("--val", type=Path, nargs="+", help="held-out site folders (other seeds)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="work folder, or the .onnx file with --export")
    parser.add_argument("--export", type=Path, default=None, metavar="CHECKPOINT", help="export a checkpoint to ONNX")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--steps", type=int, default=40, help="steps per epoch")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--crop", type=int, default=256)
    parser.add_argument("--long-side", type=int, default=800, help="image size the network learns and runs at")
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--dice", type=float, default=0.5, help="weight of the Dice term beside cross-entropy")
    parser.add_argument("--canopy", type=float, default=0.25, help="share of crops with a tree-like distractor")
    parser.add_argument("--val-stride", type=int, default=2,
                        help="judge epochs on every n-th held-out image (the best on all)")  # fmt: skip
    parser.add_argument("--minutes", type=float, default=45.0, help="stop after this much training time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--precision", choices=("bf16", "fp32"), default="bf16",
                        help="training arithmetic (evaluation and export are float32)")  # fmt: skip
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--init", type=Path, default=None, metavar="FLOAT_ONNX",
                        help="start from an exported float model of this network (fine-tuning)")  # fmt: skip
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                        help="torch device (default: cuda when there is one)")  # fmt: skip
    args = parser.parse_args()
    if args.export:
        export(args.export, args.out)
    elif not args.train or not args.val:
        parser.error("--train and --val are required for training")
    else:
        train(args)


if __name__ == "__main__":
    main()
