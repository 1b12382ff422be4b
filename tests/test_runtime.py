"""Allocator tuning used by the command line and the benchmarks."""

from __future__ import annotations

import sys

import numpy as np

from trailmap.runtime import tune_allocator


def test_tune_allocator_is_idempotent_and_harmless():
    first = tune_allocator()
    assert tune_allocator() == first
    if sys.platform.startswith("linux"):
        assert first  # glibc accepts the thresholds
    a = np.ones(4_000_000)  # a large block still allocates and frees normally
    assert a.sum() == 4_000_000
