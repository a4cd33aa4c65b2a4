"""Fits the bundle's verification calibration on synthetic validation pairs (never test pairs).

    # 1. every hypothesis of every validation pair, refined, with its features and its label
    python bench/fit_verification.py collect --pairs data/benchmarks/synth-lomatch/val \
        --out runs/s8/verif_lomatch_val.jsonl [--hypotheses 12] [--part 0/2]
    # 2. the logistic models, the thresholds, the search defaults and the scale range (--returned:
    #    default-search runs on further validation pairs, for the flag behind `registered`)
    python bench/fit_verification.py fit --records runs/s8/verif_*_val_*.jsonl \
        --scale-from data/benchmarks/synth-lomatch/val data/benchmarks/synth-match/val \
        --returned runs/s8/eval_val_lo_extra.json --out models/indoor/calibration.json
    # 3. the bundle lists it (sha256 in the manifest)
    python bench/fit_verification.py install --bundle models/indoor
    # later additions: fit-free-space (session 13), fit-screen (14), and fit-flag-boosted (18: the
    # flag where both clouds have a viewpoint as boosted trees over all eleven features, fitted on
    # `amr eval` runs of the shipped search over validation pairs; writes flag_free_space.onnx
    # beside --out, which install then lists)
    python bench/fit_verification.py fit-flag-boosted --calibration models/indoor/calibration.json \
        --runs runs/s18/val_eval/*.json --out DIR/calibration.json

A candidate's label is the benchmark's success criterion (RMSE < 0.2 m under the ground
truth; `collect --criterion kitti` for LiDAR: RRE < 5 deg and RTE < 2 m). Pairs are registered
at the bundle's reference voxel (their sets are in metres). `fit` prints, for each search policy, what it achieves on the records (selected RR, the
oracle, chains run), and precision / recall of `registered` at the chosen threshold.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from amr.geometry import grid_subsample  # noqa: E402
from amr.geometry.frames import transform_to_model_units  # noqa: E402
from amr.geometry.metrics import (  # noqa: E402
    registration_rmse,
    relative_rotation_error,
    relative_translation_error,
)
from amr.io import write_atomically  # noqa: E402
from amr.io.pairsets import load_pair_set  # noqa: E402
from amr.runtime.bundle import load_manifest, sha256_of, write_manifest  # noqa: E402
from amr.runtime.runtime import RegistrationOptions, Runtime  # noqa: E402
from amr.runtime.scale import count_sample, superpoint_count  # noqa: E402
from amr.runtime.verification import (  # noqa: E402
    CHECK_FEATURES,
    FEATURE_NAMES,
    FREE_SPACE_FEATURES,
    SEARCH_FEATURES,
    STRUCTURE_FEATURES,
    Calibration,
    Flag,
    LogisticModel,
    ScaleRange,
    TreeEnsembleModel,
    encoded_free_space,
    search_evidence,
    structure_checks,
)

SUCCESS_RMSE = 0.2
VOXEL = 0.025
TARGET_PRECISION = 0.98
# The boosted free-space flag (session 18): shallow trees, few of them, a slow rate; set once
# (session 16's depth-2 model over the seven plain features) and not tuned on the rows it is fitted on
BOOSTED_FLAG = {"max_depth": 2, "max_iter": 150, "learning_rate": 0.05, "random_state": 0}
BOOSTED_FLAG_FILE = "flag_free_space.onnx"
# The flags over the search's evidence too (session 19): where both clouds have a viewpoint, and
# where they do not (free-space checks left out); (file, features, needs viewpoints, trees). Larger
# trees than BOOSTED_FLAG's since session 20, with 6900 validation results: chosen among eight
# settings out of fold by scene, and on 2400 results drawn after the others
# (bench/speed_study/flag_refit_study.py; docs/RESULTS.md, issue 16, session 20)
SEARCH_TREES = {**BOOSTED_FLAG, "max_depth": 3, "max_iter": 300, "min_samples_leaf": 40}
# With the common view's structure figures after the evidence since session 21
# (bench/symmetry_study/; docs/RESULTS.md, "Issue 16: the common view's structure")
SEARCH_FLAGS = (("flag_search_free_space.onnx", FEATURE_NAMES + SEARCH_FEATURES + STRUCTURE_FEATURES, True,
                 SEARCH_TREES),
                ("flag_search.onnx", CHECK_FEATURES + SEARCH_FEATURES + STRUCTURE_FEATURES, False, SEARCH_TREES))
# The flags over the search's evidence hold their precision with this confidence on validation
# (registered_threshold's z: one-sided 95%), since a threshold that reaches 98% on the validation
# rows alone comes in under it on new scenes about half the time (session 19: 98.0% out of fold,
# 97.3% on the xl test pairs)
SEARCH_FLAG_Z = 1.645
# Since session 22 their thresholds are set last, on validation results of the shipped search that no
# flag was fitted on, for 98% precision in 95% of 2000 resamplings of their scenes
# (scene_bootstrap_threshold; fit-thresholds): the rule above promised 98.3% out of fold and four
# test sets of new scenes gave 97.5-98.0%, their wrong results clustered in a few scenes
THRESHOLD_CONFIDENCE = 0.95
THRESHOLD_DRAWS = 2000
# `amr eval --option` names that make a search other than the calibrated one
SEARCH_OPTIONS = ("hypotheses", "alternatives", "exhaustive", "init")


LABELS = {"rmse": f"RMSE < {SUCCESS_RMSE} m under the ground truth (at the 2.5 cm reference voxel)",
          "kitti": "RRE < 5 deg and RTE < 2 m under the ground truth (KITTI)"}


def candidate_label(transform: np.ndarray, truth: np.ndarray, sampled: np.ndarray, criterion: str,
                    voxel: float) -> tuple[float, bool]:
    """(RMSE in data units, success) of a candidate transform (4, 4) against truth (4, 4), with
    the benchmark's criterion: "rmse" (3DMatch: RMSE < 0.2 m at the 2.5 cm reference voxel,
    scaled with voxel) or "kitti" (RRE < 5 deg and RTE < 2 m)."""
    rmse = registration_rmse(sampled, transform, truth)
    if criterion == "kitti":
        return rmse, bool(relative_rotation_error(transform, truth) < 5.0
                          and relative_translation_error(transform, truth) < 2.0)
    return rmse, bool(rmse < SUCCESS_RMSE * voxel / VOXEL)


def collect(args) -> None:
    runtime = Runtime.load(args.bundle)
    voxel = runtime.manifest.reference_voxel  # the pair sets are in metres
    pair_set = load_pair_set(args.pairs)
    part, parts = (int(x) for x in args.part.split("/"))
    pairs = [p for i, p in enumerate(pair_set.pairs) if i % parts == part]
    if args.ids:  # [[set, id], ...]: e.g. only the pairs a calibration searches past the first chain
        wanted = {pair_id for folder, pair_id in json.loads(Path(args.ids).read_text())
                  if Path(folder).resolve() == Path(args.pairs).resolve()}
        pairs = [p for p in pairs if p.id in wanted]
    out = Path(args.out)
    done = set()
    if out.is_file():
        done = {json.loads(line)["id"] for line in out.read_text().splitlines() if line.strip()}
    with open(out, "a") as f:
        for pair in pairs:
            if pair.id in done:
                continue
            src, tgt = pair.load_source(), pair.load_target()
            sampled = grid_subsample(src, voxel)
            start = time.perf_counter()
            result = runtime.register(src, tgt, RegistrationOptions(voxel_size=voxel, hypotheses=args.hypotheses),
                                      exhaustive=not args.policy, alternatives=args.alternatives)
            elapsed = time.perf_counter() - start
            candidates = result.search.summary()["candidates"]
            for candidate in candidates:
                for key in ("transform", "screen_transform"):
                    if candidate[key] is not None:
                        rmse, label = candidate_label(np.array(candidate[key]), pair.T_target_source, sampled,
                                                      args.criterion, voxel)
                        candidate[key.replace("transform", "rmse")] = rmse
                        candidate[key.replace("transform", "label")] = label
            record = {"id": pair.id, "set": str(args.pairs), "criterion": args.criterion,
                      "overlap": pair.overlap, "time_s": elapsed, "exhaustive": not args.policy,
                      "chosen": result.search.chosen,
                      "timings": result.timings, "candidates": candidates}
            f.write(json.dumps(record) + "\n")
            f.flush()
            print(f"{pair.id}: {sum(c.get('label', False) for c in candidates)}/{len(candidates)} right, "
                  f"first {'ok' if candidates[0]['label'] else 'wrong'}, "
                  f"returned {'ok' if candidates[result.search.chosen]['label'] else 'wrong'}, {elapsed:.1f} s",
                  flush=True)


def _records(paths: list[str]) -> list[dict]:
    """The records of `collect` runs; a pair recorded again in a later file (collected with more
    candidates) replaces its earlier record."""
    records = {}
    for path in paths:
        for line in Path(path).read_text().splitlines():
            if line.strip():
                record = json.loads(line)
                records[(record["set"], record["id"])] = record
    return list(records.values())


def search_policy(calibration: Calibration) -> tuple[int, int, float, int]:
    """(hypotheses, refine_top, accept, alternatives) the runtime's search runs with under this
    calibration."""
    search = calibration.search
    return (search.get("hypotheses", 12), search.get("refine_top", 2), calibration.accept_threshold,
            search.get("alternatives", 0))


def replay(records: list[dict], calibration: Calibration, hypotheses: int, refine_top: int,
           accept: float | None, alternatives: int = 0) -> tuple[dict, list[dict]]:
    """Replays the runtime's search policy on exhaustive records: (summary, the returned candidate
    of each pair). Candidates beyond `hypotheses` rotations or `alternatives` runners-up (records
    collected with more) are left out, as the runtime would not have made them. Records of
    `collect --policy` runs replay too, with the calibration they ran under (their oracle is then
    a lower bound: only what the runtime refined is labelled)."""
    successes = oracle = chains = screens = 0
    returned = []
    for record in records:
        candidates = record["candidates"]
        first = candidates[0]
        pool = [first]
        if hypotheses > 1 and not (accept is not None and calibration.candidate_score(first["features"]) >= accept):
            screened = [c for c in candidates[1:] if _made(c, hypotheses, alternatives)]
            screens += len(screened)
            def screen_key(c: dict) -> tuple:
                score = calibration.screen_score(c["screen_features"])
                return -(c["screen_inliers"] or 0) if score is None else -score, c["rotation_index"]

            screened.sort(key=lambda c: (*screen_key(c), c.get("alternative", 0)))
            for candidate in screened[:refine_top]:
                pool.append(candidate)
                if accept is not None and calibration.candidate_score(candidate["features"]) >= accept:
                    break
        chains += len(pool)
        chosen = max(pool, key=lambda c: (calibration.candidate_score(c["features"]), c["num_inliers"]))
        successes += chosen["label"]
        returned.append(chosen)
        oracle += any(c.get("label", False) for c in candidates if _made(c, hypotheses, alternatives))
    n = len(records)
    return ({"hypotheses": hypotheses, "refine_top": refine_top, "accept": accept, "alternatives": alternatives,
             "selected_rr": successes / n, "oracle_rr": oracle / n, "chains_per_pair": chains / n,
             "screens_per_pair": screens / n, "pairs": n},
            returned)


def _made(candidate: dict, hypotheses: int, alternatives: int) -> bool:
    return candidate["rotation_index"] < hypotheses and candidate.get("alternative", 0) <= alternatives


def scene_of(pair_id: str) -> str:
    """The synthetic scene a pair's id names ("val-s1102-0011_09_03" -> "val-s1102-0011"): pairs
    of one scene share its rooms, so out-of-fold estimates hold whole scenes out."""
    return pair_id.rsplit("_", 2)[0]


def _logistic(rows: list[dict], key: str, cross_validate: bool = False, names: tuple[str, ...] = CHECK_FEATURES,
              quiet: bool = False, groups: list[str] | None = None) -> tuple[LogisticModel, np.ndarray | None]:
    """A logistic model of rows' labels over their `key` features `names`; with cross_validate,
    also the 10-fold out-of-fold probabilities of the rows (to choose a threshold on unseen rows)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.model_selection import GroupKFold, StratifiedKFold, cross_val_predict

    features = np.array([[c[key][name] for name in names] for c in rows])
    labels = np.array([c["label"] for c in rows], dtype=int)
    mean, scale = features.mean(axis=0), features.std(axis=0)
    scale[scale < 1e-9] = 1.0
    standardised = (features - mean) / scale
    model = LogisticRegression(C=1.0, max_iter=1000).fit(standardised, labels)
    if not quiet:
        print(f"{key}: {len(rows)} rows, {labels.mean():.1%} right; weights "
              + ", ".join(f"{n} {w:+.2f}" for n, w in zip(names, model.coef_[0], strict=True)))
    held_out = None
    if cross_validate:
        folds = (StratifiedKFold(10, shuffle=True, random_state=0) if groups is None
                 else list(GroupKFold(10).split(standardised, labels, groups)))
        held_out = cross_val_predict(LogisticRegression(C=1.0, max_iter=1000), standardised, labels,
                                     cv=folds, method="predict_proba")[:, 1]
    model = LogisticModel(names, tuple(mean), tuple(scale), tuple(model.coef_[0]), float(model.intercept_[0]))
    return model, held_out


def returned_rows(paths: list[str]) -> list[dict]:
    """The returned result of each pair of `amr eval --out` runs of amr-onnx-K with the default
    search (on further validation pairs), as {features, label, set, id, transform, rotation} rows."""
    rows = []
    for path in paths:
        run = json.loads(Path(path).read_text())
        primary = run["summary"]["primary"]
        for row in run["rows"]:
            search = (row.get("info") or {}).get("hypotheses")
            if search:
                chosen = search["candidates"][search["chosen"]]
                rows.append({"features": chosen["features"], "label": bool(row["success"][primary]),
                             "set": run["pairs"], "id": row["id"], "transform": row["transform"],
                             "rotation_deg": run["options"].get("random_rotation_deg"), "seed": run["options"].get("seed", 0)})
    return rows


# Where FreeSpace keeps the structure figures it computed (keyed by their names and
# STRUCTURE_VERSION, the pair, its turn, voxel and transform, so a cache serves every run and never a
# result it was not computed for); STRUCTURE_VERSION goes up whenever structure_checks changes
STRUCTURE_CACHE = Path("runs/structure_figures.json")
STRUCTURE_VERSION = 2


class FreeSpace:
    """The free-space checks and the structure figures of returned results, computed as the
    runtime computes them: the pair encoded at the scale the runtime chooses (for the structure,
    prepared at the voxel the run recorded, without the backbone, which they do not read), the
    result's transform in its model frames."""

    def __init__(self, runtime: Runtime | None, bundle: str | Path = "models/indoor",
                 structure_cache: Path | None = STRUCTURE_CACHE) -> None:
        self.runtime = runtime
        self.bundle = Path(bundle)
        self.pair_sets: dict[str, dict] = {}
        self._encoded: tuple | None = None  # the last pair encoded: (key, src, tgt)
        self._loaded: tuple | None = None  # the last pair loaded: (key, src, tgt)
        self._prepared: tuple | None = None  # the last pair prepared: (key, src, tgt)
        self._manifest = None
        self.structure_cache = structure_cache
        self._structures: dict[str, list[float]] | None = None
        self._unsaved = 0

    def clouds(self, set_path: str, pair_id: str, rotation_deg: float | None, seed: int):
        """The pair's clouds (data units) as `amr eval` registered them; the last pair is kept."""
        from amr.evaluation.runner import rotate_source
        from amr.geometry import random_rotation

        key = (set_path, pair_id, rotation_deg, seed)
        if self._loaded is not None and self._loaded[0] == key:
            return self._loaded[1:]
        if set_path not in self.pair_sets:
            pairs = load_pair_set(set_path).pairs
            self.pair_sets[set_path] = {p.id: (i, p) for i, p in enumerate(pairs)}
        index, pair = self.pair_sets[set_path][pair_id]
        src, tgt = pair.load_source(), pair.load_target()
        if rotation_deg:  # as `amr eval --random-rotation` turned the source (seeded by the pair's position)
            src, _ = rotate_source(src, pair.T_target_source,
                                   random_rotation(np.random.default_rng([seed, index]), rotation_deg))
        self._loaded = (key, src, tgt)
        return src, tgt

    def search_evidence(self, run: dict, row: dict) -> dict[str, float] | None:
        """SEARCH_FEATURES of a returned result as the runtime computes them (the row's own, where
        the runtime recorded them; else from its search summary and the source's centroid, which
        is the runtime's model-frame centre); None for a run of another search than the
        calibrated one."""
        info = row["info"]
        if any(name in run.get("options", {}).get("extra", {}) for name in SEARCH_OPTIONS):
            return None
        if all(name in info for name in SEARCH_FEATURES):
            return {name: float(info[name]) for name in SEARCH_FEATURES}
        if not info.get("hypotheses"):
            return None
        summary = info["hypotheses"]
        chosen = summary["candidates"][summary["chosen"]]
        if "prior_transform" not in chosen:  # runs before session 19: the returned chain's first step
            chosen = {**chosen, "prior_transform": info["step_transforms"][0]}
            summary = {**summary, "candidates": [chosen if i == summary["chosen"] else c
                                                 for i, c in enumerate(summary["candidates"])]}
        src, _ = self.clouds(run["pairs"], row["id"], run["options"].get("random_rotation_deg"),
                             run["options"].get("seed", 0))
        centre = np.asarray(src, dtype=np.float64).mean(axis=0)
        return search_evidence(summary, centre, float(info["scale"]["voxel_size"]))

    def structure(self, run: dict, row: dict) -> dict[str, float]:
        """STRUCTURE_FEATURES of a returned result as the runtime computes them: the row's own
        where its runtime recorded them, else computed here (and cached)."""
        import hashlib

        from amr.runtime.chain import prepare_encoding

        info = row["info"]
        if all(name in info for name in STRUCTURE_FEATURES):
            return {name: float(info[name]) for name in STRUCTURE_FEATURES}
        rotation, seed = run["options"].get("random_rotation_deg"), run["options"].get("seed", 0)
        voxel = float(info["scale"]["voxel_size"])
        key = hashlib.sha256(json.dumps([STRUCTURE_VERSION, STRUCTURE_FEATURES, run["pairs"], row["id"], rotation,
                                         seed, voxel, row["transform"]]).encode()).hexdigest()[:24]
        if self._structures is None:
            cache = self.structure_cache
            self._structures = json.loads(cache.read_text()) if cache is not None and cache.exists() else {}
        if key not in self._structures:
            if self._manifest is None:
                self._manifest = (self.runtime.manifest if self.runtime is not None
                                  else load_manifest(self.bundle, verify=False))
            pair_key = (run["pairs"], row["id"], rotation, seed, voxel)
            if self._prepared is None or self._prepared[0] != pair_key:
                src_points, tgt_points = self.clouds(run["pairs"], row["id"], rotation, seed)
                self._prepared = (pair_key, *(prepare_encoding(points, self._manifest.preprocess, voxel)
                                              for points in (src_points, tgt_points)))
            _, src, tgt = self._prepared
            transform = transform_to_model_units(np.asarray(row["transform"], dtype=np.float64), src.frame, tgt.frame)
            figures = structure_checks(src, tgt, transform, self._manifest.chain.anchor_radius)
            self._structures[key] = [figures[name] for name in STRUCTURE_FEATURES]
            self._unsaved += 1
            if self._unsaved >= 500:
                self.save_structures()
        return dict(zip(STRUCTURE_FEATURES, self._structures[key], strict=True))

    def save_structures(self) -> None:
        """Writes the structure figures computed so far into the cache (merged with what another
        process wrote there meanwhile)."""
        if self.structure_cache is None or not self._unsaved:
            return
        cache = self.structure_cache
        stored = json.loads(cache.read_text()) if cache.exists() else {}
        self._structures = {**stored, **self._structures}
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_atomically(cache, json.dumps(self._structures).encode())
        self._unsaved = 0

    def features(self, set_path: str, pair_id: str, transform, rotation_deg: float | None = None,
                 seed: int = 0, voxel_size: float | None = None) -> dict[str, float] | None:
        """The free-space checks of one transform (4, 4, data units) of a pair, encoded at
        voxel_size (None: the scale the runtime chooses); consecutive calls on one pair share
        its encoding."""
        key = (set_path, pair_id, rotation_deg, seed, voxel_size)
        if self._encoded is None or self._encoded[0] != key:
            src_points, tgt_points = self.clouds(set_path, pair_id, rotation_deg, seed)
            src_points = self.runtime.check_cloud(src_points, "source")
            tgt_points = self.runtime.check_cloud(tgt_points, "target")
            src, tgt, _ = self.runtime.encode_pair(src_points, tgt_points, RegistrationOptions(voxel_size=voxel_size))
            self._encoded = (key, src, tgt)
        _, src, tgt = self._encoded
        return encoded_free_space(src, tgt, transform_to_model_units(np.asarray(transform), src.frame, tgt.frame))


def precision_lower_bound(right: int, called: int, z: float) -> float:
    """The Wilson score lower bound of a precision of right / called at z standard errors
    (z = 0: the precision itself)."""
    if called == 0:
        return 0.0
    p = right / called
    if z == 0.0:
        return p
    centre = p + z * z / (2 * called)
    spread = z * np.sqrt(p * (1 - p) / called + z * z / (4 * called * called))
    return float((centre - spread) / (1 + z * z / called))


def registered_threshold(confidences: np.ndarray, right: np.ndarray, z: float = 0.0) -> float:
    """The confidence threshold for `registered`: the lowest one at which the results called
    registered are right at least TARGET_PRECISION of the time, and stay so at every higher
    threshold (with z > 0: the lowest one at which the precision's Wilson lower bound at z
    standard errors reaches TARGET_PRECISION, so that the precision holds with that confidence
    and not only on these rows; the bound already discounts a wrong result among the first few,
    which the rule at z = 0 stops at); then moved to the middle (in log-odds) of the gap below the
    lowest right result at or above it, whose lower edge is the highest wrong result under that
    right one. No wrong row lies inside the gap, so the move keeps the precision and the recall
    on these rows, and it keeps a margin from the lower edge, where unseen wrong results start
    to pass: with well-separated classes (outdoor sweeps) the lowest threshold sat just above the
    worst wrong validation result."""
    threshold = 1.0
    for t in np.sort(np.unique(confidences))[::-1]:
        called = confidences >= t
        if z > 0.0:
            if precision_lower_bound(int(right[called].sum()), int(called.sum()), z) >= TARGET_PRECISION:
                threshold = float(t)
            continue
        if right[called].mean() < TARGET_PRECISION:
            break
        threshold = float(t)
    return _gap_middle(threshold, confidences, right)


def _gap_middle(threshold: float, confidences: np.ndarray, right: np.ndarray) -> float:
    """threshold moved to the middle (in log-odds) of the gap below the lowest right result at
    or above it, whose lower edge is the highest wrong result under that right one (see
    registered_threshold)."""
    kept_right = confidences[right & (confidences >= threshold)]
    if not len(kept_right):
        return threshold
    high = float(kept_right.min())
    wrong_below = confidences[~right & (confidences < high)]
    if not len(wrong_below):
        return threshold
    from scipy.special import expit, logit

    low, high = np.clip([wrong_below.max(), high], 1e-9, 1 - 1e-9)
    return float(expit(0.5 * (logit(low) + logit(high))))


def scale_range(folders: list[str], manifest) -> ScaleRange:
    counts = []
    for folder in folders:
        for pair in load_pair_set(folder).pairs:
            for points in (pair.load_source(), pair.load_target()):
                counts.append(superpoint_count(count_sample(points), manifest.reference_voxel, manifest.preprocess))
    counts = np.array(counts)
    p1, median, p99 = np.percentile(counts, [1, 50, 99])
    print(f"superpoints of {len(counts)} validation fragments at {manifest.reference_voxel}: min {counts.min()}, p1 {p1:.0f}, "
          f"median {median:.0f}, p99 {p99:.0f}, max {counts.max()}")
    # the range a cloud must fall in to keep a power-of-ten scale: the trained fragments' spread,
    # widened by half at each end (real scans are less uniform than ours), within the bundle's cap
    return ScaleRange(low=float(0.5 * p1), median=float(median),
                      high=float(min(1.5 * p99, manifest.limits.max_superpoints)))


def fit(args) -> None:
    manifest = load_manifest(args.bundle, verify=False)
    records = _records(args.records)
    verdict, _ = _logistic([c for r in records for c in r["candidates"] if c["features"]], "features")
    screen, _ = _logistic([c for r in records for c in r["candidates"] if c.get("screen_features")],
                          "screen_features")
    probe = Calibration(verdict, 0.5, args.accept, screen)
    for n in (1, 4, 8, 12):
        for m in (1, 2, 3, 4):
            for a in (0.8, 0.9, 0.95, None):
                if n == 1 and (m > 1 or a is not None):
                    continue
                print(json.dumps(replay(records, probe, n, m, a)[0]))
    summary, returned = replay(records, probe, args.hypotheses, args.refine_top, args.accept)
    print(f"policy {json.dumps(summary)}")
    # the flag: P(right) of what the search returns, on the replayed pairs and the further
    # validation runs; its threshold is chosen on out-of-fold probabilities, rows it was not fitted on
    flag_rows = [{"features": c["features"], "label": bool(c["label"])} for c in returned]
    flag_rows += returned_rows(args.returned)
    flag, held_out = _logistic(flag_rows, "features", cross_validate=True)
    right = np.array([r["label"] for r in flag_rows])
    threshold = registered_threshold(held_out, right)
    kept = held_out >= threshold
    precision, recall = float(right[kept].mean()), float(kept[right].mean())
    print(f"registered threshold {threshold:.3f}: out-of-fold precision {precision:.3f}, recall {recall:.3f} "
          f"over {len(flag_rows)} validation results")
    provenance = {"fitted_on": sorted({r["set"] for r in records}) + [str(p) for p in args.returned],
                  "pairs": len(records), "flag_rows": len(flag_rows),
                  "label": LABELS[records[0].get("criterion", "rmse")], "target_precision": TARGET_PRECISION,
                  "date": time.strftime("%Y-%m-%d"), "search_replay": summary,
                  "registered_precision": precision, "registered_recall": recall, "threshold_rule": "gap-middle"}
    result = Calibration(verdict, threshold, args.accept, screen=screen, flag=flag,
                         scale_range=scale_range(args.scale_from, manifest) if args.scale_from else None,
                         search={"hypotheses": args.hypotheses, "refine_top": args.refine_top},
                         provenance=provenance)
    write_atomically(Path(args.out), (json.dumps(result.to_dict(), indent=1) + "\n").encode())
    print(f"wrote {args.out}")


def _with_free_space(records: list[dict], runtime: Runtime, cache: Path | None) -> list[dict]:
    """The records with the free-space checks of every refined candidate and of every screened
    prior merged into its features and screen features (where both clouds have a viewpoint),
    computed as the runtime computes them: the pair encoded at the voxel `collect` registered it
    at. Kept in `cache` (JSON lines, one per pair) so that refitting does not encode the pairs
    again."""
    done = {}
    if cache is not None and cache.is_file():
        done = {(r["set"], r["id"]): r for r in map(json.loads, cache.read_text().splitlines()) if r}
    free_space = FreeSpace(runtime)
    voxel = runtime.manifest.reference_voxel
    out = []
    with open(cache, "a") if cache is not None else open(os.devnull, "w") as f:
        for record in records:
            key = (record["set"], record["id"])
            fingerprint = _fingerprint(record)
            cached = done.get(key)
            if (cached is None or "screen_checks" not in cached
                    or cached.get("fingerprint", fingerprint) != fingerprint  # recollected (entries before
                    or len(cached["checks"]) != len(record["candidates"])):   # fingerprints: by length)
                checks = {name: [None if c[f"{kind}transform"] is None else
                                 free_space.features(record["set"], record["id"], c[f"{kind}transform"], voxel_size=voxel)
                                 for c in record["candidates"]] for name, kind in (("checks", ""), ("screen_checks", "screen_"))}
                done[key] = {"set": record["set"], "id": record["id"], "fingerprint": fingerprint, **checks}
                f.write(json.dumps(done[key]) + "\n")
            merged = []
            for c, checks, screen_checks in zip(record["candidates"], done[key]["checks"], done[key]["screen_checks"],
                                                strict=True):
                c = dict(c)
                if c["features"]:
                    c["features"] = {**c["features"], **(checks or {})}
                if c.get("screen_features"):
                    c["screen_features"] = {**c["screen_features"], **(screen_checks or {})}
                merged.append(c)
            out.append(dict(record, candidates=merged))
    return out


def _fingerprint(record: dict) -> str:
    """What a record's free-space checks depend on: its candidates' transforms, in order."""
    import hashlib

    transforms = [[c["transform"], c["screen_transform"]] for c in record["candidates"]]
    return hashlib.sha256(json.dumps(transforms).encode()).hexdigest()[:16]


def _has_free_space(features: dict | None) -> bool:
    return bool(features) and all(name in features for name in FREE_SPACE_FEATURES)


def _stacked_inputs(base: LogisticModel, features: dict) -> list[float]:
    """The stacked model's inputs: the base model's logit, the two violation shares, and each
    moved cloud's share that falls where the other sensor saw a surface but finds none of the
    other's points near (seen - overlap: in view, unmatched)."""
    logit = base.bias + sum(w * (features[n] - m) / sc for n, m, sc, w in
                            zip(base.features, base.mean, base.scale, base.weights, strict=True))
    return [logit, features["free_space_src"], features["free_space_tgt"],
            features["seen_src"] - features["overlap_src"], features["seen_tgt"] - features["overlap_tgt"]]


def _fit_stacked(inputs: np.ndarray, labels: np.ndarray, penalty: float = 1.0) -> np.ndarray:
    """(bias, a, b1..b4) of P = sigmoid(bias + a * base logit + b . free-space inputs), by
    L2-penalised logistic loss with a >= 0 and every b <= 0: free space only takes evidence away
    (a candidate far from everything violates nothing and must not gain by it)."""
    from scipy.optimize import minimize

    spread = np.maximum(inputs[:, 1:].std(axis=0), 1e-6)
    x = np.c_[np.ones(len(inputs)), inputs[:, :1], inputs[:, 1:] / spread]
    sign = np.where(labels, 1.0, -1.0)

    def loss(w):
        z = sign * (x @ w)
        value = np.logaddexp(0.0, -z).sum() + 0.5 * penalty * np.sum(w[2:] ** 2)
        grad = -(x * (sign * (1.0 - 1.0 / (1.0 + np.exp(-z))))[:, None]).sum(axis=0)
        grad[2:] += penalty * w[2:]
        return value, grad

    bounds = [(None, None), (0.0, None)] + [(None, 0.0)] * (x.shape[1] - 2)
    w = minimize(loss, np.r_[0.0, 1.0, np.zeros(x.shape[1] - 2)], jac=True, method="L-BFGS-B", bounds=bounds).x
    return np.r_[w[:2], w[2:] / spread]


def _stacked_model(base: LogisticModel, coefficients: np.ndarray) -> LogisticModel:
    """The stacked model as one LogisticModel over base.features + FREE_SPACE_FEATURES (raw
    coefficients: mean 0, scale 1), which the runtime evaluates as any other."""
    bias, a, free_src, free_tgt, unmatched_src, unmatched_tgt = coefficients
    raw = {n: 0.0 for n in base.features + FREE_SPACE_FEATURES}
    constant = bias + a * base.bias
    for n, m, sc, w in zip(base.features, base.mean, base.scale, base.weights, strict=True):
        raw[n] += a * w / sc
        constant -= a * w * m / sc
    raw["free_space_src"] += free_src
    raw["free_space_tgt"] += free_tgt
    raw["seen_src"] += unmatched_src
    raw["overlap_src"] -= unmatched_src
    raw["seen_tgt"] += unmatched_tgt
    raw["overlap_tgt"] -= unmatched_tgt
    names = tuple(raw)
    return LogisticModel(names, (0.0,) * len(names), (1.0,) * len(names), tuple(float(raw[n]) for n in names),
                         float(constant))


def _stacked(base: LogisticModel, rows: list[dict], key: str, quiet: bool = False,
             groups: list[str] | None = None) -> tuple[LogisticModel, np.ndarray | None]:
    """The base model stacked with the free-space checks (see _fit_stacked) on rows' `key`
    features; with groups, also the out-of-fold probabilities of the rows, whole groups held out."""
    from sklearn.model_selection import GroupKFold

    inputs = np.array([_stacked_inputs(base, r[key]) for r in rows])
    labels = np.array([bool(r["label"]) for r in rows])
    coefficients = _fit_stacked(inputs, labels)
    model = _stacked_model(base, coefficients)
    assert abs(model.probability(rows[0][key]) - 1.0 / (1.0 + np.exp(-(coefficients[0] + inputs[0] @ coefficients[1:])))) < 1e-6
    if not quiet:
        print(f"{key}: {len(rows)} rows stacked: {coefficients[1]:+.3f} x the base logit, free space "
              + ", ".join(f"{n} {c:+.2f}" for n, c in zip(("src", "tgt", "unmatched_src", "unmatched_tgt"), coefficients[2:],
                                                           strict=True)) + f", bias {coefficients[0]:+.2f}")
    held_out = None
    if groups is not None:
        held_out = np.zeros(len(rows))
        for train, test in GroupKFold(10).split(inputs, labels, groups):
            c = _fit_stacked(inputs[train], labels[train])
            held_out[test] = 1.0 / (1.0 + np.exp(-(c[0] + inputs[test] @ c[1:])))
    return model, held_out


def _free_space_models(records: list[dict], calibration: Calibration, quiet: bool = False
                       ) -> tuple[LogisticModel, LogisticModel]:
    """The verdict and the screen stacked with the free-space checks, on the refined candidates
    and the screened priors of records whose clouds both have a viewpoint."""
    verdict, _ = _stacked(calibration.verdict, [c for r in records for c in r["candidates"]
                                                if _has_free_space(c["features"])], "features", quiet=quiet)
    screen, _ = _stacked(calibration.screen, [c for r in records for c in r["candidates"]
                                              if _has_free_space(c.get("screen_features"))], "screen_features", quiet=quiet)
    return verdict, screen


def _out_of_fold_selection(records: list[dict], calibration: Calibration, folds: int = 10) -> dict:
    """Selected RR of the search with the free-space verdict and screen refitted without each
    tenth of the scenes and replayed on their pairs (scenes they were not fitted on)."""
    import dataclasses

    scenes = sorted({(r["set"], scene_of(r["id"])) for r in records})
    fold_of = {scene: i % folds for i, scene in
               enumerate(scenes[j] for j in np.random.default_rng(0).permutation(len(scenes)))}
    policy = search_policy(calibration)
    selected = 0
    for fold in range(folds):
        held = [r for r in records if fold_of[(r["set"], scene_of(r["id"]))] == fold]
        train = [r for r in records if fold_of[(r["set"], scene_of(r["id"]))] != fold]
        verdict, screen = _free_space_models(train, calibration, quiet=True)
        trial = dataclasses.replace(calibration, verdict_free_space=verdict, screen_free_space=screen)
        selected += replay(held, trial, *policy)[0]["selected_rr"] * len(held)
    return selected / len(records)


def fit_free_space(args) -> None:
    """Adds the free-space models to a fitted calibration: the verdict over CHECK_FEATURES +
    FREE_SPACE_FEATURES on every refined validation candidate whose clouds both have a viewpoint
    (so the search picks and stops by it there), the screen over the same on every screened prior
    (so it orders the rotations by it), and the flag over the same features on the
    results that search returns, with its own threshold (out of fold, as `fit` does). The
    screen, the accept threshold and the models without free space stay as they were, for
    candidates without viewpoints."""
    import dataclasses

    calibration = dataclasses.replace(Calibration.load(Path(args.calibration)), verdict_free_space=None,
                                      screen_free_space=None, flag_free_space=None)
    runtime = Runtime.load(args.bundle)
    records = _with_free_space(_records(args.records), runtime, Path(args.cache) if args.cache else None)
    rows = [c for r in records for c in r["candidates"] if _has_free_space(c["features"])]
    refined = sum(1 for r in records for c in r["candidates"] if c["features"])
    print(f"{len(rows)} of {refined} refined candidates have both viewpoints")
    verdict, screen = _free_space_models(records, calibration)
    policy = search_policy(calibration)
    before, _ = replay(records, calibration, *policy)  # the models without free space: not fitted here
    judged = dataclasses.replace(calibration, verdict_free_space=verdict, screen_free_space=screen)
    after, returned = replay(records, judged, *policy)
    print(f"search on the records, in sample: {json.dumps(before)}\n  with the free-space verdict: {json.dumps(after)}")
    held_out = {"selected_rr_out_of_fold": _out_of_fold_selection(records, calibration),
                "selected_rr_without": before["selected_rr"]}
    print(f"  out of fold (10 folds by scene): {json.dumps(held_out)}")
    flag_rows = [{"features": c["features"], "label": bool(c["label"]), "scene": scene_of(r["id"])}
                 for r, c in zip(records, returned, strict=True)]
    with_views = [r for r in flag_rows if _has_free_space(r["features"])]
    # its threshold from probabilities of scenes held out whole (10 folds): rows of a scene the
    # model was fitted on promise more precision than new scenes give
    scenes = [r["scene"] for r in with_views]
    flag, flag_held = _stacked(calibration.flag or calibration.verdict, with_views, "features", groups=scenes)
    right = np.array([r["label"] for r in with_views])
    threshold = registered_threshold(flag_held, right)
    chosen = flag_held >= threshold
    precision, recall = float(right[chosen].mean()), float(chosen[right].mean())
    _, plain_held = _logistic(with_views, "features", cross_validate=True, groups=scenes)
    plain_threshold = registered_threshold(plain_held, right)
    print(f"free-space flag on {len(with_views)} of {len(flag_rows)} returned results: threshold {threshold:.3f}, "
          f"out-of-fold (by scene) precision {precision:.3f}, recall {recall:.3f} (without the free-space checks on the same "
          f"rows: recall {(plain_held >= plain_threshold)[right].mean():.3f} at {plain_threshold:.3f})")
    provenance = {**calibration.provenance, "free_space": {
        "fitted_on": sorted({r["set"] for r in records}), "verdict_rows": len(rows), "flag_rows": len(with_views),
        "date": time.strftime("%Y-%m-%d"), "search_replay": after, **held_out,
        "registered_precision": precision, "registered_recall": recall}}
    result = dataclasses.replace(judged, flag_free_space=flag, registered_threshold_free_space=threshold,
                                 provenance=provenance)
    write_atomically(Path(args.out), (json.dumps(result.to_dict(), indent=1) + "\n").encode())
    print(f"wrote {args.out}")


def returned_results(paths: list[str]) -> list[tuple[dict, dict]]:
    """(run, row) of every returned result of `amr eval --out` runs that was verified (a
    transform and its figures), in file order."""
    results = []
    for path in paths:
        run = json.loads(Path(path).read_text())
        results += [(run, row) for row in run["rows"]
                    if row.get("transform") is not None and "log_inliers" in (row.get("info") or {})]
    return results


def eval_rows(paths: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`flag_arrays` of the returned results of these runs."""
    return flag_arrays(returned_results(paths))


def flag_arrays(results: list[tuple[dict, dict]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What `registered` reads of each (run, row) of `returned_results`: (R, 11) FEATURE_NAMES
    (NaN where a cloud had no viewpoint), (R,) right by the run's primary rule, (R,) "set|scene"
    groups (pairs of one scene share its rooms)."""
    features, right, groups = [], [], []
    for run, row in results:
        info = row["info"]
        features.append([np.nan if info.get(name) is None else float(info[name]) for name in FEATURE_NAMES])
        right.append(bool(row["success"][run["summary"]["primary"]]))
        groups.append(f"{run['pairs']}|{scene_of(row['id'])}")
    return np.array(features, dtype=float).reshape(-1, len(FEATURE_NAMES)), np.array(right), np.array(groups)


def boosted_flag(features: np.ndarray, right: np.ndarray, setting: dict = BOOSTED_FLAG):
    from sklearn.ensemble import HistGradientBoostingClassifier

    return HistGradientBoostingClassifier(**setting).fit(features, right)


def boosted_out_of_fold(features: np.ndarray, right: np.ndarray, groups: np.ndarray, folds: int = 10,
                        setting: dict = BOOSTED_FLAG) -> np.ndarray:
    """(R,) each row's probability from the model fitted without its tenth of the scenes."""
    from sklearn.model_selection import GroupKFold

    held_out = np.zeros(len(right))
    for train, test in GroupKFold(folds).split(features, right, groups):
        held_out[test] = boosted_flag(features[train], right[train], setting).predict_proba(features[test])[:, 1]
    return held_out


def write_trees(model, features: np.ndarray, names: tuple[str, ...], path: Path) -> tuple[TreeEnsembleModel, float]:
    """Writes a fitted HistGradientBoostingClassifier over (R, F) features in `names` order as an
    ONNX graph at `path` (skl2onnx) and returns it as the runtime reads it, with the largest
    difference of its probabilities to sklearn's on `features` (over 1e-6: refused, the file removed)."""
    from skl2onnx import to_onnx

    path.parent.mkdir(parents=True, exist_ok=True)
    # float32 features: onnxruntime's TreeEnsembleClassifier has no float64 kernel (the check below
    # catches a threshold that the cast would move past a validation row)
    graph = to_onnx(model, features[:1].astype(np.float32), options={"zipmap": False},
                    target_opset={"": 17, "ai.onnx.ml": 3})
    write_atomically(path, graph.SerializeToString())
    trees = TreeEnsembleModel(names, path.name, path)
    difference = float(np.abs(trees.probabilities(features) - model.predict_proba(features)[:, 1]).max())
    if difference > 1e-6:
        path.unlink()
        raise SystemExit(f"the ONNX trees differ from sklearn's by {difference:.2e}; nothing written")
    return trees, difference


def scene_bootstrap_threshold(confidences: np.ndarray, right: np.ndarray, groups: np.ndarray,
                              confidence: float = THRESHOLD_CONFIDENCE, draws: int = THRESHOLD_DRAWS,
                              seed: int = 0) -> float:
    """The confidence threshold for `registered` from (R,) confidences of results the flag was not
    fitted on, (R,) right, (R,) groups (scenes): the lowest one at which the precision of the
    results called registered reaches TARGET_PRECISION in `confidence` of `draws` resamplings of
    whole scenes with replacement, then moved to the middle of the gap below it as
    registered_threshold does (1.0: none reaches it). Resampling scenes, not results, counts a
    scene whose symmetric tables fool the flag on many of its pairs as the one draw of a room it
    is: a Wilson bound over results takes those pairs as independent and promises too much."""
    confidences, right = np.asarray(confidences, dtype=np.float64), np.asarray(right, dtype=bool)
    scenes, scene_index = np.unique(np.asarray(groups), return_inverse=True)
    levels = np.sort(np.unique(confidences))[::-1]  # (T,) the candidate thresholds, highest first
    rank = np.searchsorted(-levels, -confidences)  # (R,) a result is called at levels[j] for j >= rank
    called = np.zeros((len(scenes), len(levels)))
    right_called = np.zeros((len(scenes), len(levels)))
    np.add.at(called, (scene_index, rank), 1.0)
    np.add.at(right_called, (scene_index, rank), right.astype(float))
    called, right_called = np.cumsum(called, axis=1), np.cumsum(right_called, axis=1)  # (S, T)
    weights = np.random.default_rng(seed).multinomial(len(scenes), np.full(len(scenes), 1.0 / len(scenes)),
                                                      size=draws).astype(float)  # (B, S) times each scene is drawn
    drawn_called, drawn_right = weights @ called, weights @ right_called  # (B, T)
    precision = np.where(drawn_called > 0, drawn_right / np.maximum(drawn_called, 1.0), 0.0)
    holds = np.quantile(precision, 1.0 - confidence, axis=0) >= TARGET_PRECISION  # (T,)
    if not holds.any():
        return 1.0
    return _gap_middle(float(levels[np.flatnonzero(holds).max()]), confidences, right)


def search_arrays(results: list[tuple[dict, dict]], free_space: FreeSpace) -> np.ndarray:
    """(R, 5) SEARCH_FEATURES of each (run, row) of `returned_results` (NaN for a run of
    another search than the calibrated one)."""
    rows = []
    for run, row in results:
        evidence = free_space.search_evidence(run, row)
        rows.append([np.nan] * len(SEARCH_FEATURES) if evidence is None else [evidence[n] for n in SEARCH_FEATURES])
    return np.array(rows, dtype=float).reshape(-1, len(SEARCH_FEATURES))


def _search_rows(paths: list[str], structure: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """flag_arrays of these runs' returned results, and their (R, 6) search evidence, with
    (structure) their STRUCTURE_FEATURES after it (R, 12); refuses runs of another search than the
    calibrated one. The session-20 studies read it without the structure, as they ran."""
    results = returned_results(paths)
    figures, right, groups = flag_arrays(results)
    free_space = FreeSpace(None)
    evidence = search_arrays(results, free_space)
    if not np.all(np.isfinite(evidence)):
        raise SystemExit("these runs include searches other than the calibrated one "
                         f"(an --option among {SEARCH_OPTIONS}); fit on runs of the default search")
    if structure:
        figured = [free_space.structure(run, row) for run, row in results]
        free_space.save_structures()
        evidence = np.c_[evidence, np.array([[f[n] for n in STRUCTURE_FEATURES] for f in figured],
                                            dtype=float).reshape(-1, len(STRUCTURE_FEATURES))]
    return figures, evidence, right, groups


def search_flag_columns(figures: np.ndarray, evidence: np.ndarray, needs_views: bool) -> np.ndarray:
    """(R, F) what a search flag reads of (R, 11) figures and (R, E) evidence (`_search_rows`'):
    all eleven figures and the evidence (needs_views), or the seven checks and the evidence."""
    return np.c_[figures if needs_views else figures[:, :len(CHECK_FEATURES)], evidence]


def search_flag_confidences(calibration: Calibration, figures: np.ndarray,
                            evidence: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each of the calibration's search flags (SEARCH_FLAGS order): (R,) whether it can judge
    each of `_search_rows`' results (its columns all there) and the confidences of those it can."""
    judged_confidences = []
    for flag, (file, names, needs_views, _) in zip(calibration.flags, SEARCH_FLAGS, strict=True):
        if tuple(flag.model.features) != tuple(names):
            raise SystemExit(f"{file} reads other features than SEARCH_FLAGS names; refit it with fit-flag-search")
        columns = search_flag_columns(figures, evidence, needs_views)
        judged = np.all(np.isfinite(columns), axis=1)
        judged_confidences.append((judged, flag.model.probabilities(columns[judged])))
    return judged_confidences


def _precision_recall(confidences: np.ndarray, right: np.ndarray, threshold: float) -> tuple[float, float]:
    chosen = confidences >= threshold
    return (float(right[chosen].mean()) if chosen.any() else float("nan"),
            float(chosen[right].mean()) if right.any() else float("nan"))


def fit_flag_search(args) -> None:
    """Adds the flags over the search's evidence (SEARCH_FEATURES) to a calibration, tried
    before its other flags: gradient-boosted trees (each SEARCH_FLAGS entry's settings) over the
    eleven figures and the evidence, which judge results where both clouds have a viewpoint, and
    over the seven checks and the evidence, which judge the others (fitted on every result, the
    free-space checks left out). Each one's threshold from probabilities out of fold by scene, where the precision's
    lower bound (SEARCH_FLAG_Z) must reach the target; with --check-runs (validation runs not
    fitted on, e.g. with turned sources), the higher of that and the threshold at which the
    results each flag would judge there reach the target precision. The runs must be of the
    calibrated search."""
    import dataclasses

    calibration = Calibration.load(Path(args.calibration))
    figures, evidence, right, groups = _search_rows(args.runs)
    check = _search_rows(args.check_runs) if args.check_runs else None
    out = Path(args.out)
    flags, records = [], []
    for file, names, needs_views, setting in SEARCH_FLAGS:
        fitted = search_flag_columns(figures, evidence, needs_views)
        rows = np.all(np.isfinite(fitted), axis=1)
        features, labels, scenes = fitted[rows], right[rows], groups[rows]
        held_out = boosted_out_of_fold(features, labels, scenes, setting=setting)
        threshold = registered_threshold(held_out, labels, SEARCH_FLAG_Z)
        model = boosted_flag(features, labels, setting)
        record = {"file": file, "model": f"HistGradientBoostingClassifier {setting}", "features": list(names),
                  "fitted_on": sorted({g.split("|")[0] for g in scenes}), "rows": int(len(labels)),
                  "date": time.strftime("%Y-%m-%d"),
                  "threshold_rule": f"gap-middle, precision's Wilson lower bound at z = {SEARCH_FLAG_Z} >= "
                                    f"{TARGET_PRECISION}, on probabilities out of fold by scene (10 folds)",
                  "threshold_out_of_fold": threshold}
        judged = None
        if check is not None:
            check_figures, check_evidence, check_right, check_groups = check
            judged = np.all(np.isfinite(check_figures), axis=1) == needs_views  # what this flag judges there
        if judged is not None and judged.any():
            check_columns = search_flag_columns(check_figures, check_evidence, needs_views)[judged]
            check_confidences = model.predict_proba(check_columns)[:, 1]
            # at the precision itself: a few hundred rows cannot show 98% at 95% confidence
            check_threshold = registered_threshold(check_confidences, check_right[judged])
            threshold = max(threshold, check_threshold)
            check_precision, check_recall = _precision_recall(check_confidences, check_right[judged], threshold)
            record.update({"threshold_rule": record["threshold_rule"] + "; raised to where the checked runs' "
                                                                 "results reach the precision, where higher",
                           "checked_on": sorted({g.split("|")[0] for g in check_groups[judged]}),
                           "check_rows": int(judged.sum()), "threshold_check": check_threshold,
                           "check_precision": check_precision, "check_recall": check_recall})
        precision, recall = _precision_recall(held_out, labels, threshold)
        print(f"{file}: {len(labels)} results over {len(names)} features, {labels.mean():.1%} right; threshold "
              f"{threshold:.4f}: out of fold by scene precision {precision:.4f}, recall {recall:.4f}"
              + (f"; checked on {record['check_rows']}: precision {record['check_precision']:.4f}, recall "
                 f"{record['check_recall']:.4f} (its own threshold {record['threshold_check']:.4f})"
                 if "check_rows" in record else ""), flush=True)
        trees, difference = write_trees(model, features, names, out.parent / file)
        flags.append(Flag(trees, threshold))
        records.append({**record, "threshold": threshold, "registered_precision": precision,
                        "registered_recall": recall, "onnx_max_difference": difference})
    result = dataclasses.replace(calibration, flags=tuple(flags),
                                 provenance={**calibration.provenance, "flags": records})
    write_atomically(out, (json.dumps(result.to_dict(), indent=1) + "\n").encode())
    print(f"wrote {out} and {', '.join(r['file'] for r in records)} beside it")


def fit_thresholds(args) -> None:
    """Sets the thresholds of the calibration's search flags (SEARCH_FLAGS, as fit-flag-search
    wrote them) on validation runs of the shipped search that no flag was fitted on: each one
    judges the results it would judge in use (with viewpoints: those whose clouds both have one;
    without: every result, the free-space checks left out, as it was fitted), and its threshold
    becomes the higher of its fitted one and scene_bootstrap_threshold's on them, so that a
    threshold is only ever raised. Refuses runs of a set a flag was fitted on."""
    import dataclasses

    calibration = Calibration.load(Path(args.calibration))
    records = calibration.provenance.get("flags", [])
    if len(calibration.flags) != len(SEARCH_FLAGS) or len(records) != len(SEARCH_FLAGS):
        raise SystemExit(f"{args.calibration} has no search flags of fit-flag-search to set thresholds for")
    figures, evidence, right, groups = _search_rows(args.runs)
    sets = sorted({g.split("|")[0] for g in groups})
    flags, updated = [], []
    judged_confidences = search_flag_confidences(calibration, figures, evidence)
    for flag, record, (file, *_), (judged, confidences) in zip(calibration.flags, records, SEARCH_FLAGS,
                                                                judged_confidences, strict=True):
        if "threshold_fitted" in record:
            raise SystemExit(f"{file}'s threshold was already set on {record.get('thresholded_on')}: start from "
                             "fit-flag-search's calibration, with every fresh run at once")
        fitted_on = set(record.get("fitted_on", [])) | set(record.get("checked_on", []))
        if fitted_on & set(sets):
            raise SystemExit(f"{file} was fitted or checked on {sorted(fitted_on & set(sets))}: "
                             "set its threshold on validation pairs it has not seen")
        labels, scenes = right[judged], groups[judged]
        scene_count = len(np.unique(scenes))
        bootstrap = scene_bootstrap_threshold(confidences, labels, scenes, args.confidence, args.draws)
        threshold = max(flag.threshold, bootstrap)
        precision, recall = _precision_recall(confidences, labels, threshold)
        fitted_precision, fitted_recall = _precision_recall(confidences, labels, flag.threshold)
        print(f"{file}: {int(judged.sum())} results of {scene_count} scenes, {labels.mean():.1%} right; "
              f"at the fitted threshold {flag.threshold:.4f} precision {fitted_precision:.4f}, recall "
              f"{fitted_recall:.4f}; scene bootstrap threshold {bootstrap:.4f}; set {threshold:.4f}: precision "
              f"{precision:.4f}, recall {recall:.4f}", flush=True)
        flags.append(dataclasses.replace(flag, threshold=threshold))
        updated.append({**record, "threshold": threshold, "threshold_fitted": flag.threshold,
                        "threshold_rule": record["threshold_rule"] + f"; then raised where lower than the threshold at "
                                          f"which precision >= {TARGET_PRECISION} in {args.confidence:.0%} of "
                                          f"{args.draws} resamplings of the scenes of results not fitted on",
                        "thresholded_on": sets, "threshold_rows": int(judged.sum()),
                        "threshold_scenes": scene_count, "threshold_bootstrap": bootstrap,
                        "threshold_confidence": args.confidence, "threshold_draws": args.draws,
                        "threshold_precision": precision, "threshold_recall": recall,
                        "date_threshold": time.strftime("%Y-%m-%d")})
    result = dataclasses.replace(calibration, flags=tuple(flags),
                                 provenance={**calibration.provenance, "flags": updated})
    write_atomically(Path(args.out), (json.dumps(result.to_dict(), indent=1) + "\n").encode())
    print(f"wrote {args.out} (the flags' graphs unchanged: copy them beside it)")


def fit_flag_boosted(args) -> None:
    """Replaces the calibration's free-space flag (what `registered` and `confidence` read where
    both clouds have a viewpoint) by gradient-boosted trees over all eleven features, fitted on
    the returned results of validation runs; its threshold from probabilities out of fold by
    scene, where the precision's lower bound at --z reaches the target (0, the shipped flag's
    rule: the precision itself). The trees are written as an ONNX graph
    (skl2onnx; onnxruntime runs it) beside --out, and must give sklearn's probabilities."""
    import dataclasses

    calibration = Calibration.load(Path(args.calibration))
    features, right, groups = eval_rows(args.runs)
    viewed = np.all(np.isfinite(features), axis=1)
    features, right, groups = features[viewed], right[viewed], groups[viewed]
    held_out = boosted_out_of_fold(features, right, groups)
    threshold = registered_threshold(held_out, right, args.z)
    precision, recall = _precision_recall(held_out, right, threshold)
    print(f"{len(right)} returned results with both viewpoints ({(~viewed).sum()} without, left to the plain flag), "
          f"{right.mean():.1%} right; threshold {threshold:.4f}: out of fold by scene precision {precision:.4f}, "
          f"recall {recall:.4f}")
    out = Path(args.out)
    trees, difference = write_trees(boosted_flag(features, right), features, FEATURE_NAMES, out.parent / BOOSTED_FLAG_FILE)
    provenance = {**calibration.provenance, "flag_free_space": {
        "model": f"HistGradientBoostingClassifier {BOOSTED_FLAG}", "features": list(FEATURE_NAMES),
        "fitted_on": sorted({g.split("|")[0] for g in groups}), "rows": int(len(right)), "date": time.strftime("%Y-%m-%d"),
        "threshold_rule": f"gap-middle, precision's Wilson lower bound at z = {args.z} >= {TARGET_PRECISION}, "
                          "on probabilities out of fold by scene (10 folds)",
        "registered_precision": precision, "registered_recall": recall, "onnx_max_difference": difference}}
    result = dataclasses.replace(calibration, flag_free_space=trees, registered_threshold_free_space=threshold,
                                 provenance=provenance)
    write_atomically(out, (json.dumps(result.to_dict(), indent=1) + "\n").encode())
    print(f"wrote {out} and {out.parent / BOOSTED_FLAG_FILE} (largest difference to sklearn {difference:.1e})")


def fit_screen(args) -> None:
    """Refits the screening models (the plain one and the free-space one stacked on it) on every
    screened prior of the records, base-LGR runners-up included, and sets the search's
    `alternatives` and `refine_top`: the verdict, the flag and the accept threshold stay as they
    were, so the pairs the first chain settles are settled as before. Prints the search replayed
    with each setting, the screens refitted without each tenth of the scenes (10 folds by scene)
    and replayed on their pairs, beside the oracle of the candidates that setting makes."""
    import dataclasses

    calibration = Calibration.load(Path(args.calibration))
    runtime = Runtime.load(args.bundle)
    records = _with_free_space(_records(args.records), runtime, Path(args.cache) if args.cache else None)

    def screens(rows: list[dict]) -> dict:
        priors = [c for r in rows for c in r["candidates"] if c.get("screen_features")]
        screen, _ = _logistic(priors, "screen_features", quiet=True)
        stacked, _ = _stacked(screen, [c for c in priors if _has_free_space(c["screen_features"])],
                              "screen_features", quiet=True)
        return {"screen": screen, "screen_free_space": stacked}

    scenes = sorted({(r["set"], scene_of(r["id"])) for r in records})
    fold_of = {scene: i % 10 for i, scene in
               enumerate(scenes[j] for j in np.random.default_rng(0).permutation(len(scenes)))}
    fold_models = [screens([r for r in records if fold_of[(r["set"], scene_of(r["id"]))] != k]) for k in range(10)]
    hypotheses, _, accept, _ = search_policy(calibration)
    for alternatives in args.try_alternatives:
        for refine_top in args.try_refine_top:
            shipped, _ = replay(records, calibration, hypotheses, refine_top, accept, alternatives)
            selected = chains = 0
            for k in range(10):
                held = [r for r in records if fold_of[(r["set"], scene_of(r["id"]))] == k]
                trial = dataclasses.replace(calibration, **fold_models[k])
                summary, _ = replay(held, trial, hypotheses, refine_top, accept, alternatives)
                selected += summary["selected_rr"] * len(held)
                chains += summary["chains_per_pair"] * len(held)
            print(json.dumps({"alternatives": alternatives, "refine_top": refine_top,
                              "selected_rr_out_of_fold": round(selected / len(records), 4),
                              "chains_per_pair_out_of_fold": round(chains / len(records), 3),
                              "selected_rr_with_the_given_screens": round(shipped["selected_rr"], 4),
                              "oracle_rr": round(shipped["oracle_rr"], 4), "pairs": len(records)}), flush=True)
    if args.out is None:
        return
    fitted = dataclasses.replace(calibration, **screens(records),
                                 search={**calibration.search, "alternatives": args.alternatives,
                                         "refine_top": args.refine_top})
    summary, _ = replay(records, fitted, *search_policy(fitted))
    fitted = dataclasses.replace(fitted, provenance={**fitted.provenance, "screen": {
        "fitted_on": sorted({r["set"] for r in records}), "pairs": len(records),
        "screened_priors": sum(1 for r in records for c in r["candidates"] if c.get("screen_features")),
        "date": time.strftime("%Y-%m-%d"), "search_replay": summary}})
    write_atomically(Path(args.out), (json.dumps(fitted.to_dict(), indent=1) + "\n").encode())
    print(f"in sample {json.dumps(summary)}\nwrote {args.out}")


def replay_report(args) -> None:
    """What the search achieves on exhaustive records of (test) pairs, replayed with calibrations
    fitted elsewhere: the single chain (the first candidate), the selected result, the oracle (any
    refined hypothesis right), the chains a pair, and `registered` (the calibration's flag on the
    selected result's features, as the runtime computes it; "over 15 deg": registered results
    more than 15 degrees off)."""
    runtime = Runtime.load(args.bundle)
    records = _with_free_space(_records(args.records), runtime, Path(args.cache) if args.cache else None)
    truths = {}
    for folder in sorted({r["set"] for r in records}):
        truths.update({(folder, p.id): p.T_target_source for p in load_pair_set(folder).pairs})
    for path in args.calibration:
        calibration = Calibration.load(Path(path))
        summary, returned = replay(records, calibration, *search_policy(calibration))
        right = np.array([c["label"] for c in returned])
        flagged = np.array([calibration.registered(c["features"])[1] for c in returned])
        far = sum(1 for r, c, f in zip(records, returned, flagged, strict=True)
                  if f and relative_rotation_error(np.array(c["transform"]), truths[(r["set"], r["id"])]) > 15)
        print(json.dumps({"calibration": path, "pairs": len(records),
                          "single_chain_rr": round(float(np.mean([r["candidates"][0]["label"] for r in records])), 4),
                          "selected_rr": round(summary["selected_rr"], 4), "oracle_rr": round(summary["oracle_rr"], 4),
                          "chains_per_pair": round(summary["chains_per_pair"], 3),
                          "with_viewpoints": int(sum(_has_free_space(c["features"]) for c in returned)),
                          "registered": int(flagged.sum()),
                          "precision": round(float(right[flagged].mean()), 4) if flagged.any() else None,
                          "recall": round(float(flagged[right].mean()), 4) if right.any() else None,
                          "registered_over_15deg": far}), flush=True)


def report(args) -> None:
    """Precision and recall of `registered` on finished `amr eval --out` runs of the default
    search, recomputed with each calibration (its free-space flag where both clouds have a
    viewpoint): the runs' transforms are what the runtime returns, as the search is unchanged.
    One line a run and calibration; with several runs, one more for them together. The
    free-space checks are computed once a result, whatever the number of calibrations."""
    calibrations = {path: Calibration.load(Path(path)) for path in args.calibration}
    needs_evidence = any(c.uses_search_evidence for c in calibrations.values())
    needs_structure = any(c.uses_structure for c in calibrations.values())
    free_space = FreeSpace(Runtime.load(args.bundle))
    together = {path: [] for path in calibrations}

    def line(run: str, calibration: str, rows: list[tuple]) -> str:
        right = np.array([r[0] for r in rows])
        flagged = np.array([r[1] for r in rows])
        wrong_far = sum(1 for r in rows if r[1] and r[2] is not None and r[2] > 15)
        precision = right[flagged].mean() if flagged.any() else float("nan")
        return json.dumps({"run": run, "calibration": calibration, "pairs": len(rows), "right": int(right.sum()),
                           "registered": int(flagged.sum()), "precision": round(float(precision), 4),
                           "recall": round(float(flagged[right].mean()), 4) if right.any() else None,
                           "registered_over_15deg": wrong_far, "with_viewpoints": int(sum(r[3] for r in rows))})

    for path in args.runs:
        run = json.loads(Path(path).read_text())
        primary = run["summary"]["primary"]
        rotation, seed = run["options"].get("random_rotation_deg"), run["options"].get("seed", 0)
        rows = {name: [] for name in calibrations}
        for row in run["rows"]:
            info = row.get("info") or {}
            if row.get("transform") is None or "log_inliers" not in info:
                for name in calibrations:
                    rows[name].append((False, False, None, False))
                continue
            features = {name: info[name] for name in CHECK_FEATURES}
            checks = free_space.features(run["pairs"], row["id"], row["transform"], rotation, seed)
            evidence = free_space.search_evidence(run, row) if needs_evidence else None
            structure = free_space.structure(run, row) if needs_structure else None
            for name, calibration in calibrations.items():
                searched = (evidence or {}) if calibration.uses_search_evidence else {}
                structured = structure if calibration.uses_structure else {}
                figures = {**features, **(checks or {}), **searched, **structured}
                _, registered = calibration.registered(figures)
                rows[name].append((bool(row["success"][primary]), registered, row["rre_deg"], checks is not None))
        for name in calibrations:
            print(line(path, name, rows[name]), flush=True)
            together[name] += rows[name]
        free_space.save_structures()
    if len(args.runs) > 1:
        for name in calibrations:
            print(line("together", name, together[name]), flush=True)


def install(args) -> None:
    """Lists calibration.json, and the files it reads, in the bundle's manifest with their sha256."""
    import dataclasses

    bundle = Path(args.bundle)
    manifest = load_manifest(bundle, verify=False)  # the calibration is the file being replaced
    calibration = Calibration.load(bundle / "calibration.json")  # refuse to install a file the runtime cannot read
    names = ("calibration.json", *calibration.files)
    files = {**manifest.files, **{name: sha256_of(bundle / name) for name in names}}
    write_manifest(bundle, dataclasses.replace(manifest, files=files, calibration="calibration.json"))
    for name in names:
        print(f"{bundle}: {name} installed, sha256 {files[name][:12]}...")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(required=True)
    p = sub.add_parser("collect")
    p.add_argument("--pairs", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--bundle", default="models/indoor")
    p.add_argument("--hypotheses", type=int, default=12)
    p.add_argument("--alternatives", type=int, default=None,
                   help="base-LGR runners-up screened (and, exhaustive, refined) beside each frame's winner "
                        "(default: the bundle calibration's search)")
    p.add_argument("--part", default="0/1", help="K/N: every N-th pair from the K-th, to split a run")
    p.add_argument("--ids", help="a JSON list of [pair set, pair id]: only those pairs of --pairs")
    p.add_argument("--policy", action="store_true",
                   help="run the bundle's search as it is (not exhaustive): the records hold what the runtime "
                        "refined and returned, and `replay` of them with its calibration returns the same")
    p.add_argument("--criterion", choices=("rmse", "kitti"), default="rmse",
                   help="a candidate's label: 3DMatch's RMSE rule (default) or KITTI's RRE < 5 deg, RTE < 2 m")
    p.set_defaults(func=collect)
    p = sub.add_parser("fit")
    p.add_argument("--records", nargs="+", required=True)
    p.add_argument("--scale-from", nargs="*", default=[])
    p.add_argument("--returned", nargs="*", default=[],
                   help="amr eval --out runs of the default search on further validation pairs, for the flag")
    p.add_argument("--out", required=True)
    p.add_argument("--bundle", default="models/indoor")
    p.add_argument("--hypotheses", type=int, default=12)
    p.add_argument("--refine-top", type=int, default=2)
    p.add_argument("--accept", type=float, default=0.9)
    p.set_defaults(func=fit)
    p = sub.add_parser("fit-free-space", help="add the free-space verdict and flag to a fitted calibration")
    p.add_argument("--calibration", required=True)
    p.add_argument("--records", nargs="+", required=True)
    p.add_argument("--cache", help="JSON lines file keeping the records' free-space checks between fits")
    p.add_argument("--bundle", default="models/indoor")
    p.add_argument("--out", required=True)
    p.set_defaults(func=fit_free_space)
    p = sub.add_parser("fit-flag-boosted", help="the free-space flag as boosted trees over eleven features (ONNX)")
    p.add_argument("--calibration", required=True)
    p.add_argument("--runs", nargs="+", required=True, help="amr eval --out runs of the shipped search on validation pairs")
    p.add_argument("--out", required=True, help="the calibration written; flag_free_space.onnx goes beside it")
    p.add_argument("--z", type=float, default=0.0,
                   help="the threshold's margin: the precision's Wilson lower bound at this z must reach 98%% "
                        "(0: the precision itself, the shipped flag's rule)")
    p.set_defaults(func=fit_flag_boosted)
    p = sub.add_parser("fit-flag-search", help="add the flags over the search's evidence too (boosted trees, ONNX)")
    p.add_argument("--calibration", required=True)
    p.add_argument("--runs", nargs="+", required=True, help="amr eval --out runs of the shipped search on validation pairs")
    p.add_argument("--check-runs", nargs="*", default=[],
                   help="validation runs not fitted on (e.g. turned sources) whose results must reach the precision too")
    p.add_argument("--out", required=True, help="the calibration written; the flags' graphs go beside it")
    p.set_defaults(func=fit_flag_search)
    p = sub.add_parser("fit-thresholds", help="raise the search flags' thresholds on validation runs not fitted on")
    p.add_argument("--calibration", required=True)
    p.add_argument("--runs", nargs="+", required=True,
                   help="amr eval --out runs of the shipped search on validation pairs no flag was fitted on")
    p.add_argument("--confidence", type=float, default=THRESHOLD_CONFIDENCE)
    p.add_argument("--draws", type=int, default=THRESHOLD_DRAWS)
    p.add_argument("--out", required=True, help="the calibration written (the flags' graphs are not rewritten)")
    p.set_defaults(func=fit_thresholds)
    p = sub.add_parser("fit-screen", help="refit the screens on records with runners-up; set alternatives, refine_top")
    p.add_argument("--calibration", required=True)
    p.add_argument("--records", nargs="+", required=True, help="later files' pairs replace earlier files' records")
    p.add_argument("--cache", help="as fit-free-space's")
    p.add_argument("--bundle", default="models/indoor")
    p.add_argument("--try-alternatives", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--try-refine-top", type=int, nargs="+", default=[2, 3, 4])
    p.add_argument("--alternatives", type=int, default=2, help="the search written (default: the shipped one's)")
    p.add_argument("--refine-top", type=int, default=3)
    p.add_argument("--out", help="write the refitted calibration here (else only the table)")
    p.set_defaults(func=fit_screen)
    p = sub.add_parser("replay", help="the search replayed on exhaustive records with fitted calibrations")
    p.add_argument("--calibration", nargs="+", required=True)
    p.add_argument("--records", nargs="+", required=True)
    p.add_argument("--cache", help="as fit-free-space's")
    p.add_argument("--bundle", default="models/indoor")
    p.set_defaults(func=replay_report)
    p = sub.add_parser("report", help="precision and recall of registered on finished eval runs")
    p.add_argument("--calibration", nargs="+", required=True, help="one or more calibration.json, compared")
    p.add_argument("--runs", nargs="+", required=True)
    p.add_argument("--bundle", default="models/indoor")
    p.set_defaults(func=report)
    p = sub.add_parser("install")
    p.add_argument("--bundle", default="models/indoor")
    p.set_defaults(func=install)
    args = parser.parse_args()
    args.func(args)


if __name__ == "__main__":
    main()
