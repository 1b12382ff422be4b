"""A model file never runs code: hostile checkpoints are refused by every backend, in the main
environment (trailnet, onnx) and in the yolo environment (Ultralytics in its safe mode), while
genuine checkpoints still load. See tests/model_safety_check.py for the hostile forms."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from trailmap.errors import InputError
from trailmap.perception.params import SegmenterParams
from trailmap.perception.segmenter import make_segmenter

REPO = Path(__file__).resolve().parents[1]
CHECK = REPO / "tests" / "model_safety_check.py"
YOLO_PYTHON = REPO / ".venv-yolo" / "bin" / "python"


def _check(result: dict, backends: set[str]) -> None:
    report = json.dumps(result, indent=1)
    assert backends <= set(result["backends"]), report
    for backend in backends:
        cases = {k: v for k, v in result["cases"].items() if k.startswith(f"{backend}/")}
        assert len(cases) == 6, report  # zip, legacy, raw pickle; bare and in a dict
        for name, case in cases.items():
            assert not case["ran"], f"{name}: the model file ran code\n{report}"
            assert case["said"] != "LOADED" and "\n" not in case["said"], report
            assert case["said"].startswith(str(Path(result["out"]))), report  # names the file
        assert result["genuine"][backend] == "LOADED", report


def _run(python: Path, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"),
                                                        os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([str(python), str(CHECK), str(out)], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "out": str(out)}


def test_hostile_checkpoints_run_nothing_in_the_main_environment(tmp_path):
    _check(_run(Path(sys.executable), tmp_path), {"trailnet"})


def test_hostile_checkpoints_run_nothing_in_the_yolo_environment(tmp_path):
    if not YOLO_PYTHON.exists():
        msg = f"{YOLO_PYTHON} is missing: run `make setup-yolo`"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)  # the one opt-in environment; CI sets it up and fails without it
    _check(_run(YOLO_PYTHON, tmp_path), {"trailnet", "yolo"})


def test_onnx_model_with_a_custom_operator_is_refused(tmp_path):
    """onnxruntime loads no custom-op library unless registered, and trailmap registers none:
    a graph naming an operator of an unknown domain is refused with one line."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 8, 8])
    y = helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 3, 8, 8])
    node = helper.make_node("Payload", ["images"], ["output0"], domain="com.example.hostile")
    graph = helper.make_graph([node], "g", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17),
                                                    helper.make_opsetid("com.example.hostile", 1)])
    path = tmp_path / "custom_op.onnx"
    onnx.save(model, path)
    with pytest.raises(InputError) as info:
        make_segmenter(SegmenterParams(backend="onnx", model=path))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_random_bytes_are_called_a_damaged_file_not_python_objects(tmp_path):
    path = tmp_path / "noise.pt"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(InputError) as info:
        make_segmenter(SegmenterParams(backend="trailnet", model=path))
    said = str(info.value)
    assert "Python objects" not in said and "not a torch checkpoint" in said, said
