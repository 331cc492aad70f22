"""Helpers shared by the CLI commands: error reporting and the console."""
from __future__ import annotations

import functools
from typing import Callable

import typer
from rich.console import Console

from rangekit.errors import RangekitError

console = Console()
err_console = Console(stderr=True)


def reports_errors(func: Callable) -> Callable:
    """Turn a ``RangekitError`` into a one-line message and exit status 2."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except RangekitError as exc:
            err_console.print(f"[bold red]error:[/] {exc}")
            raise typer.Exit(2) from None

    return wrapper
