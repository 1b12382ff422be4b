"""Benchmark of build-map on a full-rate simulator recording: speed, memory and the stage cache.

Generates (once, into bench/recordings/, git-ignored) a recording of route path1 at the standard
sensor rates (HDL-32E 10 Hz, ZED 640x360 15 Hz), then:

- the cold build-map (empty cache) in a child process, as ``trailmap build-map`` runs it (the
  camera and the LiDAR branch side by side, the terrain and the registration stage in
  processes of their own): wall time, real-time factor (log seconds / wall seconds, target
  >= 2), CPU-seconds per log-second (all threads and the stages' processes, target <= 0.7),
  wall ms per item of each stage (perception per RGB-D frame, terrain per scan, ...), peak
  memory (target <= 1.5 GB): the build's processes' PSS summed, sampled every second (the
  libraries they share counted once), and each process's own high-water mark (VmHWM) added
  up, an upper bound;
- the warm rebuild with only the fusion weight w changed (target <= 5 % of the cold time, and
  zero perception / terrain / registration work by the pipeline's counters), and a rebuild with
  a changed terrain setting; the cache size per minute of log, per stage, and one build's
  cache next to the log's own size per minute (target: at most a tenth of it);
- a cold build of an M-minute drive (``--minutes``, 10 by default, 0 skips it): wall ms per
  RGB-D frame and per scan in its first and in its last minute (target: last within 10 % of
  first), and on the first minute's stretch of trail driven again (the latest minute whose
  poses lie within 2 m of the first minute's, ground truth: the same scenery later in an
  out-and-back drive; same target), the CPU the same items took (the terrain process's and
  the camera branch's thread's, sampled: the work per item without the waits for a core), peak
  RSS (target <= 1.5 GB), and its cache per stage and minute of log beside the log's own bytes
  per minute (target: a tenth). Then the S-second recording is built again, cold: its figures
  against its first build are the machine's own drift over the drive. The drive's recording
  takes about 1.5 GB of disk per minute (generated once, 12 minutes on a fast 2-core machine)
  and its cache about 0.15 GB per minute while it runs; with too little free disk the drive is
  skipped with a note saying how much it needs.

Usage: ``.venv/bin/python bench/bench_pipeline.py [--quick] [--seconds S] [--minutes M]``;
prints a table and writes ``bench/results/pipeline.json``. ``--quick`` uses a 10 s recording
and no long drive; ``--compressed`` records the S-second recording compressed too.

``--against REV [--pairs N]``: before and after side by side instead: N cold builds of the
S-second recording with the working tree's code and N with commit REV's (a git worktree of it,
removed after), one after the other in alternation (so that the machine's drift falls on both
alike), after a build of the small sample with each (not counted: it compiles the kernels);
prints each figure's median for both and their ratio, and writes
``bench/results/pipeline_against.json``.
Timings depend on what else the machine runs: the load average is recorded with them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from tables import print_figures
from trailmap.config import load_config
from trailmap.pipeline import STAGES, Pipeline, StageCache, StageProgress

BENCH = Path(__file__).resolve().parent


# a compressed recording: the ZED images as image_transport's compressed transports and the
# HDL-32E as packets, as field logs usually hold them
COMPRESSED = ["--compressed-images", "--lidar-packets"]


def _recording_path(seconds: float, compressed: bool = False) -> Path:
    name = f"pipeline_p1_{seconds / 60:g}min" if seconds >= 600 else \
        f"pipeline_p1_{seconds:g}s"
    return BENCH / "recordings" / f"{name}{'_compressed' if compressed else ''}.mcap"


def _recording(seconds: float, compressed: bool = False) -> Path:
    path = _recording_path(seconds, compressed)
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        trailmap = Path(sys.executable).with_name("trailmap")
        # path1 takes under 3 minutes: a longer drive goes out and back along it
        longer = ["--out-and-back"] if seconds > 120 else []
        subprocess.run([str(trailmap), "simulate", "--route", "path1", "--seed", "41",
                        "--duration", str(seconds), *longer, *(COMPRESSED if compressed else []),
                        "--out", str(path)], check=True)
    return path


# disk per minute of drive, with a margin over what was measured (the 10-minute recording
# 15.2 GB, compressed 0.33 GB a minute; one build's cache 0.15 GB a minute, two thirds of it
# the terrain entry)
RECORDING_GB_PER_MIN = {False: 1.6, True: 0.35}
CACHE_GB_PER_MIN = 0.2


def _short_of_disk(minutes: float, work: Path, compressed: bool) -> str | None:
    """Why an M-minute drive cannot run here (too little free disk), or None."""
    rec = _recording_path(60.0 * minutes, compressed)
    rec.parent.mkdir(parents=True, exist_ok=True)
    tmp = work.parent  # the cache goes in a temporary folder there
    need = {tmp: CACHE_GB_PER_MIN * minutes}  # GB per folder, folders on one disk summed
    if not rec.exists():
        if os.stat(rec.parent).st_dev == os.stat(tmp).st_dev:
            need[tmp] += RECORDING_GB_PER_MIN[compressed] * minutes
        else:
            need[rec.parent] = RECORDING_GB_PER_MIN[compressed] * minutes
    for folder, gb in need.items():
        free = shutil.disk_usage(folder).free / 1e9
        if free < gb:
            return (f"{free:.1f} GB free under {folder}, the drive needs about {gb:.0f} GB "
                    "(free some, run with --compressed-long, or with --minutes 0)")
    return None


def _build(log: Path, cache: Path, out: Path, **options) -> tuple[float, Pipeline]:
    cfg = load_config().with_options(**options)
    pipe = Pipeline(cfg, cache=cache, overwrite=True)  # the bench's own scratch map folders
    t0 = time.perf_counter()
    pipe.build_map(log, out)
    return time.perf_counter() - t0, pipe


class _Stamps(StageProgress):
    """Wall time (perf_counter) at which each perception / terrain item finished."""

    def __init__(self) -> None:
        self.times: dict[str, list[float]] = {"perception": [], "terrain": []}

    def advance(self, stage: str, n: int = 1) -> None:
        if stage in self.times:
            self.times[stage].extend([time.perf_counter()] * n)


def _child(log: Path, cache: Path, out: Path, result: Path, options: str) -> int:
    """The cold build, measured in a process of its own (its peak RSS is the build's)."""
    from trailmap.runtime import tune_allocator

    tune_allocator()  # as the CLI does
    stamps = _Stamps()
    cfg = load_config().with_options(**json.loads(options))
    pipe = Pipeline(cfg, cache=cache, overwrite=True, progress=stamps)

    def kids_cpu() -> float:  # the stages' own processes, once ended
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    c0, k0, t0 = time.process_time(), kids_cpu(), time.perf_counter()
    res = pipe.build_map(log, out)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0 + kids_cpu() - k0
    try:  # VmHWM: ru_maxrss would keep the peak of the bench process it was forked from
        from trailmap.runtime import peak_rss_kb
    except ImportError:  # the commits before it
        def peak_rss_kb() -> int:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    own = peak_rss_kb()
    kids = sum(pipe.worker_peak_rss_kb.values())  # each worker's own peak, added up
    result.write_text(json.dumps({
        "wall_s": wall, "cpu_s": cpu, "maxrss_kb": own, "children_maxrss_kb": kids,
        "worker_maxrss_kb": dict(pipe.worker_peak_rss_kb),
        # (stage_seconds is public since the pipeline became a stage graph; the bench also
        # runs against the commits before, for side-by-side timings)
        "stage_seconds": (pipe.stage_seconds() if hasattr(pipe, "stage_seconds")
                          else pipe._stage_seconds()),
        "stage_cpu_seconds": pipe.stage_cpu_seconds(),
        "computed": {s: c.computed for s, c in pipe.counters.items()},
        "frames_read": res.report["frames_read"], "scans_read": res.report["scans_read"],
        "frames_used": res.report["frames_used"], "stamps": stamps.times,
        "load_average": os.getloadavg()[0],
    }))
    return 0


def _cold(log: Path, cache: Path, out: Path, options: dict, src: Path | None = None) -> dict:
    """Run :func:`_child` in a fresh interpreter (with the CLI's OMP_WAIT_POLICY); ``src``:
    the ``src`` folder of another checkout whose trailmap it imports instead."""
    result = out.parent / f"{out.name}.measure.json"
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    if src is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(src), env.get("PYTHONPATH", "")]).rstrip(
            os.pathsep)
    child = subprocess.Popen([sys.executable, __file__, "--_child", str(log), str(cache),
                              str(out), str(result), json.dumps(options)], env=env)
    sampler = _MemorySampler(child.pid)
    try:
        if child.wait():
            raise subprocess.CalledProcessError(child.returncode, child.args)
    finally:
        sampler.stop()
    return {**json.loads(result.read_text()), **sampler.figures()}


def _process_tree(root: int) -> list[int]:
    """``root`` and every process below it (from /proc/*/stat's parent pids)."""
    parent: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # ended meanwhile
        parent[int(stat.parent.name)] = int(fields[1])
    tree, todo = [], [root]
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo += [c for c, p in parent.items() if p == pid]
    return tree


# the threads whose CPU the sampler keeps as a series: (process, thread name) -> its name there
_CPU_SERIES = {("terrain", "main"): "terrain", ("build", "perception"): "perception"}


class _MemorySampler:
    """The build's memory summed over its processes, read every ``period_s`` from each one's
    /proc/PID/smaps_rollup: PSS (the shared pages, e.g. of the libraries the three processes
    map, counted once over them) and RSS (counted in each). Their largest sums over the build
    are its footprint, beside the processes' own peaks (VmHWM) added up, an upper bound as
    those peaks need not fall at the same time. Sampled: a peak shorter than the period may
    fall between two samples. Also, twice as often, the CPU time of each thread of each
    process (/proc/PID/task/TID/stat), by the names trailmap gives them
    (``trailmap.runtime.name_thread``): a thread's last reading before it ends is what is
    counted of it, so up to half a second of each thread's CPU is missed. ``series``: at each
    reading (perf_counter, the clock of the build's stamps) the CPU so far of the terrain
    process and of the camera branch's thread, for their CPU per item minute by minute. The
    sampling costs this process 3-4 % of one core during a build (most of it the kernel's walk
    of the processes' pages for smaps_rollup)."""

    def __init__(self, pid: int, period_s: float = 1.0) -> None:
        import threading

        self.pid, self.period_s = pid, period_s
        self.peak_pss_kb = self.peak_rss_kb = 0
        self.samples = 0
        self.thread_cpu: dict[tuple[int, int], tuple[str, str, float]] = {}
        self.series: dict[str, list[tuple[float, float]]] = {k: [] for k in
                                                             _CPU_SERIES.values()}
        self._tick = os.sysconf("SC_CLK_TCK")
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        ticks, tree = 0, [self.pid]
        while not self._done.wait(self.period_s / 2):
            ticks += 1
            if ticks % 2 == 0:  # else CPU only, of the processes found a period ago
                tree = _process_tree(self.pid)
            self._read_cpu(tree)
            if ticks % 2:
                continue
            pss = rss = 0
            for pid in tree:
                try:
                    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                        if line.startswith("Pss:"):
                            pss += int(line.split()[1])
                        elif line.startswith("Rss:"):
                            rss += int(line.split()[1])
                except (OSError, ValueError):
                    continue  # ended meanwhile, or no smaps_rollup here
            self.peak_pss_kb = max(self.peak_pss_kb, pss)
            self.peak_rss_kb = max(self.peak_rss_kb, rss)
            self.samples += 1

    def _read_cpu(self, tree: list[int]) -> None:
        for pid in tree:
            try:
                tasks = os.listdir(f"/proc/{pid}/task")
                process = "build" if pid == self.pid else \
                    Path(f"/proc/{pid}/comm").read_text().strip()
            except OSError:
                continue  # ended meanwhile
            for tid in tasks:
                try:
                    stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
                except OSError:
                    continue
                name = stat[stat.index("(") + 1:stat.rindex(")")]
                fields = stat[stat.rindex(")") + 2:].split()
                cpu = (int(fields[11]) + int(fields[12])) / self._tick  # utime + stime
                if int(tid) == pid:
                    name = "main"
                self.thread_cpu[(pid, int(tid))] = (process, name, cpu)
        now, so_far = time.perf_counter(), dict.fromkeys(self.series, 0.0)
        for process, name, cpu in self.thread_cpu.values():
            if (process, name) in _CPU_SERIES:
                so_far[_CPU_SERIES[process, name]] += cpu
        for k, cpu in so_far.items():
            self.series[k].append((now, cpu))

    def stop(self) -> None:
        self._done.set()
        self._thread.join()

    def cpu_by_thread(self) -> dict[str, float]:
        """CPU seconds by process and thread name (threads of one name added up), largest
        first."""
        out: dict[str, float] = {}
        for process, name, cpu in self.thread_cpu.values():
            out[f"{process}: {name}"] = out.get(f"{process}: {name}", 0.0) + cpu
        return dict(sorted(((k, round(v, 2)) for k, v in out.items()), key=lambda kv: -kv[1]))

    def figures(self) -> dict:
        return {"sampled_peak_pss_kb": self.peak_pss_kb, "sampled_peak_rss_kb": self.peak_rss_kb,
                "memory_samples": self.samples, "memory_period_s": self.period_s,
                "cpu_by_thread": self.cpu_by_thread(), "cpu_series": self.series}


def _per_item_ms(m: dict) -> dict[str, tuple[float, int]]:
    """Wall ms per item of each stage of a measured build, with the item count."""
    sec, done = m["stage_seconds"], m["computed"]
    # perception per RGB-D frame of the log (with keyframe selection fewer are segmented)
    items = {"read": m["frames_read"] + m["scans_read"], "perception": m["frames_read"],
             "terrain": done["terrain"], "fusion": done["fusion"],
             "registration": done["registration"], "map": done["fusion"]}
    return {s: (1e3 * sec.get(s, 0.0) / max(n, 1), n) for s, n in items.items()}


def _speed_figures(m: dict, seconds: float, label: str) -> list[dict]:
    rtf = seconds / m["wall_s"]
    per_log_s = m["cpu_s"] / seconds
    rss_mb = (m["maxrss_kb"] + m["children_maxrss_kb"]) / 1024  # peaks added: an upper bound
    units = {"read": "ms/message", "perception": "ms/RGB-D frame", "terrain": "ms/scan",
             "fusion": "ms/keyframe", "registration": "ms/scan", "map": "ms/keyframe"}
    budget = {"perception": 1e3 / 15, "terrain": 1e3 / 10}  # real time: one item per period
    figures = [
        {"metric": f"{label}: cold build-map wall time", "value": round(m["wall_s"], 1),
         "unit": "s"},
        {"metric": f"{label}: real-time factor (log s / wall s)", "value": round(rtf, 3),
         "target": ">= 2.0", "ok": rtf >= 2.0},
        {"metric": f"{label}: CPU-seconds per log-second (all threads)",
         "value": round(per_log_s, 3), "unit": "CPU-s/s", "target": "<= 0.7",
         "ok": per_log_s <= 0.7},
    ]
    by_thread = m.get("cpu_by_thread")
    if by_thread:  # where the CPU goes (the measuring process's whole life, imports included)
        total = sum(by_thread.values())
        top = [f"{k} {v:.1f} ({100 * v / total:.0f} %)" for k, v in by_thread.items()
               if v >= 0.005 * total]
        figures.append({"metric": f"{label}: CPU by process and thread (sampled; the "
                        "build's processes from their start, imports included)",
                        "value": f"{total:.1f} CPU-s: " + ", ".join(top)})
    for stage, (ms, n) in _per_item_ms(m).items():
        f = {"metric": f"{label}: {stage} wall per item ({n} items)", "value": round(ms, 2),
             "unit": units[stage]}
        if stage in budget:
            f.update(target=f"<= {budget[stage]:.1f}", ok=ms <= budget[stage])
        figures.append(f)
    cpu = m.get("stage_cpu_seconds", {})
    for stage in ("perception", "terrain"):
        n = max(m["computed"][stage], 1)
        what = "segmented RGB-D frame" if stage == "perception" else "scan"
        where = "its thread" if stage == "perception" else "its thread and process"
        figures.append({"metric": f"{label}: {stage} CPU per {what} ({n}), {where}",
                        "value": round(1e3 * cpu.get(stage, 0.0) / n, 2),
                        "unit": units[stage].replace("ms", "CPU ms")})
    if "terrain analyser" in cpu:  # the critical path: the LiDAR branch around its analyser
        n = max(m["computed"]["terrain"], 1)
        analyser_ms = 1e3 * cpu["terrain analyser"] / n
        wall_ms = _per_item_ms(m)["terrain"][0]
        ratio = wall_ms / max(analyser_ms, 1e-9)
        figures += [
            {"metric": f"{label}: terrain analyser's own CPU per scan ({n})",
             "value": round(analyser_ms, 2), "unit": "CPU ms/scan"},
            {"metric": f"{label}: terrain branch wall per scan / analyser CPU per scan",
             "value": round(ratio, 2), "target": "<= 2", "ok": ratio <= 2},
        ]
        if "terrain process" in cpu:  # where the branch's wall per scan goes
            process_ms = 1e3 * cpu["terrain process"] / n
            branch_ms = 1e3 * cpu["terrain"] / n
            # decoded ahead in a thread of its own, beside the wall of feeding the stage
            decode_ms = 1e3 * cpu.get("terrain decoding", 0.0) / n
            for what, ms in (("the terrain process around the analyser (de-skew, scan "
                              "sample, millimetre clouds)", process_ms - analyser_ms),
                             ("the LiDAR branch thread (the hop to the process and back)"
                              if decode_ms else "the LiDAR branch thread (decoding, the hop "
                              "to the process)", branch_ms - process_ms - decode_ms),
                             *((("decoding, ahead in a thread of its own (CPU beside the "
                                 "wall)", decode_ms),) if decode_ms else ()),
                             ("waiting (for a core, for the other end of the hop)",
                              wall_ms - branch_ms + decode_ms)):
                figures.append({"metric": f"{label}: terrain branch per scan: {what}",
                                "value": round(ms, 2), "unit": "ms/scan"})
    figures.append({"metric": f"{label}: peak RSS (build process and its children, their "
                    "peaks added)",
                    "value": round(rss_mb, 1), "unit": "MB", "target": "<= 1536",
                    "ok": rss_mb <= 1536})
    if m.get("memory_samples"):
        pss_mb = m["sampled_peak_pss_kb"] / 1024
        figures.append({"metric": f"{label}: peak memory of the build's processes together "
                        f"(PSS summed, every {m['memory_period_s']:g} s)",
                        "value": round(pss_mb, 1), "unit": "MB", "target": "<= 1536",
                        "ok": pss_mb <= 1536})
        figures.append({"metric": f"{label}: peak RSS of the build's processes together "
                        "(shared pages counted in each, same samples)",
                        "value": round(m["sampled_peak_rss_kb"] / 1024, 1), "unit": "MB"})
    parts = {"the build process": m["maxrss_kb"], **m.get("worker_maxrss_kb", {})}
    figures.append({"metric": f"{label}: peak RSS per process",
                    "value": ", ".join(f"{k} {v / 1024:.0f}" for k, v in parts.items()),
                    "unit": "MB"})
    figures.append({"metric": f"{label}: load average (1 min) at the end",
                    "value": round(m["load_average"], 2), "unit": f"on {os.cpu_count()} CPUs"})
    return figures


def _span(times: list[float], seconds: float, start_s: float, window: float = 60.0
          ) -> list[float]:
    """The stamps of the items of log time ``start_s`` .. + ``window`` (items spread evenly
    over the log: a sensor's constant rate)."""
    n = len(times)
    a = min(int(round(n * start_s / seconds)), max(n - 2, 0))
    return times[a:a + max(int(round(n * window / seconds)), 2)]


def _minute_ms(times: list[float], seconds: float, last: bool) -> float:
    """Wall ms per item over the first (or the last) minute of the log's items."""
    return _window_ms(times, seconds, seconds - 60.0 if last else 0.0)


def _same_stretch_s(log: Path, seconds: float, window: float = 60.0) -> float | None:
    """Log time (s) of the latest minute that drives the first minute's stretch again (an
    out-and-back drive passes it once a cycle): its poses within 2 m of the first minute's at
    the same offsets (ground truth, 1 s steps); None when no later minute does."""
    from trailmap.sim.truth import load_ground_truth

    traj = load_ground_truth(log.with_suffix(".groundtruth")).trajectory
    t0 = int(traj.stamps_ns[0])
    offsets = np.arange(0.0, window, 1.0)

    def xy(start_s: float) -> np.ndarray:
        stamps = t0 + ((start_s + offsets) * 1e9).astype(np.int64)
        return traj.transforms_at(list(stamps))[:, :2, 3]

    first = xy(0.0)
    for start in np.arange(seconds - window, window, -1.0):
        if np.linalg.norm(xy(start) - first, axis=1).mean() < 2.0:
            return float(start)
    return None


def _window_ms(times: list[float], seconds: float, start_s: float, window: float = 60.0
               ) -> float:
    """Wall ms per item over the items of log time ``start_s`` .. + ``window``."""
    span = _span(times, seconds, start_s, window)
    return 1e3 * (span[-1] - span[0]) / max(len(span) - 1, 1)


def _window_cpu_ms(times: list[float], series: list, seconds: float, start_s: float,
                   window: float = 60.0) -> float | None:
    """CPU ms per item of a sampled thread (``series``: (perf_counter, its CPU so far)) over
    the same items as :func:`_window_ms` (its CPU read at their first and last stamp,
    interpolated between the samples); None without samples."""
    if len(series) < 2:
        return None
    span = _span(times, seconds, start_s, window)
    t, cpu = np.asarray(series, np.float64).T
    used = float(np.interp(span[-1], t, cpu) - np.interp(span[0], t, cpu))
    return 1e3 * used / max(len(span) - 1, 1)


_THREAD_OF = {"perception": "the camera branch's thread", "terrain": "the terrain process"}


def _long_figures(m: dict, seconds: float, log: Path) -> list[dict]:
    label = f"{seconds / 60:g}-minute drive"
    figures = [f for f in _speed_figures(m, seconds, label) if "wall per item" not in f["metric"]]
    again = _same_stretch_s(log, seconds)
    for stage, unit in (("perception", "ms/RGB-D frame"), ("terrain", "ms/scan")):
        times = m["stamps"][stage]
        first, last = _minute_ms(times, seconds, last=False), _minute_ms(times, seconds, last=True)
        if again is not None:  # the first minute's scenery, later in the drive
            same = _window_ms(times, seconds, again)
            figures.append({
                "metric": f"{label}: {stage} wall per item on the first minute's stretch "
                          f"again (from {again:.0f} s) / first minute",
                "value": round(same / first, 3), "target": "<= 1.1", "ok": same / first <= 1.1})
        figures += [
            {"metric": f"{label}: {stage} wall per item, first minute", "value": round(first, 2),
             "unit": unit},
            {"metric": f"{label}: {stage} wall per item, last minute", "value": round(last, 2),
             "unit": unit},
            {"metric": f"{label}: {stage} last / first minute", "value": round(last / first, 3),
             "target": "<= 1.1", "ok": last / first <= 1.1},
        ]
        # the CPU the same items took (not waiting for a core): the work per item, as the
        # route and the machine's speed make it
        series = m.get("cpu_series", {}).get(stage, [])
        cpu_first = _window_cpu_ms(times, series, seconds, 0.0)
        if not cpu_first:
            continue
        cpu_unit = unit.replace("ms", "CPU ms")
        cpu_last = _window_cpu_ms(times, series, seconds, seconds - 60.0)
        what = f"{label}: {stage} CPU per item ({_THREAD_OF[stage]}, sampled)"
        figures += [
            {"metric": f"{what}, first minute", "value": round(cpu_first, 2), "unit": cpu_unit},
            {"metric": f"{what}, last minute / first", "value": round(cpu_last / cpu_first, 3)},
        ]
        if again is not None:
            cpu_same = _window_cpu_ms(times, series, seconds, again)
            figures.append({"metric": f"{what}, the first minute's stretch again / first",
                            "value": round(cpu_same / cpu_first, 3)})
    return figures


def _cache_sizes(cache: Path) -> dict[str, int]:
    """Bytes of the stage cache ``cache`` per stage (its entries added up)."""
    sizes: dict[str, int] = {}
    for e in StageCache(cache).entries():
        info = e.info()
        sizes[info.stage] = sizes.get(info.stage, 0) + info.size_bytes
    return sizes


def _cache_figures(sizes: dict[str, int], log: Path, seconds: float) -> list[dict]:
    """One build's cache of the long drive per stage and minute of log, beside the log's own
    bytes per minute."""
    label = f"{seconds / 60:g}-minute drive"
    minutes = seconds / 60.0
    log_per_min = log.stat().st_size / 1e6 / minutes
    cache_per_min = sum(sizes.values()) / 1e6 / minutes
    return [
        *({"metric": f"{label}: cache size per minute of log: {s}",
           "value": round(sizes.get(s, 0) / 1e6 / minutes, 1), "unit": "MB/min"}
          for s in STAGES if s in sizes),
        {"metric": f"{label}: log size per minute of log", "value": round(log_per_min, 1),
         "unit": "MB/min"},
        {"metric": f"{label}: cache size per minute of log: the build", "unit": "MB/min",
         "value": round(cache_per_min, 1)},
        {"metric": f"{label}: cache / log size", "value": round(cache_per_min / log_per_min, 4),
         "target": "<= 0.10", "ok": cache_per_min <= 0.10 * log_per_min},
    ]


def _control_figures(before: dict, after: dict, seconds: float, minutes: float) -> list[dict]:
    """The S-second recording built again after the long drive, against its build before it:
    the machine's own drift over the drive (the same code, log and cache state)."""
    label = f"{seconds:g} s recording built again after the {minutes:g}-minute drive"
    a, b = _side_figures(after, seconds), _side_figures(before, seconds)
    return [{"metric": f"{label}: {k} / before", "value": round(a[k] / b[k], 3)}
            for k in ("cold build wall (s)", "CPU-s per log-second",
                      "terrain analyser CPU ms per scan", "camera branch CPU ms per RGB-D frame")
            if b.get(k)]


def _long_drive_chart(series: dict[str, list[float]], path: Path, title: str) -> None:
    """A line chart of each stage's wall ms per item over the minutes of the long drive, and
    (dashed, the same colour) the CPU ms its items took where ``series`` holds it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8.0, 3.6), layout="constrained")
    colour = {}
    for name, ms in series.items():
        stage, cpu = name.removesuffix(" CPU"), name.endswith(" CPU")
        line, = ax.plot(np.arange(1, len(ms) + 1), ms, marker=".", color=colour.get(stage),
                        linestyle="--" if cpu else "-",
                        label=f"{stage}, CPU" if cpu else f"{stage}, wall")
        colour.setdefault(stage, line.get_color())
    ax.set(xlabel="minute of the drive", ylabel="ms per item", title=title, ylim=(0, None))
    ax.grid(alpha=0.3)
    ax.legend(ncols=len(series), fontsize="small")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _side_figures(m: dict, seconds: float) -> dict[str, float]:
    """The figures compared side by side, of one measured cold build."""
    cpu, done = m.get("stage_cpu_seconds", {}), m["computed"]
    per = {"RGB-D frame": max(m["frames_read"], 1), "segmented RGB-D frame":
           max(done["perception"], 1), "scan": max(done["terrain"], 1)}
    return {
        "cold build wall (s)": m["wall_s"],
        "real-time factor": seconds / m["wall_s"],
        "CPU-s per log-second": m["cpu_s"] / seconds,
        "camera branch CPU ms per RGB-D frame": 1e3 * cpu.get("perception", 0) / per["RGB-D frame"],
        "camera branch CPU ms per segmented RGB-D frame":
            1e3 * cpu.get("perception", 0) / per["segmented RGB-D frame"],
        "terrain CPU ms per scan (thread and process)": 1e3 * cpu.get("terrain", 0) / per["scan"],
        "terrain analyser CPU ms per scan": 1e3 * cpu.get("terrain analyser", 0) / per["scan"],
        "registration process CPU ms per scan":
            1e3 * cpu.get("registration process", cpu.get("registration", 0)) / per["scan"],
        "terrain wall ms per scan": _per_item_ms(m)["terrain"][0],
        "peak RSS (MB)": (m["maxrss_kb"] + m["children_maxrss_kb"]) / 1024,
        "peak PSS together (MB)": m.get("sampled_peak_pss_kb", 0) / 1024,
    }


def _against(log: Path, seconds: float, rev: str, pairs: int, options: dict) -> int:
    """Cold builds with the working tree and with ``rev``, alternately (see the docstring)."""
    repo = BENCH.parent
    sha = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    work = Path(tempfile.mkdtemp(prefix="trailmap-bench-against-"))
    tree = work / "tree"
    subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", "--quiet",
                    str(tree), sha], check=True)
    sides = {sha: tree / "src", "working tree": None}
    runs: dict[str, list[dict]] = {name: [] for name in sides}
    small = repo / "data" / "samples" / "small" / "trail_small.mcap"
    try:
        for src in sides.values():  # not counted: compiles each side's numba kernels
            _cold(small, work / "cache", work / "out", options, src)
            shutil.rmtree(work / "cache")
        for i in range(pairs):
            for name in (list(sides) if i % 2 == 0 else list(sides)[::-1]):
                m = _cold(log, work / "cache", work / "out", options, sides[name])
                shutil.rmtree(work / "cache")  # each build cold
                runs[name].append(_side_figures(m, seconds))
                print(f"{name}: build {len(runs[name])} of {pairs}, "
                      f"{runs[name][-1]['cold build wall (s)']:.1f} s", flush=True)
    finally:
        subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(tree)],
                       check=False)
        shutil.rmtree(work, ignore_errors=True)
    medians = {name: {k: float(np.median([r[k] for r in rs])) for k in rs[0]}
               for name, rs in runs.items()}
    base, new = medians[sha], medians["working tree"]
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    (out / "pipeline_against.json").write_text(json.dumps(
        {"log": log.name, "seconds": seconds, "rev": sha, "pairs": pairs, "runs": runs,
         "medians": medians, "load_average": os.getloadavg()[0]}, indent=1) + "\n")
    table = Table(title=f"build-map of {log.name}: {sha} and the working tree, median of "
                  f"{pairs} cold builds each, alternately")
    for col in ("figure", sha, "working tree", "working tree / " + sha):
        table.add_column(col)
    for k in base:
        table.add_row(k, f"{base[k]:.3g}", f"{new[k]:.3g}",
                      f"{new[k] / base[k]:.3f}" if base[k] else "")
    Console().print(table)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--minutes", type=float, default=None,
                    help="also time a cold build of a drive this long (default 10, 0 = none; "
                    "--quick: none)")
    ap.add_argument("--compressed-long", action="store_true",
                    help="record the long drive compressed (JPEG RGB, compressedDepth, LiDAR "
                    "packets: about 0.33 GB a minute instead of 1.5)")
    ap.add_argument("--keyframes", type=float, nargs=2, metavar=("M", "DEG"),
                    help="keyframe selection: fuse a frame after M metres or DEG degrees "
                    "(default: the config's; 0 0 = every frame)")
    ap.add_argument("--compressed", action="store_true",
                    help="record the S-second recording compressed too")
    ap.add_argument("--against", metavar="REV",
                    help="only cold builds, side by side with commit REV's code (see above)")
    ap.add_argument("--pairs", type=int, default=3, help="cold builds each with --against")
    ap.add_argument("--_child", nargs=5, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        *paths, options = args._child
        return _child(*map(Path, paths), options)
    options = {} if args.keyframes is None else {
        "semantic_cloud__keyframe_distance_m": args.keyframes[0],
        "semantic_cloud__keyframe_angle_deg": args.keyframes[1]}
    seconds = 10.0 if args.quick else args.seconds
    minutes = args.minutes if args.minutes is not None else (0.0 if args.quick else 10.0)
    log = _recording(seconds, args.compressed)
    if args.against:
        return _against(log, seconds, args.against, max(args.pairs, 1), options)
    work = Path(tempfile.mkdtemp(prefix="trailmap-bench-pipeline-"))
    cache = work / "cache"
    try:
        measured = _cold(log, cache, work / "cold", options)
        cold_s = measured["wall_s"]
        one_build = sum(_cache_sizes(cache).values())
        warm_s, warm = _build(log, cache, work / "warm", fusion__weight=0.5, **options)
        terr_s, terr = _build(log, cache, work / "terrain", terrain__cost__threshold=0.15,
                              **options)
        sizes = _cache_sizes(cache)
        # the terrain rebuild added a second terrain / fusion / registration / map entry
        per_min = {s: sizes.get(s, 0) / 1e6 / (seconds / 60.0) for s in STAGES
                   if s != "planning"}  # a build prepares no planning map
        long, skipped, long_sizes, control = None, None, {}, None
        if minutes > 0:
            shutil.rmtree(cache, ignore_errors=True)  # room for the long drive's cache
            skipped = _short_of_disk(minutes, work, args.compressed_long)
            if skipped is None:
                long = _cold(_recording(60.0 * minutes, args.compressed_long),
                             work / "cache-long", work / "long", options)
                long_sizes = _cache_sizes(work / "cache-long")
                shutil.rmtree(work / "cache-long", ignore_errors=True)
                control = _cold(log, cache, work / "control", options)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    upstream_work = sum(warm.counters[s].computed for s in ("perception", "terrain",
                                                            "registration"))
    log_per_min = log.stat().st_size / 1e6 / (seconds / 60.0)
    cache_per_min = one_build / 1e6 / (seconds / 60.0)
    all_per_min = sum(per_min.values())
    ratio = warm_s / cold_s
    figures = [
        {"metric": "log length", "value": seconds, "unit": "s"},
        {"metric": "keyframe selection (m, deg; 0 0 = every frame)",
         "value": list(args.keyframes or (load_config().semantic_cloud.keyframe_distance_m,
                                          load_config().semantic_cloud.keyframe_angle_deg))},
        *_speed_figures(measured, seconds, f"{seconds:g} s recording"),
        {"metric": "cold build", "value": round(cold_s, 1), "unit": "s"},
        {"metric": "warm rebuild (only w changed)", "value": round(warm_s, 2), "unit": "s"},
        {"metric": "warm / cold", "value": round(ratio, 4), "target": "<= 0.05",
         "ok": ratio <= 0.05},
        {"metric": "perception+terrain+registration items computed on the warm run",
         "value": upstream_work, "target": "0", "ok": upstream_work == 0},
        {"metric": "rebuild with a terrain setting changed", "value": round(terr_s, 1),
         "unit": "s"},
        {"metric": "perception items computed after the terrain change",
         "value": terr.counters["perception"].computed, "target": "0",
         "ok": terr.counters["perception"].computed == 0},
        *({"metric": f"cache size per minute of log: {s} (2 entries: terrain..map)"
           if s != "perception" else f"cache size per minute of log: {s}",
           "value": round(v, 1), "unit": "MB/min"} for s, v in per_min.items()),
        {"metric": "log size per minute of log", "value": round(log_per_min, 1),
         "unit": "MB/min"},
        {"metric": "cache size per minute of log: one build (perception..map)",
         "value": round(cache_per_min, 1), "unit": "MB/min"},
        {"metric": "cache / log size: one build", "value": round(cache_per_min / log_per_min, 4),
         "target": "<= 0.10", "ok": cache_per_min <= 0.10 * log_per_min},
        {"metric": "cache / log size: after the three builds (two terrain..map entries)",
         "value": round(all_per_min / log_per_min, 4)},
        {"metric": "cold stage seconds", "value": measured["stage_seconds"]},
    ]
    if long is not None:
        long_log = _recording_path(60.0 * minutes, args.compressed_long)
        figures += _long_figures(long, 60.0 * minutes, long_log)
        figures += _cache_figures(long_sizes, long_log, 60.0 * minutes)
        figures += _control_figures(measured, control, seconds, minutes)
    elif skipped is not None:
        figures.append({"metric": f"{minutes:g}-minute drive", "value": "skipped: " + skipped})
    out = BENCH / "results"
    out.mkdir(exist_ok=True)
    result = {"figures": figures}
    if long is not None:  # wall and CPU ms per item of each minute of the drive, for a plot
        result["long_drive_minutes"] = {
            stage: [round(_window_ms(long["stamps"][stage], 60.0 * minutes, 60.0 * k), 2)
                    for k in range(int(minutes))]
            for stage in long["stamps"]}
        for stage, series in long.get("cpu_series", {}).items():
            cpu = [_window_cpu_ms(long["stamps"][stage], series, 60.0 * minutes, 60.0 * k)
                   for k in range(int(minutes))]
            if all(c is not None for c in cpu):
                result["long_drive_minutes"][f"{stage} CPU"] = [round(c, 2) for c in cpu]
    (out / "pipeline.json").write_text(json.dumps(result, indent=1) + "\n")
    if long is not None:
        _long_drive_chart(result["long_drive_minutes"], out / "pipeline_long_drive.png",
                          f"build-map, {minutes:g}-minute drive: per item, minute by minute")
    print_figures(f"build-map, {seconds:g} s full-rate recording"
                  + (f" and a {minutes:g}-minute drive" if long is not None else ""), figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
