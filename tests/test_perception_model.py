"""The shipped trailnet model on held-out simulated frames (seeds it was not trained on)."""

from __future__ import annotations

import torch

from trailmap.classes import TrailClass
from trailmap.config import DEFAULT_MODEL
from trailmap.perception.metrics import evaluate_dataset
from trailmap.perception.params import SegmenterParams
from trailmap.perception.segmenter import make_segmenter

from .conftest import standard_sample

MAX_MODEL_BYTES = 8_000_000


def test_shipped_model_is_small_and_loads_with_weights_only():
    assert DEFAULT_MODEL.stat().st_size <= MAX_MODEL_BYTES
    ckpt = torch.load(DEFAULT_MODEL, weights_only=True)
    assert isinstance(ckpt, dict)


def test_shipped_model_meets_the_accuracy_targets():
    segmenter = make_segmenter(SegmenterParams(model=DEFAULT_MODEL))
    # `make samples` exports 60 s of each route with seeds 201/202; training used 101/102
    metrics = evaluate_dataset(segmenter, standard_sample("heldout"), "all")
    print(metrics.as_dict())
    assert metrics.num_images >= 300
    assert metrics.miou >= 0.85
    assert metrics.iou[TrailClass.TRAIL] >= 0.90
    assert min(metrics.iou) >= 0.60, dict(zip(metrics.class_names, metrics.iou, strict=True))


def test_shipped_model_on_a_world_it_never_saw(tmp_path):
    """A park generated from a held-out world seed (make model trains on 1001-1012 and the
    standard park): every class at IoU >= 0.60, mIoU >= 0.85, trail >= 0.90 there too."""
    from typer.testing import CliRunner

    from trailmap.cli import app

    out = tmp_path / "heldout_world"
    result = CliRunner().invoke(app, [
        "simulate", "--world-seed", "2002", "--route", "path2", "--seed", "20022",
        "--sim-config", "dataset_sim",
        "--dataset", str(out)])
    assert result.exit_code == 0, result.output
    segmenter = make_segmenter(SegmenterParams(model=DEFAULT_MODEL))
    metrics = evaluate_dataset(segmenter, out, "all")
    print(metrics.as_dict())
    assert metrics.num_images >= 50
    assert not metrics.scarce.any()  # every class has enough pixels to be judged
    assert metrics.miou >= 0.85
    assert metrics.iou[TrailClass.TRAIL] >= 0.90
    assert min(metrics.iou) >= 0.60, dict(zip(metrics.class_names, metrics.iou, strict=True))
