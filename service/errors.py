"""The one error hierarchy of the package: every error it raises on purpose is an `AmrError`.

    AmrError
    ├── InputError        the clouds or files given cannot be used (amr.io.errors refines it)
    ├── OptionsError      a registration option is out of range or contradicts another
    ├── BundleError       the model bundle is missing, corrupt or inconsistent
    └── RegistrationError valid input that the computation still cannot register

Each layer raises its own subclass; only the HTTP API (amr.api.errors) maps them to
statuses, and the CLI to exit code 2. Anything else that escapes is a bug: a 500 with a request
id, never advice about units. InputError and OptionsError are also ValueErrors, so that
pydantic validators can raise them and callers that only know "bad value" still catch them.
"""

from __future__ import annotations


class AmrError(Exception):
    """Base class. `code` is stable and machine-readable (it is the API's error code)."""

    code: str = "amr_error"


class InputError(AmrError, ValueError):
    """The input (a point cloud, a file, a pair list) cannot be used."""

    code = "invalid_input"


class OptionsError(AmrError, ValueError):
    """A registration option is out of range, malformed or contradicts another."""

    code = "invalid_options"


class BundleError(AmrError):
    """The model bundle cannot be loaded or used."""

    code = "model_unavailable"


class RegistrationError(AmrError):
    """The input was valid, but no registration could be computed from it."""

    code = "registration_failed"
