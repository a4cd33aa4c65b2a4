"""A copy of a bundle whose chain stops at another tolerance: the step that moves the estimate by
less than both ends the chain (ChainConfig.stop_rotation_deg, .stop_translation; model units).

    .venv/bin/python bench/set_stop_tolerance.py --bundle models/indoor --out DIR \\
        --rotation-deg 1.0 --translation 0.03 [--note "chosen on ..."]

Only manifest.json changes (the chain settings, a `+stopR` version suffix and a provenance
entry with the previous tolerance); the bundle is sealed again. The tolerance trades steps for
accuracy: measure it (amr eval on validation pairs, then the test splits) before shipping it.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
from datetime import date
from pathlib import Path

from amr.runtime.bundle import load_manifest, write_manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--rotation-deg", type=float, required=True)
    parser.add_argument("--translation", type=float, required=True, help="model units (metres at 2.5 cm)")
    parser.add_argument("--note", default="", help="how the tolerance was chosen, for the provenance")
    args = parser.parse_args()
    if args.out.exists():
        raise SystemExit(f"{args.out} exists; remove it first")
    manifest = load_manifest(args.bundle)
    shutil.copytree(args.bundle, args.out)
    before = manifest.chain
    chain = dataclasses.replace(before, stop_rotation_deg=args.rotation_deg, stop_translation=args.translation)
    provenance = {**manifest.provenance, "stop_tolerance": {
        "from": [before.stop_rotation_deg, before.stop_translation],
        "to": [args.rotation_deg, args.translation], "date": date.today().isoformat(), "note": args.note}}
    write_manifest(args.out, dataclasses.replace(manifest, chain=chain, provenance=provenance,
                                                 version=f"{manifest.version}+stop{args.rotation_deg:g}"))
    load_manifest(args.out)  # sealed and verifiable
    print(f"{args.out}: stops below {args.rotation_deg:g} deg and {args.translation:g} (was "
          f"{before.stop_rotation_deg:g} deg and {before.stop_translation:g})")


if __name__ == "__main__":
    main()
