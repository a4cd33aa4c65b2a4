"""Registration: POST /v1/register (JSON) and POST /v1/register/files (multipart upload)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Form, Request

from amr.io import camera_from_text

from .deps import MetricsDep, ServedModelsDep
from .display import display_report
from .errors import request_id_of
from .examples import (
    REGISTER_FORM_EXAMPLES,
    REGISTER_JSON_EXAMPLES,
    REGISTER_RESPONSE_EXAMPLE,
    error_responses,
)
from .metrics import ApiMetrics
from .middleware import STARTED_KEY
from .payloads import parse_register_body, points_from_upload
from .routing import response_example, route_taking
from .schemas import RegisterFilesForm, RegisterResponse
from .state import DecodedPair, ServedModels

# Each route class checks its media type before FastAPI reads the body.
json_router = APIRouter(route_class=route_taking("application/json"))
form_router = APIRouter(route_class=route_taking("multipart/form-data"))

RESPONSES = {200: response_example(REGISTER_RESPONSE_EXAMPLE),
             **error_responses(400, 401, 404, 408, 413, 415, 422, 503, 504)}


def _finite_or_none(value: Any) -> Any:
    """The response with NaN/inf floats as null (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite_or_none(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(item) for item in value]
    return value


async def registered(request: Request, models: ServedModels, metrics: ApiMetrics, decode: Callable[[], DecodedPair],
                     model_name: str | None = None) -> dict:
    # From the request's arrival, so server_s includes reading and parsing the body.
    started = request.scope.get(STARTED_KEY, time.perf_counter())
    result, model, pair, stage_timings = await models.register(decode, model_name)
    payload = result.to_dict()
    payload["timings"] = {**stage_timings, **payload["timings"], "server_s": time.perf_counter() - started}
    payload["num_points"] = {"source": len(pair.source), "target": len(pair.target)}
    payload["request_id"] = request_id_of(request)
    if pair.display_points is not None:
        payload["display"] = display_report(pair.source, pair.target, result, pair.display_points)
    metrics.observe_registration(model.name, payload["timings"], payload["steps"], payload["num_points"])
    return _finite_or_none(payload)


@json_router.post("/v1/register", response_model=RegisterResponse, summary="Register two clouds sent as JSON",
                  description="Clouds as (N, 3) rows or as base64 of little-endian float32 (or float64) with "
                              "their shape; `options` as in the schema. Returns the transform that maps source "
                              "into target (row-major 4x4), R, its quaternion (x, y, z, w), t, every step, "
                              "quality figures, timings per stage and the model's name and version.",
                  responses=RESPONSES, openapi_extra={"requestBody": {"required": True, "content": {
                      "application/json": {"schema": {"$ref": "#/components/schemas/RegisterRequest"},
                                           "examples": REGISTER_JSON_EXAMPLES}}}})
async def register(request: Request, models: ServedModelsDep, metrics: MetricsDep) -> dict:
    # The body is read here and parsed in a worker thread by parse_register_body (not by
    # FastAPI on the event loop): see service/api/payloads.py. The schema is documented by
    # openapi_extra above.
    # The body names its model, perhaps after the clouds: they are read under the loosest
    # limits of the ready models, and the chosen model's are checked once it is known.
    limits = models.parse_limits()
    body = await request.body()

    def decode() -> DecodedPair:
        payload = parse_register_body(body, limits)
        return DecodedPair(payload.source, payload.target, payload.options, payload.model, payload.display_points)

    return await registered(request, models, metrics, decode)


@form_router.post("/v1/register/files", response_model=RegisterResponse, summary="Register two uploaded cloud files",
                  description="multipart/form-data with the files `source` and `target` (PLY, PCD, XYZ/TXT/CSV, "
                              "NPY, KITTI .bin, LAS/LAZ, E57 or 16-bit depth PNG, by extension unless "
                              "`source_format`/`target_format` say) and the options as form fields (`init` as "
                              "JSON text; `intrinsics` and `depth_scale` for depth images). Same response as "
                              "/v1/register.",
                  responses=RESPONSES)
async def register_files(request: Request, form: Annotated[RegisterFilesForm, Form(
        media_type="multipart/form-data", openapi_examples=REGISTER_FORM_EXAMPLES)],
        models: ServedModelsDep, metrics: MetricsDep) -> dict:
    limits = models.get(form.model).limits
    options = form.to_options()
    source_bytes, target_bytes = await form.source.read(), await form.target.read()

    def decode() -> DecodedPair:
        # malformed intrinsics are refused whatever the files are (a typed 422)
        camera = camera_from_text(form.intrinsics, form.depth_scale)
        return DecodedPair(
            points_from_upload(source_bytes, form.source.filename, form.source_format, "source", limits, camera),
            points_from_upload(target_bytes, form.target.filename, form.target_format, "target", limits, camera),
            options, display_points=form.display_points)

    return await registered(request, models, metrics, decode, form.model or models.default_name)


router = APIRouter(tags=["registration"])
router.include_router(json_router)
router.include_router(form_router)
