"""Open Inference Protocol (KServe v2) inference: POST /v2/models/{name}[/versions/{version}]/infer.
The protocol's parsing and answer are in inference.py."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request

from .deps import MetricsDep, ServedModelsDep
from .errors import ApiError, request_id_of
from .examples import INFER_EXAMPLES, INFER_RESPONSE_EXAMPLE, error_responses
from .inference import infer_response, parse_infer_body
from .metrics import ApiMetrics
from .middleware import STARTED_KEY
from .routes_models import model_named
from .routing import check_media_type, check_media_type_encoding, response_example
from .schemas import InferenceResponse
from .state import DecodedPair, ServedModels

# The binary tensor extension: the JSON header's length, the tensors' bytes after it.
HEADER_LENGTH = "inference-header-content-length"

router = APIRouter(tags=["inference"])

RESPONSES = {200: response_example(INFER_RESPONSE_EXAMPLE),
             **error_responses(400, 401, 404, 408, 413, 415, 422, 503, 504)}
DESCRIPTION = ("Open Inference Protocol (KServe v2) inference. Inputs SOURCE and TARGET: [N, 3] FP32 or FP64, "
               "data row-major (flat or nested), or as binary tensors after a JSON header "
               "(Inference-Header-Content-Length, `binary_data_size`); the registration options as the "
               "request's `parameters` (unknown ones refused). Outputs TRANSFORM (FP64 [4, 4], row-major, "
               "maps source into target), REGISTERED (BOOL [1]) and CONFIDENCE (FP64 [1]) when the model is "
               "calibrated, INLIER_RATIO (FP64 [1]); steps, scale and timings as response parameters. "
               "Errors have this API's one shape.")
# The body is parsed by parse_infer_body, not by FastAPI: its schema is documented here.
BODY_SCHEMA = {"requestBody": {"required": True, "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/InferenceRequest"},
                         "examples": INFER_EXAMPLES}}}}


def check_infer_media_type(request: Request) -> int | None:
    """JSON (application/json, or no Content-Type); or, with Inference-Header-Content-Length, a
    JSON header and binary tensors (application/octet-stream, application/json or no type:
    clients differ); returns that header's length."""
    declared = request.headers.get(HEADER_LENGTH)
    if declared is None:
        # Protocol clients do not all send a Content-Type (Triton reads none): no type is JSON here.
        if "content-type" in request.headers:
            check_media_type(request, "application/json")
        else:
            check_media_type_encoding(request)
        return None
    media_type = request.headers.get("content-type", "").split(";", 1)[0].strip().lower()
    if media_type not in ("", "application/json", "application/octet-stream"):
        raise ApiError(415, "unsupported_media_type", f"{request.url.path} with {HEADER_LENGTH} takes Content-Type "
                                                      f"application/octet-stream, got {media_type}")
    check_media_type_encoding(request)
    if not declared.strip().isdigit():
        raise ApiError(400, "bad_request", f"Inference-Header-Content-Length {declared!r} is not a byte count")
    return int(declared)


async def infer(request: Request, models: ServedModels, metrics: ApiMetrics, name: str,
                version: str | None = None) -> dict:
    header_length = check_infer_media_type(request)
    started = request.scope.get(STARTED_KEY, time.perf_counter())
    limits = model_named(models, name, version).limits
    body = await request.body()
    parsed = {}

    def decode() -> DecodedPair:
        parsed["payload"] = parse_infer_body(body, limits, header_length)
        return parsed["payload"].pair

    result, model, pair, stage_timings = await models.register(decode, name)
    payload = result.to_dict()
    timings = {**stage_timings, **payload["timings"], "server_s": time.perf_counter() - started}
    metrics.observe_registration(model.name, timings, payload["steps"],
                                 {"source": len(pair.source), "target": len(pair.target)})
    return infer_response(result, parsed["payload"], timings, request_id_of(request))


@router.post("/v2/models/{name}/infer", response_model=InferenceResponse,
             summary="Register two clouds: Open Inference Protocol inference", description=DESCRIPTION,
             responses=RESPONSES, openapi_extra=BODY_SCHEMA)
async def model_infer(request: Request, name: str, models: ServedModelsDep, metrics: MetricsDep) -> dict:
    return await infer(request, models, metrics, name)


@router.post("/v2/models/{name}/versions/{version}/infer", response_model=InferenceResponse,
             summary="Register two clouds on one version of a model", description=DESCRIPTION,
             responses=RESPONSES, openapi_extra=BODY_SCHEMA)
async def model_version_infer(request: Request, name: str, version: str, models: ServedModelsDep,
                              metrics: MetricsDep) -> dict:
    return await infer(request, models, metrics, name, version)
