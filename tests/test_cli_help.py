"""Help that reads right: flags without a value placeholder, defaults as names or relative
paths (never a path into the installation), choices and defaults taken from the config
models."""

from __future__ import annotations

from typing import get_args

import pytest
import typer.main
from typer.testing import CliRunner

from trailmap.cli import app
from trailmap.mapping.params import RegistrationParams
from trailmap.perception.params import BackendName, SegmenterParams, TrainParams
from trailmap.planning.params import PlannerParams

from .conftest import REPO

runner = CliRunner()
COMMANDS = [name for name, cmd in typer.main.get_command(app).commands.items()
            if not cmd.hidden and not hasattr(cmd, "commands")] + ["config show"]


@pytest.mark.parametrize("command", COMMANDS)
def test_help_has_no_bool_placeholder_and_no_installed_path(command):
    res = runner.invoke(app, [*command.split(), "--help"], env={"COLUMNS": "240"})
    assert res.exit_code == 0, res.output
    assert "<bool>" not in res.output
    assert str(REPO) not in res.output and "site-packages" not in res.output


def _help(*command: str) -> str:
    res = runner.invoke(app, [*command, "--help"], env={"COLUMNS": "300"})
    assert res.exit_code == 0, res.output
    return " ".join(res.output.replace("│", " ").split())


def test_choices_come_from_the_config_models():
    build = _help("build-map")
    assert "<" + "|".join(get_args(BackendName)) + ">" in build
    estimators = get_args(RegistrationParams.model_fields["estimator"].annotation)
    assert "<off|" + "|".join(e.replace("_", "-") for e in estimators) + ">" in build
    assert "<" + "|".join(get_args(BackendName)) + ">" in _help("eval-seg")
    assert "<mcap|ros1|ros2>" in _help("simulate")
    bad = runner.invoke(app, ["build-map", "x.mcap", "--registration", "icp"])
    assert bad.exit_code == 2 and "icp" in bad.output


def test_defaults_in_help_texts_are_the_models_defaults():
    build = _help("build-map")
    assert f"(default: {SegmenterParams().backend})" in build
    assert f"(default: {RegistrationParams().estimator.replace('_', '-')})" in build
    plan = _help("plan")
    planner = PlannerParams()
    assert f"planner.seed, {planner.seed})" in plan
    assert f"planner.time_budget_s, {planner.time_budget_s:g};" in plan
    assert f"planner.max_iterations, {planner.max_iterations})" in plan
    train = _help("train-seg")
    params = TrainParams()
    assert f"training epochs (default: {params.epochs})" in train
    assert f"images per step (default: {params.batch_size})" in train
