"""Where a registration's time goes: a per-stage profile of the runtime, and onnxruntime's own
profile of the graphs, for bench/latency.py.

The stages are timed by wrapping the functions that implement them (module attributes and the
sessions' `run`), with exclusive times: a stage called inside another (grid sampling inside the
scale choice, say) is counted once, in the inner stage. Nothing in service/ is changed; the
wrappers are removed when the profile ends. onnxruntime's profiler (SessionOptions
.enable_profiling) then splits each graph's kernel time by the part of the network its nodes
belong to (their exported names), which is where Sinkhorn shows: it is inside the head graphs.
"""

from __future__ import annotations

import collections
import contextlib
import json
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import onnxruntime as ort

# (stage, module, attribute): the functions whose time makes each stage. A name imported into
# several modules is wrapped in each (a call goes through the importing module's global).
WRAPPED_FUNCTIONS = (
    ("validate", "amr.runtime.runtime", "validate_points"),
    ("scale choice", "amr.runtime.runtime", "choose_voxel"),
    ("voxel grid", "amr.geometry.preprocess", "grid_subsample"),
    ("voxel grid", "amr.geometry.pyramid", "grid_subsample"),
    ("neighbours (KD-trees, radius search)", "amr.geometry.pyramid", "cKDTree"),
    ("neighbours (KD-trees, radius search)", "amr.geometry.pyramid", "radius_neighbors"),
    ("patches", "amr.geometry.preprocess", "point_to_node_partition"),
    ("KD-tree of the fine points", "amr.runtime.chain", "cKDTree"),
    ("structure codes", "amr.runtime.chain", "structure_codes"),
    ("anchors", "amr.runtime.chain", "compute_anchors"),
    ("LGR", "amr.runtime.chain", "extract_patch_correspondences"),
    ("LGR", "amr.runtime.chain", "local_to_global_registration"),
    ("overlap estimate", "amr.runtime.chain", "matched_point_mask"),
    ("verification", "amr.runtime.hypotheses", "verification_features"),
    ("verification", "amr.runtime.runtime", "prepare_cloud_checks"),  # made as each cloud is encoded
    ("refinement (ICP/VGICP)", "amr.runtime.runtime", "refine_transform"),
)

# the parts of a graph, by the prefix of its exported node names (export/onnx_export.py)
GRAPH_PARTS = (
    ("/transformer/", "transformer"),
    ("/optimal_transport/", "Sinkhorn"),
    ("/coarse_matching/", "superpoint matching"),
    ("/backbone/encoders.0", "KPConv stage 0"),
    ("/backbone/encoders.1", "KPConv stage 1"),
    ("/backbone/encoders.2", "KPConv stage 2"),
    ("/backbone/decoders", "decoder"),
)


class StageTimer:
    """Exclusive wall time per stage, per thread (a stage's children are subtracted from it)."""

    def __init__(self) -> None:
        self.totals: collections.Counter[str] = collections.Counter()
        self.calls: collections.Counter[str] = collections.Counter()
        self._local = threading.local()
        self._lock = threading.Lock()

    def wrap(self, stage: str, function: Callable) -> Callable:
        def timed(*args, **kwargs):
            stack = self._local.__dict__.setdefault("stack", [])
            stack.append(0.0)
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                children = stack.pop()
                if stack:
                    stack[-1] += elapsed
                with self._lock:
                    self.totals[stage] += elapsed - children
                    self.calls[stage] += 1

        timed.__wrapped__ = function
        return timed


@contextlib.contextmanager
def profiled(runtime, timer: StageTimer) -> Iterator[None]:
    """Wraps the stage functions and the runtime's sessions for the duration of the block."""
    import importlib

    undo = []
    for stage, module_name, attribute in WRAPPED_FUNCTIONS:
        module = importlib.import_module(module_name)
        original = getattr(module, attribute)  # AttributeError: the runtime moved; update the list
        setattr(module, attribute, timer.wrap(stage, original))
        undo.append((module, attribute, original))
    networks = runtime.networks
    sessions = [("backbone graph", networks.backbone)]
    sessions += [(f"head graph {k}" + (" (base)" if k == 0 else ""), session) for k, session in networks.heads.items()]
    for stage, session in sessions:  # instance attributes shadow the methods
        session.run = timer.wrap(stage, session.run)
        session.run_with_iobinding = timer.wrap(stage, session.run_with_iobinding)
    try:
        yield
    finally:
        for module, attribute, original in undo:
            setattr(module, attribute, original)
        for _, session in sessions:
            del session.run, session.run_with_iobinding


def profiling_session_factory(prefix: Path) -> Callable:
    """A drop-in for onnx_networks.make_session that also turns onnxruntime's profiler on."""
    from amr.runtime import onnx_networks

    def make(path: Path, threads: int, settings: onnx_networks.SessionSettings | None = None) -> ort.InferenceSession:
        settings = settings or onnx_networks.SessionSettings()
        options = onnx_networks.session_options(threads, settings)
        options.enable_profiling = True
        options.profile_file_prefix = str(prefix / Path(path).stem)
        return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"],
                                    disabled_optimizers=list(settings.disabled_optimizers) or None)

    return make


def graph_part(node_name: str) -> str:
    for prefix, part in GRAPH_PARTS:
        if node_name.startswith(prefix):
            return part
    return "patches, fine matching, rest"


def summarise_ort_profile(path: Path) -> tuple[int, float, dict[str, float], dict[str, float]]:
    """(runs, kernel ms in all, ms per graph part, ms per op type) of one onnxruntime profile."""
    events = json.loads(Path(path).read_text())
    parts: collections.Counter[str] = collections.Counter()
    ops: collections.Counter[str] = collections.Counter()
    runs = 0
    for event in events:
        if event.get("cat") == "Session" and event.get("name") == "model_run":
            runs += 1
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            node = event["name"][: -len("_kernel_time")]
            parts[graph_part(node)] += event["dur"] / 1000
            ops[event["args"]["op_name"]] += event["dur"] / 1000
    return runs, sum(parts.values()), dict(parts), dict(ops)


def print_stage_table(timer: StageTimer, total_s: float, pairs: int,
                      graph_split: dict[str, dict[str, float]] | None = None) -> None:
    """One row per stage: seconds per pair and share of the registrations' wall time. With
    graph_split (stage -> {part: share of its kernel time}), a graph's row is followed by its
    parts, its wall time divided by onnxruntime's kernel-time shares."""
    rows = sorted(timer.totals.items(), key=lambda item: -item[1])
    other = total_s - sum(timer.totals.values())
    print(f"{'stage':<44} {'ms / pair':>10} {'share':>7} {'calls':>6}")
    for stage, seconds in rows:
        print(f"{stage:<44} {1000 * seconds / pairs:>10.1f} {seconds / total_s:>7.1%} {timer.calls[stage]:>6}")
        for part, share in sorted((graph_split or {}).get(stage, {}).items(), key=lambda item: -item[1]):
            print(f"{'  of which ' + part:<44} {1000 * seconds * share / pairs:>10.1f} "
                  f"{seconds * share / total_s:>7.1%} {'':>6}")
    print(f"{'other (Python, feeds, bookkeeping)':<44} {1000 * other / pairs:>10.1f} {other / total_s:>7.1%}")
    print(f"{'total':<44} {1000 * total_s / pairs:>10.1f} {1:>7.0%}")


def print_ort_tables(profiles: dict[str, Path], top_ops: int = 6) -> dict[str, dict[str, float]]:
    """Per graph: kernel ms per run and the share of each part and of the top op types; returns
    {graph file stem: {part: share}}."""
    shares = {}
    for name, path in profiles.items():
        runs, kernel_ms, parts, ops = summarise_ort_profile(path)
        if not runs:
            continue
        print(f"{name}: {runs} runs, kernel {kernel_ms / runs:.1f} ms per run")
        for part, ms in sorted(parts.items(), key=lambda item: -item[1]):
            print(f"  {part:<40} {ms / runs:>9.1f} ms {ms / kernel_ms:>7.1%}")
        top = sorted(ops.items(), key=lambda item: -item[1])[:top_ops]
        print("  top ops: " + ", ".join(f"{op} {ms / kernel_ms:.0%}" for op, ms in top))
        shares[name] = {part: ms / kernel_ms for part, ms in parts.items()}
    return shares
