"""Build configuration that pyproject.toml cannot express: the top-level schemas/ and pipelines/ ship
inside the packages, so an installed wheel reads the very files a checkout reads (one copy, in the
repository's top level; the build maps them to dawn_data/schemas and dawn_model/pipelines)."""

from setuptools import find_packages, setup

SHIPPED = {"dawn_data.schemas": ("schemas", "*.json"), "dawn_model.pipelines": ("pipelines", "*.toml")}

setup(
    packages=find_packages(include=["dawn_data*", "dawn_model*"]) + list(SHIPPED),
    package_dir={package: folder for package, (folder, _) in SHIPPED.items()},
    package_data={
        "": ["*.json", "*.toml"],
        "dawn_model.navsim_config": ["agent/*.yaml"],  # NAVSIM's hydra config group `agent`
        **{p: [pattern] for p, (_, pattern) in SHIPPED.items()},
    },
)
