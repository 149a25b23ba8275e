"""What both command lines share: exit codes, choices, --version and progress bars.

Exit codes: 0 success, 1 bad input (one line naming the file and the problem), 2 usage (an unknown
option or choice, a malformed value), as click reports it.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterable
from enum import Enum
from typing import Any

import typer

from dawn_data import __version__
from dawn_data.errors import DawnDataError


def fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(1)


def bad_input_exits_1(fn):
    """Turn bad input into exit code 1 and one line naming the file; usage errors stay exit 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (DawnDataError, FileExistsError, FileNotFoundError, ValueError) as e:
            fail(str(e))

    return wrapper


def choices(name: str, values: Iterable[str]) -> type[Enum]:
    """A str Enum of `values` for a typer option or argument: `--help` lists them, and an unknown value
    is a usage error (exit 2) that names them. Members compare equal to their strings."""
    return Enum(name, {v: v for v in values}, type=str)


def add_version_option(app: typer.Typer, prog: str) -> None:
    """`PROG --version` prints the package version and exits."""

    def show(value: bool) -> None:
        if value:
            typer.echo(f"{prog} {__version__}")
            raise typer.Exit()

    @app.callback()
    def _options(
        version: bool = typer.Option(
            False, "--version", callback=show, is_eager=True, help="Print the version and exit."
        ),
    ) -> None:
        pass


def progress_bar(desc: str, unit: str, total: int | None = None) -> Any:
    """A tqdm bar on stderr (stdout stays for results)."""
    from tqdm import tqdm

    return tqdm(desc=desc, unit=unit, total=total, file=sys.stderr, dynamic_ncols=True)


def bar_progress(bar: Any) -> Callable[[int, int], None]:
    """A `progress(done, total)` callback that moves `bar`."""

    def update(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    return update
