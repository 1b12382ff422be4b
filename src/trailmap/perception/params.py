"""Pydantic parameter models of the perception stage; defaults are the paper's numbers.

Units: metres, degrees where a name says ``_deg``, pixels for image sizes (width, height).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, field_validator, model_validator

from trailmap.settings import Settings

BackendName = Literal["trailnet", "labels", "yolo", "onnx"]


def _check_size(v: tuple[int, int]) -> tuple[int, int]:
    if v[0] < 16 or v[1] < 16:
        raise ValueError("input_size must be at least 16 x 16 pixels (width, height)")
    return v


# a network input size (width, height) in pixels, at least 16 x 16
InputSize = Annotated[tuple[int, int], AfterValidator(_check_size)]


class _Params(Settings):
    """A settings model of this module (see :class:`trailmap.settings.Settings`)."""


class SegmenterParams(_Params):
    """Which segmenter runs and how.

    ``backend``: ``trailnet`` (this project's network, default), ``labels`` (the ground-truth
    label image carried on each RGBDFrame, to study fusion without segmentation error),
    ``yolo`` (an Ultralytics YOLOv8/YOLO11-seg ``.pt``; needs the ``make setup-yolo``
    environment), ``onnx`` (a YOLOv8/YOLO11-seg ONNX export run with onnxruntime).
    ``min_confidence``: pixels whose confidence (top softmax probability; for yolo/onnx the
    painted instance's) is below it become 255 (unknown).
    ``input_size``: (width, height) the network runs at; None = the size it was trained at
    (yolo: the training imgsz; onnx: the export's input shape).
    ``detection_confidence`` / ``nms_iou``: yolo/onnx instance score threshold and class-wise
    NMS IoU (ultralytics' predict defaults). ``class_map``: yolo/onnx model class name ->
    trailmap class name or id (255 / "unknown" = ignore); other names use the synonym table.
    ``num_threads``: intra-op threads of the segmenter (trailnet: torch and OpenCV, set
    process-wide when the segmenter is made; onnx: onnxruntime's session); None = as they are
    (torch: one per core), except in build-map's parallel run, where the camera branch shares
    the machine with the LiDAR branch's thread and gets 1.
    """

    backend: BackendName = "trailnet"
    model: Path | None = None
    device: str = "cpu"
    min_confidence: float = Field(0.0, ge=0.0, le=1.0)
    input_size: InputSize | None = None
    num_threads: int | None = Field(None, ge=1)
    detection_confidence: float = Field(0.25, ge=0.0, le=1.0)
    nms_iou: float = Field(0.7, gt=0.0, le=1.0)
    class_map: dict[str, str | int] = Field(default_factory=dict)


class SemanticCloudParams(_Params):
    """Semantic point cloud per RGB-D frame (DESIGN.md §1, steps 2-7).

    ``min_range``/``max_range``: kept distance from the camera (m), Euclidean
    (``range_metric="euclidean"``) or along the optical axis (``"depth"``), both ends inclusive.
    ``robot_height``: points with z in base_link (along the robot's up axis, so the robot's
    attitude is respected) above it are dropped (m); the robot profile supplies it.
    ``voxel_size``: voxel edge (m) of the map-aligned grid; each voxel -> centroid + majority label.
    ``sor_k``/``sor_alpha``: two-sided statistical outlier removal on the voxel centroids.
    ``keyframe_distance_m``/``keyframe_angle_deg``: keyframe selection by motion: an RGB-D
    frame is segmented and fused only when base_link moved at least this far (m, Euclidean)
    or turned at least this much (deg, the angle of the relative rotation) since the last frame
    used; the first frame is always used; 0 disables a criterion, both 0 use every frame.
    The default, 0.3 m / 10 deg, segments about one frame in five at a walking pace (73 of
    375 on trail_p1) with the map's class accuracy against the truth no lower than with every
    frame (trail_p1 95.3 against 94.6 %, trail_p2 94.1 against 93.7 %); the registration
    still places every LiDAR sweep, so the map's geometry does not depend on it.
    """

    min_range: float = Field(0.5, ge=0.0)
    max_range: float = Field(6.0, gt=0.0)
    range_metric: Literal["euclidean", "depth"] = "euclidean"
    height_filter: bool = True
    robot_height: float = 1.0
    voxel_size: float = Field(0.1, ge=0.0)
    sor: bool = True
    sor_k: int = Field(10, ge=1)
    sor_alpha: float = Field(2.0, gt=0.0)
    drop_unknown: bool = False
    keyframe_distance_m: float = Field(0.3, ge=0.0)
    keyframe_angle_deg: float = Field(10.0, ge=0.0, le=180.0)

    @property
    def keyframe_selection(self) -> bool:
        """Whether frames are selected by motion (a threshold is set)."""
        return self.keyframe_distance_m > 0 or self.keyframe_angle_deg > 0

    @model_validator(mode="after")
    def _check_range(self) -> SemanticCloudParams:
        if self.max_range <= self.min_range:
            raise ValueError("max_range must be larger than min_range")
        return self


class TrainParams(_Params):
    """Training of trailnet from a Roboflow / YOLO segmentation export (CPU-sized defaults).

    The paper trained YOLOv8-seg for 100 epochs at batch 64 on a GPU; trailnet is far smaller and
    these defaults (40 epochs, batch 8, 384 x 224 input) fit a few-core CPU. Augmentation follows
    the paper: rotation +-13 deg, shear +-4 deg, salt-and-pepper noise on up to 0.18 % of pixels;
    horizontal flip, brightness/contrast jitter and hue / saturation jitter (``hue``: shift up
    to this fraction of the hue circle; ``saturation``: gain within 1 +- this, as YOLOv8's
    hsv_h / hsv_s) are extra options.
    ``lovasz_weight``: weight of a Lovasz-softmax term (Berman et al. 2018, a surrogate of each
    class's IoU) added to the cross-entropy, computed on every second pixel row and column.
    ``class_map``: export class name -> trailmap class name or id (255 / "unknown" = ignore);
    names not listed are matched by the default synonym table.
    ``class_weights``: "none", "inverse_sqrt" / "inverse" of training pixel frequencies, or 8
    explicit weights. ``class_bias``: after training, per-class offsets of the logits that
    maximise the validation split's mIoU are folded into the classifier's bias (they undo the
    class weights' pull towards rare classes; see ``train.fit_class_bias``).
    ``state_path``: resumable training state (default ``<out>.state.pt``).
    """

    epochs: int = Field(40, ge=1)
    batch_size: int = Field(8, ge=1)
    lr: float = Field(2e-3, gt=0.0)
    weight_decay: float = Field(1e-4, ge=0.0)
    schedule: Literal["onecycle", "cosine"] = "onecycle"
    warmup_fraction: float = Field(0.1, gt=0.0, lt=1.0)
    input_size: InputSize = (384, 224)
    seed: int = 0
    rotation_deg: float = Field(13.0, ge=0.0)
    shear_deg: float = Field(4.0, ge=0.0)
    noise_fraction: float = Field(0.0018, ge=0.0, le=1.0)
    hflip: bool = True
    brightness: float = Field(0.2, ge=0.0, le=1.0)
    contrast: float = Field(0.2, ge=0.0, le=1.0)
    hue: float = Field(0.0, ge=0.0, le=0.5)
    saturation: float = Field(0.0, ge=0.0, le=1.0)
    lovasz_weight: float = Field(0.0, ge=0.0)
    class_weights: Literal["none", "inverse_sqrt", "inverse"] | list[float] = "none"
    class_bias: bool = True
    class_map: dict[str, str | int] = Field(default_factory=dict)
    train_split: str = "train"
    val_split: str = "val"
    test_split: str = "test"
    hparams: dict[str, int | float | list[int]] = Field(default_factory=dict)
    eval_every: int = Field(1, ge=1)
    num_threads: int | None = Field(None, ge=1)
    device: str = "cpu"
    resume: bool = False
    state_path: Path | None = None

    @field_validator("class_weights")
    @classmethod
    def _check_weights(cls, v):
        if isinstance(v, list) and (len(v) != 8 or any(w < 0 for w in v)):
            raise ValueError("class_weights as a list needs 8 non-negative numbers")
        return v


__all__ = ["BackendName", "InputSize", "SegmenterParams", "SemanticCloudParams", "TrainParams"]
