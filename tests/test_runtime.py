"""Process settings: thread pools, and glibc's allocator told to keep freed memory."""

import subprocess
import sys

import pytest


def test_keep_freed_memory_takes_on_glibc():
    import platform

    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc only")
    # a fresh process: the thresholds are process-wide and cannot be undone
    code = "from carfollow.runtime import keep_freed_memory, set_threads; set_threads(1); print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.strip() == "True"
