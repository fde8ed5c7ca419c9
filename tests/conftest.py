"""Fixtures shared by the test modules; the plain builders and stub policies they use are in
``tests/helpers.py``."""

from pathlib import Path

import pytest

from .helpers import tiny_dataset


@pytest.fixture
def tiny_data(tmp_path) -> Path:
    """The two-driver dataset of the pipeline tests, written into the test's ``tmp_path``."""
    return tiny_dataset(tmp_path)
