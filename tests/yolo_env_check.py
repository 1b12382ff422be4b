"""End-to-end check of the ``yolo`` and ``onnx`` backends, run with the yolo environment's Python.

    .venv-yolo/bin/python tests/yolo_env_check.py DATASET OUT [--epochs 2] [--imgsz 160]

Builds YOLOv8n-seg from ultralytics' bundled yaml with DATASET's 8 classes (random weights, no
pretrained download), trains it for ``--epochs`` on DATASET (a ``trailmap simulate --dataset``
export; each training image listed ``--repeat`` times so that a dozen frames give enough steps),
keeps ``best.pt`` and segments a test frame through trailmap's ``yolo`` backend. Then exports the
model to ONNX three ways and segments the frame with the ``onnx`` backend:

- ``rect``: fixed input of the shape ultralytics letterboxes this frame to for a ``.pt``
  (rectangular, padded to the stride): both backends see the same input tensor;
- ``dynamic``: dynamic input shape, which the onnx backend letterboxes the same way;
- ``square``: ultralytics' default fixed imgsz x imgsz export (more padding: a barely trained
  model answers differently, so its agreement is only reported).

It also compares instance masks decoded by trailmap with ultralytics' own decoding on smooth
random prototypes (``mask_geometry``), and records what the yolo backend says about unusable
model files (``bad_models``). Internet access is refused and recorded throughout.
Writes OUT/result.json (also printed as the last line): agreements, labelled fractions,
timings, downloads and connections attempted.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ATTEMPTS: list[str] = []  # network use attempted (refused), with where it came from


def _record(what: str) -> None:
    frames = [f for f in traceback.extract_stack()[:-2] if "/socket.py" not in f.filename]
    where = " < ".join(f"{Path(f.filename).name}:{f.lineno}" for f in reversed(frames[-14:]))
    ATTEMPTS.append(f"{what} ({where})")


def guard_network() -> None:
    """Refuse (and record) every Internet connection and name lookup from here on."""
    connect, lookup = socket.socket.connect, socket.getaddrinfo

    def guarded_connect(self: socket.socket, address: Any) -> None:
        if self.family in (socket.AF_INET, socket.AF_INET6):
            _record(f"connect {address}")
            raise OSError("network refused by yolo_env_check")
        connect(self, address)

    def guarded_lookup(host: Any, *args: Any, **kwargs: Any) -> Any:
        if host not in (None, "localhost", "127.0.0.1", "::1"):
            _record(f"getaddrinfo {host}")
            raise socket.gaierror("network refused by yolo_env_check")
        return lookup(host, *args, **kwargs)

    socket.socket.connect = guarded_connect  # type: ignore[method-assign]
    socket.getaddrinfo = guarded_lookup  # type: ignore[assignment]


class DownloadLog(logging.Handler):
    """Ultralytics log lines that announce a download."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if "downloading" in msg.lower():
            self.lines.append(msg.strip()[:200])


def compare(labels: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Agreement of two label images: over all pixels and over those either one labels."""
    same = labels == ref
    either = (labels != 255) | (ref != 255)
    return {"agreement": float(same.mean()),
            "agreement_labelled": float(same[either].mean()) if either.any() else 1.0,
            "labelled_fraction": float((labels != 255).mean())}


def mask_geometry(image_size: tuple[int, int], imgsz: int, n: int = 12) -> dict[str, float]:
    """IoU of each instance mask: trailmap's decoding vs ultralytics' ``process_mask_native``.

    Smooth random prototypes and coefficients (masks with real boundaries inside their boxes,
    which a barely trained model does not give), random boxes, the rect letterbox of an image
    of ``image_size`` at ``imgsz``.
    """
    import cv2
    import torch
    from ultralytics.utils import ops

    from trailmap.perception.onnx_backend import Detections, Letterbox, instance_masks

    w, h = image_size
    box = Letterbox.fit((w, h), (imgsz, imgsz), stride=32)
    mw, mh = box.input_size[0] // 4, box.input_size[1] // 4
    rng = np.random.default_rng(0)
    coarse = rng.normal(size=(32, max(mh // 4, 2), max(mw // 4, 2))).astype(np.float32)
    protos = np.stack([cv2.resize(c, (mw, mh), interpolation=cv2.INTER_CUBIC) for c in coarse])
    coeffs = rng.normal(size=(n, 32)).astype(np.float32)
    xy = rng.uniform([0, 0], [w * 0.6, h * 0.6], size=(n, 2))
    boxes = np.concatenate([xy, xy + rng.uniform([w * 0.2, h * 0.2], [w * 0.4, h * 0.4],
                                                 size=(n, 2))], axis=1).astype(np.float32)
    ref = ops.process_mask_native(torch.from_numpy(protos), torch.from_numpy(coeffs),
                                  torch.from_numpy(boxes.copy()), (h, w)).numpy() > 0
    det = Detections(boxes=boxes, scores=np.linspace(0.9, 0.3, n, dtype=np.float32),
                     classes=np.zeros(n, np.int64), coeffs=coeffs)
    ious, fills = [], []
    for i, top, left, crop in instance_masks(det, protos, box, order=range(n)):
        mine = np.zeros((h, w), bool)
        mine[top:top + crop.shape[0], left:left + crop.shape[1]] = crop
        union = (mine | ref[i]).sum()
        ious.append(float((mine & ref[i]).sum() / union) if union else 1.0)
        fills.append(float(crop.mean()))
    return {"min_iou": min(ious), "mean_iou": float(np.mean(ious)),
            "mean_box_fill": float(np.mean(fills)), "instances": len(ious)}


def bad_models(out_dir: Path, onnx_model: Path) -> dict[str, str]:
    """What the yolo backend says about unusable model files (one line each, or NO ERROR)."""
    import os

    import torch
    import ultralytics

    from trailmap.errors import InputError
    from trailmap.perception.params import SegmenterParams
    from trailmap.perception.segmenter import make_segmenter

    bad = out_dir / "bad"
    bad.mkdir(exist_ok=True)
    (bad / "corrupt.pt").write_bytes(os.urandom(4096))
    torch.save({"state_dict": {"w": torch.zeros(2)}}, bad / "foreign.pt")
    ultralytics.YOLO("yolov8n.yaml").save(bad / "detect.pt")  # a detection model, no masks
    cases = {"missing": bad / "missing.pt", "corrupt": bad / "corrupt.pt",
             "foreign": bad / "foreign.pt", "detect": bad / "detect.pt", "onnx": onnx_model}
    said = {}
    for name, path in cases.items():
        try:
            make_segmenter(SegmenterParams(backend="yolo", model=path))
            said[name] = "NO ERROR"
        except InputError as e:
            said[name] = str(e)
    return said


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--imgsz", type=int, default=160)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--repeat", type=int, default=40, help="times each train image is listed")
    ap.add_argument("--lr", type=float, default=0.01, help="AdamW learning rate")
    ap.add_argument("--conf", type=float, default=0.25,
                    help="detection_confidence of both backends (lowered to keep the 30 best "
                         "instances if the yolo backend labels under 1%% of the frame at it)")
    ap.add_argument("--reuse", action="store_true", help="keep OUT's best.pt if it is there")
    args = ap.parse_args(argv)
    guard_network()
    out_dir = args.out.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)

    from trailmap.perception.dataset import list_images, read_data_yaml, read_rgb
    from trailmap.perception.params import SegmenterParams
    from trailmap.perception.segmenter import make_segmenter
    from trailmap.perception.yolo import import_ultralytics

    t0 = time.perf_counter()
    ultralytics = import_ultralytics()
    downloads = DownloadLog()
    logging.getLogger("ultralytics").addHandler(downloads)
    timings: dict[str, float] = {"import": time.perf_counter() - t0}

    dataset = args.dataset.resolve()
    spec = read_data_yaml(dataset / "data.yaml")
    train_list = out_dir / "train.txt"
    train_list.write_text("".join(f"{p}\n" for p in list_images(spec.split_dir("train"))
                                  for _ in range(args.repeat)))
    data_yaml = out_dir / "data.yaml"
    data_yaml.write_text(yaml.safe_dump({
        "path": str(dataset), "train": str(train_list), "val": "valid/images",
        "names": dict(enumerate(spec.names)),
    }))

    t = time.perf_counter()
    best = out_dir / "train" / "weights" / "best.pt"
    model = ultralytics.YOLO("yolov8n-seg.yaml", task="segment")  # bundled yaml, random weights
    if not (args.reuse and best.is_file()):
        model.train(data=str(data_yaml), epochs=args.epochs, imgsz=args.imgsz, batch=args.batch,
                    workers=0, device="cpu", amp=False, plots=False, pretrained=False, seed=0,
                    deterministic=True, project=str(out_dir), name="train", exist_ok=True,
                    verbose=False, patience=0, mosaic=0.0, warmup_epochs=0, optimizer="AdamW",
                    lr0=args.lr)
    timings["train"] = time.perf_counter() - t
    if not best.is_file():
        raise SystemExit(f"training wrote no {best}")

    frame_path = (list_images(spec.split_dir("test")) or list_images(spec.split_dir("val")))[0]
    rgb = read_rgb(frame_path)
    t = time.perf_counter()
    yolo = make_segmenter(SegmenterParams(backend="yolo", model=best,
                                          detection_confidence=args.conf))
    ref = yolo.segment(rgb)
    timings["yolo_segment"] = time.perf_counter() - t
    conf = args.conf
    if (ref.labels != 255).mean() < 0.01:  # ~nothing at --conf: keep the 30 best instances
        yolo.detection_confidence = 1e-4
        scores = np.sort(yolo.predict([rgb])[0].boxes.conf.cpu().numpy())[::-1]
        conf = float(scores[min(30, len(scores)) - 1]) * 0.999 if len(scores) else 1e-4
        yolo.detection_confidence = conf
        ref = yolo.segment(rgb)
    np.save(out_dir / "yolo_labels.npy", ref.labels)
    np.save(out_dir / "frame_rgb.npy", rgb)

    from trailmap.perception.onnx_backend import Letterbox

    rect = Letterbox.fit((rgb.shape[1], rgb.shape[0]), (args.imgsz, args.imgsz), stride=32)
    exports = {"rect": (rect.input_size, False), "dynamic": ((args.imgsz, args.imgsz), True),
               "square": ((args.imgsz, args.imgsz), False)}
    results: dict[str, Any] = {}
    for name, ((w, h), dynamic) in exports.items():
        t = time.perf_counter()
        exported = Path(ultralytics.YOLO(str(best)).export(
            format="onnx", imgsz=(h, w), simplify=False, dynamic=dynamic, device="cpu"))
        onnx_path = out_dir / f"best_{name}.onnx"
        exported.replace(onnx_path)
        timings[f"export_{name}"] = time.perf_counter() - t
        seg = make_segmenter(SegmenterParams(backend="onnx", model=onnx_path,
                                             detection_confidence=conf))
        t = time.perf_counter()
        labels = seg.segment(rgb).labels
        timings[f"onnx_segment_{name}"] = time.perf_counter() - t
        results[name] = {"model": str(onnx_path), "input_size": list(seg.letterbox(rgb).input_size),
                         **compare(labels, ref.labels)}
    result = {
        "bad_models": bad_models(out_dir, out_dir / "best_rect.onnx"),
        "mask_geometry": mask_geometry((rgb.shape[1], rgb.shape[0]), args.imgsz),
        "best_pt": str(best), "frame": str(frame_path), "classes": len(yolo.model.names),
        "frame_size": [int(rgb.shape[1]), int(rgb.shape[0])], "detection_confidence": conf,
        "yolo_labelled_fraction": float((ref.labels != 255).mean()),
        "yolo_classes_seen": sorted(int(c) for c in np.unique(ref.labels)),
        "onnx": results, "timings_s": {k: round(v, 2) for k, v in timings.items()},
        "downloads": downloads.lines, "network_attempts": ATTEMPTS,
        "ultralytics": ultralytics.__version__,
    }
    (out_dir / "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
