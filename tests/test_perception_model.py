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
    assert metrics.miou >= 0.80
    assert metrics.iou[TrailClass.TRAIL] >= 0.90
