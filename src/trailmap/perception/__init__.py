"""perception: segmenters (trailnet, labels, yolo, onnx), training, metrics and the
semantic point cloud of each RGB-D frame (DESIGN.md §1).

Heavy modules (torch) load on first use of the names that need them.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS = {
    "SegmenterParams": "params",
    "SemanticCloudParams": "params",
    "TrainParams": "params",
    "Segmentation": "segmenter",
    "Segmenter": "segmenter",
    "LabelsSegmenter": "segmenter",
    "TrailnetSegmenter": "segmenter",
    "make_segmenter": "segmenter",
    "register_backend": "segmenter",
    "available_backends": "segmenter",
    "build_semantic_cloud": "semantic_cloud",
    "PerceptionResult": "stage",
    "run_perception_stage": "stage",
    "with_poses": "stage",
    "SegMetrics": "metrics",
    "evaluate_segmenter": "metrics",
    "evaluate_dataset": "metrics",
    "metrics_table": "metrics",
    "train_segmenter": "train",
    "TrainReport": "train",
    "TrainProgress": "train",
    "load_checkpoint": "trailnet",
    "SegDataset": "dataset",
    "read_data_yaml": "dataset",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
