"""Tunes the classical baselines (FPFH + RANSAC / FGR, ICP / VGICP) once, on the validation pairs.

Data (pair sets in the project's pairs.json format, metres):
- 7-Scenes redkitchen Kinect frames (4 pairs, ~270k points), voxel 0.025 m as on 3DMatch.
  Their motion is small (identity is nearly right), so each source gets a seeded random
  rotation about its origin (the camera centre) and the ground truth is composed with it.
- Stanford Bunny scans (22 pairs, object ~0.15 m); the voxel is chosen here by measurement.

Success = RRE < 15 deg and RTE < 0.3 m * (voxel / 0.025) (the 3DMatch thresholds scaled to
the data; 12 voxels). Medians are over all pairs of a set; times are per pair, one thread,
features cached (preprocessing is reported on its own).

    OMP_NUM_THREADS=1 nice .venv/bin/python bench/tune_baselines.py

writes the printed tables to bench/tune_baselines.out.txt as well.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from amr.baselines import (  # noqa: E402
    GICP_AVAILABLE,
    ClassicalConfig,
    Features,
    fgr,
    fpfh_ransac,
    gicp_refine,
    icp_refine,
    preprocess,
)
from amr.geometry.metrics import relative_rotation_error, relative_translation_error  # noqa: E402
from amr.geometry.transforms import invert, make_transform, random_rotation  # noqa: E402

DATA_ROOT = REPO_ROOT.parent / "shared" / "data" / "real"


# --------------------------------------------------------------------------- data


@dataclass
class Pair:
    pair_id: str
    src_key: str  # cache key of the source cloud (rotated clouds get their own)
    tgt_key: str
    src: np.ndarray  # (N, 3) float64, metres
    tgt: np.ndarray
    gt: np.ndarray  # (4, 4) source -> target


@dataclass
class PairSet:
    name: str
    voxel: float
    pairs: list[Pair]

    @property
    def max_rte(self) -> float:
        return 0.3 * self.voxel / 0.025


def load_pairs(
    folder: Path, rotate_seed: int | None = None, max_pairs: int | None = None
) -> list[Pair]:
    """Pairs of a pairs.json folder; with rotate_seed, each source is rotated at random (seeded per pair)."""
    spec = json.loads((folder / "pairs.json").read_text())
    clouds: dict[str, np.ndarray] = {}
    pairs = []
    for index, entry in enumerate(spec["pairs"][:max_pairs]):
        for key in (entry["source"], entry["target"]):
            if key not in clouds:
                clouds[key] = np.load(folder / key).astype(np.float64)
        src, gt, src_key = (
            clouds[entry["source"]],
            np.asarray(entry["T_target_source"], float),
            entry["source"],
        )
        if rotate_seed is not None:
            rotation = make_transform(
                random_rotation(np.random.default_rng(rotate_seed + index)), np.zeros(3)
            )
            src = src @ rotation[:3, :3].T
            gt = gt @ invert(rotation)
            src_key = f"{entry['source']}@{entry['id']}"
        pairs.append(Pair(entry["id"], src_key, entry["target"], src, clouds[entry["target"]], gt))
    return pairs


# --------------------------------------------------------------------------- running


class FeatureCache:
    """Features per (cloud, voxel, radius factor, orientation), with the seconds each took."""

    def __init__(self) -> None:
        self._store: dict[tuple, Features] = {}

    def get(self, key: str, points: np.ndarray, config: ClassicalConfig) -> Features:
        full_key = (
            key,
            config.voxel_size,
            config.feature_radius_factor,
            config.feature_max_nn,
            config.normal_orientation,
        )
        if full_key not in self._store:
            self._store[full_key] = preprocess(points, config, name=key)
        return self._store[full_key]


def errors(estimate: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    return relative_rotation_error(estimate, gt), relative_translation_error(estimate, gt)


@dataclass
class Row:
    """One configuration on one pair set: per pair (RRE deg, RTE m, seconds), global and refined."""

    label: str
    rre: np.ndarray
    rte: np.ndarray
    seconds: np.ndarray
    global_transforms: list[np.ndarray]
    success: np.ndarray
    voxel: float = 1.0

    @property
    def rate(self) -> float:
        return float(self.success.mean())


def run_global(
    pair_set: PairSet,
    config: ClassicalConfig,
    cache: FeatureCache,
    method: str = "ransac",
    refine: str | None = "icp",
    label: str = "",
) -> Row:
    rre, rte, seconds, transforms = [], [], [], []
    for pair in pair_set.pairs:
        src_f = cache.get(pair.src_key, pair.src, config)
        tgt_f = cache.get(pair.tgt_key, pair.tgt, config)
        start = time.perf_counter()
        estimate, _ = (fpfh_ransac if method == "ransac" else fgr)(src_f, tgt_f, config)
        transforms.append(estimate)
        if refine == "icp":
            estimate, _ = icp_refine(src_f, tgt_f, estimate, config)
        elif refine == "gicp":
            estimate, _ = gicp_refine(src_f, tgt_f, estimate, config)
        seconds.append(time.perf_counter() - start)
        r, t = errors(estimate, pair.gt)
        rre.append(r)
        rte.append(t)
    rre_a, rte_a = np.array(rre), np.array(rte)
    success = (rre_a < 15.0) & (rte_a < pair_set.max_rte)
    return Row(label, rre_a, rte_a, np.array(seconds), transforms, success, pair_set.voxel)


def run_refine(
    pair_set: PairSet,
    config: ClassicalConfig,
    cache: FeatureCache,
    starts: list[np.ndarray],
    refine: str | None,
) -> Row:
    """Refinement alone, from given global estimates."""
    rre, rte, seconds = [], [], []
    for pair, start_transform in zip(pair_set.pairs, starts, strict=True):
        src_f = cache.get(pair.src_key, pair.src, config)
        tgt_f = cache.get(pair.tgt_key, pair.tgt, config)
        start = time.perf_counter()
        estimate = start_transform
        if refine == "icp":
            estimate, _ = icp_refine(src_f, tgt_f, start_transform, config)
        elif refine == "gicp":
            estimate, _ = gicp_refine(src_f, tgt_f, start_transform, config)
        seconds.append(time.perf_counter() - start)
        r, t = errors(estimate, pair.gt)
        rre.append(r)
        rte.append(t)
    rre_a, rte_a = np.array(rre), np.array(rte)
    success = (rre_a < 15.0) & (rte_a < pair_set.max_rte)
    return Row(str(refine), rre_a, rte_a, np.array(seconds), starts, success, pair_set.voxel)


# --------------------------------------------------------------------------- printing


class Report:
    def __init__(self, path: Path | None) -> None:
        self.lines: list[str] = []
        self.path = path

    def __call__(self, line: str = "") -> None:
        print(line, flush=True)
        self.lines.append(line)

    def save(self) -> None:
        if self.path is not None:
            self.path.write_text("\n".join(self.lines) + "\n")


def fmt_rows(title: str, header: list[str], rows: list[list[str]], out: Report) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    out(title)
    out("| " + " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + " |")
    out("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        out("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |")
    out()


def summary_cells(rows: dict[str, Row], sets: list[PairSet]) -> list[str]:
    cells = []
    for s in sets:
        row = rows[s.name]
        cells += [
            f"{int(row.success.sum())}/{len(row.success)}",
            f"{np.median(row.rre):.2f}",
            f"{np.median(row.rte) / s.voxel:.2f}",
            f"{np.median(row.seconds):.2f}",
        ]
    return cells


def summary_header(sets: list[PairSet]) -> list[str]:
    header = []
    for s in sets:
        short = s.name.split("_")[0]
        header += [f"{short} ok", f"{short} RRE°", f"{short} RTE/vox", f"{short} s/pair"]
    return header


def score(rows: dict[str, Row]) -> tuple[float, float, float]:
    """Higher is better: mean success rate over the sets, then less total time, then lower RRE."""
    rate = float(np.mean([r.rate for r in rows.values()]))
    total_time = float(sum(r.seconds.sum() for r in rows.values()))
    rre = float(np.mean([np.median(r.rre) for r in rows.values()]))
    return (round(rate, 6), -total_time, -rre)


def robust_choice(
    results: dict[tuple, dict[str, Row]], radii: list[float], distances: list[float], first: int
) -> tuple:
    """The (radius, distance, iterations) of `results` to keep; see the rule printed with it."""

    def rate(key: tuple) -> float:
        return float(np.mean([r.rate for r in results[key].values()]))

    def mean_rate(keys: list[tuple]) -> float:
        present = [k for k in keys if k in results]
        return float(np.mean([rate(k) for k in present])) if present else 0.0

    def sort_key(key: tuple) -> tuple:
        radius, distance, iterations = key
        rows = results[key]
        return (
            round(rate(key), 6),
            round(mean_rate([(radius, d, first) for d in distances]), 6),
            round(mean_rate([(r, distance, first) for r in radii]), 6),
            -iterations,
            -round(float(np.mean([np.median(r.rte) / r.voxel for r in rows.values()])), 3),
            -float(sum(r.seconds.sum() for r in rows.values())),
        )

    return max(results, key=sort_key)


def perturb(
    gt: np.ndarray, centre: np.ndarray, angle_deg: float, shift: float, rng: np.random.Generator
) -> np.ndarray:
    """gt @ P: P turns the source by exactly angle_deg (random axis) about `centre` (3,) and shifts it by `shift`."""
    axis, direction = rng.normal(size=(2, 3))
    rotation = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(angle_deg)).as_matrix()
    direction *= shift / np.linalg.norm(direction)
    return gt @ make_transform(rotation, centre - rotation @ centre + direction)


# --------------------------------------------------------------------------- main


def parse_floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",") if v]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--kinect", type=Path, default=DATA_ROOT / "7scenes_redkitchen_kinect_frames"
    )
    parser.add_argument("--bunny", type=Path, default=DATA_ROOT / "stanford_bunny_scans")
    parser.add_argument("--kinect-voxel", type=float, default=0.025)
    parser.add_argument(
        "--bunny-voxels",
        type=parse_floats,
        default=[0.002, 0.0025, 0.003],
        help="candidate bunny voxels (m), compared with the base config",
    )
    parser.add_argument("--radius-factors", type=parse_floats, default=[5.0, 7.5, 10.0])
    parser.add_argument(
        "--max-nn-per-radius",
        type=float,
        default=4.0,
        help="feature_max_nn = this * radius_factor**2 (4 -> 100 at 5 voxels, Open3D's recipe), so a "
        "larger radius is not cut back by the neighbour cap",
    )
    parser.add_argument("--distance-factors", type=parse_floats, default=[1.0, 1.5, 2.0])
    parser.add_argument(
        "--iterations",
        type=lambda t: [int(float(v)) for v in t.split(",")],
        default=[100_000, 1_000_000],
    )
    parser.add_argument(
        "--top",
        type=int,
        default=3,
        help="how many of the best radius/distance pairs get the larger iteration budgets",
    )
    parser.add_argument("--confidence", type=float, default=0.999)
    parser.add_argument(
        "--seed", type=int, default=0, help="RANSAC seed and seed of the Kinect rotations"
    )
    parser.add_argument(
        "--max-pairs", type=int, default=None, help="first pairs of each set only (smoke test)"
    )
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "bench" / "tune_baselines.out.txt")
    args = parser.parse_args(argv)

    out = Report(args.out)
    wall_start, cpu_start = time.perf_counter(), time.process_time()
    base = ClassicalConfig(seed=args.seed, num_threads=1, ransac_confidence=args.confidence)
    out("# Tuning of the classical baselines (bench/tune_baselines.py)")
    out()
    out(
        f"command: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')} python bench/tune_baselines.py "
        + " ".join(sys.argv[1:] if argv is None else argv)
    )
    out(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared), 1 thread per run; "
        f"python {platform.python_version()}"
    )
    import open3d

    out(f"open3d {open3d.__version__}, small_gicp available: {GICP_AVAILABLE}")
    out(
        "success: RRE < 15 deg and RTE < 0.3 m * voxel / 0.025 (12 voxels); RRE/RTE medians over all pairs of a set, "
        "RTE in voxels; s/pair = median seconds of global + ICP per pair (features cached)"
    )
    out()

    kinect_pairs = load_pairs(args.kinect, rotate_seed=args.seed, max_pairs=args.max_pairs)
    bunny_pairs = load_pairs(args.bunny, max_pairs=args.max_pairs)
    cache = FeatureCache()

    def feat(radius: float) -> dict:
        return {
            "feature_radius_factor": radius,
            "feature_max_nn": int(round(args.max_nn_per_radius * radius**2)),
        }

    # 1. Bunny voxel, by measurement with the base config (thresholds fixed at the middle voxel).
    voxel_rows = []
    reference_voxel = float(np.median(args.bunny_voxels))
    best_voxel, best_voxel_score = None, None
    for voxel in args.bunny_voxels:
        pair_set = PairSet("bunny", reference_voxel, bunny_pairs)
        config = base.replace(voxel_size=voxel)
        t0 = time.perf_counter()
        counts = [len(cache.get(p.src_key, p.src, config)) for p in bunny_pairs]
        pre = (time.perf_counter() - t0) / max(len({p.src_key for p in bunny_pairs}), 1)
        row = run_global(pair_set, config, cache)
        voxel_rows.append(
            [
                f"{voxel:g}",
                f"{int(np.median(counts))}",
                f"{pre:.2f}",
                f"{int(row.success.sum())}/{len(row.success)}",
                f"{np.median(row.rre):.2f}",
                f"{np.median(row.rte) * 1000:.2f}",
                f"{np.median(row.seconds):.2f}",
            ]
        )
        candidate = score({"bunny": row})
        if best_voxel_score is None or candidate > best_voxel_score:
            best_voxel, best_voxel_score = voxel, candidate
    fmt_rows(
        f"## 1. Bunny voxel (base config: radius {base.feature_radius_factor}, distance "
        f"{base.ransac_distance_factor}, {base.ransac_max_iterations} iterations, RANSAC + ICP; "
        f"RTE threshold fixed at {0.3 * reference_voxel / 0.025 * 1000:.0f} mm)",
        ["voxel m", "points/scan", "preprocess s/scan", "ok", "RRE°", "RTE mm", "s/pair"],
        voxel_rows,
        out,
    )
    out(f"chosen bunny voxel: {best_voxel:g} m")
    out()

    sets = [
        PairSet("kinect", args.kinect_voxel, kinect_pairs),
        PairSet("bunny", best_voxel, bunny_pairs),
    ]

    # Preprocessing cost per radius.
    pre_rows = []
    for radius in args.radius_factors:
        cells = [f"{radius:g}"]
        for s in sets:
            config = base.replace(voxel_size=s.voxel, **feat(radius))
            keys = {}
            for p in s.pairs:
                keys[p.src_key] = p.src
                keys[p.tgt_key] = p.tgt
            feats = [cache.get(k, v, config) for k, v in keys.items()]
            cells += [
                f"{int(np.median([len(f) for f in feats]))}",
                f"{np.median([f.time_s for f in feats]):.2f}",
            ]
        pre_rows.append(cells)
    fmt_rows(
        f"## 2. Preprocessing (voxel sampling + normals + FPFH), per scan; feature_max_nn = "
        f"{args.max_nn_per_radius:g} * radius_factor^2",
        ["radius/vox", "kinect points", "kinect s", "bunny points", "bunny s"],
        pre_rows,
        out,
    )

    # 3. RANSAC grid: every radius x distance at the first iteration budget, the larger budgets only
    #    for the best `--top` pairs of that stage (1M iterations cost up to 10x on the hard pairs).
    grid_rows, results = [], {}

    def run_cell(radius: float, distance: float, iterations: int) -> None:
        rows = {}
        for s in sets:
            config = base.replace(
                voxel_size=s.voxel,
                ransac_distance_factor=distance,
                ransac_max_iterations=iterations,
                **feat(radius),
            )
            rows[s.name] = run_global(s, config, cache, label="")
        key = (radius, distance, iterations)
        results[key] = rows
        grid_rows.append(
            [f"{radius:g}", f"{distance:g}", f"{iterations // 1000}k"] + summary_cells(rows, sets)
        )
        print(
            f"  done {key} after {time.perf_counter() - wall_start:.0f} s",
            file=sys.stderr,
            flush=True,
        )

    first, *larger = args.iterations
    for radius, distance in itertools.product(args.radius_factors, args.distance_factors):
        run_cell(radius, distance, first)
    top = sorted(results, key=lambda k: score(results[k]), reverse=True)[: args.top]
    for iterations in larger:
        for radius, distance, _ in top:
            run_cell(radius, distance, iterations)
    fmt_rows(
        f"## 3. FPFH + RANSAC (+ point-to-plane ICP, {base.icp_distance_factor} voxels), confidence {args.confidence}; "
        f"{first // 1000}k iterations on the full grid, {', '.join(f'{i // 1000}k' for i in larger) or 'nothing'} "
        f"more for its best {args.top}",
        ["radius/vox", "dist/vox", "iters"] + summary_header(sets),
        grid_rows,
        out,
    )
    best_key = robust_choice(results, args.radius_factors, args.distance_factors, first)
    radius, distance, iterations = best_key
    out(
        f"chosen: feature_radius_factor={radius:g} (feature_max_nn={feat(radius)['feature_max_nn']}), "
        f"ransac_distance_factor={distance:g}, ransac_max_iterations={iterations}"
    )
    out(
        "rule: highest mean success rate over the two sets; ties -> highest success over the same radius at every "
        f"distance ({first // 1000}k), then over the same distance at every radius (a choice inside a plateau, not on "
        "its edge), then fewer iterations, then lower median RTE; time last (it is noisy on this shared machine)"
    )
    out()

    def chosen(s: PairSet, **changes) -> ClassicalConfig:
        return base.replace(
            voxel_size=s.voxel,
            ransac_distance_factor=distance,
            ransac_max_iterations=iterations,
            **feat(radius),
            **changes,
        )

    # 4. Normal orientation at the chosen config (an option, not a default: it assumes sensor-frame scans).
    orient_rows = []
    for orientation in ("none", "origin"):
        rows = {
            s.name: run_global(s, chosen(s, normal_orientation=orientation), cache) for s in sets
        }
        orient_rows.append([orientation] + summary_cells(rows, sets))
    fmt_rows(
        "## 4. Normal orientation at the chosen RANSAC config ('origin' assumes scans in their sensor's frame)",
        ["orientation"] + summary_header(sets),
        orient_rows,
        out,
    )

    # 5. FGR.
    fgr_rows = []
    for fgr_radius, fgr_distance in itertools.product(args.radius_factors, (0.5, 1.0)):
        rows = {
            s.name: run_global(
                s,
                base.replace(
                    voxel_size=s.voxel, fgr_distance_factor=fgr_distance, **feat(fgr_radius)
                ),
                cache,
                method="fgr",
            )
            for s in sets
        }
        fgr_rows.append([f"{fgr_radius:g}", f"{fgr_distance:g}"] + summary_cells(rows, sets))
    fmt_rows(
        f"## 5. FPFH + FGR (+ ICP), {base.fgr_iterations} iterations",
        ["radius/vox", "fgr dist/vox"] + summary_header(sets),
        fgr_rows,
        out,
    )

    # 6. Refinement from the chosen RANSAC estimates.
    chosen_rows = results[best_key]
    refine_rows = []
    variants: list[tuple[str, str | None, dict]] = [("none", None, {})]
    variants += [(f"icp {f:g}", "icp", {"icp_distance_factor": f}) for f in (1.0, 2.0, 3.0)]
    if GICP_AVAILABLE:
        variants += [(f"vgicp {f:g}", "gicp", {"gicp_distance_factor": f}) for f in (1.0, 2.0, 3.0)]
    refine_rre: dict[str, float] = {}
    for label, refine, changes in variants:
        rows = {
            s.name: run_refine(
                s, chosen(s, **changes), cache, chosen_rows[s.name].global_transforms, refine
            )
            for s in sets
        }
        cells = []
        for s in sets:
            row = rows[s.name]
            ok = row.success
            cells += [
                f"{int(ok.sum())}/{len(ok)}",
                f"{np.median(row.rre[ok]) if ok.any() else float('nan'):.3f}",
                f"{np.median(row.rte[ok]) / s.voxel if ok.any() else float('nan'):.3f}",
                f"{np.median(row.seconds) * 1000:.0f}",
            ]
        refine_rows.append([label] + cells)
        refine_rre[label] = float(
            np.mean([np.median(r.rre[r.success]) for r in rows.values() if r.success.any()])
        )
    fmt_rows(
        "## 6. Refinement of the chosen RANSAC estimates (distance in voxels); RRE/RTE medians over successful "
        "pairs only, ms = refinement alone",
        ["refine"]
        + [
            c
            for s in sets
            for c in (f"{s.name} ok", f"{s.name} RRE°", f"{s.name} RTE/vox", f"{s.name} ms")
        ],
        refine_rows,
        out,
    )

    # 6b. Capture range: refinement from the ground truth moved by a known amount about the source centroid.
    levels = [(2.0, 1.0), (5.0, 2.0), (10.0, 4.0)]  # (degrees, voxels)
    capture_rows, captures = [], {}
    for label, refine, changes in variants[1:]:
        cells, captures[label] = [], 0
        for angle, shift in levels:
            captured, total = 0, 0
            for s in sets:
                config = chosen(s, **changes)
                for index, pair in enumerate(s.pairs):
                    src_f = cache.get(pair.src_key, pair.src, config)
                    tgt_f = cache.get(pair.tgt_key, pair.tgt, config)
                    rng = np.random.default_rng([args.seed, index, int(angle)])
                    start = perturb(pair.gt, src_f.points.mean(axis=0), angle, shift * s.voxel, rng)
                    refine_stage = icp_refine if refine == "icp" else gicp_refine
                    estimate, _ = refine_stage(src_f, tgt_f, start, config)
                    r, t = errors(estimate, pair.gt)
                    captured += int(r < 1.0 and t < s.voxel)
                    total += 1
            cells.append(f"{captured}/{total}")
            captures[label] += captured
        capture_rows.append([label] + cells)
    fmt_rows(
        "## 6b. Capture range: refinement started from the ground truth turned about the source centroid and "
        "shifted; pairs (both sets) ending within RRE < 1 deg and RTE < 1 voxel",
        ["refine"] + [f"{a:g} deg + {v:g} vox" for a, v in levels],
        capture_rows,
        out,
    )

    def pick(kind: str, field: str) -> float:
        candidates = [(label, ch[field]) for label, refine, ch in variants if refine == kind]
        return max(candidates, key=lambda c: (captures[c[0]], -refine_rre[c[0]]))[1]

    refine_choice = {"icp_distance_factor": pick("icp", "icp_distance_factor")}
    if GICP_AVAILABLE:
        refine_choice["gicp_distance_factor"] = pick("gicp", "gicp_distance_factor")
    out(
        "chosen refinement: "
        + ", ".join(f"{k}={v:g}" for k, v in refine_choice.items())
        + " (rule: most captures in 6b, then lowest median RRE in 6)"
    )
    out()

    # 7. Per pair, chosen config.
    pair_rows = []
    for s in sets:
        config = chosen(s, **refine_choice)
        for pair in s.pairs:
            src_f = cache.get(pair.src_key, pair.src, config)
            tgt_f = cache.get(pair.tgt_key, pair.tgt, config)
            t_ransac, info_r = fpfh_ransac(src_f, tgt_f, config)
            t_icp, info_i = icp_refine(src_f, tgt_f, t_ransac, config)
            t_fgr, info_f = fgr(src_f, tgt_f, config)
            t_fgr_icp, info_fi = icp_refine(src_f, tgt_f, t_fgr, config)
            r1, e1 = errors(t_icp, pair.gt)
            r2, e2 = errors(t_fgr_icp, pair.gt)
            cells = [
                s.name,
                pair.pair_id,
                f"{len(src_f)}/{len(tgt_f)}",
                f"{src_f.time_s + tgt_f.time_s:.2f}",
                f"{info_r['time_ransac_s']:.2f}",
                f"{info_i['time_icp_s'] * 1000:.0f}",
                f"{r1:.2f}",
                f"{e1 / s.voxel:.2f}",
                f"{info_f['time_fgr_s']:.2f}",
                f"{r2:.2f}",
                f"{e2 / s.voxel:.2f}",
            ]
            if GICP_AVAILABLE:
                t_gicp, info_g = gicp_refine(src_f, tgt_f, t_ransac, config)
                r3, e3 = errors(t_gicp, pair.gt)
                cells += [f"{info_g['time_gicp_s'] * 1000:.0f}", f"{r3:.2f}", f"{e3 / s.voxel:.2f}"]
            pair_rows.append(cells)
    fmt_rows(
        "## 7. Per pair at the chosen config (features of both clouds computed once: preprocess s = both clouds)",
        [
            "set",
            "pair",
            "points src/tgt",
            "preprocess s",
            "ransac s",
            "icp ms",
            "R+ICP RRE°",
            "R+ICP RTE/vox",
            "fgr s",
            "F+ICP RRE°",
            "F+ICP RTE/vox",
        ]
        + (["vgicp ms", "R+VGICP RRE°", "R+VGICP RTE/vox"] if GICP_AVAILABLE else []),
        pair_rows,
        out,
    )

    chosen_fields = {
        "feature_radius_factor": radius,
        "feature_max_nn": feat(radius)["feature_max_nn"],
        "ransac_distance_factor": distance,
        "ransac_max_iterations": iterations,
        "ransac_confidence": args.confidence,
        **refine_choice,
    }
    out(
        "defaults chosen: ClassicalConfig("
        + ", ".join(f"{k}={v:g}" for k, v in chosen_fields.items())
        + f"); bunny voxel {best_voxel:g} m"
    )
    current = ClassicalConfig()
    mismatched = [k for k, v in chosen_fields.items() if getattr(current, k) != v]
    out(
        f"service/baselines/config.py defaults match: {not mismatched}"
        + (f" (differ: {mismatched})" if mismatched else "")
    )
    out(
        f"total: {time.perf_counter() - wall_start:.0f} s wall, {time.process_time() - cpu_start:.0f} s CPU"
    )
    out.save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
