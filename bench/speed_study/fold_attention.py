"""Session 16, measured and not kept: a bundle whose heads' self-attention layers make two passes
fewer over their (H, N, M) scores, the same attention to float32 rounding. The heads ran 0.95x
(bench/speed_study/head_ab.py), the whole chain 0.99-1.04x (bench/latency.py): too little for a
rewrite to maintain.

    .venv/bin/python bench/speed_study/fold_attention.py --bundle models/indoor --out /tmp/indoor-fold \\
        [--check-pairs data/benchmarks/synth-match/val]

Each exported self-attention layer with relative position embedding (export/nn/attention.py)
computes softmax((q k^T + P + b) / sqrt(d/H)) over the keys, with P the position scores and
b = q . (W_h e + b_h) of shape (H, N, 1): the same for every key of a query, so the softmax
ignores it. The Add that adds it and the MatMuls that make it go. The division by sqrt(d/H)
moves into the query projection (its weight and bias scaled by 1/sqrt(d/H); q k^T and P are
linear in q), so the softmax reads the sum directly. onnxruntime already folds the division of
the plain cross-attention layers into their MatMul, so only the self-attention layers change.

Checked, not assumed: each head's outputs on the clouds of --check-pairs must match the original
graph's (the same superpoint correspondences, their scores within 1e-5), and the tool registers the pairs
with both bundles and reports the largest difference of the transforms. Only the step graphs,
the manifest (a `+fold` version suffix, a provenance note) and the model card change. Needs the
train extra (`onnx`, the card's renderer).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper


def _graph_maps(graph: onnx.GraphProto):
    producers = {output: node for node in graph.node for output in node.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    return producers, consumers


def _scalar(graph: onnx.GraphProto, producers: dict, name: str) -> float | None:
    node = producers.get(name)
    if node is not None and node.op_type == "Constant":
        value = numpy_helper.to_array(node.attribute[0].t)
        return float(value) if value.size == 1 else None
    init = next((i for i in graph.initializer if i.name == name), None)
    if init is not None:
        value = numpy_helper.to_array(init)
        return float(value) if value.size == 1 else None
    return None


def fold_self_attention(model: onnx.ModelProto) -> int:
    """Rewrites every softmax(Div(Add(q k^T, Add(P, b)), c)) of the graph in place, where b is
    Add(MatMul(q, .), MatMul(MatMul(q, .), .)) and q = Transpose(Reshape(Gemm(x, W, B))): drops
    b, the Div, and scales W and B by 1 / c (a scaled copy per original pair). Returns how many."""
    graph = model.graph
    producers, consumers = _graph_maps(graph)
    initializers = {init.name: init for init in graph.initializer}
    scaled: dict[tuple[str, float], str] = {}
    removed: set[int] = set()
    count = 0
    for softmax in [n for n in graph.node if n.op_type == "Softmax"]:
        div = producers.get(softmax.input[0])
        if div is None or div.op_type != "Div" or len(consumers[div.output[0]]) != 1:
            continue
        divisor = _scalar(graph, producers, div.input[1])
        total = producers.get(div.input[0])
        if divisor is None or total is None or total.op_type != "Add" or len(consumers[total.output[0]]) != 1:
            continue
        first, second = (producers.get(name) for name in total.input)
        key_scores, with_bias = (first, second) if first is not None and first.op_type == "MatMul" else (second, first)
        if key_scores is None or key_scores.op_type != "MatMul" or with_bias is None or with_bias.op_type != "Add":
            continue
        q = key_scores.input[0]
        position, bias = (producers.get(name) for name in with_bias.input)
        if position is None or bias is None or position.op_type != "Transpose":
            position, bias = bias, position
        if position is None or bias is None or position.op_type != "Transpose" or bias.op_type != "Add":
            continue
        terms = [producers.get(name) for name in bias.input]
        if not all(t is not None and t.op_type == "MatMul" for t in terms):
            continue
        # b must be made of q alone: MatMul(q, .) and MatMul(MatMul(q, .), .)
        roots = [t.input[0] if t.input[0] == q else producers[t.input[0]].input[0] for t in terms]
        if roots != [q, q] or len(consumers[bias.output[0]]) != 1 or len(consumers[with_bias.output[0]]) != 1:
            continue
        transpose = producers.get(q)
        reshape = producers.get(transpose.input[0]) if transpose is not None and transpose.op_type == "Transpose" else None
        gemm = producers.get(reshape.input[0]) if reshape is not None and reshape.op_type == "Reshape" else None
        if gemm is None or gemm.op_type != "Gemm" or len(gemm.input) != 3 or not all(n in initializers for n in gemm.input[1:]):
            continue
        for slot in (1, 2):
            key = (gemm.input[slot], divisor)
            if key not in scaled:
                value = numpy_helper.to_array(initializers[gemm.input[slot]]).astype(np.float64) / divisor
                name = f"{gemm.input[slot]}/folded_scale"
                graph.initializer.append(numpy_helper.from_array(value.astype(np.float32), name))
                scaled[key] = name
            gemm.input[slot] = scaled[key]
        # the softmax reads q k^T + P
        total.input[:] = [key_scores.output[0], position.output[0]]
        softmax.input[0] = total.output[0]
        removed.update(id(n) for n in (div, with_bias, bias))
        count += 1
    if not count:
        return 0
    kept = [n for n in graph.node if id(n) not in removed]
    del graph.node[:]
    graph.node.extend(kept)
    _drop_unused(graph)
    return count


def _drop_unused(graph: onnx.GraphProto) -> None:
    """Removes nodes whose outputs nobody reads (repeatedly) and initializers nobody reads."""
    outputs = {o.name for o in graph.output}
    while True:
        read = {name for node in graph.node for name in node.input} | outputs
        dead = [n for n in graph.node if not any(o in read for o in n.output)]
        if not dead:
            break
        for node in dead:
            graph.node.remove(node)
    read = {name for node in graph.node for name in node.input} | outputs
    for init in [i for i in graph.initializer if i.name not in read]:
        graph.initializer.remove(init)
    del graph.value_info[:]


def head_outputs(runtime, pair_set_root: Path, num_pairs: int) -> list[list[np.ndarray]]:
    """Every head's outputs on the check pairs (all anchors on for the step heads)."""
    from amr.io.pairsets import load_cloud, load_pair_set
    from amr.options import RegistrationOptions

    outputs = []
    for pair in load_pair_set(pair_set_root).pairs[:num_pairs]:
        src, tgt, _ = runtime.encode_pair(load_cloud(pair.source), load_cloud(pair.target), RegistrationOptions())
        masks = np.ones(len(src.points_c), dtype=bool), np.ones(len(tgt.points_c), dtype=bool)
        for step_model in runtime.networks.heads:
            matches = runtime.networks.match(step_model, src, tgt, *masks)
            outputs.append([matches.src_node_corr, matches.tgt_node_corr, matches.node_corr_scores])
    return outputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--check-pairs", type=Path, default=Path("data/benchmarks/synth-match/val"))
    parser.add_argument("--check-count", type=int, default=6)
    args = parser.parse_args()

    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from project_structure_codes import refresh_model_card, transform_differences

    from amr.runtime.bundle import load_manifest, sha256_of, write_manifest
    from amr.runtime.runtime import Runtime

    manifest = load_manifest(args.bundle)
    if "folded_attention" in manifest.provenance:
        raise SystemExit(f"{args.bundle}: already folded")
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; remove it first")
    models = {spec.file: onnx.load(str(args.bundle / spec.file)) for spec in manifest.steps}
    counts = {file: fold_self_attention(model) for file, model in models.items()}
    if not all(counts.values()):
        raise SystemExit(f"no foldable self-attention layer in {[f for f, c in counts.items() if not c]}")
    shutil.copytree(args.bundle, args.out)
    for file, model in models.items():
        onnx.checker.check_model(model)
        onnx.save(model, str(args.out / file))
    provenance = {**manifest.provenance, "folded_attention": {"from": str(args.bundle), "layers": counts}}
    files = {**manifest.files, **{file: sha256_of(args.out / file) for file in models}}
    folded_manifest = dataclasses.replace(manifest, version=f"{manifest.version}+fold", files=files,
                                          provenance=provenance)
    write_manifest(args.out, folded_manifest)

    original, folded = Runtime.load(args.bundle), Runtime.load(args.out)
    before, after = (head_outputs(r, args.check_pairs, args.check_count) for r in (original, folded))
    # compared as sets: two correspondences of equal score may come in either order
    ordered = [[np.stack(run[:2]).T[np.lexsort(run[1::-1])], run[2][np.lexsort(run[1::-1])]] for run in before + after]
    before, after = ordered[: len(before)], ordered[len(before) :]
    same_matches = all(np.array_equal(a[0], b[0]) for a, b in zip(before, after, strict=True))
    score_difference = max(float(np.abs(a[1] - b[1]).max()) if same_matches else math.inf
                           for a, b in zip(before, after, strict=True))
    differences = transform_differences(original, folded, args.check_pairs, args.check_count)
    check = (f"{len(before)} head runs on {args.check_count} pairs of {args.check_pairs}: "
             f"{'the same' if same_matches else 'different'} correspondences, scores within {score_difference:.2g}; "
             f"transforms differ by at most {max(d[0] for d in differences):.2g} deg and "
             f"{max(d[1] for d in differences):.2g} data units")
    provenance["folded_attention"]["check"] = check
    write_manifest(args.out, dataclasses.replace(folded_manifest, provenance=provenance))
    refresh_model_card(args.out)
    load_manifest(args.out)
    print(f"{counts} self-attention layers folded -> {args.out}: {check}")
    if not same_matches or score_difference > 1e-5:
        raise SystemExit("the folded heads differ beyond float32 rounding: check the rewrite")


if __name__ == "__main__":
    main()
