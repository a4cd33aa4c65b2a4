"""`amr serve`: uvicorn running the app factory, with the `amr` loggers beside uvicorn's."""

from __future__ import annotations

import copy
import os
from pathlib import Path

from .settings import ApiSettings

APP_FACTORY = "service.api.app:create_app"


def log_config(level: str) -> dict:
    """uvicorn's logging configuration plus the service's own `amr` loggers."""
    from uvicorn.config import LOGGING_CONFIG

    config = copy.deepcopy(LOGGING_CONFIG)
    config["loggers"]["amr"] = {"handlers": ["default"], "level": level.upper(), "propagate": False}
    return config


def serve(host: str, port: int, workers: int = 1, bundle: Path | None = None, log_level: str = "info") -> int:
    """Runs the server until SIGINT/SIGTERM (in-flight requests are given the request timeout to
    finish). Settings come from AMR_* variables; `bundle` sets AMR_BUNDLE for every worker."""
    import uvicorn

    if bundle is not None:
        os.environ["AMR_BUNDLE"] = str(Path(bundle).resolve())
    settings = ApiSettings()  # fail here, once, with pydantic's message, rather than in each worker
    uvicorn.run(APP_FACTORY, factory=True, host=host, port=port, workers=workers, log_level=log_level,
                log_config=log_config(log_level), timeout_graceful_shutdown=int(settings.request_timeout_s) + 1)
    return 0
