"""`StepNetworks` over a bundle's ONNX graphs, with onnxruntime: no torch anywhere.

One InferenceSession per graph, each with `threads` intra-op threads (the chain runs them one
after another, so inter-op parallelism buys nothing) and no memory arena (see SessionSettings).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from amr.geometry import PreparedCloud

from .bundle import BundleError, Manifest
from .chain import EncodedCloud, PatchMatches, cloud_structure_codes, precompute_structure_codes


@dataclass(frozen=True)
class SessionSettings:
    """onnxruntime session options the runtime sets (bench/latency.py --session compares them).

    graph_optimization: "disable", "basic", "extended" or "all"; execution_mode: "sequential"
    or "parallel" (inter-op threads run independent nodes at once); cpu_mem_arena: keep freed
    buffers for the next run; mem_pattern: plan one allocation per run from the shapes seen;
    allow_spinning: let idle intra-op threads spin for the next op instead of sleeping.
    """

    graph_optimization: str = "all"
    execution_mode: str = "sequential"
    inter_op_threads: int = 1
    # Without the arena each run frees its temporaries: with it every session keeps its own
    # high-water mark (60-75 MB per head graph at 1000 superpoints, 7 graphs), which took a
    # 100k-point pair from 885 MB to 1.2 GB peak; the time per pair was the same (bench/memory.py,
    # bench/latency.py).
    cpu_mem_arena: bool = False
    mem_pattern: bool = True
    disabled_optimizers: tuple[str, ...] = ()
    # onnxruntime's intra-op threads spin after each run by default; between runs the chain's
    # numpy stages (and, with two threads, the other cloud's codes) need that core: without the
    # spinning a two-thread registration took 0.93x the time, median (docs/RESULTS.md, "Issue
    # 22: speed, session 15"). One thread has no pool to spin.
    allow_spinning: bool = False


GRAPH_OPTIMIZATION_LEVELS = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}
EXECUTION_MODES = {"sequential": ort.ExecutionMode.ORT_SEQUENTIAL, "parallel": ort.ExecutionMode.ORT_PARALLEL}


def session_options(threads: int, settings: SessionSettings = SessionSettings()) -> ort.SessionOptions:
    """The onnxruntime options of every session: `threads` intra-op threads and `settings`."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = max(int(threads), 1)
    options.inter_op_num_threads = max(int(settings.inter_op_threads), 1)
    options.execution_mode = EXECUTION_MODES[settings.execution_mode]
    options.graph_optimization_level = GRAPH_OPTIMIZATION_LEVELS[settings.graph_optimization]
    options.enable_cpu_mem_arena = settings.cpu_mem_arena
    options.enable_mem_pattern = settings.mem_pattern
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if settings.allow_spinning else "0")
    return options


def make_session(path: Path, threads: int, settings: SessionSettings = SessionSettings()) -> ort.InferenceSession:
    options = session_options(threads, settings)
    try:
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"],
                                    disabled_optimizers=list(settings.disabled_optimizers) or None)
    except Exception as exc:  # onnxruntime raises its own exception types for a bad graph
        raise BundleError(f"onnxruntime cannot load {path.name}: {exc}") from exc


def backbone_feed(prepared: PreparedCloud, input_names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The backbone graph's inputs for one cloud, by name (see export/onnx_export.py)."""
    pyramid = prepared.pyramid
    arrays = {"feats": np.ones((len(pyramid.points[0]), 1), dtype=np.float32)}
    for kind, stages in (("points", pyramid.points), ("neighbors", pyramid.neighbors),
                         ("subsampling", pyramid.subsampling), ("upsampling", pyramid.upsampling)):
        dtype = np.float32 if kind == "points" else np.int64
        for i, array in enumerate(stages):
            arrays[f"{kind}_{i}"] = np.ascontiguousarray(array, dtype=dtype)
    return {name: arrays[name] for name in input_names}


def cloud_feed(side: str, cloud: EncodedCloud, codes: np.ndarray) -> dict[str, np.ndarray]:
    """The head graph's inputs for one cloud, prefixed `src_` or `tgt_`; codes (M, M, c) from
    `cloud_structure_codes`."""
    patches = cloud.patches
    return {
        f"{side}_codes": codes,
        f"{side}_feats_c": np.ascontiguousarray(cloud.feats_c, dtype=np.float32),
        f"{side}_points_f": np.ascontiguousarray(cloud.points_f, dtype=np.float32),
        f"{side}_feats_f": np.ascontiguousarray(cloud.feats_f, dtype=np.float32),
        f"{side}_node_knn_indices": np.ascontiguousarray(patches.node_knn_indices, dtype=np.int64),
        f"{side}_node_knn_masks": np.ascontiguousarray(patches.node_knn_masks, dtype=bool),
        f"{side}_node_masks": np.ascontiguousarray(patches.node_masks, dtype=bool),
    }


class OnnxStepNetworks:
    """The bundle's backbone and heads (step model 0 = the base head) as onnxruntime sessions."""

    def __init__(self, directory: Path, manifest: Manifest, threads: int = 1, codes_chunk_rows: int = 64,
                 settings: SessionSettings = SessionSettings()) -> None:
        directory = Path(directory)
        self.manifest = manifest
        self.backbone = make_session(directory / manifest.backbone.file, threads, settings)
        self.backbone_inputs = manifest.backbone.inputs
        self.codes_chunk_rows = max(int(codes_chunk_rows), 1)
        self.threads = max(int(threads), 1)  # also the threads for the two clouds' codes
        self.heads = {spec.step_model: make_session(directory / spec.file, threads, settings)
                      for spec in manifest.steps}
        if sorted(self.heads) != list(range(len(manifest.steps))):
            raise BundleError(f"the bundle's step graphs are {sorted(self.heads)}, not 0..{len(manifest.steps) - 1}")

    @property
    def num_step_models(self) -> int:
        return len(self.heads) - 1

    def encode(self, prepared: PreparedCloud) -> tuple[np.ndarray, np.ndarray]:
        feats_c, feats_f = self.backbone.run(["feats_c", "feats_f"], backbone_feed(prepared, self.backbone_inputs))
        return feats_c, feats_f

    def structure_codes(self, cloud: EncodedCloud) -> np.ndarray:
        """(M, M, c) float32 structure-embedding codes of one cloud, in numpy, computed once and
        kept in its cache (`cloud_structure_codes`), `codes_chunk_rows` rows at a time."""
        return cloud_structure_codes(cloud, self.manifest.structure, self.codes_chunk_rows)

    def match(
        self,
        step_model: int,
        src: EncodedCloud,
        tgt: EncodedCloud,
        src_anchor_mask: np.ndarray | None,
        tgt_anchor_mask: np.ndarray | None,
    ) -> PatchMatches:
        # plain numpy feeds: binding each cloud's inputs once as OrtValues (IO binding) measured
        # 0.99x the time of the head runs with the caches flushed between variants
        # (bench/session_options.py), so it is not worth the extra state
        precompute_structure_codes((src, tgt), self.manifest.structure, self.codes_chunk_rows, self.threads)
        feed = {**cloud_feed("src", src, self.structure_codes(src)),
                **cloud_feed("tgt", tgt, self.structure_codes(tgt))}
        if step_model > 0:
            feed["src_anchor_mask"] = np.asarray(src_anchor_mask, dtype=bool)
            feed["tgt_anchor_mask"] = np.asarray(tgt_anchor_mask, dtype=bool)
        outputs = self.heads[step_model].run(None, feed)
        (src_corr, tgt_corr, corr_scores, score_matrices, src_points, tgt_points, src_masks,
         tgt_masks) = outputs
        return PatchMatches(src_corr, tgt_corr, corr_scores, score_matrices, src_points.astype(np.float64),
                            tgt_points.astype(np.float64), src_masks, tgt_masks)
