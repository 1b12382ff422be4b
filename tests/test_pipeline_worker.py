"""The camera branch's child process (pipeline.worker): same clouds, ends with its parent."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from trailmap.perception.params import SegmenterParams, SemanticCloudParams
from trailmap.perception.segmenter import make_segmenter
from trailmap.perception.stage import perceive_frame
from trailmap.pipeline.worker import PerceptionWorker
from trailmap.types import CameraIntrinsics, RGBDFrame

T_BASE_CAMERA = np.array([[0, 0, 1, 0.3], [-1, 0, 0, 0], [0, -1, 0, 0.6], [0, 0, 0, 1.0]])


def _frame(seed: int) -> RGBDFrame:
    rng = np.random.default_rng(seed)
    h, w = 48, 64
    k = np.array([[40.0, 0, w / 2], [0, 40.0, h / 2], [0, 0, 1]])
    return RGBDFrame(stamp_ns=seed * 1_000_000, rgb=rng.integers(0, 255, (h, w, 3), np.uint8),
                     depth=rng.uniform(0.3, 8.0, (h, w)).astype(np.float32),
                     intrinsics=CameraIntrinsics(w, h, k),
                     labels=rng.integers(0, 8, (h, w), np.uint8))


def test_the_child_gives_the_in_process_clouds():
    params, cloud_params = SegmenterParams(backend="labels"), SemanticCloudParams()
    here = make_segmenter(params)
    t_mb = np.eye(4)
    t_mb[:3, 3] = (2.0, -1.0, 0.1)
    with PerceptionWorker(params, T_BASE_CAMERA, cloud_params, keep_labels=True) as worker:
        for seed in (1, 2):
            got = worker.perceive(_frame(seed), t_mb)
            want = perceive_frame(_frame(seed), t_mb, here, T_BASE_CAMERA, cloud_params).cloud
            assert len(want.points) > 100
            np.testing.assert_array_equal(got.points, want.points)
            np.testing.assert_array_equal(got.labels, want.labels)
            assert got.stamp_ns == want.stamp_ns and got.frame_id == want.frame_id
        assert worker.cpu_seconds > 0


def test_an_error_in_the_child_is_raised_in_the_caller():
    from trailmap.errors import InputError

    params = SegmenterParams(backend="labels")
    with PerceptionWorker(params, T_BASE_CAMERA, SemanticCloudParams()) as worker:
        # labels are not sent to a model backend: the labels backend then has none
        with pytest.raises(InputError, match="label"):
            worker.perceive(_frame(3), np.eye(4))


CHILD = """
import os, sys, numpy as np
sys.path.insert(0, {tests!r})
from test_pipeline_worker import T_BASE_CAMERA, _frame
from trailmap.perception.params import SegmenterParams, SemanticCloudParams
from trailmap.pipeline.worker import PerceptionWorker
w = PerceptionWorker(SegmenterParams(backend="labels"), T_BASE_CAMERA, SemanticCloudParams(),
                     keep_labels=True)
w.perceive(_frame(1), np.eye(4))
print(*w._pool._processes, flush=True)
os._exit(0)  # as a killed build: no shutdown of the pool
"""


def test_the_child_ends_when_the_build_process_is_gone():
    code = CHILD.format(tests=str(Path(__file__).parent))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    pid = int(out.split()[0])

    def running() -> bool:  # a zombie has ended too (who reaps it is not ours to say)
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 10
    while running() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not running()
