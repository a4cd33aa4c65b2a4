"""A bundle whose backbone computes KPConv's kernel influences through one matrix product a stage:
the backbone about 0.7x the time, its outputs equal to float32 rounding (not bit for bit).

    .venv/bin/python bench/gram_kpconv_distances.py --bundle models/indoor --out DIR \\
        [--check-pairs data/benchmarks/synth-match/test] [--tolerance 1e-5]

The input is a backbone that `bench/split_kpconv_distances.py` rewrote (all shipped bundles): each
KPConv block computes sqrt((x - kx)^2 + (y - ky)^2 + (z - kz)^2) of its (N, H, 3) neighbour offsets
against its (P, 3) kernel points, one coordinate at a time, then divides by the kernel extent
sigma. That is 11 elementwise passes over (N, H, P) tensors, and on this machine such passes are
the backbone's cost: they stream 8 MB a pass through memory at stage 0 of a 3DMatch-size cloud.

Here the squared distance comes from the identity |o - k|^2 = |o|^2 - 2 o.k + |k|^2 as one
product of the augmented offsets [o, |o|^2, 1] (N, H, 5) with the constant
[-2 k, 1, |k|^2]^T / sigma^2 (5, P). A Clip at 0 takes away the negative rounding of a cancelling
sum, and a Sqrt gives d / sigma: 3 passes where there were 11. The offsets' squared norms and
the augmented offsets are made once per neighbour table, and equal products are made one
(onnxoptimizer's duplicate initializers, then onnxruntime's common-subexpression elimination), so
each stage computes its influences once.

It is not bit for bit: where a neighbour sits almost on a kernel point the sum cancels, and d /
sigma there is off by up to about sqrt(float32 eps) |o| / sigma (an influence near 1 off by about
1e-3); elsewhere by float32 rounding. So the tool checks that the backbone's outputs on the clouds
of --check-pairs are within --tolerance of the original's (largest difference relative to the
largest value of each output), else it writes nothing; the registrations' equivalence is measured
separately (docs/RESULTS.md, "Issue 22 ... session 17").

Only backbone.onnx changes; the manifest gets its new sha256, a `+gram` version suffix and a
provenance note, and the bundle is sealed again. Needs the `onnx` and `onnxoptimizer` packages
(the train extra), not the runtime.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parent))
from split_kpconv_distances import (  # noqa: E402
    outputs_before_and_after,
    rebuild_nodes,
    rewrite_arguments,
    share_identical_initializers,
    write_backbone_bundle,
)


def _is_scalar(value: np.ndarray | None, expected: float) -> bool:
    return value is not None and value.size == 1 and float(value.reshape(())) == expected


def gram_kernel_distances(model: onnx.ModelProto) -> int:
    """Rewrites in place every split distance block Sqrt(Add(Add(d0^2, d1^2), d2^2)) with
    d_c = Sub(Split(offsets)[c], kernel column c), together with the Div by sigma that reads it,
    into Sqrt(Clip(MatMul([o, |o|^2, 1], W), 0, 1)), the Clip after 1 - d / sigma folded into it;
    returns how many blocks."""
    graph = model.graph
    original = list(graph.node)
    positions = {id(node): i for i, node in enumerate(original)}
    producers = {output: node for node in original for output in node.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in original:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    initializers = {init.name: init for init in graph.initializer}
    constants = {node.output[0]: node for node in original if node.op_type == "Constant"}

    def constant_value(name: str) -> np.ndarray | None:
        if name in initializers:
            return numpy_helper.to_array(initializers[name])
        if name in constants:
            return numpy_helper.to_array(helper.get_attribute_value(constants[name].attribute[0]))
        return None

    def squared_difference(name: str) -> tuple[onnx.NodeProto, onnx.NodeProto] | None:
        """(Mul, Sub) if `name` is Mul(d, d) with d = Sub(a coordinate, a constant column)."""
        mul = producers.get(name)
        if mul is None or mul.op_type != "Mul" or mul.input[0] != mul.input[1]:
            return None
        sub = producers.get(mul.input[0])
        if sub is None or sub.op_type != "Sub" or constant_value(sub.input[1]) is None:
            return None
        return mul, sub

    one = "gram/one"
    graph.initializer.extend([numpy_helper.from_array(np.ones((1, 1, 1), np.float32), one),
                              numpy_helper.from_array(np.zeros((), np.float32), "gram/zero"),
                              numpy_helper.from_array(np.ones((), np.float32), "gram/one_scalar")])
    renamed: dict[str, str] = {}  # outputs of removed Clips -> the tensor that now stands for them
    augmented: dict[str, str] = {}  # offsets (N, H, 3) -> [o, |o|^2, 1] (N, H, 5)
    new_nodes: dict[int, list[onnx.NodeProto]] = {}  # insert before the node at this index
    removed: set[int] = set()  # positions in `original`
    count = 0
    for position, sqrt in enumerate(original):
        if sqrt.op_type != "Sqrt":
            continue
        xyz = producers.get(sqrt.input[0])
        xy = producers.get(xyz.input[0]) if xyz is not None and xyz.op_type == "Add" else None
        if xy is None or xy.op_type != "Add":
            continue
        terms = [squared_difference(name) for name in (*xy.input, xyz.input[1])]
        if any(term is None for term in terms):
            continue
        split = producers.get(terms[0][1].input[0])
        if split is None or split.op_type != "Split" or [term[1].input[0] for term in terms] != list(split.output):
            continue
        users = consumers.get(sqrt.output[0], [])
        sigma = constant_value(users[0].input[1]) if len(users) == 1 and users[0].op_type == "Div" else None
        if sigma is None or sigma.size != 1:
            continue
        div = users[0]
        # influence = max(0, 1 - d / sigma): with the squared distance clipped to [0, 1] before the
        # root, 1 - d / sigma is already >= 0 (and exactly 0 where it was clipped), so the Clip
        # after it goes, one pass fewer, the same numbers
        one_minus = next(iter(consumers.get(div.output[0], [])), None)
        last_clip = next(iter(consumers.get(one_minus.output[0], [])), None) if one_minus is not None else None
        fold_clip = (len(consumers.get(div.output[0], [])) == 1 and one_minus.op_type == "Sub"
                     and one_minus.input[1] == div.output[0] and _is_scalar(constant_value(one_minus.input[0]), 1.0)
                     and len(consumers.get(one_minus.output[0], [])) == 1 and last_clip.op_type == "Clip"
                     and len(last_clip.input) >= 2 and _is_scalar(constant_value(last_clip.input[1]), 0.0)
                     and (len(last_clip.input) < 3 or not last_clip.input[2]))
        kernel = np.stack([constant_value(term[1].input[1]).reshape(-1) for term in terms], axis=1)  # (P, 3)
        sigma2 = float(sigma.reshape(())) ** 2
        weights = np.concatenate([-2.0 * kernel.T, np.ones((1, len(kernel))), (kernel ** 2).sum(axis=1)[None]])
        prefix = sqrt.name or sqrt.output[0]
        weights_name = f"{prefix}/gram_weights"
        graph.initializer.append(numpy_helper.from_array((weights / sigma2).astype(np.float32), weights_name))
        before = new_nodes.setdefault(position, [])
        offsets = split.input[0]
        if offsets not in augmented:
            norm, shape, ones = f"{offsets}/squared_norm", f"{offsets}/norm_shape", f"{offsets}/ones"
            augmented[offsets] = f"{offsets}/augmented"
            before += [helper.make_node("ReduceSumSquare", [offsets], [norm], axes=[-1], keepdims=1, name=norm),
                       helper.make_node("Shape", [norm], [shape], name=shape),
                       helper.make_node("Expand", [one, shape], [ones], name=ones),
                       helper.make_node("Concat", [offsets, norm, ones], [augmented[offsets]], axis=-1,
                                        name=augmented[offsets])]
        before += [helper.make_node("MatMul", [augmented[offsets], weights_name], [f"{prefix}/gram"],
                                    name=f"{prefix}/gram"),
                   helper.make_node("Clip", [f"{prefix}/gram", "gram/zero", *(["gram/one_scalar"] if fold_clip else [])],
                                    [f"{prefix}/gram_clipped"], name=f"{prefix}/gram_clipped"),
                   helper.make_node("Sqrt", [f"{prefix}/gram_clipped"], [div.output[0]], name=f"{prefix}/scaled")]
        removed.update(positions[id(node)] for node in (sqrt, div, xy, xyz, *(n for term in terms for n in term)))
        if fold_clip:
            renamed[last_clip.output[0]] = one_minus.output[0]
            removed.add(positions[id(last_clip)])
        count += 1
    if any(output.name in renamed for output in graph.output):
        raise ValueError("a removed Clip's output is a graph output")
    for node in original:
        for slot, name in enumerate(node.input):
            if name in renamed:
                node.input[slot] = renamed[name]
    rebuild_nodes(graph, original, new_nodes, removed)
    return count


def main() -> None:
    parser = rewrite_arguments(__doc__)
    parser.add_argument("--tolerance", type=float, default=1e-5,
                        help="largest difference of each backbone output, relative to its largest value")
    args = parser.parse_args()

    from amr.runtime.bundle import load_manifest

    manifest = load_manifest(args.bundle)
    model = onnx.load(str(args.bundle / manifest.backbone.file))
    count = gram_kernel_distances(model)
    if not count:
        raise SystemExit(f"{args.bundle}: no split kernel distances to rewrite (run bench/split_kpconv_distances.py"
                         " first)")
    shared = share_identical_initializers(model)
    clouds, original, rewritten = outputs_before_and_after(args, manifest, model)
    relative = max(float(np.abs(a.astype(np.float64) - b).max() / np.abs(a).max())
                   for a, b in zip(original, rewritten, strict=True))
    if not relative <= args.tolerance:
        raise SystemExit(f"the rewritten backbone is off by {relative:.3g} relative, above {args.tolerance:g};"
                         " nothing written")
    check = (f"backbone outputs within {relative:.2g} of the original's (relative to each output's largest value)"
             f" on {len(clouds)} clouds of {args.check_pairs}")
    record = {"from": str(args.bundle), "original_backbone_sha256": manifest.files[manifest.backbone.file],
              "rewritten": count, "shared_initializers": shared, "relative_difference": relative, "check": check}
    write_backbone_bundle(args.bundle, args.out, model, "+gram", {"gram_kpconv_distances": record})
    print(f"{count} KPConv distance blocks rewritten ({shared} equal constants made one); {check}; -> {args.out}")


if __name__ == "__main__":
    main()
