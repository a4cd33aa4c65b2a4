"""The registration contract: what a caller may choose per registration, in one typed object.

The library (`amr.register(..., **options)`), the CLI (flags and `--config FILE`), the HTTP API
(the JSON `options` object and the upload's form fields), batch and evaluation all build a
`RegistrationOptions`; its validation is the only one. Bounds that depend on a bundle (how many
step models it has) are checked by the runtime against that bundle.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from amr.errors import OptionsError
from amr.geometry.transforms import check_rigid

# A chain converges in a few steps; an unbounded count would let one request allocate without limit.
MAX_STEPS = 32
# The octahedral group: 24 rotations cover every turn of the source to within 62.8 degrees.
MAX_HYPOTHESES = 24
REFINE_METHODS = ("icp", "gicp")
# the optional library each refinement needs, and the extra that installs it
REFINE_LIBRARIES = {"icp": ("open3d", "classical"), "gicp": ("small_gicp", "gicp")}

Matrix4 = Annotated[list[list[float]], Field(min_length=4, max_length=4,
                                             description="4x4, row-major (rows of the matrix)")]


class RegistrationOptions(BaseModel):
    """What a caller may choose per registration.

    steps: refinement steps K (None: the bundle's default; 0: the base estimate alone).
    voxel_size: the data's equivalent of the model's reference voxel (2.5 cm for the indoor
        bundles, 0.5 m for outdoor; `Manifest.reference_voxel`), in the data's units; or unit_scale: metres per data unit (0.001 for
        millimetres). At most one; neither: automatic scale from the clouds
        (`amr.runtime.scale`).
    init: (4, 4) rigid initial transform (source into target) used as X_0 instead of the base
        model's estimate.
    refine: None, "icp" (open3d point-to-plane) or "gicp" (small_gicp VGICP) after the chain.
    hypotheses: rotations of the source tried when the first result is not confidently right
        (None: the bundle's calibrated default; 1: the single chain alone).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    steps: int | None = Field(None, ge=0, le=MAX_STEPS, description="refinement steps K; default the model's (see "
                              "/v2/models/{name}); 0 gives the base estimate alone")
    voxel_size: float | None = Field(None, gt=0, allow_inf_nan=False,
                                     description="the data's equivalent of the model's reference voxel (indoor 2.5 cm, "
                                                 "outdoor 0.5 m: see /v2/models/{name}), "
                                                 "in the data's units (0.002 for a 15 cm object)")
    unit_scale: float | None = Field(None, gt=0, allow_inf_nan=False,
                                     description="metres per data unit (0.001 for millimetres); give this "
                                                 "or voxel_size, not both; neither: automatic scale from "
                                                 "the clouds (see `scale` in the response)")
    init: Matrix4 | None = Field(None, description="initial transform X_0 (source into target, row-major "
                                                   "4x4, rigid) used instead of the base model's estimate")
    refine: Literal["icp", "gicp"] | None = Field(None, description="classical refinement after the chain: "
                                                  "point-to-plane ICP or VGICP")
    hypotheses: int | None = Field(None, ge=1, le=MAX_HYPOTHESES,
                                   description="source rotations tried when the first result is not "
                                               "confidently right; default the model's; 1: one chain only")

    @field_validator("init", mode="before")
    @classmethod
    def _array_init(cls, value: Any) -> Any:
        # Library callers pass numpy arrays; the model keeps plain lists (JSON, hashing, repr).
        return value.tolist() if isinstance(value, np.ndarray) else value

    @field_validator("init")
    @classmethod
    def _rigid_init(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is not None:
            check_rigid(value, "init")  # a ValueError: pydantic reports it with the field's name
        return value

    @model_validator(mode="after")
    def _one_unit(self) -> RegistrationOptions:
        if self.voxel_size is not None and self.unit_scale is not None:
            raise ValueError("give voxel_size or unit_scale, not both")
        return self

    @property
    def init_matrix(self) -> np.ndarray | None:
        """init as a (4, 4) float64 array, or None."""
        return None if self.init is None else np.asarray(self.init, dtype=np.float64)

    def __init__(self, **values: Any) -> None:
        # Direct construction (library, CLI, batch) raises the package's own OptionsError, with
        # every problem in one line; the HTTP API validates its request bodies through pydantic's
        # own path and keeps the per-field details.
        try:
            super().__init__(**values)
        except ValidationError as exc:
            raise OptionsError(describe_errors(exc)) from None

    @classmethod
    def from_file(cls, path: str | Path, **overrides: Any) -> RegistrationOptions:
        """Options from a TOML (.toml) or YAML (.yaml/.yml) file, a table of the fields above;
        `overrides` (flags given besides the file, None left out) take precedence."""
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise OptionsError(f"{path}: cannot read the options file ({exc.strerror or exc})") from None
        suffix = path.suffix.lower()
        try:
            if suffix == ".toml":
                import tomllib

                data = tomllib.loads(text)
            elif suffix in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(text)
            elif suffix == ".json":
                data = json.loads(text)
            else:
                raise OptionsError(f"{path}: options files are .toml, .yaml/.yml or .json, not '{suffix}'")
        except OptionsError:
            raise
        except Exception as exc:  # each parser has its own error type; all mean "not this format"
            raise OptionsError(f"{path}: not valid {suffix.lstrip('.').upper()} ({exc})") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise OptionsError(f"{path}: expected a table of options, got {type(data).__name__}")
        if overrides.get("voxel_size") is not None or overrides.get("unit_scale") is not None:
            # a scale given as a flag replaces the file's, whichever of the two each names
            data = {k: v for k, v in data.items() if k not in ("voxel_size", "unit_scale")}
        return cls(**{**data, **{k: v for k, v in overrides.items() if v is not None}})


def missing_library(module: str, extra: str, what: str) -> str | None:
    """Why `what` cannot run here (its optional library `module` is not installed), or None."""
    if importlib.util.find_spec(module) is not None:
        return None
    return f"{what} needs {module}, which is not installed here (pip install 'amr-registration[{extra}]')"


def missing_refine_library(method: str | None) -> str | None:
    """Why `refine=method` cannot run here, or None."""
    if method is None:
        return None
    module, extra = REFINE_LIBRARIES[method]
    return missing_library(module, extra, f"refine={method!r}")


def describe_errors(exc: ValidationError) -> str:
    """pydantic's errors as one line: `field: problem; ...` (without the offending input)."""
    parts = []
    for error in exc.errors():
        where = ".".join(str(p) for p in error.get("loc", ()))
        message = str(error.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{where}: {message}" if where else message)
    return "; ".join(parts)
