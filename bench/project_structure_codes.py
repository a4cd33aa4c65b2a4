"""A bundle whose heads read the structure-embedding codes projected onto a small basis: the same
scores to float32 rounding, with the heads' largest products and the codes about a third the size.

    .venv/bin/python bench/project_structure_codes.py --bundle models/indoor --out /tmp/indoor-codes \\
        --fit-pairs data/synth/val_lo_extra data/benchmarks/synth-match/val data/benchmarks/synth-lomatch/val \\
        [--tolerance 1e-6] [--check-pairs data/benchmarks/synth-match/val]

Every self-attention layer of a head reads the (M, M, c) codes of its cloud, c = 2 s + 1 = 65,
only through one product: scores (M, M, H) = codes @ (E^T W_h^T q_h) with E (d, c) the
embedding's weight (export/nn/attention.py). The codes of real clouds span few directions: most
of the sinusoids' frequencies are far below 1 over the distances and angles a cloud holds, so
those columns are nearly linear in each other. With B (c, r) the r leading principal directions
of the codes of validation clouds, codes @ B @ B^T reproduces the codes up to a part the heads
read through E at a relative size the tool reports per head (1e-6 or less by default, about the
float32 rounding of the scores), and up to their mean, which adds the same score to every key of
a query and so leaves the softmax unchanged. So each head's E becomes E @ B (d, r), its codes
inputs (M, M, r), and the runtime computes codes @ B directly (amr.geometry.structure, from
tables of the projected sinusoids).

The clouds are encoded as the runtime encodes them (default options: automatic scale), each
pair's two fragments and, with --merged (default on), each fragment merged with its scene's
nearest other one (the 3DMatch-size clouds of bench/latency.py): the basis must cover the
largest distances a cloud presents. Fit on validation pairs only. The check registers
--check-pairs with both bundles and reports the largest difference in the returned transforms.

Only the step graphs, the manifest (`structure.code_basis`, format version 4, a `+codes<r>`
version suffix, a provenance note) and the model card (its measured results kept) change; the
bundle is sealed again. Needs the train extra (`onnx`, the card's renderer).
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper


def code_weight_name(model: onnx.ModelProto, code_dim: int) -> str:
    """The embedding weight E (d, code_dim): the one initializer of that width that MatMuls read
    (directly or through Identity nodes, as the exporter shares it between the two clouds)."""
    candidates = [init.name for init in model.graph.initializer
                  if len(init.dims) == 2 and init.dims[1] == code_dim]
    if len(candidates) != 1:
        raise SystemExit(f"expected one (d, {code_dim}) initializer in the head graph, found {candidates}")
    return candidates[0]


def project_head(model: onnx.ModelProto, basis: np.ndarray) -> None:
    """Rewrites a head graph in place: E -> E @ basis (c, r), codes inputs (M, M, c) -> (M, M, r)."""
    code_dim, rank = basis.shape
    name = code_weight_name(model, code_dim)
    init = next(i for i in model.graph.initializer if i.name == name)
    weight = numpy_helper.to_array(init)
    projected = (weight.astype(np.float64) @ basis.astype(np.float64)).astype(np.float32)
    init.CopyFrom(numpy_helper.from_array(projected, name))
    codes_inputs = [i for i in model.graph.input if i.name.endswith("_codes")]
    if len(codes_inputs) != 2:
        raise SystemExit(f"expected src_codes and tgt_codes inputs, found {[i.name for i in codes_inputs]}")
    for graph_input in codes_inputs:
        last = graph_input.type.tensor_type.shape.dim[-1]
        if last.dim_value != code_dim:
            raise SystemExit(f"{graph_input.name}: last dimension {last.dim_value}, expected {code_dim}")
        last.dim_value = rank
    # value_info of the rewritten tensors would carry the old width: let onnx infer them again
    del model.graph.value_info[:]


def principal_directions(mean_sum: np.ndarray, outer_sum: np.ndarray, count: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The codes' sums -> (variances descending (c,), principal directions (c, c) as columns, the
    centred covariance (c, c)), float64."""
    mean = mean_sum / count
    covariance = outer_sum / count - np.outer(mean, mean)
    variances, directions = np.linalg.eigh(covariance)
    order = np.argsort(variances)[::-1]
    return np.maximum(variances[order], 0.0), directions[:, order], covariance


def read_error(weight: np.ndarray, covariance: np.ndarray, directions: np.ndarray) -> float:
    """Relative size of what a head reads through E (d, c) of the codes' centred part outside the
    span of `directions` (c, r): sqrt(tr(E R S R E^T) / tr(E S E^T)), R = I - B B^T."""
    weight = weight.astype(np.float64)
    residual = np.eye(len(covariance)) - directions @ directions.T
    outside = weight @ residual
    return float(np.sqrt(max(np.trace(outside @ covariance @ outside.T), 0.0) / np.trace(weight @ covariance @ weight.T)))


def fit_clouds(runtime, pair_sets: list[Path], pairs_per_set: int, merged: bool):
    """The superpoints (M, 3, model units) of every fitting cloud, encoded as `register` does."""
    from latency import merged_pair, scene_fragments

    from amr.io.pairsets import load_cloud, load_pair_set
    from amr.options import RegistrationOptions

    for root in pair_sets:
        pair_set = load_pair_set(root)
        fragments = scene_fragments(pair_set) if merged and (pair_set.root / "fragments.json").is_file() else None
        for pair in pair_set.pairs[:pairs_per_set]:
            clouds = [(load_cloud(pair.source), load_cloud(pair.target))]
            if fragments is not None:
                clouds.append(merged_pair(pair_set, fragments, pair))
            for src_points, tgt_points in clouds:
                src, tgt, _ = runtime.encode_pair(src_points, tgt_points, RegistrationOptions())
                yield root, src.points_c
                yield root, tgt.points_c


def transform_differences(original, projected, pair_set_root: Path, num_pairs: int) -> list[tuple[float, float]]:
    """(rotation deg, translation data units) between the two bundles' results on each pair."""
    from amr.geometry.metrics import rotation_error_deg
    from amr.io.pairsets import load_cloud, load_pair_set

    pair_set = load_pair_set(pair_set_root)
    differences = []
    for pair in pair_set.pairs[:num_pairs]:
        src_points, tgt_points = load_cloud(pair.source), load_cloud(pair.target)
        a = original.register(src_points, tgt_points).transform
        b = projected.register(src_points, tgt_points).transform
        differences.append((rotation_error_deg(a[:3, :3], b[:3, :3]), float(np.linalg.norm(a[:3, 3] - b[:3, 3]))))
    return differences


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/indoor"))
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--fit-pairs", type=Path, nargs="+", required=True, help="validation pair sets")
    parser.add_argument("--pairs-per-set", type=int, default=12)
    parser.add_argument("--no-merged", dest="merged", action="store_false")
    parser.add_argument("--tolerance", type=float, default=1e-6, help="largest relative read error a head may have")
    parser.add_argument("--check-pairs", type=Path, default=Path("data/benchmarks/synth-match/val"))
    parser.add_argument("--check-count", type=int, default=6)
    parser.add_argument("--spectrum", action="store_true",
                        help="also print each rank's residual variance and largest read error")
    args = parser.parse_args()

    from amr.export.bundle import refresh_model_card
    from amr.geometry.structure import structure_codes
    from amr.runtime.bundle import load_manifest, sha256_of, write_manifest
    from amr.runtime.runtime import Runtime

    manifest = load_manifest(args.bundle)
    if manifest.structure.code_basis is not None:
        raise SystemExit(f"{args.bundle}: the heads already read projected codes")
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; remove it first")
    runtime = Runtime.load(args.bundle)
    code_dim = manifest.structure.code_dim
    mean_sum, outer_sum, count, clouds = np.zeros(code_dim), np.zeros((code_dim, code_dim)), 0, 0
    largest = {}
    for root, points_c in fit_clouds(runtime, args.fit_pairs, args.pairs_per_set, args.merged):
        codes = structure_codes(points_c, manifest.structure).reshape(-1, code_dim).astype(np.float64)
        mean_sum += codes.sum(0)
        outer_sum += codes.T @ codes
        count, clouds = count + len(codes), clouds + 1
        largest[str(root)] = max(largest.get(str(root), 0), len(points_c))
    variances, directions, covariance = principal_directions(mean_sum, outer_sum, count)

    models = {spec.file: onnx.load(str(args.bundle / spec.file)) for spec in manifest.steps}
    weights = {file: numpy_helper.to_array(next(i for i in model.graph.initializer
                                                if i.name == code_weight_name(model, code_dim)))
               for file, model in models.items()}
    if args.spectrum:
        print("rank  residual variance  largest read error")
        for r in range(1, code_dim + 1):
            residual = float(variances[r:].sum() / variances.sum())
            worst = max(read_error(w, covariance, directions[:, :r]) for w in weights.values())
            print(f"{r:4d}  {residual:17.2e}  {worst:18.2e}")
            if worst < 1e-9:
                break
    rank = next(r for r in range(1, code_dim + 1)
                if max(read_error(w, covariance, directions[:, :r]) for w in weights.values()) <= args.tolerance)
    basis = directions[:, :rank].astype(np.float32)
    errors = {file: read_error(w, covariance, basis.astype(np.float64)) for file, w in weights.items()}
    print(f"{clouds} clouds ({count} codes; superpoints at most {largest}); rank {rank} of {code_dim}: "
          + ", ".join(f"{file} read error {e:.1e}" for file, e in errors.items()))

    shutil.copytree(args.bundle, args.out)
    for file, model in models.items():
        project_head(model, basis)
        model = onnx.shape_inference.infer_shapes(model)
        onnx.checker.check_model(model)
        onnx.save(model, str(args.out / file))
    structure = dataclasses.replace(manifest.structure, code_basis=basis.tolist())
    provenance = dict(manifest.provenance)
    provenance["projected_structure_codes"] = {
        "from": str(args.bundle), "rank": rank, "code_dim": code_dim, "tolerance": args.tolerance,
        "read_error": {file: float(f"{e:.3g}") for file, e in errors.items()},
        "fit": {"pair_sets": [str(p) for p in args.fit_pairs], "pairs_per_set": args.pairs_per_set,
                "merged": args.merged, "clouds": clouds},
    }
    files = {**manifest.files, **{file: sha256_of(args.out / file) for file in models}}
    new_manifest = dataclasses.replace(manifest, version=f"{manifest.version}+codes{rank}", structure=structure,
                                       files=files, provenance=provenance, format_version=4)
    write_manifest(args.out, new_manifest)

    projected_runtime = Runtime.load(args.out)  # sealed and verifiable
    differences = transform_differences(runtime, projected_runtime, args.check_pairs, args.check_count)
    worst_rotation = max(d[0] for d in differences)
    worst_translation = max(d[1] for d in differences)
    provenance["projected_structure_codes"]["check"] = (
        f"{len(differences)} pairs of {args.check_pairs}: transforms differ by at most {worst_rotation:.2g} deg "
        f"and {worst_translation:.2g} data units")
    write_manifest(args.out, dataclasses.replace(new_manifest, provenance=provenance))
    refresh_model_card(args.out)
    load_manifest(args.out)
    print(f"-> {args.out}: {provenance['projected_structure_codes']['check']}")
    if worst_rotation > 0.5:
        shutil.rmtree(args.out)
        raise SystemExit("the projected heads change a registration by more than 0.5 deg: check the fit; "
                         "nothing written")


if __name__ == "__main__":
    main()
