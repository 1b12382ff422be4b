"""Segmentation metrics: confusion matrix, per-class IoU, mIoU, pixel accuracy.

Conventions: ground-truth pixels labelled 255 (unknown) are ignored. A prediction of 255 (the
segmenter abstained, e.g. below ``min_confidence``) on a labelled pixel counts as a miss for
that class (a false negative) and as no class's false positive; the confusion matrix keeps
those in an extra last column. Rows = ground truth, columns = prediction.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from trailmap.classes import CLASS_NAMES, NUM_CLASSES

if TYPE_CHECKING:
    from rich.table import Table

    from trailmap.perception.segmenter import Segmenter

# A class with fewer ground-truth pixels than this share of the labelled ones is "scarce": its
# IoU rests on a few objects (or, with none, counts only false positives), so it says little
# about the model; tables flag it and give the mIoU over the other classes beside the full one.
SCARCE_SHARE = 5e-4


def confusion_matrix(
    labels: np.ndarray, pred: np.ndarray, num_classes: int = NUM_CLASSES
) -> np.ndarray:
    """(C, C + 1) int64 counts: [true class, predicted class]; last column = predicted unknown.

    Ground-truth pixels outside 0..C-1 (255 unknown) are ignored; predictions outside 0..C-1
    count in the last column.
    """
    labels = np.asarray(labels).ravel()
    pred = np.asarray(pred).ravel()
    if labels.shape != pred.shape:
        raise ValueError(f"label and prediction sizes differ: {labels.size} vs {pred.size}")
    gt = labels.astype(np.int64)
    pr = pred.astype(np.int64)
    valid = (gt >= 0) & (gt < num_classes)
    gt, pr = gt[valid], pr[valid]
    pr = np.where((pr >= 0) & (pr < num_classes), pr, num_classes)
    counts = np.bincount(gt * (num_classes + 1) + pr, minlength=num_classes * (num_classes + 1))
    return counts.reshape(num_classes, num_classes + 1)


@dataclass(frozen=True)
class SegMetrics:
    """Metrics of one evaluation.

    ``confusion``: (C, C + 1) as :func:`confusion_matrix`; ``iou``: (C,) per class, NaN where
    the class is neither in the ground truth nor predicted; ``miou``: mean IoU over the classes
    present (ground truth or prediction); ``pixel_accuracy``: correct / labelled pixels.
    """

    confusion: np.ndarray
    class_names: tuple[str, ...]
    iou: np.ndarray
    miou: float
    pixel_accuracy: float
    num_pixels: int
    num_images: int = 0

    @property
    def support(self) -> np.ndarray:
        """Labelled ground-truth pixels per class."""
        return self.confusion.sum(axis=1)

    @property
    def scarce(self) -> np.ndarray:
        """(C,) bool: classes with under ``SCARCE_SHARE`` of the labelled pixels (none included)."""
        return self.support < SCARCE_SHARE * max(self.num_pixels, 1)

    @property
    def miou_supported(self) -> float:
        """mIoU over the classes that are not :attr:`scarce` (NaN when all are)."""
        keep = ~self.scarce & ~np.isnan(self.iou)
        return float(self.iou[keep].mean()) if keep.any() else float("nan")

    def as_dict(self) -> dict:
        """Plain-Python summary (JSON-friendly; NaN IoU -> None)."""
        return {
            "miou": self.miou,
            "pixel_accuracy": self.pixel_accuracy,
            "num_pixels": self.num_pixels,
            "num_images": self.num_images,
            "iou": {
                n: (None if np.isnan(v) else float(v))
                for n, v in zip(self.class_names, self.iou, strict=True)
            },
            "support": {n: int(s) for n, s in zip(self.class_names, self.support, strict=True)},
            "scarce": [n for n, f in zip(self.class_names, self.scarce, strict=True) if f],
            "miou_supported": None if np.isnan(self.miou_supported) else self.miou_supported,
        }


def metrics_from_confusion(
    confusion: np.ndarray, class_names: tuple[str, ...] = CLASS_NAMES, num_images: int = 0
) -> SegMetrics:
    """IoU_c = TP / (TP + FP + FN) per class, mIoU over present classes, pixel accuracy."""
    conf = np.asarray(confusion, dtype=np.int64)
    c = conf.shape[0]
    if conf.shape == (c, c):  # a square matrix without the unknown column
        conf = np.concatenate([conf, np.zeros((c, 1), np.int64)], axis=1)
    if conf.shape != (c, c + 1):
        raise ValueError(f"confusion must be (C, C) or (C, C + 1), got {conf.shape}")
    tp = np.diag(conf[:, :c]).astype(np.float64)
    gt = conf.sum(axis=1).astype(np.float64)
    predicted = conf[:, :c].sum(axis=0).astype(np.float64)
    union = gt + predicted - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / union, np.nan)
    present = union > 0
    total = int(gt.sum())
    return SegMetrics(
        confusion=conf,
        class_names=tuple(class_names)[:c],
        iou=iou,
        miou=float(iou[present].mean()) if present.any() else float("nan"),
        pixel_accuracy=float(tp.sum() / total) if total else float("nan"),
        num_pixels=total,
        num_images=num_images,
    )


def evaluate_segmenter(
    segmenter: Segmenter,
    samples: Iterable[tuple[np.ndarray, np.ndarray]],
    num_classes: int = NUM_CLASSES,
    class_names: tuple[str, ...] = CLASS_NAMES,
    progress=None,
) -> SegMetrics:
    """Run ``segmenter.segment(rgb)`` over (rgb (H, W, 3) uint8 RGB, labels (H, W)) pairs.

    The prediction is compared at the label image's size (resized nearest-neighbour if the
    segmenter returns another size). ``progress(n)`` is called after each image with the count.
    """
    import cv2

    total = np.zeros((num_classes, num_classes + 1), dtype=np.int64)
    n = 0
    for rgb, labels in samples:
        pred = segmenter.segment(rgb).labels
        if pred.shape != labels.shape[:2]:
            h, w = labels.shape[:2]
            pred = cv2.resize(pred, (w, h), interpolation=cv2.INTER_NEAREST)
        total += confusion_matrix(labels, pred, num_classes)
        n += 1
        if progress is not None:
            progress(n)
    return metrics_from_confusion(total, class_names, num_images=n)


def evaluate_dataset(
    segmenter: Segmenter,
    dataset_dir,
    split: str = "test",
    class_map: dict[str, str | int] | None = None,
    progress=None,
) -> SegMetrics:
    """Evaluate on one split of a Roboflow / YOLO segmentation export (see ``dataset``), or
    on every split that holds images with ``split="all"``."""
    from trailmap.perception.dataset import SegDataset, optional_split, read_data_yaml

    if split != "all":
        ds = SegDataset.from_export(dataset_dir, split, class_map=class_map)
        return evaluate_segmenter(segmenter, ds, progress=progress)
    spec = read_data_yaml(dataset_dir, class_map)
    parts = [optional_split(dataset_dir, spec, s) for s in ("train", "val", "test")]
    samples = (x for ds in parts if ds is not None for x in ds)
    return evaluate_segmenter(segmenter, samples, progress=progress)


def metrics_table(metrics: SegMetrics, title: str = "segmentation") -> Table:
    """A rich table: per-class IoU and pixel support, then mIoU and pixel accuracy; scarce
    classes (:attr:`SegMetrics.scarce`) are marked and, when there are any, the mIoU over the
    others follows."""
    from rich.table import Table

    table = Table(title=title)
    table.add_column("class")
    table.add_column("IoU %", justify="right")
    table.add_column("pixels", justify="right")
    rows = zip(metrics.class_names, metrics.iou, metrics.support, metrics.scarce, strict=True)
    for name, iou, sup, few in rows:
        table.add_row(f"{name} (scarce)" if few else name,
                      "—" if np.isnan(iou) else f"{100 * iou:.1f}", f"{int(sup):,}",
                      style="dim" if few else None)
    table.add_section()
    table.add_row("mIoU", _percent(metrics.miou), f"{metrics.num_pixels:,}", style="bold")
    if metrics.scarce.any():
        table.add_row("mIoU without scarce", _percent(metrics.miou_supported), "")
    table.add_row("pixel accuracy", _percent(metrics.pixel_accuracy), "", style="bold")
    # unknown predictions on labelled pixels (abstentions)
    abst = int(metrics.confusion[:, -1].sum())
    if abst:
        table.add_row("predicted unknown", f"{100 * abst / max(metrics.num_pixels, 1):.1f}", "")
    if metrics.scarce.any():
        table.caption = (f"scarce: under {100 * SCARCE_SHARE:g} % of the labelled pixels; their "
                         "IoU rests on a few objects (with none, on false positives only): "
                         "evaluate more frames to judge them")
    return table


def _percent(v: float) -> str:
    return "—" if np.isnan(v) else f"{100 * v:.1f}"


__all__ = [
    "SCARCE_SHARE",
    "SegMetrics",
    "confusion_matrix",
    "evaluate_dataset",
    "evaluate_segmenter",
    "metrics_from_confusion",
    "metrics_table",
]


def labelled_frames(log, every: int, overrides: dict[str, str] | None = None):
    """(rgb, labels) of every ``every``-th RGB-D frame of a recording with a labels topic;
    ``log`` is a path or an open :class:`~trailmap.io.LogReader` (left open)."""
    from contextlib import nullcontext

    from trailmap.io import LogReader, iter_rgbd_frames, open_log, roles_for

    with nullcontext(log) if isinstance(log, LogReader) else open_log(log) as reader:
        roles = roles_for(reader, overrides)
        roles.require("labels", "eval-seg needs ground-truth label images")
        for i, frame in enumerate(iter_rgbd_frames(reader, roles)):
            if i % every == 0 and frame.labels is not None:
                yield frame.rgb, frame.labels
