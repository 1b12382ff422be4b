"""Instance masks -> one semantic label image, shared by the ``yolo`` and ``onnx`` backends.

YOLO-seg models give instances (box, class, confidence, mask). Trailmap's segmenters give one
class per pixel, so masks are painted onto a 255-filled (unknown) label image in ascending
confidence: where instances overlap, the most confident one wins. The confidence image holds
the painted instance's confidence (0 where unknown).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import numpy as np

from trailmap.classes import UNKNOWN
from trailmap.errors import InputError
from trailmap.perception.dataset import DatasetWarning, map_class_names
from trailmap.perception.segmenter import Segmentation, apply_min_confidence

MAX_DETECTIONS = 300  # instances kept per image after NMS (as ultralytics)


def make_instance_segmenter(cls, params, what: str):
    """Build a YOLO-style instance segmenter backend ``cls`` from SegmenterParams; ``what``
    names the model file it needs (for the error when ``segmenter.model`` is unset)."""
    if params.model is None:
        raise InputError(f"segmenter.model is not set; give the path of {what}")
    return cls(
        params.model,
        device=params.device,
        min_confidence=params.min_confidence,
        input_size=params.input_size,
        num_threads=params.num_threads,
        detection_confidence=params.detection_confidence,
        nms_iou=params.nms_iou,
        class_map=params.class_map,
    )


def model_class_lut(
    names: Sequence[str], class_map: Mapping[str, str | int] | None, where: str
) -> np.ndarray:
    """(nc,) uint8 table: model class index -> trailmap id (255 for classes it has no match for).

    Names are matched like dataset exports (``class_map`` first, then the synonym table); a
    model none of whose classes is a trailmap class is an InputError.
    """
    lut, unmatched = map_class_names(names, class_map, where=f"{where}: segmenter.class_map")
    if len(names) and len(unmatched) == len(names):
        raise InputError(
            f"{where}: none of the model's classes ({', '.join(map(str, names))}) is a trailmap "
            f"class; map them with segmenter.class_map (model name -> trailmap class)"
        )
    if unmatched:
        warnings.warn(
            f"{where}: model classes {', '.join(unmatched)} match no trailmap class; "
            f"their pixels become unknown (map them with segmenter.class_map)",
            DatasetWarning,
            stacklevel=3,
        )
    return lut


def paint_order(scores: np.ndarray) -> np.ndarray:
    """Indices of ``scores`` in ascending order (stable: among equals the later one wins)."""
    return np.argsort(np.asarray(scores), kind="stable")


class InstanceCanvas:
    """A (height, width) label image that instance masks are painted onto, one at a time."""

    def __init__(self, height: int, width: int) -> None:
        self.labels = np.full((height, width), UNKNOWN, np.uint8)
        self.confidence = np.zeros((height, width), np.float32)

    def paint(
        self, mask: np.ndarray, class_id: int, score: float, top: int = 0, left: int = 0
    ) -> None:
        """Paint boolean ``mask`` (placed with its corner at row ``top``, column ``left``)."""
        h, w = mask.shape
        lab = self.labels[top : top + h, left : left + w]
        conf = self.confidence[top : top + h, left : left + w]
        lab[mask] = class_id
        conf[mask] = 0.0 if class_id == UNKNOWN else score

    def result(self, min_confidence: float = 0.0) -> Segmentation:
        """The painted :class:`Segmentation` (pixels below ``min_confidence`` become 255)."""
        apply_min_confidence(self.labels, self.confidence, min_confidence)
        return Segmentation(labels=self.labels, confidence=self.confidence)
