"""Synthetic indoor scenes and Kinect-like scans, paired at controlled overlap (issue 3).

Pipeline: `scene.build_scene` (floor plan, walls with doors and windows,
furniture, clutter; an open3d ray-casting mesh) -> `trajectory.handheld_walk`
(a hand-held scanning walk) -> `sensor.render_fragment` (ray-cast depth frames
with Kinect noise and missing returns, TSDF-fused into a fragment in its
first camera's frame, 2.5 cm) -> `generate.generate_pair_set` (pairs whose
overlap fills equal bins, written with amr.io.pairsets). Everything is
seeded per scene (seeds.py). No torch here.

    from amr.export.data.synth import generate_pair_set, build_benchmark
    generate_pair_set("data/synth/train", "train", n_pairs=1000, seed=0)
    build_benchmark("synth-match", "data/benchmarks", "test")

Names are imported lazily, so `amr --help` (which imports the CLI module)
does not load numpy, scipy or open3d.
"""

from importlib import import_module

_EXPORTS = {
    "BENCHMARKS": "benchmarks", "BenchmarkSpec": "benchmarks", "benchmark_dir": "benchmarks",
    "build_benchmark": "benchmarks",
    "add_synth_arguments": "cli", "run_synth": "cli",
    "FragmentConfig": "config", "PairConfig": "config", "SceneConfig": "config", "SensorConfig": "config",
    "SynthConfig": "config", "TrajectoryConfig": "config",
    "SceneFragments": "generate", "Summary": "generate", "generate_pair_set": "generate",
    "scene_fragments": "generate",
    "Scene": "scene", "build_scene": "scene",
    "SPLIT_CODES": "seeds", "scene_id": "seeds", "scene_key": "seeds",
    "DepthDistortion": "sensor", "Fragment": "sensor", "render_fragment": "sensor",
    "Walk": "trajectory", "fragment_windows": "trajectory", "handheld_walk": "trajectory",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
