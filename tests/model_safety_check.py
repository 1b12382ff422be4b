"""Hostile model files against every segmenter backend this environment has.

    python tests/model_safety_check.py OUT_DIR

Run by tests/test_model_safety.py with the main environment's Python (trailnet, onnx) and with
the yolo environment's (yolo). Each hostile ``.pt`` unpickles to an object whose ``__reduce__``
creates a marker file: a loader that runs code from a model file leaves the marker behind. The
forms: a torch zip archive (``torch.save``), torch's legacy serialisation and a raw pickle, each
as a bare object and inside a checkpoint-like dict. A genuine checkpoint of each backend must
still load. Prints one JSON object: per backend and case, the error line (or ``LOADED``) and
whether the marker appeared.
"""

from __future__ import annotations

import builtins
import json
import pickle
import sys
from pathlib import Path


class Payload:
    """Unpickles by calling ``open(marker, "w")``: creates the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.open, (self.marker, "w"))


def hostile_files(folder: Path) -> dict[str, tuple[Path, Path]]:
    """name -> (model file, its marker) for every hostile form."""
    import torch

    folder.mkdir(parents=True, exist_ok=True)
    cases = {}
    for wrap in ("bare", "dict"):
        for form in ("zip", "legacy", "pickle"):
            name = f"{form}_{wrap}"
            marker = folder / f"{name}.marker"
            obj = Payload(marker)
            if wrap == "dict":
                obj = {"model": obj, "train_args": {}, "state_dict": {"w": torch.zeros(2)}}
            path = folder / f"{name}.pt"
            if form == "zip":
                torch.save(obj, path)
            elif form == "legacy":
                torch.save(obj, path, _use_new_zipfile_serialization=False)
            else:
                path.write_bytes(pickle.dumps(obj, protocol=2))
            cases[name] = (path, marker)
    return cases


def try_load(backend: str, path: Path) -> str:
    from trailmap.errors import TrailmapError
    from trailmap.perception.params import SegmenterParams
    from trailmap.perception.segmenter import make_segmenter

    try:
        make_segmenter(SegmenterParams(backend=backend, model=path))
    except TrailmapError as exc:
        return str(exc)
    return "LOADED"


def genuine(backend: str, folder: Path) -> Path:
    """A real checkpoint of ``backend``: the shipped trailnet, or a YOLOv8n-seg from its yaml."""
    if backend == "trailnet":
        from trailmap.config import DEFAULT_MODEL

        return Path(DEFAULT_MODEL)
    from trailmap.classes import CLASS_NAMES
    from trailmap.perception.yolo import import_ultralytics

    path = folder / "genuine_yolov8n_seg.pt"
    model = import_ultralytics().YOLO("yolov8n-seg.yaml", task="segment")
    model.model.names = dict(enumerate(CLASS_NAMES))  # as trained on a trailmap export
    model.save(path)
    return path


def main(out: Path) -> dict:
    from trailmap.perception.segmenter import available_backends

    backends = [b for b in ("trailnet", "yolo") if b in available_backends()]
    if "yolo" in backends:
        try:
            from trailmap.perception.yolo import import_ultralytics

            import_ultralytics()
        except Exception:
            backends.remove("yolo")
    result: dict = {"backends": backends, "cases": {}, "genuine": {}}
    for backend in backends:
        folder = out / backend
        for name, (path, marker) in hostile_files(folder).items():
            said = try_load(backend, path)
            result["cases"][f"{backend}/{name}"] = {"said": said, "ran": marker.exists()}
        result["genuine"][backend] = try_load(backend, genuine(backend, folder))
    return result


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))
