"""`amr serve`: uvicorn running the app factory, with the `amr` loggers beside uvicorn's, and
uvicorn's HTTP/1.1 protocol answering unparseable requests in the API's error shape."""

from __future__ import annotations

import copy
import json
import os
import uuid
from pathlib import Path

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from .errors import error_content
from .settings import ApiSettings

APP_FACTORY = "amr.api.app:create_app"
HTTP_PROTOCOL = "amr.api.server:JsonErrorH11Protocol"


class JsonErrorH11Protocol(H11Protocol):
    """uvicorn's h11 protocol, except that a request h11 cannot parse (a malformed
    Content-Length, a bad request line or header) gets the API's JSON error shape, not plain
    text. uvicorn answers those before the app sees a request, so no middleware can; this
    overrides uvicorn's `send_400_response` (tests/test_api.py pins it, so an upgrade that
    changes the hook fails there). The answer skips the app: it is not in /metrics."""

    def send_400_response(self, msg: str) -> None:
        request_id = uuid.uuid4().hex
        body = json.dumps(error_content(
            "bad_request", "the request is not valid HTTP/1.1 (for one, a Content-Length that is not a "
                           "decimal byte count); the connection is closed", request_id)).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                   (b"x-request-id", request_id.encode()), (b"connection", b"close")]
        for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"), h11.Data(data=body),
                      h11.EndOfMessage()):
            self.transport.write(self.conn.send(event))
        self.transport.close()


def log_config(level: str) -> dict:
    """uvicorn's logging configuration plus the service's own `amr` loggers."""
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["loggers"]["amr"] = {"handlers": ["default"], "level": level.upper(), "propagate": False}
    return config


def serve(host: str, port: int, workers: int = 1, bundle: Path | None = None, log_level: str = "info",
          model_repository: Path | None = None, models: str | None = None) -> int:
    """Runs the server until SIGINT/SIGTERM (in-flight requests are given the request timeout to
    finish). Settings come from AMR_* variables; `bundle` (one bundle), or `model_repository`
    and `models` (every bundle of a folder, or those named), set them for every worker."""
    import uvicorn

    from amr.runtime.repository import discover_bundles, parse_model_list

    # The flags say where the models are; a variable of the environment for the other way is dropped.
    if bundle is not None:
        os.environ.pop("AMR_MODEL_REPOSITORY", None)
        os.environ.pop("AMR_MODELS", None)
        os.environ["AMR_BUNDLE"] = str(Path(bundle).resolve())
    if model_repository is not None or models is not None:
        os.environ.pop("AMR_BUNDLE", None)
    if model_repository is not None:
        os.environ["AMR_MODEL_REPOSITORY"] = str(Path(model_repository).resolve())
    if models is not None:
        os.environ["AMR_MODELS"] = models
    settings = ApiSettings()  # fail here, once, with pydantic's message, rather than in each worker
    if settings.bundle is None:  # a repository without a chosen model fails here too (BundleError)
        discover_bundles(settings.model_repository, parse_model_list(settings.models))
    uvicorn.run(APP_FACTORY, factory=True, host=host, port=port, workers=workers, log_level=log_level,
                log_config=log_config(log_level), http=HTTP_PROTOCOL,
                timeout_graceful_shutdown=int(settings.request_timeout_s) + 1)
    return 0
