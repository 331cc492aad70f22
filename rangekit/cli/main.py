"""Entry point of the ``rangekit`` command."""
from __future__ import annotations

import typer

import rangekit

from . import calibrate
from . import convert as convert_cmd
from . import info as info_cmd
from . import inspect_cmd
from . import view

app = typer.Typer(
    name="rangekit",
    help="Range-image LiDAR datasets for range-view 3D detectors: read KITTI and Waymo, "
    "estimate laser intrinsics, assemble range images with box targets, write shards.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("inspect", no_args_is_help=True)(inspect_cmd.inspect_command)
app.command("calibrate", no_args_is_help=True)(calibrate.calibrate_command)
app.command("convert", no_args_is_help=True)(convert_cmd.convert_command)
app.command("info")(info_cmd.info)
app.add_typer(view.app, name="view")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"rangekit {rangekit.__version__}")
        raise typer.Exit()


@app.callback()
def _options(
    version: bool = typer.Option(
        False, "--version", callback=_print_version, is_eager=True, help="Print the rangekit version and exit."
    ),
) -> None:
    """The options before any command (``--version``)."""


def main() -> None:
    app()


if __name__ == "__main__":
    main()
