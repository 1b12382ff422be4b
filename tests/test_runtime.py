"""Allocator tuning used by the command line and the benchmarks; a stage in a process of its
own (the parallel build-map's LiDAR branch and registration)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from trailmap.errors import TrailmapError
from trailmap.mapping.registration import RegistrationStage
from trailmap.runtime import (
    StageProcess,
    WorkerError,
    name_thread,
    peak_rss_kb,
    release_free_memory,
    tune_allocator,
)


def test_tune_allocator_is_idempotent_and_harmless():
    first = tune_allocator()
    assert tune_allocator() == first
    if sys.platform.startswith("linux"):
        assert first  # glibc accepts the thresholds
    a = np.ones(4_000_000)  # a large block still allocates and frees normally
    assert a.sum() == 4_000_000


_FREED_BLOCKS = """
import numpy as np
from trailmap.runtime import release_free_memory, tune_allocator

def anon_mb():
    for line in open("/proc/self/status"):
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) // 1024

tune_allocator()
base = anon_mb()
blocks = [np.ones(2**20 // 8) for _ in range(300)]  # 300 MB in heap blocks (under 32 MB)
pin = np.ones(16)  # allocated after them
del blocks
kept = anon_mb()
released = release_free_memory()
print(base, kept, anon_mb(), released)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's heap and /proc")
def test_release_free_memory_gives_back_what_the_tuned_heap_kept():
    """With the tuned allocator, freed heap blocks stay resident for reuse (why a build's
    end phase would otherwise add to the stage phase's memory); releasing gives them back."""
    import subprocess

    out = subprocess.run([sys.executable, "-c", _FREED_BLOCKS], capture_output=True, text=True,
                         check=True).stdout.split()
    base, kept, after, released = int(out[0]), int(out[1]), int(out[2]), out[3]
    assert released == "True"
    assert kept - base > 250, (base, kept)  # freed, still resident
    assert kept - after > 250, (kept, after)  # given back
    assert release_free_memory()  # and here, in the test's own process


class Counter:
    """A small stateful stage: process adds, state/restore carry the total."""

    def __init__(self, start: int) -> None:
        self.total = start
        self.pid = os.getpid()

    def process(self, x: np.ndarray) -> np.ndarray:
        if x.size == 0:
            raise ValueError("empty input")
        self.total += int(x.sum())
        return x * 2

    def state(self) -> dict[str, np.ndarray]:
        return {"total": np.array(self.total)}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        self.total = int(state["total"])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl and /proc")
def test_threads_and_stage_processes_carry_their_names_for_the_system():
    """What top -H, ps -L and the pipeline bench's CPU by thread read: the thread's name
    without "trailmap-", cut to the 15 bytes the system keeps; a stage process's own name."""
    import threading

    def comm(pid: int, tid: int | None = None) -> str:
        task = f"/task/{tid}" if tid is not None else ""
        with open(f"/proc/{pid}{task}/comm") as f:
            return f.read().strip()

    seen: dict[str, str] = {}

    def named(name: str) -> None:
        assert name_thread(name)
        seen[name] = comm(os.getpid(), threading.get_native_id())

    for name in ("trailmap-fusion", "trailmap-perception-decode"):
        t = threading.Thread(target=named, args=(name,))
        t.start()
        t.join()
    assert seen == {"trailmap-fusion": "fusion", "trailmap-perception-decode": "perception-deco"}
    worker = StageProcess("trailmap-terrain").build(Counter, 0)
    try:
        assert comm(worker.attribute("pid")) == "terrain"
    finally:
        worker.close()


def test_stage_process_runs_the_stage_in_a_child_with_its_state_and_errors():
    worker = StageProcess("test-counter", preload=("numpy",)).build(Counter, 5)
    try:
        assert worker.in_child
        assert worker.attribute("pid") != os.getpid()
        assert np.array_equal(worker.process(np.arange(4)), np.arange(4) * 2)
        assert int(worker.state()["total"]) == 11
        worker.restore({"total": np.array(100)})
        worker.set_attribute("total", worker.attribute("total") + 1)
        assert int(worker.state()["total"]) == 101
        with pytest.raises(ValueError, match="empty input"):  # raised here, child still up
            worker.process(np.zeros(0))
        assert int(worker.state()["total"]) == 101
    finally:
        worker.close()
    worker.close()  # idempotent


class Printer:
    """A stage that prints what it is given (to the child's stdout, block-buffered in a file)."""

    def process(self, text: str) -> int:
        print(text)
        return len(text)


def test_a_closed_stage_process_exits_cleanly_with_its_output_flushed(capfd, monkeypatch):
    """close() ends the child without its interpreter's teardown: what it printed is not lost
    and its exit status is 0."""
    monkeypatch.delenv("PYTHONUNBUFFERED", raising=False)  # the child's stdout buffered
    worker = StageProcess("test-printer").build(Printer)
    try:
        assert worker.in_child
        assert worker.process("line from the child") == 19
    finally:
        worker.close()
    assert worker._process.returncode == 0
    assert "line from the child" in capfd.readouterr().out


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads Linux's VmHWM")
def test_a_stage_process_reports_its_own_peak_memory_not_its_parents():
    ballast = np.ones(400 * 2**20 // 8)  # 400 MB resident here when the child is forked
    assert peak_rss_kb() >= 400 * 1024
    worker = StageProcess("test-counter", preload=("numpy",)).build(Counter, 0)
    try:
        assert worker.in_child
        worker.process(np.ones(60 * 2**20 // 8))  # 60 MB there (sent, then doubled)
    finally:
        worker.close()
    del ballast
    assert 60 * 1024 <= worker.peak_rss_kb < 350 * 1024


def test_stage_process_says_so_when_its_child_dies():
    """A killed child is a WorkerError, which the CLI prints as one line (a TrailmapError)."""
    assert issubclass(WorkerError, TrailmapError)
    worker = StageProcess("test-counter").build(Counter, 0)
    try:
        assert worker.in_child
        worker._process.kill()
        worker._process.wait()
        with pytest.raises(WorkerError, match=r"test-counter process ended unexpectedly "
                                              r"\(exit code -9 \(killed: out of memory\?\)\); "
                                              "a rerun continues"):
            worker.process(np.ones(3))
    finally:
        worker.close()


class _NotInChild:
    """A factory the child cannot build (it fails there, works here)."""

    def __init__(self) -> None:
        if os.environ.get("TRAILMAP_TEST_PARENT_PID") != str(os.getpid()):
            raise RuntimeError("not buildable in the child")
        self.pid = os.getpid()

    def process(self, x):
        return x + 1


def test_stage_process_runs_the_stage_here_when_the_child_cannot_build_it(monkeypatch):
    monkeypatch.setenv("TRAILMAP_TEST_PARENT_PID", str(os.getpid()))
    worker = StageProcess("test-local").build(_NotInChild)
    try:
        assert not worker.in_child
        assert worker.process(1) == 2 and worker.attribute("pid") == os.getpid()
    finally:
        worker.close()


class _Sleeper:
    """A stage whose ``process`` sleeps ``seconds`` (a stuck child, as far as the caller can
    tell)."""

    def process(self, seconds: float) -> float:
        import time

        time.sleep(seconds)
        return seconds


def test_a_child_that_does_not_answer_is_ended_with_an_error_naming_it(capfd):
    import time

    worker = StageProcess("test-sleeper", call_timeout_s=2.0).build(_Sleeper)
    try:
        assert worker.in_child and worker.process(0.0) == 0.0
        t0 = time.monotonic()
        with pytest.raises(WorkerError, match="test-sleeper process did not answer process "
                                              "in 2 s"):
            worker.process(3600.0)
        assert time.monotonic() - t0 < 30.0
        assert worker._process.poll() is not None  # ended, not left running
        with pytest.raises(WorkerError, match="ended after an earlier failure"):
            worker.process(0.0)
    finally:
        worker.close()
    # the stuck child's stacks were printed (faulthandler, on the parent's SIGUSR1)
    err = capfd.readouterr().err
    assert "in _serve" in err and "test_runtime.py" in err


def test_a_child_that_is_not_ready_in_time_is_replaced_by_a_stage_here(tmp_path, monkeypatch):
    """A child stuck on start (here: a preload module that sleeps on import) is ended after
    the start timeout and the stage built in the calling process, with the reason kept."""
    import time

    (tmp_path / "trailmap_test_slow_import.py").write_text("import time\ntime.sleep(3600)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    t0 = time.monotonic()
    worker = StageProcess("test-slow", preload=("trailmap_test_slow_import",),
                          start_timeout_s=2.0).build(Counter, 1)
    try:
        assert not worker.in_child
        assert time.monotonic() - t0 < 30.0
        assert "not ready in 2 s" in worker.fallback_reason
        assert worker._process.poll() is not None
        assert np.array_equal(worker.process(np.arange(3)), np.arange(3) * 2)
        assert worker.attribute("pid") == os.getpid()
    finally:
        worker.close()


def test_registration_in_a_child_equals_registration_here():
    """The registration stage gives bit-identical results in its own process."""
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-10, 10, (3000, 2)), rng.normal(0, 0.02, 3000)]
    walls = np.c_[rng.uniform(-10, 10, 800), np.full(800, 6.0), rng.uniform(0, 2, 800)]
    cloud = np.vstack([ground, walls]).astype(np.float32)
    from trailmap.terrain.stage import TerrainResult
    from trailmap.types import TerrainCloud

    def result(k: int) -> TerrainResult:
        pose = np.eye(4)
        pose[0, 3] = 0.3 * k
        scan = cloud + np.float32([0.3 * k + 0.01 * np.sin(k), 0.0, 0.0])
        empty = TerrainCloud(k, "map", np.zeros((0, 3)), np.zeros(0))
        return TerrainResult(stamp_ns=k, cloud=empty, cost=np.zeros(0), sensor_pose=pose,
                             deskewed=True, reset=False, n_points=len(scan), scan=scan)

    here, reasons = RegistrationStage(), []
    worker = StageProcess("test-registration").build(RegistrationStage)
    try:
        for k in range(6):
            a, b = here.process(result(k)), worker.process(result(k))
            assert a.reason == b.reason
            reasons.append(a.reason)
            assert np.array_equal(a.correction, b.correction)
    finally:
        worker.close()
    assert "ok" in reasons  # ICP ran, not only the first / between-keyframes cases
