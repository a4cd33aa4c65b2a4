"""Session 18, issue 22: one attention block of the heads' size (4 heads, 573 x 573, d = 128, an
additive (M, M, 4) position score) as the exported graph computes it (MatMul, Transpose, Add, Div,
Softmax, MatMul) against onnxruntime's fused com.microsoft MultiHeadAttention given the score as its
attention bias; 30 runs each, three rounds. Prints the largest output difference first.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed_study/mha_attention.py
"""
import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper

N = M = 573
HEADS, D = 4, 128
D_HEAD = D // HEADS
INPUTS = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [None, D]) for n in "qkv"]
INPUTS.append(helper.make_tensor_value_info("pos", TensorProto.FLOAT, [None, None, HEADS]))
OUTPUT = [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)]


def decomposed():
    node = helper.make_node
    nodes = [
        node("Reshape", ["q", "s3"], ["q3"]), node("Transpose", ["q3"], ["qh"], perm=[1, 0, 2]),
        node("Reshape", ["k", "s3"], ["k3"]), node("Transpose", ["k3"], ["kt"], perm=[1, 2, 0]),
        node("Reshape", ["v", "s3"], ["v3"]), node("Transpose", ["v3"], ["vh"], perm=[1, 0, 2]),
        node("MatMul", ["qh", "kt"], ["scores"]), node("Transpose", ["pos"], ["pos_t"], perm=[2, 0, 1]),
        node("Add", ["scores", "pos_t"], ["biased"]), node("Div", ["biased", "scale"], ["scaled"]),
        node("Softmax", ["scaled"], ["weights"], axis=-1), node("MatMul", ["weights", "vh"], ["heads"]),
        node("Transpose", ["heads"], ["merged"], perm=[1, 0, 2]), node("Reshape", ["merged", "s2"], ["out"])]
    constants = [helper.make_tensor("s3", TensorProto.INT64, [3], [-1, HEADS, D_HEAD]),
                 helper.make_tensor("s2", TensorProto.INT64, [2], [-1, D]),
                 helper.make_tensor("scale", TensorProto.FLOAT, [], [np.sqrt(D_HEAD)])]
    graph = helper.make_graph(nodes, "decomposed", INPUTS, OUTPUT, constants)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def fused():
    node = helper.make_node
    nodes = [node("Unsqueeze", [n, "axis0"], [f"{n}1"]) for n in "qkv"]
    nodes += [node("Transpose", ["pos"], ["pos_t"], perm=[2, 0, 1]), node("Unsqueeze", ["pos_t", "axis0"], ["bias"]),
              node("MultiHeadAttention", ["q1", "k1", "v1", "", "", "bias"], ["out1"], domain="com.microsoft",
                   num_heads=HEADS),
              node("Squeeze", ["out1", "axis0"], ["out"])]
    graph = helper.make_graph(nodes, "fused", INPUTS, OUTPUT, [helper.make_tensor("axis0", TensorProto.INT64, [1], [0])])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid("com.microsoft", 1)])


rng = np.random.default_rng(0)
feeds = {n: rng.standard_normal((N, D)).astype(np.float32) for n in "qkv"}
feeds["pos"] = rng.standard_normal((N, M, HEADS)).astype(np.float32)
options = ort.SessionOptions()
options.intra_op_num_threads = options.inter_op_num_threads = 1
sessions = {name: ort.InferenceSession(make().SerializeToString(), options, providers=["CPUExecutionProvider"])
            for name, make in (("decomposed", decomposed), ("fused", fused))}
outputs = {name: s.run(None, feeds)[0] for name, s in sessions.items()}
print(f"largest difference {np.abs(outputs['decomposed'] - outputs['fused']).max():.3g} "
      f"(largest output {np.abs(outputs['decomposed']).max():.3g})")
for round_ in range(3):
    for name, s in sessions.items():
        start = time.perf_counter()
        for _ in range(30):
            s.run(None, feeds)
        print(round_, name, f"{(time.perf_counter() - start) / 30 * 1e3:.2f} ms")
