"""Liveness and readiness (Open Inference Protocol), never behind the API key."""

from __future__ import annotations

from fastapi import APIRouter

from .deps import ServedModelsDep
from .examples import error_responses
from .routing import response_example
from .schemas import Liveness, Readiness

router = APIRouter(tags=["health"])


@router.get("/v2/health/live", response_model=Liveness, summary="The process is up",
            responses={200: response_example({"live": True})})
async def live() -> dict:
    return {"live": True}


@router.get("/v2/health/ready", response_model=Readiness,
            summary="Every model is loaded and warmed (503 until then, or if one failed to load)",
            responses={200: response_example({"ready": True}), **error_responses(503)})
async def ready(models: ServedModelsDep) -> dict:
    if not models.ready:
        raise models.not_ready_error()
    return {"ready": True}
