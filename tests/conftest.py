"""Fixtures shared by the test modules; the plain builders and stub policies they use are in
``tests/helpers.py``."""

import os
import platform
from pathlib import Path

# The tests' stored numbers (tests/data/tiny_numbers.json, compared to 1e-6) were computed with
# numpy's, torch's and MKL's AVX2 kernels; on a CPU with AVX-512 their default kernels round a few
# values otherwise and DDPG's training carries that into the fourth digit. Set before numpy and
# torch load (they read these once), for the test process and the subprocesses it starts; a value
# set by the caller is kept.
if platform.machine().lower() in ("x86_64", "amd64"):
    for _name, _value in (("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL"), ("ATEN_CPU_CAPABILITY", "avx2"),
                          ("MKL_ENABLE_INSTRUCTIONS", "AVX2")):
        os.environ.setdefault(_name, _value)

import pytest  # noqa: E402

from .helpers import tiny_dataset  # noqa: E402


@pytest.fixture
def tiny_data(tmp_path) -> Path:
    """The two-driver dataset of the pipeline tests, written into the test's ``tmp_path``."""
    return tiny_dataset(tmp_path)
