"""Computes the base model's priors on step-training pairs in parts, so two processes share the work.

`amr train steps` computes every prior itself on its first run (one process). On two cores:

    python scripts/step_priors.py --base B --data D1 D2 D3 --part 0/2 &
    python scripts/step_priors.py --base B --data D1 D2 D3 --part 1/2 ; wait
    python scripts/step_priors.py --base B --data D1 D2 D3 --merge

Each part goes through the same `PriorStore` as training, into its own file; `--merge` folds the
parts into the file `amr train steps` reads (the encoded scans are shared on disk as they are).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from amr.export.train.steps import (
    FeatureStore,
    PriorStore,
    StepTrainingConfig,
    file_sha256,
    load_base,
    pair_set_key,
)
from amr.geometry import LGRConfig
from amr.io import write_atomically
from amr.io.pairsets import load_pair_sets
from amr.runtime.chain import ChainConfig


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True)
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--cache", default="runs/cache")
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--part", help="K/N: pairs K, K+N, K+2N, ...")
    group.add_argument("--merge", action="store_true")
    args = parser.parse_args()

    base_path = Path(args.base)
    base, base_config = load_base(base_path)
    features = FeatureStore(base, base_config.preprocess, file_sha256(base_path), Path(args.cache))
    chain = ChainConfig(base_config.preprocess, LGRConfig(), anchor_radius=StepTrainingConfig().anchor_radius)
    name = pair_set_key(args.data)
    store = PriorStore(features, chain, Path(args.cache), name)
    pairs = load_pair_sets(args.data).pairs
    if args.merge:
        for part in sorted(store.file.parent.glob(f"priors_{name}.part*.json")):
            store.priors.update(json.loads(part.read_text()))
        missing = [pair.id for pair in pairs if pair.id not in store.priors]
        if missing:
            raise SystemExit(f"{len(missing)} pairs have no prior yet, e.g. {missing[:3]}")
        store.save()
        print(f"{store.file}: {len(store.priors)} priors")
        return 0
    k, n = (int(x) for x in args.part.split("/"))
    part_file = store.file.with_name(f"priors_{name}.part{k}.json")
    mine = pairs[k::n]
    start = time.perf_counter()
    for i, pair in enumerate(mine):
        store.get(pair)
        if (i + 1) % 50 == 0 or i + 1 == len(mine):
            write_atomically(part_file, json.dumps({p.id: store.priors[p.id] for p in mine[: i + 1]}).encode())
            print(f"  {i + 1}/{len(mine)} pairs, {time.perf_counter() - start:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
