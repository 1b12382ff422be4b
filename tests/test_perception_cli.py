"""train-seg and eval-seg from the command line, on data the simulator exports."""

from __future__ import annotations

import json
import shutil

import torch
from typer.testing import CliRunner

from trailmap.cli import app

runner = CliRunner()


def test_train_then_eval_on_dataset_and_recording(tiny_recording, tmp_path):
    root, _ = tiny_recording
    model = tmp_path / "m.pt"
    result = runner.invoke(app, ["train-seg", str(root / "dataset"), "--out", str(model),
                                 "--epochs", "1", "--batch-size", "4"])
    assert result.exit_code == 0, result.output
    assert "epoch 1/1" in result.output  # epochs are counted from 1
    ckpt = torch.load(model, weights_only=True)
    assert ckpt["format"] == "trailmap.segmentation-model" and ckpt["format_version"] == 1
    assert ckpt["architecture"] == "trailnet" and ckpt["metadata"]["epochs"] == 1
    metrics = tmp_path / "m.json"
    result = runner.invoke(app, ["eval-seg", str(root / "dataset"), "--model", str(model),
                                 "--split", "all", "--json", str(metrics)])
    assert result.exit_code == 0, result.output
    data = json.loads(metrics.read_text())
    assert 0.0 <= data["miou"] <= 1.0 and data["num_images"] > 0
    # An export whose yaml is named data.yml is a dataset too, not a recording.
    yml = tmp_path / "export"
    shutil.copytree(root / "dataset", yml)
    (yml / "data.yaml").rename(yml / "data.yml")
    result = runner.invoke(app, ["eval-seg", str(yml), "--model", str(model), "--split", "all",
                                 "--json", str(metrics)])
    assert result.exit_code == 2 and "--overwrite" in result.output  # never replaced unasked
    result = runner.invoke(app, ["eval-seg", str(yml), "--model", str(model), "--split", "all",
                                 "--json", str(metrics), "--overwrite"])
    assert result.exit_code == 0, result.output
    assert json.loads(metrics.read_text())["num_images"] == data["num_images"]
    result = runner.invoke(app, ["eval-seg", str(root / "tiny.mcap"), "--model", str(model),
                                 "--every", "3"])
    assert result.exit_code == 0, result.output
    assert "mIoU" in result.output


def test_eval_seg_bad_inputs(tiny_recording, tmp_path):
    root, _ = tiny_recording
    result = runner.invoke(app, ["eval-seg", str(root / "dataset"),
                                 "--model", str(tmp_path / "missing.pt")])
    assert result.exit_code != 0 and "missing.pt" in result.output
    assert "Traceback" not in result.output
    result = runner.invoke(app, ["train-seg", str(tmp_path), "--out", str(tmp_path / "m.pt")])
    assert result.exit_code != 0 and "data.yaml" in result.output
