"""Finding a pipeline recipe: a path to a TOML file, or the name of one shipped with the package.

The recipes live in the repository's `pipelines/` folder and ship inside the wheel
(`dawn_data.resources`), so `--pipeline paper_navsim` works in a checkout and in an installed package.
"""

from __future__ import annotations

from pathlib import Path

from dawn_data.errors import DawnDataError
from dawn_data.resources import shipped_dir


def pipelines_dir() -> Path:
    """The folder of the shipped pipeline recipes."""
    import dawn_model

    return shipped_dir(dawn_model.__file__, "pipelines")


def pipeline_names() -> list[str]:
    """Names of the shipped recipes (file stems), sorted."""
    return sorted(p.stem for p in pipelines_dir().glob("*.toml"))


def resolve_pipeline(value: str | Path) -> Path:
    """An existing file as given, else the shipped recipe of that name (`paper_navsim[.toml]`)."""
    path = Path(value)
    if path.is_file():
        return path
    if len(path.parts) == 1:
        shipped = pipelines_dir() / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
        if shipped.is_file():
            return shipped
    raise DawnDataError(
        path, f"pipeline file does not exist, nor is it a shipped pipeline ({', '.join(pipeline_names())})"
    )
