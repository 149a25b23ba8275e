"""`dawn-data cache-latents`, provided by the model package through an entry point.

Encoding latents needs the model, and ``dawn_data`` never imports it: the command is whatever the
``dawn_data.commands`` entry point named ``cache-latents`` provides (the model package registers its
implementation there). Loading that entry point imports only the command's typer module; torch and the
model load when the command runs. Without the model package installed the command says so and exits 1.
"""

from __future__ import annotations

from importlib.metadata import entry_points

import typer

GROUP = "dawn_data.commands"


def plugin_command(name: str):
    """The typer command function registered under ``name`` in the ``dawn_data.commands`` group."""
    for ep in entry_points(group=GROUP):
        if ep.name == name:
            return ep.load()
    return None


def _missing(
    args: list[str] = typer.Argument(None, help="Arguments of the command (needs the model package)."),
) -> None:
    """Cache encoder-level or resampler-level latents of every window (needs the model package)."""
    typer.echo(
        "error: cache-latents needs the model package (pip install 'dawn-toolkit[model]'), "
        "which provides it through the dawn_data.commands entry point",
        err=True,
    )
    raise typer.Exit(1)


cache_latents = plugin_command("cache-latents") or _missing

if __name__ == "__main__":
    typer.run(cache_latents)
