"""Issue 17, item 12: the regressions a review slipped past the suite must now fail a test. Each
mutation is applied alone, in place, the named tests run, and the file is restored byte for byte
(whatever else happens), so run it on a clean tree:

    .venv/bin/python scripts/mutations.py        # about 10 minutes; prints caught / NOT CAUGHT
"""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTATIONS = [
    ("batch: source and target swapped", "service/batch/workers.py",
     "src, tgt = load_encoding(Path(task.src_cache)), load_encoding(Path(task.tgt_cache))",
     "src, tgt = load_encoding(Path(task.tgt_cache)), load_encoding(Path(task.src_cache))",
     ["tests/test_shipped_bundle.py", "tests/test_batch.py"]),
    ("anchors: radius doubled", "service/geometry/anchors.py",
     "src_matched = matched_point_mask(src_points_f, tgt_tree, transform, radius)",
     "src_matched = matched_point_mask(src_points_f, tgt_tree, transform, 2 * radius)",
     ["tests/test_geometry_registration.py"]),
    ("early stopping: the rotation criterion dropped", "service/runtime/chain.py",
     "if moved_rotation < config.stop_rotation_deg and moved_translation < config.stop_translation:",
     "if moved_translation < config.stop_translation:",
     ["tests/test_amr_steps.py", "tests/test_bundle_runtime.py"]),
    ("AMR_MAX_POINTS not capped at the bundle's limit", "service/api/state.py",
     "max_points=min(cap, bundle_limits.max_points))", "max_points=cap)",
     ["tests/test_api.py::test_api_key_guards_every_route_but_health"]),
    ("the 400 error code changed", "service/api/errors.py", '400: "bad_request",', '400: "bad_input",',
     ["tests/test_api.py::test_bad_inputs_get_a_clear_4xx_and_the_server_stays_up"]),
]


def main() -> int:
    missed = 0
    for label, name, old, new, tests in MUTATIONS:
        path = ROOT / name
        original = path.read_bytes()
        text = original.decode()
        if text.count(old) != 1:
            print(f"{label}: the code to mutate is not there once ({name}); update this script")
            missed += 1
            continue
        path.write_text(text.replace(old, new))
        try:
            done = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:warnings", *tests],
                                  cwd=ROOT, capture_output=True, text=True)
        finally:
            path.write_bytes(original)
        failed = [line for line in done.stdout.splitlines() if line.startswith("FAILED")]
        print(f"{label}: {'caught by ' + failed[0][7:] if done.returncode and failed else 'NOT CAUGHT'}", flush=True)
        missed += not (done.returncode and failed)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
