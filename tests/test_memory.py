"""The allocator tuning that `falls run` applies: freed step temporaries are reused."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

# Allocate and free 8 MB arrays the way a step does; print the page faults this cost.
CHURN = """
import resource, sys
import numpy as np
from pipeline.memory import retain_freed_memory
if sys.argv[1] == "tuned":
    assert retain_freed_memory()
np.ones(1_000_000)  # warm up
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    a = np.ones(1_000_000)
    b = a * 2.0
    del a, b
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="tunes glibc's malloc only")
def test_retaining_freed_memory_removes_the_page_faults_of_each_step():
    def faults(mode: str) -> int:
        done = subprocess.run([sys.executable, "-c", CHURN, mode], capture_output=True, text=True, check=True)
        return int(done.stdout)

    default, tuned = faults("default"), faults("tuned")
    assert default > 50 * 100  # each fresh 8 MB array faults hundreds of pages in (measured ~400)
    assert tuned < default / 20
