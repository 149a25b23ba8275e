"""Folders that ship with the packages: the schemas (and the model's pipeline recipes).

They live once, at the repository's top level. A wheel carries them inside the package
(`setup.py` maps `schemas/` to `dawn_data/schemas/` and `pipelines/` into the model package), so an
installed package and a checkout read the very same files: the package's own copy when installed,
the top-level folder beside the package in a checkout.
"""

from __future__ import annotations

from pathlib import Path


def shipped_dir(package_file: str, name: str) -> Path:
    """The folder `name` shipped with the package whose `__init__.py` is `package_file`."""
    package = Path(package_file).resolve().parent
    for candidate in (package / name, package.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"{package / name}: shipped folder {name}/ is missing (broken installation)")
