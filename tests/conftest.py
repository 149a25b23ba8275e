"""The fixture modules of the whole suite (tests/fixtures/), registered once as pytest plugins."""

pytest_plugins = [
    "tests.fixtures.pattern_source",
    "tests.fixtures.small_datasets",
    "tests.fixtures.training",
]
