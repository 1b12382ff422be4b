"""The ``yolo`` segmenter backend: an Ultralytics YOLOv8 / YOLO11-seg ``.pt`` checkpoint.

This is the paper's model family. Ultralytics needs torch 2.14.1 + torchvision 0.29.1, which
the main install's CPU torch cannot run, so the backend runs in its own environment:
``make setup-yolo``, then ``.venv-yolo/bin/trailmap``. Everything runs offline
(:func:`prepare_ultralytics`): no weight, font or package downloads, the model always given by
an absolute path of an existing file.

Ultralytics predicts in BGR (its numpy convention), so the RGB image is reordered; instance
masks at full image resolution (``retina_masks``) are painted in ascending confidence onto a
255-filled label image (:mod:`trailmap.perception.instances`).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from trailmap.errors import InputError
from trailmap.perception.instances import (
    MAX_DETECTIONS,
    InstanceCanvas,
    make_instance_segmenter,
    model_class_lut,
    paint_order,
)
from trailmap.perception.params import SegmenterParams
from trailmap.perception.segmenter import (
    Segmentation,
    Segmenter,
    check_rgb,
    file_digest,
    register_backend,
)

SETUP_HINT = "run `make setup-yolo` and use `.venv-yolo/bin/trailmap`"


def config_dir() -> Path:
    """Ultralytics' settings folder: ``$YOLO_CONFIG_DIR``, else ``<environment>/ultralytics-config``
    (the yolo environment's own, where ``make setup-yolo`` puts the fonts)."""
    env = os.environ.get("YOLO_CONFIG_DIR")
    return Path(env) if env else Path(sys.prefix) / "ultralytics-config"


def prepare_ultralytics() -> Path:
    """Set ultralytics up to run offline; call before importing it. Returns its config folder.

    YOLO_OFFLINE=1 (no online checks, telemetry or hub), YOLO_AUTOINSTALL=0 (no pip installs),
    ULTRALYTICS_SAFE_LOAD=1 (checkpoints unpickled with ``weights_only=True`` against
    ultralytics' allow-list of its own model classes, so a model file cannot run code),
    YOLO_CONFIG_DIR with Arial.ttf in place in its ``Ultralytics`` subfolder (matplotlib's
    DejaVuSans, so that dataset checks and plots never download a font).
    """
    folder = config_dir()
    os.environ["YOLO_CONFIG_DIR"] = str(folder)
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_AUTOINSTALL"] = "0"
    os.environ["ULTRALYTICS_SAFE_LOAD"] = "1"
    fonts = folder / "Ultralytics"  # ultralytics' USER_CONFIG_DIR
    fonts.mkdir(parents=True, exist_ok=True)
    for name in ("Arial.ttf", "Arial.Unicode.ttf"):
        if not (fonts / name).exists():
            try:
                import matplotlib

                src = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
                shutil.copyfile(src, fonts / name)
            except (ImportError, OSError):
                pass  # only plots need it; predict does not
    return folder


def _reason(exc: BaseException, path: Path | None = None) -> str:
    """The first line of an exception, without ultralytics' "ERROR" prefix or the path."""
    text = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    if path is not None:
        text = text.replace(str(path), "the file")
    text = re.sub(r"^\W*ERROR\W*", "", text).strip()
    text = text.split(". Use an official")[0]  # ultralytics' advice to fetch its own model
    return text if len(text) <= 160 else text[:157] + "..."


def import_ultralytics() -> Any:
    """The ``ultralytics`` module, prepared offline; InputError when it cannot be imported."""
    if "ultralytics" not in sys.modules:
        prepare_ultralytics()
    try:
        import ultralytics
    except Exception as e:  # ImportError, or torchvision failing beside the wrong torch
        raise InputError(
            f"the 'yolo' segmenter backend needs ultralytics, which does not import here "
            f"({_reason(e)}); {SETUP_HINT} (or export the model to ONNX and use backend 'onnx')"
        ) from None
    return ultralytics


def require_safe_load() -> None:
    """Put ultralytics' checkpoint loading in its safe mode (``weights_only=True`` with its
    allow-list) even when it was imported before :func:`prepare_ultralytics`; InputError when
    this ultralytics has no safe mode (a model file could then run code on load)."""
    try:
        from ultralytics.nn import tasks
    except Exception as e:
        raise InputError(f"ultralytics' model loader does not import ({_reason(e)}); "
                         f"{SETUP_HINT}") from None
    safe = getattr(tasks, "_SafeLoad", None)
    if safe is None or not getattr(safe, "SUPPORTED", False) or not hasattr(tasks, "SAFE_LOAD"):
        raise InputError("this ultralytics cannot load checkpoints safely (weights_only); "
                         f"{SETUP_HINT} (its pinned ultralytics has the safe mode)")
    tasks.SAFE_LOAD = True


class YoloSegmenter(Segmenter):
    """An Ultralytics YOLOv8 / YOLO11-seg checkpoint (see the module docstring).

    ``input_size`` (width, height) is passed as ultralytics' ``imgsz``; None = the training
    imgsz stored in the checkpoint. Ultralytics letterboxes each image to it (rectangular,
    padded to the stride).
    """

    name = "yolo"

    def __init__(
        self,
        model: str | Path,
        device: str = "cpu",
        min_confidence: float = 0.0,
        input_size: tuple[int, int] | None = None,
        num_threads: int | None = None,
        detection_confidence: float = 0.25,
        nms_iou: float = 0.7,
        class_map: dict[str, str | int] | None = None,
    ) -> None:
        ultralytics = import_ultralytics()
        path = Path(model).expanduser().resolve()  # absolute: a bare name would be downloaded
        if not path.is_file():
            raise InputError(
                f"{path}: YOLO model not found; give the path of an Ultralytics YOLOv8/YOLO11-seg "
                f"checkpoint (.pt), e.g. runs/segment/train/weights/best.pt"
            )
        if path.suffix.lower() != ".pt":
            hint = " (use backend 'onnx' for an ONNX export)" if path.suffix == ".onnx" else ""
            raise InputError(
                f"{path}: not an Ultralytics checkpoint; the 'yolo' backend takes a YOLO-seg "
                f".pt file{hint}"
            )
        import torch

        if num_threads:
            torch.set_num_threads(int(num_threads))
        require_safe_load()
        try:
            self.model = ultralytics.YOLO(str(path), task="segment")
            task = getattr(self.model, "task", None)
            names = self.model.names
        except Exception as e:  # torch / pickle / ultralytics errors on a bad file
            raise InputError(
                f"{path}: not a readable Ultralytics checkpoint ({_reason(e, path)}); give a "
                f"YOLO-seg .pt written by ultralytics (train or export)"
            ) from None
        if task != "segment":
            raise InputError(
                f"{path}: a YOLO '{task}' model, not a segmentation one; the 'yolo' backend "
                f"needs a -seg checkpoint (e.g. trained from yolov8n-seg.yaml)"
            )
        self.path = path
        self.device = device
        self.min_confidence = float(min_confidence)
        self.detection_confidence = float(detection_confidence)
        self.nms_iou = float(nms_iou)
        self.imgsz = (input_size[1], input_size[0]) if input_size else None  # ultralytics (h, w)
        ordered = [names[k] for k in sorted(names)] if isinstance(names, dict) else list(names)
        self.names = tuple(str(n) for n in ordered)
        self.lut = model_class_lut(self.names, class_map, str(path))

    @cached_property
    def _digest(self) -> str:
        return file_digest(self.path)

    def fingerprint(self) -> str:
        """``yolo:<sha256 of the checkpoint, 16 hex>:<imgsz>:conf..:iou..:min..``."""
        size = f"{self.imgsz[1]}x{self.imgsz[0]}" if self.imgsz else "trained"
        return (
            f"yolo:{self._digest}:{size}:conf{self.detection_confidence:g}:"
            f"iou{self.nms_iou:g}:min{self.min_confidence:g}"
        )

    def predict(self, images: Sequence[np.ndarray]) -> list[Any]:
        """Ultralytics ``Results`` of RGB ``images`` (full-resolution masks)."""
        bgr = [np.ascontiguousarray(check_rgb(im)[:, :, ::-1]) for im in images]
        kwargs: dict[str, Any] = {"imgsz": self.imgsz} if self.imgsz else {}
        return self.model.predict(
            bgr,
            conf=self.detection_confidence,
            iou=self.nms_iou,
            device=self.device,
            retina_masks=True,
            verbose=False,
            max_det=MAX_DETECTIONS,
            **kwargs,
        )

    def to_segmentation(self, result: Any) -> Segmentation:
        """Paint one ``Results``' instance masks in ascending confidence."""
        h, w = result.orig_shape
        canvas = InstanceCanvas(h, w)
        if result.masks is not None and len(result.boxes):
            masks = result.masks.data.cpu().numpy() > 0.5
            scores = result.boxes.conf.cpu().numpy()
            classes = result.boxes.cls.cpu().numpy().astype(np.int64)
            for i in paint_order(scores):
                canvas.paint(masks[i], int(self.lut[classes[i]]), float(scores[i]))
        return canvas.result(self.min_confidence)

    def segment_batch(self, images: Sequence[np.ndarray]) -> list[Segmentation]:
        """Segment images (ultralytics batches them)."""
        return [self.to_segmentation(r) for r in self.predict(list(images))] if images else []

    def segment(self, rgb: np.ndarray) -> Segmentation:
        return self.segment_batch([rgb])[0]


def _make_yolo(params: SegmenterParams) -> Segmenter:
    import_ultralytics()  # first: without it, no model file would help
    return make_instance_segmenter(
        YoloSegmenter,
        params,
        "an Ultralytics YOLOv8/YOLO11-seg checkpoint (.pt) for the 'yolo' backend",
    )


register_backend("yolo", _make_yolo)
