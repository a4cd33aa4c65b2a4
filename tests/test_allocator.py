"""The runtime's malloc settings: freed working memory is reused, not faulted in again."""

from __future__ import annotations

import subprocess
import sys

import pytest

from amr.runtime.allocator import glibc

on_glibc = glibc() is not None

# sets the allocator up as argv[1] says, then runs ten passes that each hold six 8 MB arrays at
# once (a graph run's intermediates) and free them, and prints the minor page faults of the passes
PASSES = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from amr.runtime.allocator import keep_freed_memory
    assert keep_freed_memory()
elif sys.argv[1].startswith("runtime"):
    from amr.runtime.runtime import Runtime
    Runtime.load(sys.argv[2], tune_allocator=sys.argv[1] == "runtime")

def one_pass():
    arrays = [np.ones(2_000_000, dtype=np.float32) for _ in range(6)]
    return sum(float(a[::1024].sum()) for a in arrays)

one_pass()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    one_pass()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
PAGES_PER_PASS = 6 * 8_000_000 // 4096


def _faults(mode: str, bundle: str = "") -> int:
    result = subprocess.run([sys.executable, "-c", PASSES, mode, bundle], capture_output=True, text=True, check=True)
    return int(result.stdout.strip())


@pytest.mark.skipif(not on_glibc, reason="the settings are glibc's; elsewhere they are left alone")
def test_freed_blocks_are_reused_instead_of_faulted_in_again():
    assert _faults("default") > 2 * PAGES_PER_PASS  # glibc gives freed heap tops back, so passes fault in again
    assert _faults("tuned") < 100


@pytest.mark.skipif(not on_glibc, reason="the settings are glibc's; elsewhere they are left alone")
def test_the_runtime_tunes_the_allocator_on_load_unless_told_not_to(shared_tiny_bundle):
    assert _faults("runtime", str(shared_tiny_bundle.dir)) < 100
    assert _faults("runtime-untuned", str(shared_tiny_bundle.dir)) > 2 * PAGES_PER_PASS
