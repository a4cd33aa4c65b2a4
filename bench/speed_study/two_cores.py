"""Session 17: what this machine's second core gives numpy, apart from any of the runtime's
code: a compute-bound loop (sine over an array in L1) and a memory-bound one (a multiply over
16 MB), each done twice one after the other and then twice at once in two threads; twice.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/two_cores.py
"""
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

small = np.random.default_rng(0).random(16384).astype(np.float32)  # 64 kB
large = np.random.default_rng(1).random(4_000_000).astype(np.float32)  # 16 MB


def compute(_=None) -> None:
    for _ in range(400):
        np.sin(small)


def stream(_=None) -> None:
    out = np.empty_like(large)
    for _ in range(20):
        np.multiply(large, np.float32(1.0001), out=out)


with ThreadPoolExecutor(2) as pool:
    for name, work in (("compute-bound", compute), ("memory-bound", stream)):
        for _ in range(2):
            start = time.perf_counter()
            work()
            work()
            middle = time.perf_counter()
            list(pool.map(work, range(2)))
            ratio = (time.perf_counter() - middle) / (middle - start)
            print(f"{name}: two at once {ratio:.2f}x the time of one after the other")
