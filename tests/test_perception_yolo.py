"""The yolo and onnx segmenter backends.

Main-environment tests: the onnx backend's letterbox, NMS and mask decoding on crafted arrays
(hand-computed expectations), crafted ONNX graphs through onnxruntime, bad model files, and the
yolo backend's colour order and painting with a stand-in model. The end-to-end test runs
tests/yolo_env_check.py inside the yolo environment (``make setup-yolo``): train YOLOv8n-seg for
two epochs, segment with the yolo backend, export to ONNX, compare with the onnx backend.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from trailmap.classes import CLASS_NAMES
from trailmap.errors import InputError
from trailmap.perception.dataset import DatasetWarning
from trailmap.perception.instances import InstanceCanvas, model_class_lut, paint_order
from trailmap.perception.onnx_backend import (
    Detections,
    Letterbox,
    OnnxSegmenter,
    box_iou,
    decode_end2end,
    decode_predictions,
    nms,
    paint_instances,
    xywh_to_xyxy,
)
from trailmap.perception.params import SegmenterParams
from trailmap.perception.segmenter import available_backends, make_segmenter

REPO = Path(__file__).resolve().parents[1]
YOLO_PYTHON = REPO / ".venv-yolo" / "bin" / "python"
CHECK = REPO / "tests" / "yolo_env_check.py"


# -- letterbox ---------------------------------------------------------------------------------
def test_letterbox_fit_square_and_rect():
    box = Letterbox.fit((640, 360), (320, 320))
    assert (box.resized, box.input_size, box.pad_x, box.pad_y) == ((320, 180), (320, 320), 0, 70)
    assert box.scale_x == box.scale_y == 0.5
    rect = Letterbox.fit((640, 360), (320, 320), stride=32)  # 140 rows of padding -> 140 % 32
    assert (rect.input_size, rect.pad_y) == ((320, 192), 6)
    odd = Letterbox.fit((640, 362), (320, 320))  # 139 rows: 69 above, 70 below (ultralytics)
    assert (odd.resized, odd.pad_y) == ((320, 181), 69)
    tall = Letterbox.fit((100, 200), (64, 64))
    assert (tall.resized, tall.pad_x, tall.pad_y) == ((32, 64), 16, 0)


def test_letterbox_apply_and_boxes_back():
    rgb = np.zeros((360, 640, 3), np.uint8)
    rgb[:, :320] = (200, 10, 30)
    box = Letterbox.fit((640, 360), (320, 320), stride=32)
    x = box.apply(rgb)
    assert x.shape == (192, 320, 3)
    assert (x[:6] == 114).all() and (x[-6:] == 114).all()  # grey border, 6 rows each side
    assert (x[6:186, :150] == (200, 10, 30)).all() and (x[6:186, 170:] == 0).all()
    back = box.boxes_to_image(np.array([[10, 76, 110, 126], [-5, 0, 400, 300]], np.float32))
    np.testing.assert_allclose(back, [[20, 140, 220, 240], [0, 0, 640, 360]])


# -- boxes and NMS -----------------------------------------------------------------------------
def test_xywh_and_iou():
    np.testing.assert_allclose(xywh_to_xyxy(np.array([[50.0, 40, 20, 10]])), [[40, 35, 60, 45]])
    a = np.array([0.0, 0, 10, 10])
    others = np.array([[1.0, 0, 11, 10], [0, 0, 10, 5], [20, 20, 30, 30], [3, 3, 3, 3]])
    np.testing.assert_allclose(box_iou(a, others), [90 / 110, 0.5, 0.0, 0.0])


def test_nms_greedy_classwise_and_threshold():
    boxes = np.array([[0.0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30]])
    scores = np.array([0.9, 0.8, 0.7])
    assert nms(boxes, scores, 0.7).tolist() == [0, 2]  # IoU 0.82 suppresses the second box
    assert nms(boxes, scores, 0.7, classes=np.array([0, 1, 0])).tolist() == [0, 1, 2]
    assert nms(boxes, scores, 0.85).tolist() == [0, 1, 2]
    half = np.array([[0.0, 0, 10, 10], [0, 0, 10, 5]])  # IoU exactly 0.5
    assert nms(half, np.array([0.9, 0.8]), 0.5).tolist() == [0, 1]  # kept: not above
    assert nms(half, np.array([0.9, 0.8]), 0.49).tolist() == [0]
    apart = np.array([[0.0, 0, 1, 1], [5, 5, 6, 6], [9, 9, 10, 10]])
    assert nms(apart, np.array([0.2, 0.9, 0.5]), 0.5).tolist() == [1, 2, 0]  # by score
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def _output0(anchors: list[tuple[list[float], list[float], list[float]]]) -> np.ndarray:
    """(4 + nc + nm, A) from per-anchor (cx cy w h, class scores, coefficients)."""
    return np.array([box + cls + coef for box, cls, coef in anchors], np.float32).T


def test_decode_predictions_hand_computed():
    pred = _output0([
        ([50, 50, 20, 20], [0.9, 0.1], [1, 0]),
        ([52, 50, 20, 20], [0.8, 0.0], [2, 0]),  # IoU 0.82 with anchor 0, same class: dropped
        ([52, 50, 20, 20], [0.0, 0.6], [3, 0]),  # same box, other class: kept
        ([70, 70, 10, 10], [0.1, 0.2], [4, 0]),  # below the threshold
        ([10, 10, 4, 4], [0.3, 0.0], [5, 0]),
    ])
    det = decode_predictions(pred, num_classes=2, conf_threshold=0.25, iou_threshold=0.7)
    np.testing.assert_allclose(det.scores, [0.9, 0.6, 0.3])
    assert det.classes.tolist() == [0, 1, 0]
    np.testing.assert_allclose(det.boxes, [[40, 40, 60, 60], [42, 40, 62, 60], [8, 8, 12, 12]])
    assert det.coeffs[:, 0].tolist() == [1, 3, 5]
    few = decode_predictions(pred, 2, 0.25, 0.7, max_det=2)
    assert len(few) == 2
    none = decode_predictions(pred, 2, 0.95, 0.7)
    assert len(none) == 0 and none.coeffs.shape == (0, 2)


def test_decode_end2end():
    rows = np.array([[0, 0, 4, 4, 0.3, 1, 1, 0], [2, 2, 8, 8, 0.9, 0, 0, 1],
                     [0, 0, 1, 1, 0.1, 0, 0, 0]], np.float32)
    det = decode_end2end(rows, conf_threshold=0.25)
    np.testing.assert_allclose(det.scores, [0.9, 0.3])
    assert det.classes.tolist() == [0, 1] and det.coeffs.tolist() == [[0, 1], [1, 0]]


# -- masks -------------------------------------------------------------------------------------
def _halves() -> np.ndarray:
    """Two 8 x 8 prototypes: +1 on the left half / -1 right; +1 on the top half / -1 bottom."""
    left = np.where(np.arange(8)[None, :] < 4, 1.0, -1.0) * np.ones((8, 1))
    return np.stack([left, left.T]).astype(np.float32)


def test_paint_instances_ascending_confidence_and_box_crop():
    box = Letterbox.fit((8, 8), (8, 8))  # identity: prototypes at image resolution
    det = Detections(boxes=np.array([[0, 0, 8, 8], [0, 0, 8, 8], [4.5, 0, 8, 8]], np.float32),
                     scores=np.array([0.5, 0.8, 0.9], np.float32), classes=np.array([0, 1, 0]),
                     coeffs=np.array([[1, 0], [0, 1], [-1, 0]], np.float32))
    lut = np.array([2, 5], np.uint8)
    seg = paint_instances(det, _halves(), box, lut)
    expect = np.full((8, 8), 255)
    expect[4:, :4] = 2  # left half (0.5), under the more confident top half
    expect[:4, :] = 5  # top half (0.8)
    expect[:, 5:] = 2  # right half (0.9), only inside its box: columns 5..7 (x1 = 4.5)
    assert seg.labels.tolist() == expect.tolist()
    conf = np.zeros((8, 8), np.float32)
    conf[4:, :4], conf[:4, :], conf[:, 5:] = 0.5, 0.8, 0.9
    np.testing.assert_allclose(seg.confidence, conf)
    strict = paint_instances(det, _halves(), box, lut, min_confidence=0.6)
    assert (strict.labels[4:, :4] == 255).all() and (strict.labels[:4, :5] == 5).all()
    empty = paint_instances(Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int),
                                       np.zeros((0, 2))), _halves(), box, lut)
    assert (empty.labels == 255).all() and (empty.confidence == 0).all()


def test_masks_undo_the_letterbox():
    # a 16 x 8 image in an 8 x 8 input: scaled by 0.5 to 8 x 4, 2 grey rows above and below
    box = Letterbox.fit((16, 8), (8, 8))
    assert (box.resized, box.pad_y) == ((8, 4), 2)
    proto = np.full((1, 8, 8), -1.0, np.float32)
    proto[0, 2:4] = 1.0  # the top half of the image's rows in the input (rows 2..5)
    det = Detections(boxes=np.array([[0, 0, 16, 8]], np.float32), scores=np.array([0.7]),
                     classes=np.array([0]), coeffs=np.array([[1.0]], np.float32))
    seg = paint_instances(det, proto, box, np.array([6], np.uint8))
    assert (seg.labels[:4] == 6).all() and (seg.labels[4:] == 255).all()
    # prototypes at a quarter of the input's resolution (as YOLO's): +1 on input rows 0..3,
    # -1 on 4..7; image row y samples prototype row (y + 0.5) / 8: positive for y <= 3
    coarse = np.array([[[1.0, 1.0], [-1.0, -1.0]]], np.float32)
    seg = paint_instances(det, coarse, box, np.array([6], np.uint8))
    assert (seg.labels[:4] == 6).all() and (seg.labels[4:] == 255).all()


def test_canvas_and_order():
    assert paint_order(np.array([0.5, 0.2, 0.5, 0.9])).tolist() == [1, 0, 2, 3]
    canvas = InstanceCanvas(2, 3)
    canvas.paint(np.ones((2, 2), bool), 255, 0.9, left=1)  # an unmatched class: unknown
    canvas.paint(np.array([[True]]), 4, 0.4)
    seg = canvas.result()
    assert seg.labels.tolist() == [[4, 255, 255], [255, 255, 255]]
    assert seg.confidence.tolist() == [[pytest.approx(0.4), 0, 0], [0, 0, 0]]


def test_model_class_names_mapped_onto_trailmap():
    with pytest.warns(DatasetWarning, match="sky"):
        lut = model_class_lut(["Trail", "tree trunk", "sky"], None, "m.onnx")
    assert lut.tolist() == [2, 5, 255]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lut = model_class_lut(["Trail", "tree trunk", "sky"], {"sky": "vegetation"}, "m.onnx")
    assert lut.tolist() == [2, 5, 6]
    with pytest.raises(InputError, match=r"m\.onnx: none of the model's classes .*class_map"):
        model_class_lut(["person", "car"], None, "m.onnx")


# -- the onnx backend on crafted ONNX graphs -------------------------------------------------
def _onnx_model(path: Path, out0: np.ndarray, out1: np.ndarray, input_hw=(8, 8),
                meta: dict[str, str] | None = None, dynamic: bool = False) -> Path:
    """An ONNX model whose outputs are constants ``out0``/``out1``, with metadata ``meta``."""
    import onnx  # the dev extra's: builds graphs; the backend itself needs only onnxruntime
    from onnx import TensorProto, helper, numpy_helper

    shape = [1, 3, *input_hw] if not dynamic else ["batch", 3, "height", "width"]
    nodes, outputs = [], []
    for name, arr in (("output0", out0), ("output1", out1)):
        if arr is None:
            continue
        nodes.append(helper.make_node("Constant", [], [f"{name}_c"],
                                      value=numpy_helper.from_array(arr.astype(np.float32))))
        nodes.append(helper.make_node("Identity", [f"{name}_c"], [name]))
        outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(arr.shape)))
    graph = helper.make_graph(nodes, "crafted",
                              [helper.make_tensor_value_info("images", TensorProto.FLOAT, shape)],
                              outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if meta:
        helper.set_model_props(model, meta)
    onnx.save(model, str(path))
    return path


def _crafted(tmp_path: Path, **kw) -> Path:
    # 2 classes, 2 prototypes at the 8 x 8 input; anchors: left-half "trail" (0.5), top-half
    # "tree trunk" (0.8), a low-scoring one
    out0 = _output0([([4, 4, 8, 8], [0.5, 0.0], [1, 0]), ([4, 4, 8, 8], [0.0, 0.8], [0, 1]),
                     ([4, 4, 2, 2], [0.1, 0.1], [1, 1])])[None]
    meta = {"names": "{0: 'trail', 1: 'Tree Trunk'}", "stride": "32", "end2end": "False"}
    return _onnx_model(tmp_path / "crafted.onnx", out0, _halves()[None], meta=meta, **kw)


def test_onnx_backend_segments_crafted_model(tmp_path):
    seg = make_segmenter(SegmenterParams(backend="onnx", model=_crafted(tmp_path)))
    assert isinstance(seg, OnnxSegmenter) and seg.names == ("trail", "Tree Trunk")
    assert seg.input_size == (8, 8) and not seg.dynamic and seg.num_classes == 2
    out = seg.segment(np.zeros((8, 8, 3), np.uint8))
    expect = np.full((8, 8), 255)
    expect[4:, :4] = 2
    expect[:4] = 5
    assert out.labels.tolist() == expect.tolist()
    # a 16 x 16 image is scaled into the 8 x 8 input; the masks come back at 16 x 16
    big = seg.segment(np.zeros((16, 16, 3), np.uint8))
    assert big.labels.shape == (16, 16)
    assert (big.labels[:8] == 5).all() and (big.labels[8:, :8] == 2).all()
    assert (big.labels[8:, 8:] == 255).all()
    assert seg.fingerprint().startswith("onnx:") and ":8x8:conf0.25:" in seg.fingerprint()
    other = make_segmenter(SegmenterParams(backend="onnx", model=seg.path, nms_iou=0.5))
    assert other.fingerprint() != seg.fingerprint()
    mapped = make_segmenter(SegmenterParams(backend="onnx", model=seg.path,
                                            class_map={"trail": "rough_trail"}))
    assert mapped.lut.tolist() == [7, 5]


def test_onnx_backend_feeds_rgb_scaled_to_unit(tmp_path):
    seg = make_segmenter(SegmenterParams(backend="onnx", model=_crafted(tmp_path)))
    fed = {}
    real = seg.session

    class Spy:
        def run(self, names, feed):
            fed.update(feed)
            return real.run(names, feed)

    seg.session = Spy()
    rgb = np.zeros((8, 8, 3), np.uint8)
    rgb[..., 0], rgb[..., 2] = 255, 51  # red, a little blue
    seg.segment(rgb)
    x = fed["images"]
    assert x.shape == (1, 3, 8, 8) and x.dtype == np.float32
    np.testing.assert_allclose(x[0, :, 0, 0], [1.0, 0.0, 0.2])  # channel 0 is red: RGB


def test_onnx_backend_dynamic_and_end2end(tmp_path):
    dyn = make_segmenter(SegmenterParams(backend="onnx", model=_onnx_model(
        tmp_path / "dyn.onnx", _output0([([4, 4, 8, 8], [0.9], [1, 0])])[None], _halves()[None],
        meta={"names": "{0: 'grass'}", "imgsz": "[320, 320]", "stride": "32"}, dynamic=True)))
    assert dyn.dynamic and dyn.input_size == (320, 320)
    assert dyn.letterbox(np.zeros((360, 640, 3), np.uint8)).input_size == (320, 192)
    fixed = make_segmenter(SegmenterParams(backend="onnx", model=dyn.path, input_size=(160, 96)))
    assert fixed.input_size == (160, 96)
    rows = np.array([[[0, 0, 8, 4, 0.9, 1, 1, 0], [0, 0, 8, 8, 0.6, 0, 0, 1]]], np.float32)
    e2e = make_segmenter(SegmenterParams(backend="onnx", model=_onnx_model(
        tmp_path / "e2e.onnx", rows, _halves()[None],
        meta={"names": "{0: 'rock', 1: 'root'}", "end2end": "True"})))
    assert e2e.end2end
    out = e2e.segment(np.zeros((8, 8, 3), np.uint8))
    expect = np.full((8, 8), 255)
    expect[:4] = 1  # rock: top half (0.6)
    expect[:4, :4] = 3  # root: left half within its box (rows 0..3), more confident
    assert out.labels.tolist() == expect.tolist()


def test_onnx_backend_bad_models(tmp_path):
    with pytest.raises(InputError, match=r"segmenter\.model is not set"):
        make_segmenter(SegmenterParams(backend="onnx"))
    missing = tmp_path / "missing.onnx"
    with pytest.raises(InputError, match=re.escape(f"{missing}: ONNX model not found")):
        make_segmenter(SegmenterParams(backend="onnx", model=missing))
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(os.urandom(3000))
    with pytest.raises(InputError, match=re.escape(f"{corrupt}: not a readable ONNX")) as err:
        make_segmenter(SegmenterParams(backend="onnx", model=corrupt))
    assert "\n" not in str(err.value)
    detect = _onnx_model(tmp_path / "detect.onnx", np.zeros((1, 84, 21)), None)  # no protos
    with pytest.raises(InputError, match=r"detect\.onnx: not a YOLO segmentation export"):
        make_segmenter(SegmenterParams(backend="onnx", model=detect))
    few = _onnx_model(tmp_path / "few.onnx", np.zeros((1, 30, 21)), np.zeros((1, 32, 2, 2)))
    with pytest.raises(InputError, match="not a YOLO segmentation export"):
        make_segmenter(SegmenterParams(backend="onnx", model=few))  # 30 < 4 + 1 + 32 rows
    unnamed = _onnx_model(tmp_path / "unnamed.onnx", np.zeros((1, 4 + 3 + 2, 5)),
                          np.zeros((1, 2, 2, 2)))
    with pytest.raises(InputError, match="3 classes but no 'names' metadata"):
        make_segmenter(SegmenterParams(backend="onnx", model=unnamed))
    mismatch = _onnx_model(tmp_path / "mismatch.onnx", np.zeros((1, 4 + 3 + 2, 5)),
                           np.zeros((1, 2, 2, 2)), meta={"names": "{0: 'grass'}"})
    with pytest.raises(InputError, match="names 1 classes but its outputs have 3"):
        make_segmenter(SegmenterParams(backend="onnx", model=mismatch))
    with pytest.raises(InputError, match=r"takes 8 x 8 input, not segmenter\.input_size 16 x 16"):
        make_segmenter(SegmenterParams(backend="onnx", model=_crafted(tmp_path),
                                       input_size=(16, 16)))
    eight = _onnx_model(tmp_path / "eight.onnx", np.zeros((1, 4 + 8 + 2, 5)),
                        np.zeros((1, 2, 2, 2)))  # no names, 8 classes: trailmap's own order
    assert make_segmenter(SegmenterParams(backend="onnx", model=eight)).names == CLASS_NAMES


# -- the yolo backend, without ultralytics -----------------------------------------------------
def test_main_environment_has_no_ultralytics_and_says_what_to_do():
    assert importlib.util.find_spec("ultralytics") is None, "ultralytics belongs in .venv-yolo"
    assert "yolo" not in available_backends() and "onnx" in available_backends()
    for params in (SegmenterParams(backend="yolo"),
                   SegmenterParams(backend="yolo", model=REPO / "best.pt")):
        with pytest.raises(InputError, match=r"make setup-yolo.*\.venv-yolo/bin/trailmap") as err:
            make_segmenter(params)
        assert "\n" not in str(err.value)


class _Tensor:
    def __init__(self, a):
        self.a = np.asarray(a)

    def cpu(self):
        return self

    def numpy(self):
        return self.a

    def __len__(self):
        return len(self.a)


class _Boxes:
    def __init__(self, conf, cls):
        self.conf, self.cls = _Tensor(conf), _Tensor(cls)

    def __len__(self):
        return len(self.conf)


def test_yolo_backend_feeds_bgr_and_paints_ascending():
    from trailmap.perception.yolo import YoloSegmenter

    masks = np.zeros((2, 4, 6), np.uint8)
    masks[0, :, :3] = 1  # left, confidence 0.9
    masks[1, :2, :] = 1  # top, confidence 0.4: painted first, under the left one
    result = SimpleNamespace(orig_shape=(4, 6), masks=SimpleNamespace(data=_Tensor(masks)),
                             boxes=_Boxes([0.9, 0.4], [1, 0]))
    calls = {}

    class Model:
        def predict(self, images, **kw):
            calls["images"], calls["kw"] = images, kw
            return [result]

    seg = YoloSegmenter.__new__(YoloSegmenter)  # no checkpoint: a stand-in model
    seg.model, seg.imgsz, seg.device = Model(), None, "cpu"
    seg.detection_confidence, seg.nms_iou, seg.min_confidence = 0.3, 0.6, 0.0
    seg.lut = np.array([2, 1], np.uint8)
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 0] = 200  # red
    out = seg.segment(rgb)
    (bgr,) = calls["images"]
    assert bgr[0, 0].tolist() == [0, 0, 200]  # ultralytics takes BGR numpy images
    assert calls["kw"]["retina_masks"] and calls["kw"]["conf"] == 0.3 and calls["kw"]["iou"] == 0.6
    expect = np.full((4, 6), 255)
    expect[:2] = 2
    expect[:, :3] = 1
    assert out.labels.tolist() == expect.tolist()
    assert out.confidence[0, 5] == pytest.approx(0.4) and out.confidence[3, 0] == pytest.approx(0.9)


# -- the real thing, in the yolo environment ---------------------------------------------------
def _yolo_python() -> Path:
    if YOLO_PYTHON.exists():
        return YOLO_PYTHON
    msg = f"{YOLO_PYTHON} is missing: run `make setup-yolo` (the ~6 GB Ultralytics environment)"
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)  # the one opt-in environment; CI sets it up and fails without it


@pytest.mark.slow
def test_yolo_environment_train_segment_export_agree(tmp_path, tiny_world, robot):
    """YOLOv8n-seg from its yaml, 2 epochs on a tiny simulated export, yolo vs onnx backend."""
    python = _yolo_python()
    from trailmap.sim.config import SimConfig
    from trailmap.sim.record import simulate

    dataset = tmp_path / "dataset"
    summary = simulate(tiny_world, SimConfig(), robot, "tiny", 4, 6.0, [], dataset_dir=dataset)
    assert summary.dataset_frames >= 12
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "check"
    proc = subprocess.run([str(python), str(CHECK), str(dataset), str(out)], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    res = json.loads((out / "result.json").read_text())
    report = json.dumps(res, indent=1)
    assert res["classes"] == 8, report
    assert res["downloads"] == [] and res["network_attempts"] == [], report
    assert res["yolo_labelled_fraction"] >= 0.01, report  # the model finds something
    for name in ("rect", "dynamic"):  # same input tensor as ultralytics: same label image
        assert res["onnx"][name]["agreement"] >= 0.95, report
        assert res["onnx"][name]["agreement_labelled"] >= 0.8, report
    assert res["mask_geometry"]["min_iou"] >= 0.95, report
    assert 0.2 < res["mask_geometry"]["mean_box_fill"] < 0.8, report  # masks with boundaries
    bad = res["bad_models"]
    assert set(bad) == {"missing", "corrupt", "foreign", "detect", "onnx"}, report
    for said in bad.values():
        assert said != "NO ERROR" and "\n" not in said, report
        assert said.startswith(str(out)), report  # names the file
    assert "not found" in bad["missing"] and "'detect' model" in bad["detect"]
    assert "backend 'onnx'" in bad["onnx"]

    # the ONNX export in this (main) environment: onnxruntime only, no ultralytics
    seg = make_segmenter(SegmenterParams(backend="onnx", model=out / "best_rect.onnx",
                                         detection_confidence=res["detection_confidence"]))
    labels = seg.segment(np.load(out / "frame_rgb.npy")).labels
    assert (labels == np.load(out / "yolo_labels.npy")).mean() >= 0.95

    # the user's way in: .venv-yolo/bin/trailmap with the yolo backend
    cli = subprocess.run([str(python), "-m", "trailmap.cli", "eval-seg", str(dataset),
                          "--backend", "yolo", "--model", res["best_pt"], "--split", "test"],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0 and "mIoU" in cli.stdout, cli.stderr[-2000:] + cli.stdout


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
