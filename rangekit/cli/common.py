"""Helpers shared by the CLI commands: error reporting and the console."""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Callable

import typer
from rich.console import Console
from rich.markup import escape

from rangekit import datasets
from rangekit.datasets import DatasetAdapter
from rangekit.errors import ConfigError, RangekitError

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


def dataset_inputs(args: list[str], what: str = "convert") -> tuple[DatasetAdapter, list[Path]]:
    """The dataset and input paths of ``[DATASET] PATH...``: named first (``kitti``, ``waymo``), else detected.

    A first word that names a registered dataset (and is no existing path)
    picks it; otherwise the registry detects the dataset of the first path.
    """
    if args and args[0] in datasets.names() and not Path(args[0]).exists():
        adapter, paths = datasets.get(args[0]), [Path(a) for a in args[1:]]
        if not paths:
            raise ConfigError(f"`rangekit {what} {adapter.name}` needs a PATH: {adapter.description}")
        return adapter, paths
    if not args:
        raise ConfigError(f"`rangekit {what}` needs a PATH: {datasets.described()}")
    paths = [Path(a) for a in args]
    return datasets.detect(paths[0]), paths
