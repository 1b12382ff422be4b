"""Shipped files (configs, robot profiles, worlds, sim and training settings, the model) read
through importlib.resources; options take a user's file or a shipped name; `trailmap config
show` prints the effective config; no code assumes a repository root."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.config import DEFAULT_CONFIG, DEFAULT_MODEL, PipelineConfig, load_config
from trailmap.errors import ConfigError
from trailmap.resources import resolve, shipped, shipped_names
from trailmap.robot import load_profile
from trailmap.sim import load_sim_config
from trailmap.sim.config import load_world

from .conftest import REPO

runner = CliRunner()


def test_every_shipped_file_is_the_repositorys_one():
    assert shipped_names("config") == ["default", "sparse_lidar"]
    for kind, folder in (("config", "configs"), ("robot", "configs/robots"),
                         ("world", "configs/worlds"), ("sim", "configs/sim"),
                         ("train", "configs/train")):
        names = shipped_names(kind)
        assert names == sorted(p.stem for p in (REPO / folder).glob("*.yaml")), kind
        for name in names:
            assert shipped(kind, name).read_bytes() == (REPO / folder / f"{name}.yaml").read_bytes()
    assert DEFAULT_CONFIG.read_bytes() == (REPO / "configs" / "default.yaml").read_bytes()
    model = REPO / "data" / "samples" / "models" / "trailnet.pt"
    assert DEFAULT_MODEL.read_bytes() == model.read_bytes()
    assert (DEFAULT_MODEL.parent / "README.md").is_file()  # the model card ships with it


def test_a_shipped_name_or_a_users_file(tmp_path, monkeypatch):
    assert load_config("sparse_lidar") == load_config(REPO / "configs" / "sparse_lidar.yaml")
    assert load_config("sparse_lidar.yaml") == load_config("sparse_lidar")
    assert load_profile("husky_hdl32e_zed2i").name == load_profile().name
    assert load_world("trail_park") == load_world(REPO / "configs" / "worlds" / "trail_park.yaml")
    assert load_sim_config("small") != load_sim_config(None)
    mine = tmp_path / "sparse_lidar.yaml"
    mine.write_text("fusion:\n  weight: 0.25\n")
    monkeypatch.chdir(tmp_path)
    assert resolve("config", "sparse_lidar.yaml") == Path("sparse_lidar.yaml")  # the user's
    assert load_config("sparse_lidar.yaml").fusion.weight == 0.25
    assert load_config("sparse_lidar").fusion.weight == 0.75  # no such file: the shipped one


@pytest.mark.parametrize("name", ["nope", "nope.yaml", "sub/nope.yaml", "nope.json"])
def test_an_unknown_name_says_what_ships(name):
    with pytest.raises(ConfigError) as err:
        load_config(name)
    assert "default, sparse_lidar" in str(err.value) and name in str(err.value)


def test_config_show_prints_the_effective_config(tmp_path):
    shown = runner.invoke(app, ["config", "show"])
    assert shown.exit_code == 0, shown.output
    data = yaml.safe_load(shown.stdout)
    assert set(data) == set(PipelineConfig.model_fields)
    assert data["segmenter"]["model"] is None  # the shipped model, not a path into a venv
    again = tmp_path / "mine.yaml"
    again.write_text(shown.stdout)
    assert load_config(again) == load_config()
    user = tmp_path / "user.yaml"
    user.write_text("planner:\n  seed: 7\n")
    part = runner.invoke(app, ["config", "show", "--config", str(user), "--section", "planner"])
    assert part.exit_code == 0, part.output
    planner = yaml.safe_load(part.stdout)
    assert list(planner) == ["planner"] and planner["planner"]["seed"] == 7
    assert planner["planner"]["max_iterations"] == load_config().planner.max_iterations


def test_config_show_of_a_missing_file_is_one_line():
    res = runner.invoke(app, ["config", "show", "--config", "missing/my.yaml"])
    assert res.exit_code == 2
    assert res.output.count("\n") == 1 and res.output.startswith("error: missing/my.yaml")


def test_no_code_assumes_a_repository_root():
    hits = [f"{p.relative_to(REPO)}:{i}" for p in (REPO / "src").rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if re.search(r"__file__|\.parents\[", line)]
    assert hits == []
