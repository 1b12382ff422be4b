"""Training of trailnet from a Roboflow / YOLO segmentation export (CPU-friendly, seeded).

Images are resized to ``TrainParams.input_size`` (polygons rasterised straight at that size),
augmented as in the paper (rotation, shear, salt-and-pepper noise; optional flip,
brightness/contrast and hue/saturation jitter), and fitted with cross-entropy (ignore_index =
255, optional class weights, an optional Lovasz-softmax term), AdamW and a one-cycle or warm-up
+ cosine schedule stepped per batch. A resumable training state is written atomically after
every epoch; the final model checkpoint (plain dict, ``torch.load(weights_only=True)``-loadable)
is written atomically at the end and evaluated at the images' native size on the val and test
splits.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from trailmap.classes import CLASS_NAMES, NUM_CLASSES, UNKNOWN
from trailmap.errors import ConfigError, InputError
from trailmap.perception.dataset import (
    DatasetSpec,
    SegDataset,
    optional_split,
    read_data_yaml,
    read_rgb,
)
from trailmap.perception.metrics import (
    SegMetrics,
    confusion_matrix,
    evaluate_segmenter,
    metrics_from_confusion,
)
from trailmap.perception.params import TrainParams
from trailmap.perception.segmenter import TrailnetSegmenter, resize_to_input
from trailmap.perception.trailnet import (
    ARCHITECTURE,
    DEFAULT_MEAN,
    DEFAULT_STD,
    atomic_torch_save,
    build_model,
    count_parameters,
    make_checkpoint,
    save_checkpoint,
)

STATE_FORMAT = "trailmap.train-state"
STATE_VERSION = 1
# params that may differ between a run and its resumption
_RUNTIME_FIELDS = {"resume", "state_path", "num_threads", "device", "eval_every", "val_split",
                   "test_split"}


@dataclass(frozen=True)
class TrainProgress:
    """Progress event of :func:`train_segmenter`, by ``phase``:

    - "load": an image read (training images, then validation ones); ``step`` of ``steps``
      counts from 1; ``epoch`` is 0 (no epoch started yet);
    - "train": after each batch; ``step`` = batch 1..``steps`` of the epoch, ``loss`` the
      epoch's running mean, ``lr`` the current learning rate;
    - "val": after a validation (every ``eval_every`` epochs and after the last); ``loss`` the
      validation loss, ``metrics`` at the input size;
    - "epoch": the epoch is done and the state saved; ``loss`` its mean training loss, ``lr``
      the last; no ``metrics`` (they come with "val");
    - "eval": the final native-size evaluation of the val, then the test split, with its
      ``metrics``; ``epoch`` = ``epochs``, ``step`` = ``steps`` = 0;
    - "done": last, as "eval" without metrics.

    In "train", "val" and "epoch" events ``epoch`` counts from 1: it is k = 1..``epochs``
    during and at the end of the k-th epoch (a resumed run starts at the first epoch not yet
    done), so ``(epoch - 1) * steps + step`` of ``epochs * steps`` batches are done.
    """

    phase: str
    epoch: int
    epochs: int
    step: int
    steps: int
    loss: float | None = None
    lr: float | None = None
    metrics: SegMetrics | None = None


@dataclass(frozen=True)
class EpochRecord:
    """One finished epoch: mean training loss, last lr, validation loss / mIoU / accuracy."""

    epoch: int
    train_loss: float
    lr: float
    seconds: float
    val_loss: float | None = None
    val_miou: float | None = None
    val_pixel_accuracy: float | None = None


@dataclass(frozen=True)
class TrainReport:
    """Outcome of :func:`train_segmenter`; ``valid``/``test`` at native image size (after the
    class offsets, which were fitted on the val split: its figures are optimistic)."""

    model_path: Path
    state_path: Path
    start_epoch: int
    epochs: int
    history: tuple[EpochRecord, ...]
    valid: SegMetrics | None
    test: SegMetrics | None
    num_params: int
    export_names: tuple[str, ...]
    class_lut: tuple[int, ...]
    unmatched: tuple[str, ...]
    num_train: int
    num_val: int
    seconds: float
    class_bias: dict[str, Any] | None = None  # the fitted logit offsets, see fit_class_bias


ProgressFn = Callable[[TrainProgress], None]


# ---------------------------------------------------------------------------------- augmentation


def affine_matrix(width: int, height: int, angle_deg: float, shear_x_deg: float,
                  shear_y_deg: float) -> np.ndarray:
    """2x3 matrix: rotation by ``angle_deg`` and shear about the image centre (pixels)."""
    c = np.array([[1, 0, (width - 1) / 2], [0, 1, (height - 1) / 2], [0, 0, 1]], np.float64)
    ci = np.array([[1, 0, -(width - 1) / 2], [0, 1, -(height - 1) / 2], [0, 0, 1]], np.float64)
    a = math.radians(angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    sh = np.array([[1, math.tan(math.radians(shear_x_deg)), 0],
                   [math.tan(math.radians(shear_y_deg)), 1, 0], [0, 0, 1]])
    return (c @ rot @ sh @ ci)[:2]


def augment(rgb: np.ndarray, labels: np.ndarray, rng: np.random.Generator, p: TrainParams
            ) -> tuple[np.ndarray, np.ndarray]:
    """Random flip, rotation (+-rotation_deg), shear (+-shear_deg), hue / saturation,
    brightness/contrast, and salt-and-pepper noise on a uniform 0..noise_fraction share of the
    pixels.

    Areas rotated in from outside are black in the image and 255 (ignored) in the labels.
    """
    h, w = labels.shape
    if p.hflip and rng.random() < 0.5:
        rgb, labels = rgb[:, ::-1], labels[:, ::-1]
    angle = rng.uniform(-p.rotation_deg, p.rotation_deg) if p.rotation_deg else 0.0
    shx, shy = (rng.uniform(-p.shear_deg, p.shear_deg, 2) if p.shear_deg else (0.0, 0.0))
    if angle or shx or shy:
        m = affine_matrix(w, h, angle, shx, shy)
        rgb = cv2.warpAffine(np.ascontiguousarray(rgb), m, (w, h), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        labels = cv2.warpAffine(np.ascontiguousarray(labels), m, (w, h),
                                flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=UNKNOWN)
    if p.hue or p.saturation:
        hsv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2HSV)  # H in 0..179
        shift = round(rng.uniform(-p.hue, p.hue) * 180)
        gain = 1.0 + rng.uniform(-p.saturation, p.saturation)
        hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
        hsv[..., 1] = np.clip(hsv[..., 1] * gain, 0, 255).astype(np.uint8)
        rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if p.brightness or p.contrast:
        c = 1.0 + rng.uniform(-p.contrast, p.contrast)
        b = 255.0 * rng.uniform(-p.brightness, p.brightness)
        f = rgb.astype(np.float32)
        mean = f.mean()
        rgb = np.clip((f - mean) * c + mean + b, 0, 255).astype(np.uint8)
    else:
        rgb = np.array(rgb, copy=True)
    if p.noise_fraction > 0:
        n = round(rng.uniform(0, p.noise_fraction) * h * w)
        if n:
            flat = rgb.reshape(-1, 3)
            idx = rng.choice(h * w, size=n, replace=False)
            flat[idx] = np.where(rng.random(n) < 0.5, 0, 255).astype(np.uint8)[:, None]
    return np.ascontiguousarray(rgb), np.ascontiguousarray(labels)


# ------------------------------------------------------------------------------------- data prep


def _load_resized(ds: SegDataset, size: tuple[int, int], report: Callable[[int], None] | None
                  = None) -> tuple[np.ndarray, np.ndarray]:
    """All images resized to ``size`` (w, h) as (N, h, w, 3) uint8 and labels (N, h, w).

    Kept in memory: about 0.35 MB per image at 384 x 224.
    """
    w, h = size
    imgs = np.empty((len(ds), h, w, 3), np.uint8)
    labs = np.empty((len(ds), h, w), np.uint8)
    for i in range(len(ds)):
        imgs[i] = resize_to_input(read_rgb(ds.images[i]), size)
        labs[i] = ds.labels_for(i, w, h)  # polygons rasterised straight at the input size
        if report is not None:
            report(i + 1)
    return imgs, labs


def _to_tensor(imgs: np.ndarray) -> torch.Tensor:
    mean = torch.tensor(DEFAULT_MEAN).view(1, 3, 1, 1) * 255.0
    std = torch.tensor(DEFAULT_STD).view(1, 3, 1, 1) * 255.0
    x = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).float()
    return (x - mean) / std


def lovasz_softmax(logits: torch.Tensor, labels: torch.Tensor, ignore: int = UNKNOWN
                   ) -> torch.Tensor:
    """Lovasz-softmax loss (Berman, Rannen Triki, Blaschko 2018): for each class present in
    ``labels`` (B, H, W), the Lovasz extension of its Jaccard loss over the sorted errors of
    the softmax of ``logits`` (B, C, H, W); the mean over those classes. Pixels ``ignore``
    are left out."""
    probs = logits.softmax(1).permute(0, 2, 3, 1).reshape(-1, logits.shape[1])
    lab = labels.reshape(-1)
    keep = lab != ignore
    probs, lab = probs[keep], lab[keep]
    losses = []
    for c in torch.unique(lab):
        fg = (lab == c).to(probs.dtype)
        errors = (fg - probs[:, c]).abs()
        errors, order = torch.sort(errors, descending=True)
        fg = fg[order]
        gts = fg.sum()
        inter = gts - fg.cumsum(0)
        union = gts + (1.0 - fg).cumsum(0)
        jaccard = 1.0 - inter / union
        grad = torch.cat((jaccard[:1], jaccard[1:] - jaccard[:-1]))
        losses.append(torch.dot(errors, grad))
    return torch.stack(losses).mean() if losses else logits.sum() * 0.0


def _class_weights(p: TrainParams, labels: np.ndarray) -> torch.Tensor | None:
    if isinstance(p.class_weights, list):
        return torch.tensor(p.class_weights, dtype=torch.float32)
    if p.class_weights == "none":
        return None
    counts = np.bincount(labels.ravel(), minlength=256)[:NUM_CLASSES].astype(np.float64)
    present = counts > 0
    freq = counts / max(counts.sum(), 1.0)
    w = np.ones(NUM_CLASSES)
    power = 0.5 if p.class_weights == "inverse_sqrt" else 1.0
    w[present] = freq[present] ** -power
    w[present] /= w[present].mean()
    w = np.clip(w, 0.05, 20.0)
    return torch.tensor(w, dtype=torch.float32)


def _param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay = [q for q in model.parameters() if q.ndim >= 2]
    other = [q for q in model.parameters() if q.ndim < 2]
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": other, "weight_decay": 0.0}]


def _scheduler(opt: torch.optim.Optimizer, p: TrainParams, total_steps: int):
    if p.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=p.lr, total_steps=max(total_steps, 1), pct_start=p.warmup_fraction
        )
    warm = max(1, round(p.warmup_fraction * total_steps))

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        t = (step - warm) / max(total_steps - warm, 1)
        return 0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))

    return torch.optim.lr_scheduler.LambdaLR(opt, factor)


def _params_dict(p: TrainParams) -> dict[str, Any]:
    return p.model_dump(mode="json")


def default_state_path(out_path: Path) -> Path:
    """Where the resumable training state of ``out_path`` lives by default."""
    return out_path.with_name(out_path.name + ".state.pt")


def recalibrate_batchnorm(model: torch.nn.Module, imgs: np.ndarray, batch: int,
                          device: torch.device, seed: int = 0, max_images: int = 512) -> None:
    """Re-estimate BatchNorm running statistics for the current weights ("precise BN").

    Running averages collected during training lag behind the changing weights, which can wreck
    eval-mode predictions on small data; this recomputes them as exact averages over (a seeded
    subset of) the un-augmented training images. Gradients and weights are untouched.
    """
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not bns or len(imgs) == 0:
        return
    order = np.random.default_rng([seed, 7_777]).permutation(len(imgs))[:max_images]
    order.sort()
    was_training = model.training
    model.eval()
    momenta = []
    for bn in bns:
        momenta.append(bn.momentum)
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average
        bn.train()
    with torch.no_grad():
        for s in range(0, len(order), batch):
            model(_to_tensor(imgs[order[s:s + batch]]).to(device))
    for bn, mom in zip(bns, momenta, strict=True):
        bn.momentum = mom
    model.train(was_training)


def _evaluate_resized(model: torch.nn.Module, imgs: np.ndarray, labs: np.ndarray,
                      batch: int, device: torch.device) -> tuple[float, SegMetrics]:
    """Mean (unweighted) cross-entropy and metrics at the training input size."""
    model.eval()
    total = np.zeros((NUM_CLASSES, NUM_CLASSES + 1), np.int64)
    loss_sum, n_pix = 0.0, 0
    with torch.inference_mode():
        for s in range(0, len(imgs), batch):
            x = _to_tensor(imgs[s:s + batch]).to(device)
            y = torch.from_numpy(labs[s:s + batch].astype(np.int64)).to(device)
            logits = model(x)
            loss_sum += float(F.cross_entropy(logits, y, ignore_index=UNKNOWN, reduction="sum"))
            n_pix += int((y != UNKNOWN).sum())
            total += confusion_matrix(labs[s:s + batch], logits.argmax(1).cpu().numpy())
    return (loss_sum / n_pix if n_pix else float("nan")), metrics_from_confusion(total)


def _labelled_logits(model: torch.nn.Module, imgs: np.ndarray, labs: np.ndarray, batch: int,
                     device: torch.device, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(C, P) float32 logits and (P,) labels of the labelled pixels of every ``stride``-th
    row and column of the images (at the training input size)."""
    model.eval()
    logits, labels = [], []
    with torch.inference_mode():
        for s in range(0, len(imgs), batch):
            out = model(_to_tensor(imgs[s:s + batch]).to(device))[:, :, ::stride, ::stride]
            lab = labs[s:s + batch, ::stride, ::stride]
            keep = lab != UNKNOWN
            logits.append(out.permute(1, 0, 2, 3).cpu().numpy()[:, keep])
            labels.append(lab[keep])
    return np.concatenate(logits, axis=1), np.concatenate(labels)


def fit_class_bias(logits: np.ndarray, labels: np.ndarray, rounds: int = 3,
                   steps: tuple[float, ...] = (-1.5, -1.0, -0.6, -0.3, -0.15,
                                               0.15, 0.3, 0.6, 1.0, 1.5)
                   ) -> tuple[np.ndarray, float, float]:
    """Per-class offsets b of the logits that maximise the mIoU of argmax(logits + b).

    Class weights in the loss move the decision boundary towards the up-weighted rare classes
    (a weighted loss fits scores of w_c·p_c); the offsets undo that shift as far as it costs
    IoU. Coordinate ascent over ``steps`` per class, ``rounds`` times; b is centred (softmax
    does not change with a common offset). ``logits`` (C, P), ``labels`` (P,) in 0..C-1.
    Returns (b, mIoU before, mIoU after).
    """
    c = logits.shape[0]
    lab = labels.astype(np.int64) * c

    def miou(b: np.ndarray) -> float:
        pred = np.argmax(logits + b[:, None].astype(logits.dtype), axis=0)
        conf = np.bincount(lab + pred, minlength=c * c).reshape(c, c)
        return metrics_from_confusion(conf).miou

    b = np.zeros(c, np.float64)
    start = best = miou(b)
    for _ in range(rounds):
        improved = False
        for k in range(c):
            for d in steps:
                t = b.copy()
                t[k] += d
                v = miou(t)
                if v > best + 1e-6:
                    best, b, improved = v, t, True
        if not improved:
            break
    return (b - b.mean()).astype(np.float32), start, best


def _load_state(state_path: Path, p: TrainParams) -> dict[str, Any]:
    try:
        state = torch.load(state_path, map_location="cpu", weights_only=True)
    except Exception as exc:
        first = str(exc).strip().splitlines()[0][:100] if str(exc).strip() else ""
        raise InputError(f"{state_path}: unreadable training state ({first}); delete it to "
                         f"start over, or train without resume") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(f"{state_path}: not a trailmap training state; delete it to start over")
    saved = {k: v for k, v in state.get("params", {}).items() if k not in _RUNTIME_FIELDS}
    now = {k: v for k, v in _params_dict(p).items() if k not in _RUNTIME_FIELDS}
    diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
    if diff:
        raise InputError(
            f"{state_path}: saved with different training settings ({', '.join(diff)}); "
            f"resume with the same settings, or delete the state file to start over"
        )
    return state


def train_segmenter(dataset_dir: str | Path, out_path: str | Path,
                    params: TrainParams | None = None, progress: ProgressFn | None = None
                    ) -> TrainReport:
    """Train trailnet on the export at ``dataset_dir``; write the model to ``out_path``.

    With ``params.resume`` the run continues from the training state (``params.state_path``,
    default ``<out_path>.state.pt``) when it exists; otherwise it starts at epoch 0.
    """
    p = params or TrainParams()
    t_start = time.perf_counter()
    out_path = Path(out_path)
    state_path = Path(p.state_path) if p.state_path else default_state_path(out_path)
    if p.num_threads:
        torch.set_num_threads(p.num_threads)
    device = torch.device(p.device)
    spec: DatasetSpec = read_data_yaml(dataset_dir, p.class_map)
    train_ds = SegDataset.from_export(dataset_dir, p.train_split, spec=spec)
    val_ds = optional_split(dataset_dir, spec, p.val_split)
    test_ds = optional_split(dataset_dir, spec, p.test_split)

    n_load = len(train_ds) + (len(val_ds) if val_ds is not None else 0)

    def loaded(offset: int) -> Callable[[int], None] | None:
        if progress is None:
            return None
        return lambda i: progress(TrainProgress("load", 0, p.epochs, offset + i, n_load))

    imgs, labs = _load_resized(train_ds, p.input_size, loaded(0))
    if not np.any(labs != UNKNOWN):
        raise InputError(
            f"{spec.yaml_path}: the '{p.train_split}' split has no labelled pixels of trailmap "
            f"classes (export classes: {', '.join(spec.names)}); check class_map"
        )
    val = (_load_resized(val_ds, p.input_size, loaded(len(train_ds))) if val_ds is not None
           else None)
    weight = _class_weights(p, labs)

    torch.manual_seed(p.seed)
    try:
        model = build_model(ARCHITECTURE, dict(p.hparams)).to(device)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"train.hparams: {exc}; see trailnet.DEFAULT_HPARAMS") from None
    opt = torch.optim.AdamW(_param_groups(model, p.weight_decay), lr=p.lr)
    n = len(imgs)
    n_batches = max(1, math.ceil(n / p.batch_size))
    total_steps = p.epochs * n_batches
    sched = _scheduler(opt, p, total_steps)
    history: list[EpochRecord] = []
    start_epoch = 0
    if p.resume and state_path.is_file():
        state = _load_state(state_path, p)
        if int(state.get("num_train", n)) != n:
            raise InputError(
                f"{state_path}: saved for {state.get('num_train')} training images, the dataset "
                f"now has {n}; delete the state file to start over"
            )
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        history = [EpochRecord(**h) for h in state.get("history", [])]
        start_epoch = int(state["epoch"])
    w_dev = weight.to(device) if weight is not None else None

    for epoch in range(start_epoch, p.epochs):
        t0 = time.perf_counter()
        model.train()
        torch.manual_seed(p.seed * 100_003 + epoch)  # dropout stream, reproducible on resume
        order = np.random.default_rng([p.seed, epoch]).permutation(n)
        loss_sum, n_steps = 0.0, 0
        for b, idx in enumerate(np.array_split(order, n_batches)):
            xs, ys = [], []
            for i in idx:
                rng = np.random.default_rng([p.seed, epoch, int(i)])
                a, lab = augment(imgs[i], labs[i], rng, p)
                xs.append(a)
                ys.append(lab)
            x = _to_tensor(np.stack(xs)).to(device)
            y = torch.from_numpy(np.stack(ys).astype(np.int64)).to(device)
            logits = model(x)
            if bool((y != UNKNOWN).any()):
                loss = F.cross_entropy(logits, y, weight=w_dev, ignore_index=UNKNOWN)
                if p.lovasz_weight:
                    loss = loss + p.lovasz_weight * lovasz_softmax(logits[:, :, ::2, ::2],
                                                                   y[:, ::2, ::2])
            else:
                loss = logits.sum() * 0.0
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_sum += float(loss.detach())
            n_steps += 1
            if progress is not None:
                progress(TrainProgress("train", epoch + 1, p.epochs, b + 1, n_batches,
                                       loss_sum / n_steps, float(opt.param_groups[0]["lr"])))
        val_loss = val_miou = val_acc = None
        if val is not None and ((epoch + 1) % p.eval_every == 0 or epoch + 1 == p.epochs):
            recalibrate_batchnorm(model, imgs, p.batch_size, device, p.seed)
            vl, vm = _evaluate_resized(model, val[0], val[1], p.batch_size, device)
            val_loss, val_miou, val_acc = vl, vm.miou, vm.pixel_accuracy
            if progress is not None:
                progress(TrainProgress("val", epoch + 1, p.epochs, n_batches, n_batches,
                                       vl, float(opt.param_groups[0]["lr"]), vm))
        history.append(EpochRecord(epoch + 1, loss_sum / max(n_steps, 1),
                                   float(opt.param_groups[0]["lr"]), time.perf_counter() - t0,
                                   val_loss, val_miou, val_acc))
        atomic_torch_save({
            "format": STATE_FORMAT,
            "format_version": STATE_VERSION,
            "epoch": epoch + 1,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "history": [asdict(h) for h in history],
            "params": _params_dict(p),
            "num_train": int(n),
        }, state_path)
        if progress is not None:
            progress(TrainProgress("epoch", epoch + 1, p.epochs, n_batches, n_batches,
                                   history[-1].train_loss, history[-1].lr))

    if val is None or start_epoch == p.epochs:  # else done with the last validation
        recalibrate_batchnorm(model, imgs, p.batch_size, device, p.seed)
    model.eval()
    class_bias = None
    if p.class_bias and val is not None:  # folded into the classifier: nothing new at run time
        logits, labels = _labelled_logits(model, val[0], val[1], p.batch_size, device)
        bias, before, after = fit_class_bias(logits, labels)
        del logits, labels
        with torch.no_grad():
            model.classifier.bias += torch.from_numpy(bias).to(device)
        class_bias = {"split": p.val_split, "offsets": [float(v) for v in bias],
                      "val_miou_before": before, "val_miou_after": after}
    metadata = {
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "torch": torch.__version__,
        "dataset": str(spec.yaml_path),
        "export_names": list(spec.names),
        "class_lut": [int(v) for v in spec.class_lut],
        "num_train": int(n),
        "num_val": len(val_ds) if val_ds is not None else 0,
        "epochs": p.epochs,
        "params": _params_dict(p),
        "history": [asdict(h) for h in history],
        "class_bias": class_bias,
    }
    ckpt = make_checkpoint(model, dict(p.hparams), input_size=p.input_size,
                           class_names=CLASS_NAMES, channel_order="RGB", mean=DEFAULT_MEAN,
                           std=DEFAULT_STD, metadata=metadata)
    save_checkpoint(ckpt, out_path)

    seg = TrailnetSegmenter(out_path, device=p.device)
    valid_m = test_m = None
    if val_ds is not None:
        valid_m = evaluate_segmenter(seg, val_ds)
        if progress is not None:
            progress(TrainProgress("eval", p.epochs, p.epochs, 0, 0, metrics=valid_m))
    if test_ds is not None:
        test_m = evaluate_segmenter(seg, test_ds)
        if progress is not None:
            progress(TrainProgress("eval", p.epochs, p.epochs, 0, 0, metrics=test_m))
    if progress is not None:
        progress(TrainProgress("done", p.epochs, p.epochs, 0, 0))
    return TrainReport(
        model_path=out_path,
        state_path=state_path,
        start_epoch=start_epoch,
        epochs=p.epochs,
        history=tuple(history),
        valid=valid_m,
        test=test_m,
        num_params=count_parameters(model),
        export_names=spec.names,
        class_lut=tuple(int(v) for v in spec.class_lut),
        unmatched=spec.unmatched,
        num_train=int(n),
        num_val=len(val_ds) if val_ds is not None else 0,
        seconds=time.perf_counter() - t_start,
        class_bias=class_bias,
    )
