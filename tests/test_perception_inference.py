"""trailnet's inference path: BatchNorm folding, NHWC memory, the OpenCV upsampling of the logits,
threads; checked against the plain eval-mode network and torch's own upsampling and softmax."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from trailmap.config import DEFAULT_MODEL
from trailmap.perception.segmenter import TrailnetSegmenter, labels_from_logits
from trailmap.perception.trailnet import (
    build_model,
    fold_batchnorm,
    make_checkpoint,
    quarter_size,
    save_checkpoint,
)


def _model_with_statistics(seed: int = 0):
    """A trailnet whose BatchNorms have non-trivial running statistics and affine parameters."""
    torch.manual_seed(seed)
    model = build_model()
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
            assert n == len(m.running_mean)
    return model.eval()


def test_folded_network_computes_the_same_logits_and_leaves_the_model_alone():
    model = _model_with_statistics()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    folded = fold_batchnorm(model)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    x = torch.randn(2, 3, 64, 96)
    with torch.inference_mode():
        ref = model(x)
        out = folded(x)
        out_cl = folded.to(memory_format=torch.channels_last)(
            x.contiguous(memory_format=torch.channels_last))
    scale = ref.abs().max().item()
    assert scale > 0.1
    assert (out - ref).abs().max().item() <= 1e-4 * scale
    assert (out_cl - ref).abs().max().item() <= 1e-4 * scale
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the original is untouched


@pytest.mark.parametrize("shape", [(224, 384), (225, 383), (17, 30)])
def test_quarter_size_is_the_size_of_the_networks_quarter_features(shape):
    model = build_model().eval()
    with torch.inference_mode():
        f4 = model.stage4(model.stem(torch.zeros(1, 3, *shape)))
    assert tuple(f4.shape[2:]) == quarter_size(*shape)


def test_labels_from_logits_match_torch_upsampling_argmax_and_softmax():
    rng = np.random.default_rng(3)
    low = (rng.normal(0, 3, (8, 56, 96))).astype(np.float32)
    lab, conf = labels_from_logits(low, (640, 360))
    assert lab.shape == conf.shape == (360, 640) and lab.dtype == np.uint8
    assert conf.dtype == np.float32
    up = F.interpolate(torch.from_numpy(low)[None], size=(360, 640), mode="bilinear",
                       align_corners=False)[0]
    prob = torch.softmax(up, dim=0)
    top, arg = prob.max(dim=0)
    np.testing.assert_allclose(conf, top.numpy(), atol=1e-4)  # bilinear weights rounded differently
    # argmax differs only where the two best upsampled logits are within rounding of each other
    srt = torch.sort(up, dim=0, descending=True).values
    close = (srt[0] - srt[1]).numpy() < 1e-3
    differ = lab != arg.numpy()
    assert not np.any(differ & ~close)
    assert differ.mean() < 1e-4
    assert (conf >= 1 / 8 - 1e-6).all() and (conf <= 1 + 1e-6).all()


def test_labels_from_logits_ties_keep_the_first_channel():
    low = np.zeros((3, 4, 5), np.float32)
    low[1, :, 2:] = 1.0
    low[2, :, 2:] = 1.0  # channel 1 and 2 tie: 1 wins, as torch.max does
    lab, conf = labels_from_logits(low, (5, 4))
    assert (lab[:, :2] == 0).all() and (lab[:, 2:] == 1).all()
    np.testing.assert_allclose(conf[:, :2], 1 / 3, rtol=1e-6)


def _reference_segmentation(seg: TrailnetSegmenter, rgb: np.ndarray):
    """The unfolded, NCHW network with torch's upsampling to the image size (the former path)."""
    x = seg._prepare(rgb).transpose(2, 0, 1)[None].copy()
    with torch.inference_mode():
        logits = seg.model(torch.from_numpy(x), output_size=rgb.shape[:2])
        prob = torch.softmax(logits, dim=1)
        top, arg = prob.max(dim=1)
    return arg[0].numpy().astype(np.uint8), top[0].numpy()


def test_shipped_model_segments_as_the_plain_network_does():
    seg = TrailnetSegmenter(DEFAULT_MODEL)
    rng = np.random.default_rng(0)
    # a smooth image with structure (large-scale colour fields), not just noise
    low = rng.integers(0, 256, (9, 16, 3)).astype(np.uint8)
    rgb = cv2.resize(low, (640, 360), interpolation=cv2.INTER_CUBIC)
    lab, conf = _reference_segmentation(seg, rgb)
    out = seg.segment(rgb)
    assert out.labels.shape == (360, 640) and out.confidence.shape == (360, 640)
    assert np.mean(out.labels == lab) > 0.9999
    np.testing.assert_allclose(out.confidence, conf, atol=1e-4)
    # a batch of two gives each image's own result
    other = rgb[::-1].copy()
    both = seg.segment_batch([rgb, other])
    assert np.array_equal(both[0].labels, out.labels)
    assert np.mean(both[1].labels == seg.segment(other).labels) > 0.9999


def test_num_threads_sets_torch_and_opencv_threads(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "m.pt"
    save_checkpoint(make_checkpoint(build_model(), {}, input_size=(64, 48)), path)
    t0, c0 = torch.get_num_threads(), cv2.getNumThreads()
    try:
        TrailnetSegmenter(path, num_threads=1)
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
        seg = TrailnetSegmenter(path)  # None: left as they are
        assert seg.num_threads is None and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(t0)
        cv2.setNumThreads(c0)
