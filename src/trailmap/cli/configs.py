"""`trailmap config show`: the effective pipeline config."""

from __future__ import annotations

from typing import Annotated

import typer

from trailmap.cli.common import CommandApp, ConfigFile, app, choice_type, user_errors
from trailmap.config import PipelineConfig

config_app = CommandApp(name="config", help="The pipeline config: the shipped defaults merged "
                        "with a user's file.")
app.add_typer(config_app)


@config_app.command("show", epilog="Example: trailmap config show --config sparse_lidar > "
                    "my.yaml (then edit my.yaml and run build-map --config my.yaml)")
@user_errors
def show(
    config: ConfigFile = None,
    only: Annotated[
        choice_type(tuple(PipelineConfig.model_fields)) | None,
        typer.Option("--section", help="print only this section"),
    ] = None,
) -> None:
    """Print the effective config (every key, defaults merged with --config) as YAML."""
    from trailmap.config import effective_yaml

    typer.echo(effective_yaml(config, section=only), nl=False)
