"""One segmenter interface and its backends, chosen by name from ``SegmenterParams``.

Every backend takes (H, W, 3) uint8 images in RGB order and returns a :class:`Segmentation`:
class ids per pixel (trailmap ids, 255 = unknown) and a confidence in 0..1. Backends:
``trailnet`` (this project's network), ``labels`` (the ground-truth label image carried on an
RGBDFrame), and, in modules of their own imported on first use, ``yolo`` (Ultralytics, in the
``make setup-yolo`` environment: :mod:`trailmap.perception.yolo`) and ``onnx`` (a YOLO-seg ONNX
export on onnxruntime: :mod:`trailmap.perception.onnx_backend`). More can be added with
:func:`register_backend`.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from trailmap.classes import NUM_CLASSES, UNKNOWN
from trailmap.errors import InputError
from trailmap.perception.params import SegmenterParams
from trailmap.types import RGBDFrame

if TYPE_CHECKING:
    from trailmap.perception.trailnet import TrailnetCheckpoint


@dataclass(frozen=True)
class Segmentation:
    """Per-pixel result: ``labels`` (H, W) uint8 trailmap ids (255 unknown), ``confidence``
    (H, W) float32 in 0..1 (top class probability; 0 where unknown)."""

    labels: np.ndarray
    confidence: np.ndarray


class Segmenter(ABC):
    """RGB image -> :class:`Segmentation`. Subclasses implement :meth:`segment`."""

    name: str = "segmenter"

    @abstractmethod
    def segment(self, rgb: np.ndarray) -> Segmentation:
        """Segment one (H, W, 3) uint8 RGB image; the result has the image's size."""

    def segment_batch(self, images: Sequence[np.ndarray]) -> list[Segmentation]:
        """Segment several images (default: one at a time)."""
        return [self.segment(im) for im in images]

    def segment_frame(self, frame: RGBDFrame) -> Segmentation:
        """Segment an RGB-D frame's RGB image (the labels backend reads its labels instead)."""
        return self.segment(frame.rgb)

    def fingerprint(self) -> str:
        """A short string identifying this segmenter's output (for stage-cache keys)."""
        return self.name


def file_digest(path: str | os.PathLike, n: int = 16) -> str:
    """The first ``n`` hex digits of the sha256 of a file's bytes (read in 1 MiB chunks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:n]


def resize_to_input(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``rgb`` resized to a network input ``size`` (width, height); as is if already that size.

    INTER_AREA when both sides shrink, else INTER_LINEAR (training and inference alike).
    """
    w, h = size
    if rgb.shape[1] == w and rgb.shape[0] == h:
        return rgb
    interp = cv2.INTER_AREA if rgb.shape[1] > w and rgb.shape[0] > h else cv2.INTER_LINEAR
    return cv2.resize(rgb, (w, h), interpolation=interp)


def check_rgb(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` as an array, checked to be an (H, W, 3) uint8 RGB image (ValueError if not)."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    return rgb


def apply_min_confidence(labels: np.ndarray, conf: np.ndarray, min_confidence: float) -> None:
    """Set ``labels`` (in place) to unknown (255) where ``conf`` is below ``min_confidence``."""
    if min_confidence > 0:
        labels[conf < min_confidence] = UNKNOWN



def labels_from_logits(logits: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (labels uint8 channel index, confidence float32) of (C, h, w) logits upsampled
    bilinearly (half-pixel centres) to ``size`` (width, height).

    labels = the first channel of the largest logit; confidence = the top softmax probability
    1 / sum_c exp(l_c - l_max) (in 1/C..1). One plane at a time: no (C, H, W) float array.
    """
    w, h = size
    planes = [cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR)
              if p.shape != (h, w) else np.array(p, np.float32) for p in logits]
    top = planes[0].copy()
    arg = np.zeros((h, w), np.uint8)
    for c in range(1, len(planes)):
        np.putmask(arg, planes[c] > top, c)  # strictly larger: ties keep the first channel
        np.maximum(top, planes[c], out=top)
    total = np.zeros((h, w), np.float32)
    tmp = np.empty((h, w), np.float32)
    for p in planes:  # OpenCV's exp: no slow path on the tiny results of large negatives
        cv2.subtract(p, top, dst=tmp)
        cv2.exp(tmp, dst=tmp)
        cv2.add(total, tmp, dst=total)
    return arg, np.reciprocal(total, out=total)


class LabelsSegmenter(Segmenter):
    """Ground-truth backend: returns the label image carried on each RGBDFrame.

    For studying fusion and mapping without segmentation error. Confidence is 1 on known
    labels, 0 on unknown; ids outside the eight classes become 255.
    """

    name = "labels"

    def segment(self, rgb: np.ndarray) -> Segmentation:
        raise InputError(
            "the 'labels' segmenter backend reads ground-truth label images from RGB-D frames, "
            "not plain images; use it on a recording with a label topic, or choose 'trailnet'"
        )

    def segment_frame(self, frame: RGBDFrame) -> Segmentation:
        if frame.labels is None:
            raise InputError(
                f"frame at {frame.stamp_ns} ns has no ground-truth label image; the 'labels' "
                f"segmenter backend needs a recording with a label topic (or choose 'trailnet')"
            )
        return self.from_labels(frame.labels)

    @staticmethod
    def from_labels(labels: np.ndarray) -> Segmentation:
        """Segmentation of a ground-truth (H, W) label image."""
        raw = np.asarray(labels)
        if raw.ndim == 3:
            raw = raw[:, :, 0]
        valid = (raw >= 0) & (raw < NUM_CLASSES)
        lab = np.where(valid, raw, UNKNOWN).astype(np.uint8)
        return Segmentation(labels=lab, confidence=valid.astype(np.float32))


class TrailnetSegmenter(Segmenter):
    """The trailnet network from a checkpoint (see :mod:`trailmap.perception.trailnet`).

    The image is resized to the network's input size (``input_size`` or the checkpoint's),
    converted to the checkpoint's channel order and normalisation; logits are upsampled
    bilinearly to the image size; confidence = top softmax probability; pixels below
    ``min_confidence`` become 255.
    """

    name = "trailnet"

    def __init__(self, model: str | Path | TrailnetCheckpoint, device: str = "cpu",
                 min_confidence: float = 0.0, input_size: tuple[int, int] | None = None,
                 num_threads: int | None = None) -> None:
        import torch

        from trailmap.perception.trailnet import (
            TrailnetCheckpoint,
            fold_batchnorm,
            load_checkpoint,
        )

        if num_threads:  # process-wide, as the caller asked: torch's and OpenCV's pools
            torch.set_num_threads(int(num_threads))
            cv2.setNumThreads(int(num_threads))
        self.num_threads = int(num_threads) if num_threads else None
        self.device = torch.device(device)
        ckpt = model if isinstance(model, TrailnetCheckpoint) else load_checkpoint(model, device)
        self.checkpoint = ckpt
        self.model = ckpt.model.to(self.device).eval()
        # what runs: BatchNorm folded into the convolutions, NHWC (channels_last) memory, the
        # layout the prepared images already have and the one oneDNN's depthwise kernels take
        self._net = fold_batchnorm(self.model).to(memory_format=torch.channels_last)
        self.input_size = tuple(input_size) if input_size else ckpt.input_size
        self.min_confidence = float(min_confidence)
        self.bgr = ckpt.channel_order == "BGR"
        # mean / std are given in the checkpoint's channel order, applied after reordering
        mean = np.asarray(ckpt.mean, np.float32) * 255.0
        std = np.asarray(ckpt.std, np.float32) * 255.0
        self._scale = (1.0 / std).astype(np.float32)
        self._offset = (-mean / std).astype(np.float32)
        self._lut_np = np.asarray(ckpt.class_ids, dtype=np.uint8)  # output channel -> id
        self._identity = list(ckpt.class_ids) == list(range(len(ckpt.class_ids)))

    @cached_property
    def _digest(self) -> str:
        return file_digest(self.checkpoint.path)

    def fingerprint(self) -> str:
        """``trailnet:<sha256 of the checkpoint file, 16 hex>:<input WxH>:min<confidence>``."""
        w, ht = self.input_size
        return f"trailnet:{self._digest}:{w}x{ht}:min{self.min_confidence:g}"

    def _prepare(self, rgb: np.ndarray) -> np.ndarray:
        """(h, w, 3) float32 normalised network input in the checkpoint's channel order."""
        rgb = resize_to_input(rgb, self.input_size)
        if self.bgr:
            rgb = rgb[:, :, ::-1]
        x = np.multiply(rgb, self._scale, dtype=np.float32)
        x += self._offset
        return x

    def _logits(self, x: np.ndarray) -> np.ndarray:
        """(n, C, h/4, w/4) float32 logits of a (n, h, w, 3) prepared batch (numpy, CPU)."""
        import torch

        from trailmap.perception.trailnet import quarter_size

        with torch.inference_mode():
            # NHWC memory viewed as NCHW: a channels_last tensor without a copy
            xt = torch.from_numpy(x).to(self.device).permute(0, 3, 1, 2)
            q = quarter_size(int(xt.shape[2]), int(xt.shape[3]))
            logits = self._net(xt, output_size=q)  # the network's own last step is then a copy
            return logits.float().cpu().contiguous().numpy()

    def segment_batch(self, images: Sequence[np.ndarray]) -> list[Segmentation]:
        """Segment images; those of equal size run as one batch.

        The network's 1/4-resolution logits are upsampled bilinearly (half-pixel centres, as
        its own ``F.interpolate(align_corners=False)``) to the image size plane by plane with
        OpenCV; labels = first arg-max over classes, confidence = top softmax probability
        1 / sum_c exp(l_c - l_max), both per pixel at the image size.
        """
        images = [check_rgb(im) for im in images]
        out: list[Segmentation | None] = [None] * len(images)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, im in enumerate(images):
            groups.setdefault(im.shape[:2], []).append(i)
        for (h, w), idx in groups.items():
            prepared = [self._prepare(images[i]) for i in idx]
            x = prepared[0][None] if len(idx) == 1 else np.stack(prepared)
            low = self._logits(x)
            for j, i in enumerate(idx):
                lab, conf = labels_from_logits(low[j], (w, h))
                if not self._identity:
                    lab = self._lut_np[lab]
                apply_min_confidence(lab, conf, self.min_confidence)
                out[i] = Segmentation(labels=lab, confidence=conf)
        return out  # type: ignore[return-value]

    def segment(self, rgb: np.ndarray) -> Segmentation:
        return self.segment_batch([rgb])[0]


SegmenterFactory = Callable[[SegmenterParams], Segmenter]
_BACKENDS: dict[str, SegmenterFactory] = {}


def register_backend(name: str, factory: SegmenterFactory) -> None:
    """Register (or replace) a segmenter backend by name: ``factory(params) -> Segmenter``."""
    _BACKENDS[name] = factory


# backend -> (module registering it on import, the optional package it needs)
_LAZY_BACKENDS = {
    "yolo": ("trailmap.perception.yolo", "ultralytics"),
    "onnx": ("trailmap.perception.onnx_backend", "onnxruntime"),
}


def available_backends() -> tuple[str, ...]:
    """Names of the backends usable in this install."""
    lazy = {n for n, (_, pkg) in _LAZY_BACKENDS.items() if importlib.util.find_spec(pkg)}
    return tuple(sorted(set(_BACKENDS) | lazy))


def _make_trailnet(params: SegmenterParams) -> Segmenter:
    if params.model is None:
        raise InputError(
            "segmenter.model is not set; give the path of a trailnet checkpoint (.pt), e.g. one "
            "written by `trailmap train-seg`, or choose segmenter backend 'labels'"
        )
    return TrailnetSegmenter(params.model, device=params.device,
                             min_confidence=params.min_confidence,
                             input_size=params.input_size, num_threads=params.num_threads)


register_backend("trailnet", _make_trailnet)
register_backend("labels", lambda params: LabelsSegmenter())


def make_segmenter(params: SegmenterParams | None = None) -> Segmenter:
    """The segmenter named by ``params.backend`` (InputError when it is not installed)."""
    params = params or SegmenterParams()
    if params.backend not in _BACKENDS and params.backend in _LAZY_BACKENDS:
        importlib.import_module(_LAZY_BACKENDS[params.backend][0])  # registers it
    factory = _BACKENDS.get(params.backend)
    if factory is None:
        raise InputError(
            f"segmenter backend '{params.backend}' is not available in this install; use one "
            f"of: {', '.join(available_backends())}"
        )
    return factory(params)
