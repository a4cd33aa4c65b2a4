"""A scan folder as one map: candidate edges, their registrations, and a robust pose graph.

Conventions: scan 0 is the world frame; a pose is `world_from_scan` (4, 4), mapping a scan's
points into the world; an edge (source, target) holds `T_target_source`, as every registration
of the project does. The optimiser is open3d's `global_optimization` (Levenberg-Marquardt with
a line process, Choi et al. 2015): loop-closure edges are "uncertain", and the line process
drops the ones that disagree with the rest of the graph.

Stages, each a function here: `candidate_edges` (which pairs to register), `optimise_pose_graph`
(its initial poses from a spanning tree of the trusted edges, consecutive pairs first; then the
optimisation and the pruning), and the trajectory writers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..geometry import invert, matrix_to_quaternion

# Defaults of the edge rule (see candidate_edges).
WINDOW = 3
LOOP_CANDIDATES = 2
ALL_PAIRS_UP_TO = 12


@dataclass(frozen=True)
class Edge:
    """A registered pair: `transform` maps source-scan points into the target scan's frame.

    kind: why the pair was registered ("consecutive", "window", "loop" or "all");
    confidence / registered: the runtime's calibrated verdict (None without a calibration).
    """

    source: int
    target: int
    transform: np.ndarray
    confidence: float | None
    registered: bool | None
    kind: str

    @property
    def trusted(self) -> bool:
        """Usable in the graph: registered, or without a verdict at all (an uncalibrated bundle)."""
        return self.registered is not False


@dataclass
class PoseGraphResult:
    """poses: world_from_scan of each scan, None for a scan no kept edge connects to scan 0;
    kept: per edge, whether it is in the optimised graph (False: untrusted, or pruned by the
    line process); pruned: the indices of the trusted edges the optimiser rejected."""

    poses: list[np.ndarray | None]
    kept: list[bool]
    pruned: list[int] = field(default_factory=list)

    @property
    def unconnected(self) -> list[int]:
        return [i for i, pose in enumerate(self.poses) if pose is None]


def candidate_edges(num_scans: int, window: int = WINDOW, descriptors: np.ndarray | None = None,
                    loop_candidates: int = LOOP_CANDIDATES,
                    all_pairs_up_to: int = ALL_PAIRS_UP_TO) -> list[tuple[int, int, str]]:
    """The pairs (source, target, kind) to register, each once, source < target.

    - a folder of at most `all_pairs_up_to` scans: every pair;
    - else every scan with the next `window` scans ("consecutive" for the next one, "window"
      for the others);
    - plus, given `descriptors` (S, D), one per scan, for each scan the `loop_candidates` most
      similar scans (cosine) outside its window ("loop").
    """
    if num_scans <= all_pairs_up_to:
        return [(i, j, "consecutive" if j == i + 1 else "all") for i in range(num_scans)
                for j in range(i + 1, num_scans)]
    pairs: dict[tuple[int, int], str] = {}
    for i in range(num_scans):
        for j in range(i + 1, min(i + window, num_scans - 1) + 1):
            pairs[(i, j)] = "consecutive" if j == i + 1 else "window"
    if descriptors is not None and loop_candidates > 0:
        unit = np.asarray(descriptors, dtype=np.float64)
        unit = unit / np.maximum(np.linalg.norm(unit, axis=1, keepdims=True), 1e-12)
        similarity = unit @ unit.T
        for i in range(num_scans):
            order = [j for j in np.argsort(-similarity[i]) if abs(int(j) - i) > window]
            for j in order[:loop_candidates]:
                pairs.setdefault((min(i, int(j)), max(i, int(j))), "loop")
    return [(i, j, kind) for (i, j), kind in sorted(pairs.items())]


def scan_descriptor(feats_c: np.ndarray) -> np.ndarray:
    """A global descriptor of one encoded scan from its superpoint features (N, C): the mean and
    the max over superpoints, (2C,), unit length. Scans of the same place score high."""
    feats = np.asarray(feats_c, dtype=np.float64)
    descriptor = np.concatenate([feats.mean(axis=0), feats.max(axis=0)])
    return descriptor / max(float(np.linalg.norm(descriptor)), 1e-12)


# The spanning tree takes consecutive pairs first (a sequence's neighbours overlap most and are
# the likeliest right), then the others by confidence; its edges are certain for the line process,
# so a wrong one there cannot be pruned. Measured on a synthetic 31-scan walk (docs/RESULTS.md,
# "Issue 20"): preferring window edges over loops as well put a confident wrong window edge in the
# tree (ATE 0.60 m); ranking them by confidence gave 0.045 m.
TREE_PREFERENCE = {"consecutive": 1}


def _edge_score(edge: Edge) -> tuple[int, float]:
    return TREE_PREFERENCE.get(edge.kind, 0), edge.confidence if edge.confidence is not None else 0.0


def _spanning_tree(num_scans: int, edges: Sequence[Edge],
                   usable: Sequence[bool]) -> tuple[list[np.ndarray | None], set[int]]:
    """world_from_scan from a spanning tree over the usable edges, grown from scan 0 (Prim's
    order: the best edge out of the tree first, by TREE_PREFERENCE and then confidence), and the
    tree's edge indices; scans off the tree get None."""
    poses: list[np.ndarray | None] = [None] * num_scans
    poses[0] = np.eye(4)
    tree: set[int] = set()
    while True:
        candidates = [i for i, edge in enumerate(edges)
                      if usable[i] and (poses[edge.source] is None) != (poses[edge.target] is None)]
        if not candidates:
            return poses, tree
        best = max(candidates, key=lambda i: _edge_score(edges[i]))
        tree.add(best)
        edge = edges[best]
        if poses[edge.source] is not None:  # world_from_target = world_from_source @ inv(T_target_source)
            poses[edge.target] = poses[edge.source] @ invert(edge.transform)
        else:
            poses[edge.source] = poses[edge.target] @ edge.transform


def chained_poses(num_scans: int, edges: Sequence[Edge]) -> list[np.ndarray | None]:
    """The consecutive transforms chained from scan 0, as `amr batch --merged` does (whatever
    their verdict): the baseline a map must beat. A missing consecutive pair (not registered, or
    failed) leaves every later scan None."""
    by_pair = {(e.source, e.target): e for e in edges if e.target == e.source + 1}
    poses: list[np.ndarray | None] = [np.eye(4)] + [None] * (num_scans - 1)
    for i in range(1, num_scans):
        edge = by_pair.get((i - 1, i))
        if edge is None or poses[i - 1] is None:
            break
        poses[i] = poses[i - 1] @ invert(edge.transform)
    return poses


def edge_information(src_points: np.ndarray, tgt_points: np.ndarray, transform: np.ndarray,
                     max_correspondence_distance: float, confidence: float | None) -> np.ndarray:
    """(6, 6) information matrix of an edge: open3d's, from the correspondences of the source
    (N, 3) and target (M, 3) points within max_correspondence_distance (their units) under
    transform, scaled by the edge's confidence (1 without one), so doubtful edges pull less."""
    import open3d as o3d

    def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))

    information = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        cloud(src_points), cloud(tgt_points), max_correspondence_distance, np.asarray(transform, dtype=np.float64))
    return np.asarray(information) * (1.0 if confidence is None else float(confidence))


def optimise_pose_graph(num_scans: int, edges: Sequence[Edge], information: Sequence[np.ndarray],
                        max_correspondence_distance: float, edge_prune_threshold: float = 0.25,
                        preference_loop_closure: float = 1.0) -> PoseGraphResult:
    """Optimises world_from_scan over the trusted edges and prunes the inconsistent ones.

    information: per edge, its (6, 6) information matrix (open3d's, from the clouds under the
        edge's transform), already weighted by the edge's confidence.
    max_correspondence_distance: in the clouds' units, the inlier distance the information
        matrices were computed at.
    The edges whose verdict says "not registered" stay out. Of the rest, a spanning tree
    anchors the graph (certain edges) and every other edge is "uncertain": the
    line process keeps it or prunes it (see TREE_PREFERENCE). A wrong edge the tree needs (the only registered link to
    a scan) is not caught; the verdict is what guards those.
    """
    import open3d as o3d

    registration = o3d.pipelines.registration
    usable = [edge.trusted for edge in edges]
    poses, tree = _spanning_tree(num_scans, edges, usable)
    graph = registration.PoseGraph()
    node_of: dict[int, int] = {}
    for scan, pose in enumerate(poses):
        if pose is not None:
            node_of[scan] = len(graph.nodes)
            graph.nodes.append(registration.PoseGraphNode(pose))
    in_graph = [i for i, edge in enumerate(edges) if usable[i] and edge.source in node_of and edge.target in node_of]
    for index in in_graph:
        edge = edges[index]
        # open3d: an edge (s, t, T) says T ~ inv(pose_t) @ pose_s, i.e. T_target_source
        graph.edges.append(registration.PoseGraphEdge(node_of[edge.source], node_of[edge.target], edge.transform,
                                                      np.asarray(information[index], dtype=np.float64),
                                                      uncertain=index not in tree))
    if len(graph.edges):
        option = registration.GlobalOptimizationOption(
            max_correspondence_distance=max_correspondence_distance, edge_prune_threshold=edge_prune_threshold,
            preference_loop_closure=preference_loop_closure, reference_node=0)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            registration.global_optimization(graph, registration.GlobalOptimizationLevenbergMarquardt(),
                                             registration.GlobalOptimizationConvergenceCriteria(), option)
    surviving = {(e.source_node_id, e.target_node_id) for e in graph.edges}
    kept = [False] * len(edges)
    for index in in_graph:
        kept[index] = (node_of[edges[index].source], node_of[edges[index].target]) in surviving
    pruned = [index for index in in_graph if not kept[index]]
    optimised: list[np.ndarray | None] = [None] * num_scans
    reached = _reachable(num_scans, edges, kept)
    for scan, node in node_of.items():
        if scan in reached:
            optimised[scan] = np.asarray(graph.nodes[node].pose).copy()
    return PoseGraphResult(optimised, kept, pruned)


def _reachable(num_scans: int, edges: Sequence[Edge], kept: Sequence[bool]) -> set[int]:
    reached, frontier = {0}, [0]
    while frontier:
        scan = frontier.pop()
        for index, edge in enumerate(edges):
            if kept[index] and scan in (edge.source, edge.target):
                other = edge.target if scan == edge.source else edge.source
                if other not in reached:
                    reached.add(other)
                    frontier.append(other)
    return reached


def trajectory_kitti(poses: Sequence[np.ndarray | None]) -> str:
    """KITTI odometry poses: per connected scan, the top 3x4 of world_from_scan, row-major
    (unconnected scans are left out: KITTI has no marker for them)."""
    return "".join(" ".join(f"{v:.9g}" for v in pose[:3].reshape(-1)) + "\n" for pose in poses if pose is not None)


def trajectory_tum(poses: Sequence[np.ndarray | None], stamps: Sequence[float] | None = None) -> str:
    """TUM RGB-D trajectory: `timestamp tx ty tz qx qy qz qw` per connected scan; the timestamp
    is the scan's index unless stamps are given."""
    lines = []
    for index, pose in enumerate(poses):
        if pose is None:
            continue
        stamp = stamps[index] if stamps is not None else float(index)
        values = [*pose[:3, 3], *matrix_to_quaternion(pose[:3, :3])]
        lines.append(f"{stamp:.6f} " + " ".join(f"{v:.9g}" for v in values) + "\n")
    return "".join(lines)
