"""FastAPI dependencies: what a route needs from the app, read from `request.app.state`, where
create_app() keeps the served models, the settings and the metrics.

A route asks for one by annotating a parameter with its alias (`models: ServedModelsDep`). The
dependencies are `async def` so that they run on the event loop: a sync one would wait for a
worker thread, and health calls must not queue behind a busy thread pool.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from .metrics import ApiMetrics
from .settings import ApiSettings
from .state import ServedModels


async def served_models(request: Request) -> ServedModels:
    return request.app.state.models


async def api_settings(request: Request) -> ApiSettings:
    return request.app.state.settings


async def api_metrics(request: Request) -> ApiMetrics:
    return request.app.state.metrics


ServedModelsDep = Annotated[ServedModels, Depends(served_models)]
SettingsDep = Annotated[ApiSettings, Depends(api_settings)]
MetricsDep = Annotated[ApiMetrics, Depends(api_metrics)]
