"""`--executor ray` against a real two-node Ray cluster, started by these tests in a network
namespace of their own (loopback its only interface, so Ray has no other address to take and
no traffic leaves it).

``test_the_ray_tests_run_in_their_own_network_namespace`` re-runs this module's cluster tests
(marked ``ray_cluster``; deselected elsewhere, see conftest.py) under ``unshare -n`` with a
fresh HOME holding a new Ray authentication token, and fails unless every one of them passed.
Inside, a module fixture starts the head and a second node (``ray.cluster_utils.Cluster``, one
CPU each) and the tests run the CLI against its address, as a user would: a reduced sweep and a
batch of three sample logs give the tables and maps of a local run; two tasks of one log build
it once into the shared cache; a node removed mid-batch
(by its handle) has its task run again elsewhere and the maps stay identical; an unreachable
address and a missing token are one ``error:`` line each, exit 2, before any work.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from .conftest import REPO, SAMPLES, standard_sample

NETNS_ENV = "TRAILMAP_TEST_NETNS"  # set inside the namespace
TRAILMAP = [sys.executable, "-m", "trailmap.cli"]
SMALL = SAMPLES / "small" / "trail_small.mcap"
SWEEP = ["--segmenter", "labels", "--weights", "0,1", "--runs", "2", "--start", "-43.88",
         "-39.98", "1.35", "--goal", "-34.93", "-36.41", "1.93", "--iterations", "400"]

cluster_test = pytest.mark.ray_cluster


def _cli(*args: str, env: dict | None = None, timeout: float = 900):
    return subprocess.run([*TRAILMAP, *args], capture_output=True, text=True, timeout=timeout,
                          env=env)


def _batch_logs() -> list[str]:
    """Three sample logs: two 25 s drives (long enough to be caught mid-build) and the small
    one."""
    return [str(standard_sample("trail_p1.mcap")), str(standard_sample("trail_p2.mcap")),
            str(SMALL)]


def _rows(folder: Path) -> dict[str, dict]:
    with open(folder / "batch.csv") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def _sweep_rows(folder: Path) -> list[dict]:
    with open(folder / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("plan_time_s")  # the one timing figure of a run
    return rows


# ------------------------------------------------------------------------ the launcher
def test_the_ray_tests_run_in_their_own_network_namespace():
    if os.geteuid() != 0:
        pytest.skip("making a network namespace (unshare -n) needs root; CI runs as root")
    pytest.importorskip("ray", reason="the dev environment (make setup) installs trailmap[ray]")
    for tool in ("unshare", "ip"):
        assert shutil.which(tool), f"{tool} is missing (util-linux / iproute2)"
    expected = sum(1 for name, f in globals().items() if name.startswith("test_")
                   and any(m.name == "ray_cluster" for m in getattr(f, "pytestmark", [])))
    ray_cli = Path(sys.executable).with_name("ray")
    script = (
        # Ray's own files (its current-cluster address) in a folder of this run's, not the
        # machine's /tmp/ray, which a fresh machine does not have and Ray does not make
        "set -e; ip link set lo up; export HOME=$(mktemp -d) RAY_TMPDIR=$(mktemp -d) "
        f"RAY_USAGE_STATS_ENABLED=0 {NETNS_ENV}=1; mkdir \"$RAY_TMPDIR/ray\"; "
        f"{ray_cli} get-auth-token --generate >/dev/null 2>&1; "
        f"exec {sys.executable} -m pytest -q -p no:cacheprovider -m ray_cluster "
        f"{Path(__file__).relative_to(REPO)}")
    r = subprocess.run(["unshare", "-n", "bash", "-c", script], cwd=REPO, capture_output=True,
                       text=True, timeout=1800)
    print(r.stdout[-6000:], r.stderr[-3000:])
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    summary = r.stdout.strip().splitlines()[-1]
    assert re.search(rf"\b{expected} passed\b", summary), summary
    assert "skipped" not in summary and "failed" not in summary, summary


# ------------------------------------------------------------- inside the namespace
@pytest.fixture(scope="module")
def cluster():
    assert os.environ.get(NETNS_ENV) == "1", "run by the launcher test, in its namespace"
    from ray.cluster_utils import Cluster

    temp = tempfile.mkdtemp(prefix="tm-ray-")  # short: Ray's socket paths live in it
    c = Cluster(initialize_head=True, head_node_args={
        "num_cpus": 1, "include_dashboard": False, "temp_dir": temp})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    yield c
    c.shutdown()
    shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def local_batch(tmp_path_factory):
    """The batch of the three logs on local processes: the reference."""
    tmp = tmp_path_factory.mktemp("local")
    r = _cli("batch", *_batch_logs(), "--out", str(tmp / "out"), "--jobs", "2",
             "--cache-dir", str(tmp / "cache"))
    assert r.returncode == 0, r.stderr
    return _rows(tmp / "out")


@cluster_test
def test_a_batch_on_ray_gives_the_maps_of_a_local_batch(cluster, local_batch, tmp_path):
    r = _cli("batch", *_batch_logs(), "--out", str(tmp_path / "out"), "--executor", "ray",
             "--ray-address", cluster.address, "--cache-dir", str(tmp_path / "cache"))
    assert r.returncode == 0, r.stderr
    rows = _rows(tmp_path / "out")
    assert list(rows) == list(local_batch)
    for name, row in rows.items():
        assert row["status"] == "built", row
        assert row["map_digest"] == local_batch[name]["map_digest"], name
        for key in ("map_points", "ape_m", "map_class_accuracy", "duration_s"):
            assert row[key] == local_batch[name][key], (name, key)
    data = json.loads((tmp_path / "out" / "batch.json").read_text())
    assert data["executor"].startswith("ray 127.0.0.1:") and "2 nodes" in data["executor"]
    pids = {row["host"] for row in rows.values()}
    assert len(pids) >= 2  # the tasks ran in more than one worker


@cluster_test
def test_two_tasks_of_one_log_on_the_cluster_share_its_cache_entries(cluster, tmp_path):
    """The same recording twice (two paths, the same bytes): both tasks run at once on the
    two nodes; one builds, the other waits for its writer locks and reads what it wrote."""
    from trailmap.pipeline.cache import StageCache

    copy = tmp_path / "copy" / SMALL.name
    copy.parent.mkdir()
    shutil.copy(SMALL, copy)
    cache = tmp_path / "cache"
    r = _cli("batch", str(SMALL), str(copy), "--out", str(tmp_path / "out"), "--executor",
             "ray", "--ray-address", cluster.address, "--cache-dir", str(cache))
    assert r.returncode == 0, r.stderr
    rows = list(_rows(tmp_path / "out").values())
    assert sorted(row["status"] for row in rows) == ["built", "cached"]
    assert rows[0]["map_digest"] == rows[1]["map_digest"]
    assert rows[0]["host"] != rows[1]["host"]
    entries = StageCache(cache).entries()
    assert sorted(e.stage for e in entries) == sorted(
        ["perception", "terrain", "fusion", "registration", "map"])
    for e in entries:
        assert e.complete and e.good_prefix()[0] == len(e.manifest["chunks"]), e.path


@cluster_test
def test_a_sweep_on_ray_gives_the_table_of_jobs_1(cluster, tmp_path):
    common = [str(SMALL), *SWEEP, "--cache-dir", str(tmp_path / "cache")]
    local = _cli("sweep-weights", *common, "--out", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr
    on_ray = _cli("sweep-weights", *common, "--out", str(tmp_path / "ray"), "--executor",
                  "ray", "--ray-address", cluster.address)
    assert on_ray.returncode == 0, on_ray.stderr
    assert (tmp_path / "ray" / "table.md").read_text() == \
        (tmp_path / "local" / "table.md").read_text()
    assert _sweep_rows(tmp_path / "ray") == _sweep_rows(tmp_path / "local")
    data = json.loads((tmp_path / "ray" / "sweep.json").read_text())
    assert data["executor"].startswith("ray 127.0.0.1:")


@cluster_test
def test_a_node_removed_mid_batch_has_its_task_run_again(cluster, local_batch, tmp_path):
    """Both nodes build a drive (one CPU each); the second node is removed while neither has
    finished, so its task dies with it and Ray runs it again on the head; the batch ends with
    the local maps."""
    nodes = [n for n in cluster.list_all_nodes() if not n.head]
    assert len(nodes) == 1
    out, cache = tmp_path / "out", tmp_path / "cache"
    proc = subprocess.Popen([*TRAILMAP, "batch", *_batch_logs(), "--out", str(out),
                             "--executor", "ray", "--ray-address", cluster.address,
                             "--cache-dir", str(cache)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    drives = {Path(p).name for p in _batch_logs()[:2]}
    while True:  # both drives started (their entries exist), none finished
        started = set()
        for info in cache.glob("perception/*/info.json"):
            started.add(json.loads(info.read_text()).get("log"))
        if drives <= started:
            break
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    rows = json.loads((out / "batch.json").read_text())["rows"]
    assert all(r["status"] == "pending" for r in rows), rows
    cluster.remove_node(nodes[0])  # kills its raylet and its workers
    try:
        _stdout, stderr = proc.communicate(timeout=900)
        assert proc.returncode == 0, stderr
        done = _rows(out)
        for name, row in done.items():
            assert row["status"] == "built", row
            assert row["map_digest"] == local_batch[name]["map_digest"], name
    finally:
        cluster.add_node(num_cpus=1)  # the cluster as the other tests expect it
        cluster.wait_for_nodes()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@cluster_test
def test_an_unreachable_address_and_a_missing_token_are_one_line_each(cluster, tmp_path):
    t0 = time.monotonic()
    r = _cli("batch", str(SMALL), "--out", str(tmp_path / "a"), "--executor", "ray",
             "--ray-address", f"127.0.0.1:{_free_port()}", timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith(
        "error: --ray-address 127.0.0.1:"), r.stderr
    assert "no Ray head answers there" in r.stderr
    assert time.monotonic() - t0 < 60 and not (tmp_path / "a").exists()
    empty_home = tmp_path / "home"
    empty_home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env["HOME"] = str(empty_home)
    r = _cli("sweep-weights", str(SMALL), *SWEEP, "--out", str(tmp_path / "b"), "--executor",
             "ray", "--ray-address", cluster.address, env=env, timeout=120)
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: --ray-address {cluster.address}: the cluster wants its "
                           "authentication token"), r.stderr
    assert not (tmp_path / "b").exists()
    assert "Traceback" not in r.stderr
