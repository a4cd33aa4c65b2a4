"""The model repository: a folder whose subfolders are bundles, each served under its manifest's name.

Triton and KServe serve every model of a repository folder; `amr serve` does the same with
the shipped `models/` folder by default. A bundle's name is the `name` of its manifest (what
`/v2/models/{name}` and a response's `model.name` say), so renaming a folder does not rename
a model. Finding the bundles reads each manifest.json only: verifying the sha256 sums and
loading the ONNX sessions is the runtime's work, done later (the server does it in the
background).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from amr.errors import BundleError

from .bundle import DEFAULT_BUNDLE, MANIFEST_NAME, Manifest, load_manifest

# The shipped repository: the folder that holds the default bundle.
DEFAULT_REPOSITORY = DEFAULT_BUNDLE.parent
# The model a request gets when it names none, when the repository has it.
DEFAULT_MODEL = DEFAULT_BUNDLE.name


@dataclass(frozen=True)
class BundleRef:
    """One bundle of a repository, before it is loaded.

    manifest: read but not verified (None when it cannot be read: the bundle is still listed,
    under its folder's name, so that loading it reports why it fails).
    """

    name: str
    directory: Path
    manifest: Manifest | None

    @property
    def version(self) -> str | None:
        return None if self.manifest is None else self.manifest.version


def read_bundle_ref(directory: Path) -> BundleRef:
    """A bundle folder as a BundleRef, named by its manifest (by the folder when that is unreadable)."""
    directory = Path(directory)
    try:
        manifest = load_manifest(directory, verify=False)
    except BundleError:
        return BundleRef(directory.name, directory, None)
    return BundleRef(manifest.name, directory, manifest)


def discover_bundles(repository: Path | None = None, names: Sequence[str] | None = None) -> list[BundleRef]:
    """The bundles of a repository folder (default: the shipped one), sorted by name, or the
    ones `names` chooses, in that order.

    A bundle is a subfolder holding a manifest.json; other entries (a package's __init__.py,
    __pycache__) are not bundles.

    Raises:
        BundleError: the folder is missing or holds no bundle, two bundles share a name, or a
            chosen name is not among them.
    """
    root = Path(repository) if repository is not None else DEFAULT_REPOSITORY
    if not root.is_dir():
        raise BundleError(f"the model repository {root} is not a folder")
    refs = [read_bundle_ref(folder) for folder in sorted(root.iterdir())
            if folder.is_dir() and (folder / MANIFEST_NAME).is_file()]
    if not refs:
        raise BundleError(f"the model repository {root} holds no bundle (no subfolder with a {MANIFEST_NAME})")
    by_name: dict[str, BundleRef] = {}
    for ref in refs:
        if ref.name in by_name:
            raise BundleError(f"two bundles of {root} are named {ref.name!r} ({by_name[ref.name].directory.name} "
                              f"and {ref.directory.name}); a model name must be unique")
        by_name[ref.name] = ref
    if names is None:
        return sorted(by_name.values(), key=lambda ref: ref.name)
    missing = [name for name in names if name not in by_name]
    if missing:
        raise BundleError(f"the model repository {root} has no model {', '.join(map(repr, missing))}; it has "
                          f"{', '.join(sorted(by_name))}")
    return [by_name[name] for name in dict.fromkeys(names)]


def bundle_named(name: str, repository: Path | None = None) -> Path:
    """The folder of the bundle called `name` in the repository (default: the shipped one)."""
    return discover_bundles(repository, [name])[0].directory


def default_model(names: Sequence[str]) -> str:
    """The model a request that names none gets: `indoor` when served, else the first of `names`."""
    if not names:
        raise BundleError("no model is served")
    return DEFAULT_MODEL if DEFAULT_MODEL in names else names[0]


def parse_model_list(text: str | None) -> list[str] | None:
    """`a,b` (a flag or AMR_MODELS) as ["a", "b"]; None or blank: every model."""
    if text is None or not text.strip():
        return None
    return [name.strip() for name in text.split(",") if name.strip()]
