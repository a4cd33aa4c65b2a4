"""AMR point cloud registration: the torch-free runtime, imported as `amr`.

    import amr
    result = amr.register("source.ply", "target.ply")   # or (N, 3) arrays; options as keywords
    print(result.transform, result.registered, result.confidence)

Everything here runs on numpy, scipy, onnxruntime and open3d only; the torch training side
(`amr.export`) imports from here, never the other way round. The names below load on first
use, so `import amr` stays cheap for code that needs one submodule.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_PUBLIC = {
    "register": "library", "load_model": "library", "read_point_cloud": "library",
    "RegistrationOptions": "options", "RegistrationResult": "runtime.runtime", "Runtime": "runtime.runtime",
    "AmrError": "errors", "InputError": "errors", "OptionsError": "errors", "BundleError": "errors",
    "RegistrationError": "errors",
}
__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_PUBLIC[name]}"), name)
    globals()[name] = value
    return value
