"""The Python API: `import amr`, then

    result = amr.register("source.ply", "target.ply", voxel_size=0.002)
    result.transform, result.registered, result.confidence

`register` takes arrays (N, 3) or paths of any readable format, and the registration options
(`amr.RegistrationOptions`) as keywords. The model loads once per bundle and stays loaded; to
register many pairs with one model, or with another bundle, load it yourself:

    model = amr.load_model("models/indoor")
    for a, b in pairs:
        result = model.register(amr.read_point_cloud(a), amr.read_point_cloud(b), amr.RegistrationOptions())
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

import numpy as np

from .io import read_point_cloud as _read_point_cloud
from .options import RegistrationOptions
from .runtime.bundle import DEFAULT_BUNDLE
from .runtime.repository import bundle_named
from .runtime.runtime import RegistrationResult, Runtime

Cloud = np.ndarray | str | os.PathLike


def read_point_cloud(path: str | os.PathLike) -> np.ndarray:
    """A point cloud file (format from its extension) as (N, 3) float64 points in the file's units."""
    return _read_point_cloud(path)


@functools.lru_cache(maxsize=4)
def _cached_model(directory: str, threads: int, tune_allocator: bool) -> Runtime:
    return Runtime.load(directory, threads=threads, tune_allocator=tune_allocator)


def load_model(bundle: str | os.PathLike | None = None, threads: int = 1, tune_allocator: bool = True) -> Runtime:
    """A model bundle, loaded and verified once per process and directory: a bundle folder, or
    the name of a model of the shipped repository (`amr.models`, e.g. "indoor"); default the
    shipped `indoor`. `threads`: onnxruntime threads per graph; `tune_allocator`: see
    amr.runtime.allocator (process-wide malloc thresholds)."""
    if bundle is None:
        directory = DEFAULT_BUNDLE
    elif Path(bundle).is_dir():
        directory = Path(bundle)
    else:
        directory = bundle_named(str(bundle))  # BundleError names the models there are
    return _cached_model(str(directory.resolve()), int(threads), bool(tune_allocator))


def _points(cloud: Cloud, name: str, model: Runtime) -> np.ndarray:
    if isinstance(cloud, str | os.PathLike):
        limits = model.manifest.limits
        return _read_point_cloud(cloud, min_points=limits.min_points, max_points=limits.max_points)
    return model.check_cloud(np.asarray(cloud), name)


def register(source: Cloud, target: Cloud, *, model: Runtime | str | os.PathLike | None = None,
             **options: Any) -> RegistrationResult:
    """Registers source onto target: the transform (4, 4) mapping source points into the target
    frame, `p_target = R @ p_source + t`, in the clouds' units.

    source, target: (N, 3) arrays or point cloud files.
    model: a loaded model (`load_model`), a bundle directory or a model name of the shipped
        repository; default the shipped bundle.
    options: `RegistrationOptions` fields (steps, voxel_size or unit_scale, init, refine,
        hypotheses); an unknown or out-of-range one raises `amr.OptionsError`.

    Raises the `amr.AmrError` family: InputError (unreadable or unusable clouds),
    OptionsError, BundleError.
    """
    registration = RegistrationOptions(**options)
    runtime = model if isinstance(model, Runtime) else load_model(model)
    return runtime.register(_points(source, "source", runtime), _points(target, "target", runtime), registration)
