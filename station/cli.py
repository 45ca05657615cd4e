"""The `station` command line.

Every command turns the station's typed errors into one clear message and a
non-zero exit status; tracebacks are only for bugs.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from station.config import load_config
from station.errors import ConfigError, StationError


class StationGroup(click.Group):
    """Click group that prints `StationError`s as messages, not tracebacks."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except StationError as error:
            click.secho(f"error: {error}", fg="red", err=True)
            sys.exit(2 if isinstance(error, ConfigError) else 1)


@click.group(cls=StationGroup)
@click.version_option(package_name="star-calibration-station")
def main() -> None:
    """Star-sensor ground-calibration station."""


@main.group("config")
def config_group() -> None:
    """Bench config files."""


@config_group.command("check")
@click.argument("config_file", type=click.Path(path_type=Path))
def config_check(config_file: Path) -> None:
    """Validate CONFIG_FILE and print the resolved config (defaults filled in)."""
    config = load_config(config_file)
    click.echo(f"# {config_file}: valid, config hash {config.hash()}")
    click.echo(config.to_toml())
