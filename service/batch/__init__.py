"""`amr batch`: a folder of scans registered pair by pair, or placed in one map. The stages:

    plan       the scans of a folder and the pairs to register
    executors  where tasks run: this process, a local process pool, or a dask cluster
    workers    what a task does: encode one scan into the cache, register one cached pair
    cache      the encoding cache (one portable .npz per scan)
    results    the JSON-lines results, progress, the chained trajectory and merged cloud
    run        `run_batch`: plan -> encode -> register -> results
    posegraph  edges and the robust pose graph of a map
    map        `run_map`: `amr batch --map`, every scan in one frame
"""

from .executors import DaskExecutor, Executor, ProcessExecutor, SerialExecutor
from .map import MapSummary, run_map
from .plan import PAIR_MODES, PlannedPair, discover_scans, plan_pairs
from .results import chain_to_first_frame, read_results, tum_timestamp, write_trajectories
from .run import BatchSummary, run_batch
from .workers import load_worker_runtime

__all__ = [
    "PAIR_MODES", "BatchSummary", "DaskExecutor", "Executor", "MapSummary", "PlannedPair", "ProcessExecutor",
    "SerialExecutor", "chain_to_first_frame", "discover_scans", "load_worker_runtime", "plan_pairs", "read_results",
    "run_batch", "run_map", "tum_timestamp", "write_trajectories",
]
