"""Named synthetic benchmarks with fixed seeds, one command each.

| name          | overlap   | test pairs | val pairs | seed |
|---------------|-----------|------------|-----------|------|
| synth-match   | 0.3 - 0.9 | 200        | 100       | 1001 |
| synth-lomatch | 0.1 - 0.3 | 200        | 100       | 1002 |
| synth-lomatch-xl | 0.1 - 0.3 | 800      | -         | 1003 |
| synth-kitti   | (KITTI: frames >= 10 m apart) | 200 | 100 | 2001 |

(3DMatch / 3DLoMatch split their pairs at 30 % overlap the same way.) The
seed is the scene seed inside each split; scenes of different splits never
coincide (see seeds.py) and the two benchmarks use different seeds, so no
scene is shared between any two of the four sets. Benchmarks always use the
default SynthConfig, so a benchmark name means one fixed set of files.

synth-lomatch-xl is four times synth-lomatch's test split on other scenes: on 200 pairs one
RR has a standard error of about 3.4 points, too coarse to tell apart chains that differ by one
or two; on the 1000 pairs of both sets it is about 1.5. It is left out of `all` (it took 11 minutes
to build here, beside a training job) and is built by name.

synth-kitti is outdoor (`domain`): LiDAR sequences in the KITTI odometry layout (outdoor.py), its
pairs KITTI's, at least 10 m apart; the overlap fields do not apply to it. `all` builds the indoor
benchmarks; `--domain outdoor --benchmark all` builds synth-kitti.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .config import SynthConfig
from .generate import Summary, generate_pair_set


@dataclass(frozen=True)
class BenchmarkSpec:
    name: str
    seed: int
    min_overlap: float
    max_overlap: float
    pairs: dict[str, int] = field(default_factory=lambda: {"test": 200, "val": 100})
    in_all: bool = True  # built by `--benchmark all` (of its domain)
    domain: str = "indoor"  # "outdoor": KITTI-layout LiDAR sequences, no overlap bins


BENCHMARKS = {
    "synth-match": BenchmarkSpec("synth-match", 1001, 0.3, 0.9),
    "synth-lomatch": BenchmarkSpec("synth-lomatch", 1002, 0.1, 0.3),
    "synth-lomatch-xl": BenchmarkSpec("synth-lomatch-xl", 1003, 0.1, 0.3, pairs={"test": 800}, in_all=False),
    "synth-kitti": BenchmarkSpec("synth-kitti", 2001, 0.0, 1.0, pairs={"test": 200, "val": 100}, domain="outdoor"),
}


def benchmark_dir(name: str, out: str | Path, split: str) -> Path:
    """Where build_benchmark writes: out/<name>/<split>/ (pairs.json, fragments/, synth.json; outdoor: KITTI layout)."""
    return Path(out) / name / split


def build_benchmark(name: str, out: str | Path, split: str, workers: int = 1, threads: int = 1,
                    progress=None) -> Summary:
    """Builds benchmark `name` (a key of BENCHMARKS) for split 'test' or 'val' under out/.

    Returns a generate.Summary, or for an outdoor benchmark an outdoor.OutdoorSummary.
    """
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; known: {', '.join(sorted(BENCHMARKS))}")
    spec = BENCHMARKS[name]
    if split not in spec.pairs:
        raise ValueError(f"benchmark {name} has splits {sorted(spec.pairs)}, not {split!r}")
    if spec.domain == "outdoor":
        from .outdoor import generate_kitti_set
        from .outdoor_config import OutdoorConfig

        return generate_kitti_set(benchmark_dir(name, out, split), split, spec.pairs[split], spec.seed,
                                  OutdoorConfig(), workers=workers, threads=threads, name=f"{name}-{split}",
                                  progress=progress)
    return generate_pair_set(
        benchmark_dir(name, out, split), split, spec.pairs[split], spec.seed,
        spec.min_overlap, spec.max_overlap, config=SynthConfig(), workers=workers, threads=threads,
        name=f"{name}-{split}", progress=progress,
    )
