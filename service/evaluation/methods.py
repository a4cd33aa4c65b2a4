"""A small registry of registration methods, so `amr eval` can run any of them by name.

A method is built from `MethodOptions` by a factory and then called on the two
clouds; the learned models register themselves here the same way as the
classical baselines.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..errors import OptionsError


class UnknownMethodError(OptionsError, KeyError):
    """No registered method has this name (a KeyError too, for callers that look names up)."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0]) if self.args else ""

DEFAULT_VOXEL = 0.025


@dataclass(frozen=True)
class MethodOptions:
    """What every method may be told.

    voxel_size: the scale of the data, in its units: the voxel that plays the
        role of 3DMatch's 2.5 cm for this data. Classical methods sample at it;
        learned models scale the data by 0.025 / voxel_size into their own units.
        None: not given; the bundle's runtime then chooses the scale from the clouds,
        and everything else (classical methods, the scoring) uses 0.025.
    seed: for methods with randomness (RANSAC), so runs repeat.
    extra: method-specific options by name (for example `steps`).
    """

    voxel_size: float | None = None
    seed: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def sampling_voxel(self) -> float:
        """The voxel to sample at: the given one, else 3DMatch's 2.5 cm."""
        return DEFAULT_VOXEL if self.voxel_size is None else float(self.voxel_size)


@dataclass
class MethodResult:
    """transform: (4, 4) float64 source into target; info: figures the method reports."""

    transform: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


class RegistrationMethod(Protocol):
    def __call__(self, src_points: np.ndarray, tgt_points: np.ndarray) -> MethodResult:
        """Registers source (N, 3) onto target (M, 3), both in the data's units."""
        ...


MethodFactory = Callable[[MethodOptions], RegistrationMethod]

_REGISTRY: dict[str, tuple[MethodFactory, str]] = {}


def register_method(name: str, description: str) -> Callable[[MethodFactory], MethodFactory]:
    """Decorator adding a factory to the registry under `name`."""

    def decorate(factory: MethodFactory) -> MethodFactory:
        if name in _REGISTRY:
            raise ValueError(f"method {name!r} is registered twice")
        _REGISTRY[name] = (factory, description)
        return factory

    return decorate


_PLUGINS_LOADED = False


def _load_builtin_methods() -> None:
    """Imports the built-in methods and the `amr.methods` entry points (the torch models of export/).

    Lazy, so `import amr` stays light; a plugin that fails to import is
    listed with the reason instead of breaking the registry.
    """
    global _PLUGINS_LOADED
    from . import builtin_methods  # noqa: F401

    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    from importlib.metadata import entry_points

    for entry in entry_points(group="amr.methods"):
        if entry.name in _REGISTRY:
            continue
        try:
            factory = entry.load()
        except ImportError as exc:
            factory = _unavailable(entry.name, exc)
            _REGISTRY[entry.name] = (factory, f"(unavailable: {exc})")
            continue
        _REGISTRY[entry.name] = (factory, (factory.__doc__ or "").strip().splitlines()[0] if factory.__doc__ else "")


def _unavailable(name: str, exc: Exception) -> MethodFactory:
    def factory(options: MethodOptions):
        raise OptionsError(f"method {name!r} cannot be built here: {exc}")

    return factory


def available_methods() -> dict[str, str]:
    """Method names and one-line descriptions."""
    _load_builtin_methods()
    return {name: description for name, (_, description) in sorted(_REGISTRY.items())}


def resolve_method_name(name: str) -> tuple[str, dict[str, Any]]:
    """A registered name, or a family member: "amr-5" is "amr-K" with steps=5."""
    if name in _REGISTRY:
        return name, {}
    prefix, _, count = name.rpartition("-")
    if prefix and count.isdigit() and f"{prefix}-K" in _REGISTRY:
        return f"{prefix}-K", {"steps": int(count)}
    raise UnknownMethodError(f"unknown method {name!r}; known: {', '.join(sorted(_REGISTRY))} (K = a number of steps)")


def build_method(name: str, options: MethodOptions) -> RegistrationMethod:
    """Builds the method `name` ("amr-5" builds "amr-K" with steps 5); KeyError lists the known names."""
    _load_builtin_methods()
    registered, extra = resolve_method_name(name)
    if extra:
        options = MethodOptions(options.voxel_size, options.seed, {**options.extra, **extra})
    return _REGISTRY[registered][0](options)
