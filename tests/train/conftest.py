"""The training tests run torch on one thread (restored after each test): see tests/fixtures/training.py."""

import pytest

from tests.fixtures.training import one_thread


@pytest.fixture(autouse=True)
def single_thread():
    with one_thread():
        yield
