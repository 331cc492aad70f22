"""Helpers shared by the CLI commands: error reporting and the console."""
from __future__ import annotations

import functools
from typing import Callable

import typer
from rich.console import Console
from rich.markup import escape

from rangekit.errors import RangekitError

console = Console()
err_console = Console(stderr=True)


def plain(value: object) -> str:
    """``value`` as text that rich prints as it is: library messages and paths hold ``[line 1]``, ``[nan, ...]``."""
    return escape(str(value))


def reports_errors(func: Callable) -> Callable:
    """Turn a ``RangekitError`` into a one-line message (the library's text, unchanged) and exit status 2."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except RangekitError as exc:
            err_console.print(f"[bold red]error:[/] {plain(exc)}", soft_wrap=True)  # unwrapped: paths stay whole
            raise typer.Exit(2) from None

    return wrapper
