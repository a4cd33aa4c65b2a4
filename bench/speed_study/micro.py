"""The per-value costs behind "Measured, not kept" (docs/RESULTS.md, "Issue 22: speed, session
15"): numpy's float32 sine and arctan2, a row gather from a sine table, onnxruntime's Sin, a
page fault, and the structure codes of one cloud at several chunk sizes (bit for bit).

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/micro.py
"""
import mmap
import resource
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper

from amr.geometry.structure import StructureConfig, structure_codes


def per_value_ns(function, size: int, repeats: int = 10) -> float:
    function()
    start = time.perf_counter()
    for _ in range(repeats):
        function()
    return (time.perf_counter() - start) / repeats / size * 1e9


rng = np.random.default_rng(0)
x = (rng.random((64, 400, 32)) * 12).astype(np.float32)
out = np.empty_like(x)
print(f"np.sin float32: {per_value_ns(lambda: np.sin(x, out=out), x.size):.2f} ns a value")
y = rng.random(x.shape, dtype=np.float32)
print(f"np.arctan2 float32: {per_value_ns(lambda: np.arctan2(x, y, out=out), x.size):.2f} ns a value")
table = np.sin(np.linspace(0, 12, 4097)[:, None] * np.ones(32)).astype(np.float32)
rows = rng.integers(0, 4097, 64 * 400)
gathered = np.empty((len(rows), 32), np.float32)
print(f"row gather from a (4097, 32) table: "
      f"{per_value_ns(lambda: np.take(table, rows, axis=0, out=gathered), gathered.size):.2f} ns a value")

graph = helper.make_graph([helper.make_node("Sin", ["x"], ["y"])], "sin",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, None)],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)])
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
model.ir_version = 8
options = ort.SessionOptions()
options.intra_op_num_threads = 1
session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
print(f"onnxruntime Sin: {per_value_ns(lambda: session.run(None, {'x': x}), x.size):.2f} ns a value")

size = 256 * 1024 * 1024
area = mmap.mmap(-1, size)
pages = np.frombuffer(area, dtype=np.uint8)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
start = time.perf_counter()
pages[::4096] = 1
seconds = time.perf_counter() - start
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
print(f"page fault (first touch of fresh anonymous memory): {seconds / max(faults, 1) * 1e6:.2f} us, {faults} faults")
del pages
area.close()

points = (rng.random((400, 3)) * np.array([6, 5, 2.5])).astype(np.float32)
config = StructureConfig()
reference = structure_codes(points, config)
for chunk_rows in (4, 8, 16, 32, 64):
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        codes = structure_codes(points, config, chunk_rows=chunk_rows)
        best = min(best, time.perf_counter() - start)
    assert np.array_equal(codes, reference)
    print(f"structure codes of 400 superpoints, chunks of {chunk_rows} rows: {best * 1e3:.1f} ms")
