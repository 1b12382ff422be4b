"""trailmap installed as a user installs it: the wheel built from this checkout, installed
(non-editable, with constraints.txt) into a fresh virtualenv, runs each command with its
defaults from a folder outside the checkout, finding its configs, robot profile, world and
model inside the installed package."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import REPO, SAMPLES

pytestmark = pytest.mark.slow

SMALL = SAMPLES / "small"
GOAL = ["-35.0", "-37.6", "2.0"]  # a traversable point of the small sample's map (make demo)


def _run(args: list[str], cwd: Path, env: dict, timeout: float = 600) -> str:
    t0 = time.monotonic()
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    print(f"{time.monotonic() - t0:6.1f} s  {' '.join(args[:3])}")
    assert proc.returncode == 0, f"{args}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv bin folder, a work folder outside the checkout holding the small sample, env)."""
    tmp = tmp_path_factory.mktemp("wheel")
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["TRAILMAP_CACHE_DIR"] = str(tmp / "cache")
    _run([sys.executable, "-m", "pip", "wheel", str(REPO), "--no-deps", "-q", "-w",
          str(tmp / "dist")], tmp, env)
    (wheel,) = (tmp / "dist").glob("trailmap-*.whl")
    _run([sys.executable, "-m", "venv", str(tmp / "venv")], tmp, env)
    bin_dir = tmp / "venv" / "bin"
    _run([str(bin_dir / "python"), "-m", "pip", "install", "-q", "--no-compile", "-c",
          str(REPO / "constraints.txt"), str(wheel)], tmp, env, timeout=1200)
    work = tmp / "work"
    work.mkdir()
    shutil.copy(SMALL / "trail_small.mcap", work)
    shutil.copytree(SMALL / "trail_small.groundtruth", work / "trail_small.groundtruth")
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    return bin_dir, work, env


def test_the_installed_package_holds_its_resources(installed):
    bin_dir, work, env = installed
    out = _run([str(bin_dir / "python"), "-c",
                "import trailmap, trailmap.config as c, trailmap.resources as r;"
                "print(trailmap.__file__); print(c.DEFAULT_CONFIG); print(c.DEFAULT_MODEL);"
                "print(r.shipped('robot', 'husky_hdl32e_zed2i')); print(r.shipped('world', "
                "'trail_park')); print(r.shipped('sim', 'small'))"], work, env)
    site = Path(out.splitlines()[0]).parent
    assert str(REPO) not in out
    for line in out.splitlines()[1:]:
        assert Path(line).is_file() and Path(line).is_relative_to(site), line


def test_every_command_runs_with_its_defaults_outside_the_checkout(installed):
    bin_dir, work, env = installed
    tm = str(bin_dir / "trailmap")
    _run([tm, "info", "trail_small.mcap"], work, env)
    _run([tm, "simulate", "--duration", "2", "--sim-config", "small", "--out", "sim.mcap"],
         work, env)
    assert (work / "sim.mcap").is_file()
    _run([tm, "terrain", "trail_small.mcap"], work, env)
    assert (work / "out" / "trail_small" / "terrain.mcap").is_file()
    _run([tm, "build-map", "trail_small.mcap"], work, env)
    assert (work / "out" / "map" / "map.npz").is_file()
    _run([tm, "plan", "--goal", *GOAL], work, env)
    assert (work / "out" / "plan" / "plan.mcap").is_file()
    _run([tm, "sweep-weights", "trail_small.mcap", "--route", "path1", "--weights", "0,1",
          "--runs", "1", "--iterations", "500"], work, env)
    assert (work / "out" / "sweep" / "metrics.png").is_file()
    _run([tm, "batch", "trail_small.mcap", "sim.mcap", "--jobs", "2"], work, env)
    assert (work / "out" / "batch" / "trail_small" / "map.npz").is_file()
    assert (work / "out" / "batch" / "sim" / "map.npz").is_file()
    assert "| trail_small | cached |" in (work / "out" / "batch" / "batch.md").read_text()
    no_ray = subprocess.run([tm, "batch", "trail_small.mcap", "--executor", "ray", "--out",
                             "rb"], cwd=work, env=env, capture_output=True, text=True,
                            timeout=300)  # the wheel alone, without its ray extra
    assert no_ray.returncode == 2 and "pip install 'trailmap[ray]'" in no_ray.stderr
    text = _run([tm, "eval-seg", "trail_small.mcap"], work, env)
    assert "mIoU" in text
    shown = _run([tm, "config", "show", "--config", "sparse_lidar"], work, env)
    assert "registration:" in shown
    helps = "".join(_run([tm, cmd, "--help"], work, env | {"COLUMNS": "200"})
                    for cmd in ("simulate", "build-map", "plan", "train-seg"))
    assert str(REPO) not in helps and "site-packages" not in helps
