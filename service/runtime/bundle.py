"""The model bundle: manifest.json, the ONNX graphs and the model card, verified before use.

Layout (one folder per bundle under models/):

    manifest.json   format version, K, preprocessing, structure-embedding and chain settings,
                    graphs, sha256 of files
    backbone.onnx   once per cloud
    step_0.onnx     the base head (X_0)
    step_k.onnx     the step heads f_1..f_K
    calibration.json  optional: the verification model behind `registered` and `confidence`,
                    the hypothesis-search defaults and the automatic-scale range
    bundle.sha256   sha256 of every other file, manifest.json included (rewritten with the
                    manifest); checked at load with the manifest's own list
    MODEL_CARD.md   training data and budget, measured results, limits

A bundle whose format version is not this runtime's, whose files are missing or do not
match their sha256, or whose manifest does not match bundle.sha256, is refused with a `BundleError` that says which file and what to do.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from amr.errors import BundleError, OptionsError
from amr.geometry import LGRConfig, PreprocessConfig
from amr.geometry.structure import StructureConfig
from amr.options import MAX_STEPS

from .. import models as _shipped_models
from .chain import ChainConfig

# 2: the heads read the structure-embedding codes (codes.onnx, once per cloud) instead of
# recomputing them from points_c in every step.
# 3: the codes come from numpy (amr.geometry.structure, settings under "structure"), about
# 4x faster than codes.onnx; the graph is gone.
# 4: "structure" may carry a code_basis: the heads read the codes projected onto it
# (bench/project_structure_codes.py). Version 3 bundles read as before (no basis).
FORMAT_VERSION = 4
READABLE_FORMAT_VERSIONS = (3, 4)
MANIFEST_NAME = "manifest.json"
# sha256 of every file of the bundle, the manifest included (sha256sum's format), rewritten with
# the manifest: an edited manifest (limits, chain settings) is refused like an edited graph
CHECKSUMS_NAME = "bundle.sha256"
# The shipped bundle: package data of amr.models (the checkout's models/ in an editable install).
DEFAULT_BUNDLE = Path(_shipped_models.__file__).resolve().parent / "indoor"


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class GraphSpec:
    """One ONNX graph: its file, the step model it implements (None for the backbone), and its
    input names in order."""

    file: str
    inputs: tuple[str, ...]
    step_model: int | None = None


@dataclass(frozen=True)
class Limits:
    """What the bundle admits: raw points per cloud (before voxelisation) and superpoints per
    cloud (the transformer's pairwise embedding grows with their square)."""

    max_points: int = 2_000_000
    max_superpoints: int = 1200
    min_points: int = 100


@dataclass(frozen=True)
class Manifest:
    """What a bundle declares. `mode` "amr": step model k runs at step k; "peal": one step model
    runs at every step. `default_steps`: K when the caller does not say. `structure`: how the
    heads' structure-embedding codes are computed from the superpoints."""

    name: str
    version: str
    preprocess: PreprocessConfig
    chain: ChainConfig
    structure: StructureConfig
    backbone: GraphSpec
    steps: tuple[GraphSpec, ...]
    files: dict[str, str]
    mode: str = "amr"
    default_steps: int = 0
    reference_voxel: float = 0.025
    level_clouds: bool = False
    limits: Limits = field(default_factory=Limits)
    provenance: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    calibration: str | None = None

    @property
    def num_step_models(self) -> int:
        return len(self.steps) - 1  # steps[0] is the base head

    def schedule(self, steps: int) -> tuple[int, ...]:
        """The step models run for `steps` refinement steps (at most MAX_STEPS: a chain converges
        in a few, and an unbounded count would let one request allocate without limit)."""
        if not 0 <= steps <= MAX_STEPS:
            raise OptionsError(f"steps must be in 0..{MAX_STEPS}, got {steps}")
        if self.mode == "peal":
            return (1,) * steps if self.num_step_models else ()
        if steps > self.num_step_models:
            raise OptionsError(f"this bundle has {self.num_step_models} step models; {steps} steps were asked for")
        return tuple(range(1, steps + 1))

    def to_dict(self) -> dict:
        chain = asdict(self.chain)
        chain.pop("preprocess")
        return {
            "format_version": self.format_version, "name": self.name, "version": self.version, "mode": self.mode,
            "default_steps": self.default_steps, "reference_voxel": self.reference_voxel,
            "level_clouds": self.level_clouds, "preprocess": asdict(self.preprocess), "structure": asdict(self.structure), "chain": chain,
            "limits": asdict(self.limits),
            "graphs": {"backbone": asdict(self.backbone), "steps": [asdict(s) for s in self.steps]},
            "files": dict(self.files), "provenance": self.provenance, "calibration": self.calibration,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Manifest:
        version = data.get("format_version")
        if version not in READABLE_FORMAT_VERSIONS:
            raise BundleError(f"bundle format version {version!r}; this runtime reads versions "
                              f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))}: "
                              "re-export the bundle with `amr export` from this checkout")
        try:
            preprocess = dict(data["preprocess"])
            preprocess["neighbor_limits"] = tuple(preprocess["neighbor_limits"])
            preprocess = PreprocessConfig(**preprocess)
            chain = dict(data["chain"])
            lgr = LGRConfig(**chain.pop("lgr"))
            graphs = data["graphs"]
            return cls(
                name=data["name"], version=data["version"], mode=data.get("mode", "amr"),
                default_steps=int(data.get("default_steps", 0)),
                reference_voxel=float(data.get("reference_voxel", 0.025)),
                level_clouds=bool(data.get("level_clouds", False)),
                preprocess=preprocess, chain=ChainConfig(preprocess=preprocess, lgr=lgr, **chain),
                structure=_structure(data["structure"], version),
                limits=Limits(**data.get("limits", {})),
                backbone=GraphSpec(graphs["backbone"]["file"], tuple(graphs["backbone"]["inputs"])),
                steps=tuple(GraphSpec(g["file"], tuple(g["inputs"]), g["step_model"]) for g in graphs["steps"]),
                files=dict(data["files"]), provenance=dict(data.get("provenance", {})),
                calibration=data.get("calibration"),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BundleError(f"the manifest is malformed ({type(exc).__name__}: {exc})") from exc


def _structure(data: dict, version: int) -> StructureConfig:
    if version < 4 and data.get("code_basis") is not None:
        raise ValueError("a code_basis needs format version 4")
    return StructureConfig(**data)


def write_manifest(directory: Path, manifest: Manifest) -> Path:
    """Writes manifest.json and seals the bundle (bundle.sha256 over every file, the new manifest
    included)."""
    path = Path(directory) / MANIFEST_NAME
    path.write_text(json.dumps(manifest.to_dict(), indent=2) + "\n")
    seal_bundle(directory)
    return path


def seal_bundle(directory: Path) -> Path:
    """(Re)writes bundle.sha256: `sha256  name` for every file of the bundle folder but itself."""
    directory = Path(directory)
    names = sorted(p.name for p in directory.iterdir() if p.is_file() and p.name != CHECKSUMS_NAME)
    path = directory / CHECKSUMS_NAME
    path.write_text("".join(f"{sha256_of(directory / name)}  {name}\n" for name in names))
    return path


def _check_file(directory: Path, name: str, expected: str, source: str) -> None:
    file = directory / name
    if not file.is_file():
        raise BundleError(f"bundle file {name} is missing from {directory}")
    actual = sha256_of(file)
    if actual != expected:
        raise BundleError(f"bundle file {name} is corrupt: sha256 {actual[:12]}... where {source} says "
                          f"{expected[:12]}...; re-fetch or re-export the bundle")


def verify_seal(directory: Path) -> None:
    """Checks every file bundle.sha256 lists, manifest.json among them."""
    path = Path(directory) / CHECKSUMS_NAME
    if not path.is_file():
        raise BundleError(f"no {CHECKSUMS_NAME} in {directory}: the bundle is not sealed; re-export it, or seal it "
                          "with `python -c \"from amr.runtime.bundle import seal_bundle; seal_bundle('DIR')\"` "
                          "if its files are known good")
    entries = {}
    for line in path.read_text().splitlines():
        expected, sep, name = line.partition("  ")
        if not sep or len(expected) != 64:
            raise BundleError(f"{path} is malformed at {line!r}")
        entries[name] = expected
    if MANIFEST_NAME not in entries:
        raise BundleError(f"{path} does not cover {MANIFEST_NAME}")
    for name, expected in entries.items():
        _check_file(Path(directory), name, expected, CHECKSUMS_NAME)


def load_manifest(directory: Path, verify: bool = True) -> Manifest:
    """Reads and (by default) verifies a bundle: every listed file present with its sha256."""
    directory = Path(directory)
    path = directory / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(f"no {MANIFEST_NAME} in {directory}: not a model bundle (export one with `amr export`)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{path} is not valid JSON: {exc}") from exc
    manifest = Manifest.from_dict(data)
    needed = {manifest.backbone.file, *(s.file for s in manifest.steps)}
    if manifest.calibration is not None:
        needed.add(manifest.calibration)
    unlisted = needed - set(manifest.files)
    if unlisted:
        raise BundleError(f"the manifest lists no sha256 for {sorted(unlisted)}")
    if verify:
        for name, expected in manifest.files.items():
            _check_file(directory, name, expected, "the manifest")
        verify_seal(directory)
    return manifest
