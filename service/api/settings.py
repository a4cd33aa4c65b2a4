"""The HTTP service's settings, read from `AMR_*` environment variables (pydantic-settings).

Every field is documented in docs/API.md; `amr serve --bundle` sets AMR_BUNDLE for its workers,
`--model-repository` and `--models` AMR_MODEL_REPOSITORY and AMR_MODELS.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1 << 20


class ApiSettings(BaseSettings):
    """Settings of one server process (each uvicorn worker reads its own copy)."""

    model_config = SettingsConfigDict(env_prefix="AMR_", extra="ignore", frozen=True)

    bundle: Path | None = Field(
        None, description="serve this one bundle folder (AMR_BUNDLE) instead of a model repository")
    model_repository: Path | None = Field(
        None, description="folder whose subfolders are bundles, every one served (AMR_MODEL_REPOSITORY); unset: "
                          "the shipped models/ folder (unless AMR_BUNDLE is set)")
    models: str | None = Field(
        None, description="comma-separated names of the repository's models to serve (AMR_MODELS); unset: all")
    api_key: SecretStr | None = Field(
        None, description="when set (AMR_API_KEY), every route but /v2/health/* needs it, as "
                          "`X-API-Key: KEY` or `Authorization: Bearer KEY`; empty means unset")
    threads: int = Field(1, ge=1, description="onnxruntime intra-op threads per session (AMR_THREADS)")
    max_concurrency: int = Field(
        2, ge=1, description="registrations computed at once per worker (AMR_MAX_CONCURRENCY); "
                             "about cores / AMR_THREADS")
    max_queue: int = Field(
        8, ge=0, description="registrations admitted to wait for a free slot (AMR_MAX_QUEUE); "
                             "past that a request gets 503 with Retry-After")
    retry_after_s: int = Field(2, ge=1, description="the Retry-After of a 503, in seconds (AMR_RETRY_AFTER_S)")
    request_timeout_s: float = Field(
        120.0, gt=0, description="per-request limit on decoding, queueing and computing, in seconds; "
                                 "past it the request gets 504 (AMR_REQUEST_TIMEOUT_S)")
    body_timeout_s: float = Field(
        30.0, gt=0, description="longest wait for the next part of a request body, in seconds; past it the "
                                "request gets 408 and the connection is closed (AMR_BODY_TIMEOUT_S)")
    max_body_bytes: int = Field(
        64 * MIB, ge=1024, description="largest request body, counted while it is read; larger gets 413 "
                                       "(AMR_MAX_BODY_BYTES)")
    max_points: int | None = Field(
        None, ge=1, description="most points per cloud (AMR_MAX_POINTS); never above the bundle's limit")
    warmup: bool = Field(True, description="run every ONNX session once before reporting ready (AMR_WARMUP)")
    verify_bundle: bool = Field(True, description="check the bundle's sha256 sums at load (AMR_VERIFY_BUNDLE)")

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_no_key(cls, value):
        # `AMR_API_KEY=` in a compose file or a unit means "no key", not "the empty key".
        return None if value in ("", None) else value

    @model_validator(mode="after")
    def _one_source_of_models(self):
        if self.bundle is not None and (self.model_repository is not None or self.models):
            raise ValueError("AMR_BUNDLE serves one bundle; it cannot be combined with AMR_MODEL_REPOSITORY or "
                             "AMR_MODELS")
        return self

    def api_key_value(self) -> str | None:
        return self.api_key.get_secret_value() if self.api_key is not None else None
