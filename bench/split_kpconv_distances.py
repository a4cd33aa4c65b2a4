"""A bundle whose backbone computes KPConv's kernel distances one coordinate at a time, and once per
stage: the same numbers, bit for bit, with the whole backbone about 0.6x the time (0.8x for the
split, 0.64-0.74x of that for the sharing).

    .venv/bin/python bench/split_kpconv_distances.py --bundle models/indoor --out models/indoor-split \\
        [--check-pairs data/benchmarks/synth-match/test]

Each exported KPConv computes the distance of every neighbour offset (N, H, 3) to every kernel
point (P, 3) as ReduceL2(Unsqueeze(offsets, 2) - kernel_points, axis -1): a broadcast Sub whose
two inputs alternate along the last axes, which onnxruntime's CPU kernel walks in runs of 3
floats (half the backbone's time in its profiler, docs/RESULTS.md "Issue 22"). Written per
coordinate, sqrt((x - kx)^2 + (y - ky)^2 + (z - kz)^2) with each (N, H, 1) - (P,) a scalar
against a run of P, is the same float32 arithmetic in the same order (a sum of 3 squares, left
to right, as the reduction does). The rewrite is checked, not assumed: the backbone's outputs
on the clouds of --check-pairs must equal the original's exactly, else nothing is written.
(Computing it kernel-major, (P, N, H), to get runs of N H floats gains nothing: onnxruntime's
transpose optimiser moves the layout back. What is left is memory traffic: every elementwise
pass over the (N, H, P) tensors streams them through memory.)

Then identical constants are made one (onnxoptimizer's `eliminate_duplicate_initializer`): the
KPConv blocks of a stage read the same neighbours and the same kernel disposition (the export
shares it through Identity nodes), but the split gives each block its own kernel columns, so
onnxruntime computed each stage's (N, H, P) distances once per block. With one initializer, its
common-subexpression elimination computes them once per stage (the backbone 0.64-0.74x again,
the same numbers). A bundle already split gets only this step.

Only backbone.onnx changes; the manifest gets its new sha256, a `+split` and/or `+shared` version
suffix and a provenance note, and the bundle is sealed again (bundle.sha256). Needs the `onnx` and
`onnxoptimizer` packages (the train extra), not the runtime.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper


def rebuild_nodes(graph: onnx.GraphProto, original: list[onnx.NodeProto], inserted: dict[int, list[onnx.NodeProto]],
                  removed: set[int]) -> None:
    """Sets the graph's nodes to `original` with inserted[i] placed before node i and the nodes at
    the positions in `removed` left out, then drops every node and initializer nothing reads (what
    fed the rewritten blocks alone; the graph is a pure function of its inputs, so no output changes)."""
    nodes = []
    for i, node in enumerate(original):
        nodes += inserted.get(i, [])
        if i not in removed:
            nodes.append(node)
    while True:
        used = {name for node in nodes for name in node.input} | {output.name for output in graph.output}
        kept = [node for node in nodes if any(output in used for output in node.output)]
        if len(kept) == len(nodes):
            break
        nodes = kept
    del graph.node[:]
    graph.node.extend(nodes)
    for init in [init for init in graph.initializer if init.name not in used]:
        graph.initializer.remove(init)


def split_kernel_distances(model: onnx.ModelProto) -> int:
    """Rewrites every Sub(offsets (N, H, 1, 3), kernel_points (P, 3)) -> ReduceL2(axes=[-1],
    keepdims=0) of the graph in place; returns how many. offsets must come from an Unsqueeze at
    axis 2 of an (N, H, 3) tensor (as export/nn/kpconv.py writes it)."""
    graph = model.graph
    producers = {output: node for node in graph.node for output in node.output}
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    initializers = {init.name: init for init in graph.initializer}
    constants = {node.output[0]: node for node in graph.node if node.op_type == "Constant"}
    reduce_position = {node.name: i for i, node in enumerate(graph.node) if node.op_type == "ReduceL2"}

    def constant_value(name: str) -> np.ndarray | None:
        """The value of an initializer, a Constant node's output or an Identity of one (the
        exporter writes all three: equal kernel dispositions are shared through Identity)."""
        if name in producers and producers[name].op_type == "Identity":
            return constant_value(producers[name].input[0])
        if name in initializers:
            return numpy_helper.to_array(initializers[name])
        if name in constants:
            return numpy_helper.to_array(helper.get_attribute_value(constants[name].attribute[0]))
        return None

    def axes_of(node: onnx.NodeProto) -> list[int] | None:
        for attribute in node.attribute:
            if attribute.name == "axes":
                return list(helper.get_attribute_value(attribute))
        value = constant_value(node.input[1]) if len(node.input) > 1 else None
        return None if value is None else value.tolist()

    splits: dict[str, list[str]] = {}  # offsets (N, H, 3) -> its three (N, H, 1) coordinates
    new_nodes: dict[int, list[onnx.NodeProto]] = {}  # insert before the node at this index
    removed: set[int] = set()
    count = 0
    original = list(graph.node)  # one list of the nodes: protobuf makes a new wrapper per access
    for position, sub in enumerate(original):
        kernel = constant_value(sub.input[1]) if sub.op_type == "Sub" else None
        if kernel is None or not sub.input[1].endswith("kernel_points") or kernel.ndim != 2 or kernel.shape[1] != 3:
            continue
        users = consumers.get(sub.output[0], [])
        if len(users) != 1 or users[0].op_type != "ReduceL2":
            continue
        reduce = users[0]
        keepdims = next((helper.get_attribute_value(a) for a in reduce.attribute if a.name == "keepdims"), 1)
        unsqueeze = producers.get(sub.input[0])
        if axes_of(reduce) != [-1] or keepdims != 0 or unsqueeze is None or unsqueeze.op_type != "Unsqueeze" \
                or axes_of(unsqueeze) != [2]:
            continue
        offsets = unsqueeze.input[0]
        before = new_nodes.setdefault(position, [])
        if offsets not in splits:
            splits[offsets] = [f"{offsets}/coordinate_{c}" for c in range(3)]
            split_sizes = f"{offsets}/split_sizes"
            graph.initializer.append(numpy_helper.from_array(np.array([1, 1, 1], dtype=np.int64), split_sizes))
            before.append(helper.make_node("Split", [offsets, split_sizes], splits[offsets], axis=2,
                                           name=f"{offsets}/split_coordinates"))
        prefix = sub.name
        squares = []
        for c in range(3):
            column = f"{sub.input[1]}/coordinate_{c}"
            if column not in initializers:
                graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(kernel[:, c]), column))
                initializers[column] = graph.initializer[-1]
            before += [helper.make_node("Sub", [splits[offsets][c], column], [f"{prefix}/d{c}"], name=f"{prefix}/d{c}"),
                       helper.make_node("Mul", [f"{prefix}/d{c}", f"{prefix}/d{c}"], [f"{prefix}/d{c}^2"],
                                        name=f"{prefix}/d{c}^2")]
            squares.append(f"{prefix}/d{c}^2")
        before += [helper.make_node("Add", squares[:2], [f"{prefix}/xy"], name=f"{prefix}/xy"),
                   helper.make_node("Add", [f"{prefix}/xy", squares[2]], [f"{prefix}/xyz"], name=f"{prefix}/xyz"),
                   helper.make_node("Sqrt", [f"{prefix}/xyz"], [reduce.output[0]], name=f"{prefix}/distance")]
        removed.update({position, reduce_position[reduce.name]})
        count += 1
    rebuild_nodes(graph, original, new_nodes, removed)
    return count


def share_identical_initializers(model: onnx.ModelProto) -> int:
    """Makes initializers of equal dtype, shape and value one, in place; returns how many went."""
    import onnxoptimizer

    before = len(model.graph.initializer)
    model.CopyFrom(onnxoptimizer.optimize(model, ["eliminate_duplicate_initializer"]))
    return before - len(model.graph.initializer)


def backbone_outputs(graph: Path | onnx.ModelProto, clouds, manifest) -> list[np.ndarray]:
    """feats_c and feats_f of each prepared cloud, from a graph file or a model (saved to a scratch
    file, so that both run through the runtime's own session settings)."""
    import tempfile

    from amr.runtime.onnx_networks import backbone_feed, make_session

    if isinstance(graph, onnx.ModelProto):
        with tempfile.TemporaryDirectory() as scratch:
            onnx.save(graph, f"{scratch}/backbone.onnx")
            return backbone_outputs(Path(scratch) / "backbone.onnx", clouds, manifest)
    session = make_session(graph, 1)
    return [array for prepared in clouds
            for array in session.run(["feats_c", "feats_f"], backbone_feed(prepared, manifest.backbone.inputs))]


def check_clouds(manifest, pair_set_dir: Path, count: int) -> list:
    """The first `count` fragments of a pair set, prepared as the runtime prepares them at 2.5 cm."""
    from amr.geometry import prepare_cloud
    from amr.geometry.frames import ScaledFrame
    from amr.io.pairsets import load_cloud, load_pair_set

    pair_set = load_pair_set(pair_set_dir)
    paths = [path for pair in pair_set.pairs for path in (pair.source, pair.target)][:count]
    clouds = []
    for path in paths:
        points = load_cloud(path)
        frame = ScaledFrame(points.mean(axis=0), 0.025 / manifest.reference_voxel)
        clouds.append(prepare_cloud(frame.to_model(points), manifest.preprocess))
    return clouds


def write_backbone_bundle(bundle: Path, out: Path, model: onnx.ModelProto, suffix: str, provenance: dict) -> None:
    """Copies `bundle` to `out` with `model` as its backbone, the version suffixed, the provenance
    entries added, the model card rendered again (its measured results kept) and the bundle sealed
    again."""
    import dataclasses

    from amr.export.bundle import refresh_model_card
    from amr.runtime.bundle import load_manifest, sha256_of, write_manifest

    manifest = load_manifest(bundle)
    shutil.copytree(bundle, out)
    backbone_path = out / manifest.backbone.file
    onnx.save(model, str(backbone_path))
    files = {**manifest.files, manifest.backbone.file: sha256_of(backbone_path)}
    write_manifest(out, dataclasses.replace(manifest, version=f"{manifest.version}{suffix}", files=files,
                                            provenance={**manifest.provenance, **provenance}))
    refresh_model_card(out)
    load_manifest(out)  # sealed and verifiable


def rewrite_arguments(description: str) -> argparse.ArgumentParser:
    """The options every backbone rewrite takes: the bundle, the output folder and the check clouds."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--check-pairs", type=Path, default=Path("data/benchmarks/synth-match/test"))
    parser.add_argument("--check-clouds", type=int, default=6)
    return parser


def outputs_before_and_after(args: argparse.Namespace, manifest, model: onnx.ModelProto) -> tuple[list, list, list]:
    """Checks the rewritten model, refuses an --out that exists, and runs the original backbone and
    the rewritten one on the check clouds: (clouds, original outputs, rewritten outputs)."""
    onnx.checker.check_model(model)
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; remove it first")
    clouds = check_clouds(manifest, args.check_pairs, args.check_clouds)
    return (clouds, backbone_outputs(args.bundle / manifest.backbone.file, clouds, manifest),
            backbone_outputs(model, clouds, manifest))


def main() -> None:
    args = rewrite_arguments(__doc__).parse_args()

    from amr.runtime.bundle import load_manifest

    manifest = load_manifest(args.bundle)
    model = onnx.load(str(args.bundle / manifest.backbone.file))
    count = split_kernel_distances(model)
    shared = share_identical_initializers(model)
    if not count and not shared:
        raise SystemExit(f"{args.bundle}: nothing to rewrite (no broadcast kernel distances, no equal constants)")
    clouds, original, rewritten = outputs_before_and_after(args, manifest, model)
    if not all(np.array_equal(a, b) for a, b in zip(original, rewritten, strict=True)):
        difference = max(float(np.abs(a.astype(np.float64) - b).max()) for a, b in zip(original, rewritten, strict=True))
        raise SystemExit(f"the rewritten backbone differs (max |difference| {difference:.3g}); nothing written")

    record = {"from": str(args.bundle), "original_backbone_sha256": manifest.files[manifest.backbone.file],
              "check": f"backbone outputs equal bit for bit on {len(clouds)} clouds of {args.check_pairs}"}
    provenance, suffix = {}, ""
    if count:
        provenance["split_kpconv_distances"] = {**record, "rewritten": count}
        suffix += "+split"
    if shared:
        provenance["shared_initializers"] = {**record, "removed": shared}
        suffix += "+shared"
    write_backbone_bundle(args.bundle, args.out, model, suffix, provenance)
    print(f"{count} KPConv distance blocks rewritten, {shared} duplicate initializers removed; backbone outputs "
          f"equal bit for bit on {len(clouds)} clouds; -> {args.out}")


if __name__ == "__main__":
    main()
