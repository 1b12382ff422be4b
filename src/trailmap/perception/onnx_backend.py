"""The ``onnx`` segmenter backend: a YOLOv8 / YOLO11-seg ONNX export run with onnxruntime.

Decoding is done here in numpy, so a deployment needs neither torch nor ultralytics. The steps
follow ultralytics' predict: letterbox the RGB image into the network input (scale to fit,
centre, pad with grey 114), keep anchors whose best class score exceeds
``detection_confidence``, class-wise NMS at ``nms_iou`` (at most 300 instances), mask logits =
coefficients @ prototypes, resampled to full image resolution with one bilinear warp that undoes
the letterbox, cropped to the box and thresholded at 0 (sigmoid 0.5). Instances are painted in
ascending confidence onto a 255-filled label image (:mod:`trailmap.perception.instances`).

Model outputs (ultralytics ``export(format="onnx")``): ``output0`` (1, 4 + nc + nm, anchors):
cx, cy, w, h in input pixels, nc class scores, nm mask coefficients; ``output1`` (1, nm, mh, mw)
mask prototypes. End-to-end exports (``end2end`` metadata, YOLO26) give ``output0`` as
(1, max_det, 6 + nm): x1, y1, x2, y2, score, class, coefficients, already without duplicates.
Class names come from the export's ``names`` metadata and are mapped onto trailmap's classes.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from trailmap.classes import CLASS_NAMES, NUM_CLASSES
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

PAD_VALUE = 114  # letterbox grey, as ultralytics
MAX_NMS = 30000  # candidates entering NMS, highest scores first (as ultralytics)


@dataclass(frozen=True)
class Letterbox:
    """How an image sits in the network input: ``input = image * (scale_x, scale_y) + pad``.

    ``resized``: (width, height) the image is resized to; ``pad_x``/``pad_y``: left/top
    padding; ``input_size``: (width, height) of the network input.
    """

    image_size: tuple[int, int]
    input_size: tuple[int, int]
    resized: tuple[int, int]
    pad_x: int
    pad_y: int

    @property
    def scale_x(self) -> float:
        return self.resized[0] / self.image_size[0]

    @property
    def scale_y(self) -> float:
        return self.resized[1] / self.image_size[1]

    @classmethod
    def fit(
        cls, image_size: tuple[int, int], target: tuple[int, int], stride: int | None = None
    ) -> Letterbox:
        """Fit an image of ``image_size`` (w, h) into ``target`` (w, h), as ultralytics'
        LetterBox: with ``stride``, shrink the input to the image's aspect (padding each side
        only to a multiple of ``stride``, for dynamic-shape models)."""
        w, h = image_size
        tw, th = target
        r = min(tw / w, th / h)
        nw, nh = max(round(w * r), 1), max(round(h * r), 1)
        dw, dh = tw - nw, th - nh
        if stride:
            dw, dh = dw % stride, dh % stride
        left, top = round(dw / 2 - 0.1), round(dh / 2 - 0.1)
        return cls(
            image_size=(w, h),
            input_size=(nw + dw, nh + dh),
            resized=(nw, nh),
            pad_x=left,
            pad_y=top,
        )

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The (in_h, in_w, 3) letterboxed copy of ``image`` (bilinear resize, grey border)."""
        if (image.shape[1], image.shape[0]) != self.resized:
            image = cv2.resize(image, self.resized, interpolation=cv2.INTER_LINEAR)
        iw, ih = self.input_size
        nw, nh = self.resized
        return cv2.copyMakeBorder(
            image,
            self.pad_y,
            ih - nh - self.pad_y,
            self.pad_x,
            iw - nw - self.pad_x,
            cv2.BORDER_CONSTANT,
            value=(PAD_VALUE,) * 3,
        )

    def boxes_to_image(self, boxes: np.ndarray) -> np.ndarray:
        """(n, 4) x1 y1 x2 y2 from input pixels to image pixels, clipped to the image."""
        out = (boxes - [self.pad_x, self.pad_y, self.pad_x, self.pad_y]) / [
            self.scale_x,
            self.scale_y,
            self.scale_x,
            self.scale_y,
        ]
        w, h = self.image_size
        return np.clip(out, 0, [w, h, w, h]).astype(np.float32)


@dataclass(frozen=True)
class Detections:
    """Instances after NMS, most confident first: ``boxes`` (n, 4) x1 y1 x2 y2, ``scores``
    (n,), ``classes`` (n,) model class indices, ``coeffs`` (n, nm) mask coefficients."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    coeffs: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)


def xywh_to_xyxy(xywh: np.ndarray) -> np.ndarray:
    """(n, 4) centre x, centre y, width, height -> x1, y1, x2, y2."""
    xy, half = xywh[:, :2], xywh[:, 2:4] / 2
    return np.concatenate([xy - half, xy + half], axis=1)


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one x1 y1 x2 y2 ``box`` with each of (n, 4) ``boxes``."""
    wh = np.clip(np.minimum(box[2:], boxes[:, 2:]) - np.maximum(box[:2], boxes[:, :2]), 0, None)
    inter = wh[:, 0] * wh[:, 1]
    area = np.prod(np.clip(box[2:] - box[:2], 0, None))
    areas = np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 0, None), axis=1)
    union = area + areas - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def nms(
    boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, classes: np.ndarray | None = None
) -> np.ndarray:
    """Greedy non-maximum suppression: indices of kept boxes, highest score first.

    A box is dropped when its IoU with a kept, higher-scoring box exceeds ``iou_threshold``;
    with ``classes``, only boxes of the same class suppress each other.
    """
    boxes = np.asarray(boxes, np.float64)
    if classes is not None and len(boxes):
        span = float(np.abs(boxes).max()) * 2 + 1  # shift classes apart: no cross-class overlap
        boxes = boxes + (np.asarray(classes, np.float64) * span)[:, None]
    order = np.argsort(-np.asarray(scores), kind="stable")
    keep: list[int] = []
    while order.size:
        i, rest = order[0], order[1:]
        keep.append(int(i))
        order = rest[box_iou(boxes[i], boxes[rest]) <= iou_threshold]
    return np.asarray(keep, np.int64)


def decode_predictions(
    pred: np.ndarray,
    num_classes: int,
    conf_threshold: float,
    iou_threshold: float,
    max_det: int = MAX_DETECTIONS,
) -> Detections:
    """Detections of one image's ``output0`` (4 + nc + nm, anchors), boxes in input pixels."""
    pred = np.asarray(pred, np.float32)
    scores_all = pred[4 : 4 + num_classes]
    cls = scores_all.argmax(axis=0)
    score = np.take_along_axis(scores_all, cls[None], axis=0)[0]
    cand = np.flatnonzero(score > conf_threshold)
    if cand.size > MAX_NMS:
        cand = cand[np.argsort(-score[cand], kind="stable")[:MAX_NMS]]
    boxes = xywh_to_xyxy(pred[:4, cand].T)
    keep = nms(boxes, score[cand], iou_threshold, cls[cand])[:max_det]
    sel = cand[keep]
    return Detections(
        boxes=boxes[keep],
        scores=score[sel],
        classes=cls[sel],
        coeffs=pred[4 + num_classes :, sel].T,
    )


def decode_end2end(
    pred: np.ndarray, conf_threshold: float, max_det: int = MAX_DETECTIONS
) -> Detections:
    """Detections of one image's end-to-end ``output0`` (max_det, 6 + nm), input pixels."""
    pred = np.asarray(pred, np.float32)
    rows = pred[pred[:, 4] > conf_threshold][:max_det]
    rows = rows[np.argsort(-rows[:, 4], kind="stable")]
    return Detections(
        boxes=rows[:, :4],
        scores=rows[:, 4],
        classes=rows[:, 5].astype(np.int64),
        coeffs=rows[:, 6:],
    )


def instance_masks(
    det: Detections, protos: np.ndarray, box: Letterbox, order: Iterable[int] | None = None
) -> Iterator[tuple[int, int, int, np.ndarray]]:
    """``(index, top, left, mask)`` per instance of ``det`` (boxes in image pixels), ``mask``
    being boolean over the instance's box, from ``protos`` (nm, mh, mw); ``order``: indices
    to yield (default: ascending confidence, the painting order).

    Mask logits are computed at prototype resolution, then each is resampled onto the pixels of
    its box only, by one bilinear warp from image pixels to prototype coordinates (undoing the
    letterbox exactly), and kept where the logit is positive.
    """
    if not len(det):
        return
    w, h = box.image_size
    nm, mh, mw = protos.shape
    logits = (det.coeffs.astype(np.float32) @ protos.reshape(nm, -1)).reshape(-1, mh, mw)
    # image pixel centre x -> prototype coordinate: ((x + 0.5) * scale + pad) * mw / in_w - 0.5
    ax, ay = box.scale_x * mw / box.input_size[0], box.scale_y * mh / box.input_size[1]
    bx = box.pad_x * mw / box.input_size[0] - 0.5
    by = box.pad_y * mh / box.input_size[1] - 0.5
    # the pixels of a box: columns i with x1 <= i < x2, rows likewise (as ultralytics' crop)
    ib = np.clip(np.ceil(det.boxes), 0, [w, h, w, h]).astype(np.int64)
    for i in paint_order(det.scores) if order is None else order:
        x0, y0, x1, y1 = (int(v) for v in ib[i])
        if x1 <= x0 or y1 <= y0:
            continue
        warp = np.array([[ax, 0.0, ax * (x0 + 0.5) + bx], [0.0, ay, ay * (y0 + 0.5) + by]])
        crop = cv2.warpAffine(
            logits[i],
            warp,
            (x1 - x0, y1 - y0),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        yield int(i), y0, x0, crop > 0


def paint_instances(
    det: Detections,
    protos: np.ndarray,
    box: Letterbox,
    lut: np.ndarray,
    min_confidence: float = 0.0,
) -> Segmentation:
    """Paint ``det``'s masks (:func:`instance_masks`) in ascending confidence; class ids via
    ``lut`` (model class -> trailmap id)."""
    w, h = box.image_size
    canvas = InstanceCanvas(h, w)
    for i, top, left, mask in instance_masks(det, protos, box):
        canvas.paint(mask, int(lut[det.classes[i]]), float(det.scores[i]), top, left)
    return canvas.result(min_confidence)


def _literal(meta: dict[str, str], key: str) -> Any:
    try:
        return ast.literal_eval(meta[key]) if key in meta else None
    except (ValueError, SyntaxError):
        return None


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:200] if text else type(exc).__name__


class OnnxSegmenter(Segmenter):
    """A YOLOv8 / YOLO11-seg ONNX export, run with onnxruntime (see the module docstring).

    The image is given in RGB, the order ultralytics trains and exports with.
    """

    name = "onnx"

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
        try:
            import onnxruntime as ort
        except ImportError as e:
            raise InputError(
                f"the 'onnx' segmenter backend needs onnxruntime ({_short(e)}); install it with "
                f"pip install 'trailmap[onnx]'"
            ) from None
        self.path = Path(model)
        if not self.path.is_file():
            raise InputError(
                f"{self.path}: ONNX model not found; give the path of a YOLOv8/YOLO11-seg ONNX "
                f"export (e.g. from `yolo export model=best.pt format=onnx`)"
            )
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if num_threads:
            opts.intra_op_num_threads = int(num_threads)
        providers = ["CPUExecutionProvider"]
        if device.startswith("cuda"):
            if "CUDAExecutionProvider" not in ort.get_available_providers():
                raise InputError(
                    f"segmenter.device {device!r}: this onnxruntime has no CUDA support; "
                    f"install onnxruntime-gpu or use device 'cpu'"
                )
            providers.insert(0, "CUDAExecutionProvider")
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise InputError(
                f"{self.path}: not a readable ONNX model ({_short(e)}); re-export it with "
                f"`yolo export model=best.pt format=onnx`"
            ) from None
        self.min_confidence = float(min_confidence)
        self.detection_confidence = float(detection_confidence)
        self.nms_iou = float(nms_iou)
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self._inspect(meta, input_size)
        self.lut = model_class_lut(self.names, class_map, str(self.path))

    def _inspect(self, meta: dict[str, str], input_size: tuple[int, int] | None) -> None:
        """Check inputs/outputs; set input name, size, stride, class/mask counts, layout."""
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        shapes = ", ".join(f"{o.name} {tuple(o.shape)}" for o in outputs)
        wrong = InputError(
            f"{self.path}: not a YOLO segmentation export (outputs: {shapes}); expected "
            f"(1, 4 + classes + 32, anchors) boxes and (1, 32, h, w) mask prototypes: export a "
            f"-seg model"
        )
        if len(inputs) != 1 or len(inputs[0].shape) != 4 or len(outputs) < 2:
            raise wrong
        dets = [o for o in outputs if len(o.shape) == 3]
        protos = [o for o in outputs if len(o.shape) == 4]
        if len(dets) != 1 or len(protos) != 1 or not isinstance(protos[0].shape[1], int):
            raise wrong
        self._input = inputs[0].name
        self._outputs = [dets[0].name, protos[0].name]
        self.num_masks = int(protos[0].shape[1])
        rows, cols = dets[0].shape[1:]
        names = _literal(meta, "names")
        if isinstance(names, dict):
            names = [names[k] for k in sorted(names)]
        names = [str(n) for n in names] if isinstance(names, (list, tuple)) and names else None
        flag = meta.get("end2end")  # ultralytics writes it; without it, tell by the shape
        self.end2end = flag.lower() == "true" if flag is not None else cols == 6 + self.num_masks
        if self.end2end:
            if cols != 6 + self.num_masks:
                raise wrong
            nc = len(names) if names else NUM_CLASSES
        elif isinstance(rows, int):
            nc = rows - 4 - self.num_masks
            if nc < 1:
                raise wrong
        elif names:  # dynamic channel count: take the class count from the names
            nc = len(names)
        else:
            raise wrong
        if names is None:
            if nc != NUM_CLASSES:
                raise InputError(
                    f"{self.path}: the model has {nc} classes but no 'names' metadata to map "
                    f"them onto trailmap's; export it with ultralytics"
                )
            names = list(CLASS_NAMES)  # an export of trailmap's own eight classes, in order
        if len(names) != nc:
            raise InputError(
                f"{self.path}: its metadata names {len(names)} classes but its outputs have "
                f"{nc}; re-export the model"
            )
        self.names, self.num_classes = tuple(names), nc
        stride = _literal(meta, "stride")
        self.stride = int(stride) if isinstance(stride, int) else 32
        h, w = inputs[0].shape[2:]
        if isinstance(h, int) and isinstance(w, int):
            if input_size is not None and tuple(input_size) != (w, h):
                raise InputError(
                    f"{self.path}: the model takes {w} x {h} input, not segmenter.input_size "
                    f"{input_size[0]} x {input_size[1]}; drop input_size or re-export at that "
                    f"imgsz"
                )
            self.input_size, self.dynamic = (w, h), False
        else:  # dynamic shape: fit to input_size (or the export's imgsz), pad to the stride
            imgsz = _literal(meta, "imgsz")
            if input_size is not None:
                self.input_size = tuple(input_size)
            elif isinstance(imgsz, (list, tuple)) and len(imgsz) == 2:
                self.input_size = (int(imgsz[1]), int(imgsz[0]))
            else:
                self.input_size = (640, 640)
            self.dynamic = True

    @cached_property
    def _digest(self) -> str:
        return file_digest(self.path)

    def fingerprint(self) -> str:
        """``onnx:<sha256 of the model, 16 hex>:<input WxH>:conf..:iou..:min..``."""
        w, ht = self.input_size
        return (
            f"onnx:{self._digest}:{w}x{ht}:conf{self.detection_confidence:g}:"
            f"iou{self.nms_iou:g}:min{self.min_confidence:g}"
        )

    def letterbox(self, rgb: np.ndarray) -> Letterbox:
        """The letterbox this model's input uses for an image like ``rgb``."""
        return Letterbox.fit(
            (rgb.shape[1], rgb.shape[0]), self.input_size, self.stride if self.dynamic else None
        )

    def detect(self, rgb: np.ndarray) -> tuple[Detections, np.ndarray, Letterbox]:
        """Run the model: detections (boxes in image pixels), prototypes, letterbox."""
        rgb = check_rgb(rgb)
        box = self.letterbox(rgb)
        x = box.apply(rgb).transpose(2, 0, 1)[None].astype(np.float32) / 255.0
        pred, protos = self.session.run(self._outputs, {self._input: x})
        rows = 6 + self.num_masks if self.end2end else 4 + self.num_classes + self.num_masks
        if pred.shape[2 if self.end2end else 1] != rows or protos.shape[1] != self.num_masks:
            raise InputError(
                f"{self.path}: the model output {pred.shape} and {protos.shape}, not the "
                f"{rows} values per anchor and {self.num_masks} prototypes it declares; "
                f"re-export it"
            )
        if self.end2end:
            det = decode_end2end(pred[0], self.detection_confidence)
        else:
            det = decode_predictions(
                pred[0], self.num_classes, self.detection_confidence, self.nms_iou
            )
        return replace(det, boxes=box.boxes_to_image(det.boxes)), protos[0], box

    def segment(self, rgb: np.ndarray) -> Segmentation:
        det, protos, box = self.detect(rgb)
        return paint_instances(det, protos, box, self.lut, self.min_confidence)


def _make_onnx(params: SegmenterParams) -> Segmenter:
    return make_instance_segmenter(
        OnnxSegmenter, params, "a YOLOv8/YOLO11-seg ONNX export (.onnx) for the 'onnx' backend"
    )


register_backend("onnx", _make_onnx)
