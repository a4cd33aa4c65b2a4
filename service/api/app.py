"""The FastAPI application: registration routes, Open Inference Protocol style health and
metadata, Prometheus metrics.

`create_app()` reads its settings from the environment (see settings.py); uvicorn runs it as a
factory: `uvicorn --factory amr.api.app:create_app`, or `amr serve`.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Form, Request, Response
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from pydantic.json_schema import models_json_schema

from amr import __version__
from amr.io import SUPPORTED_FORMATS, camera_from_text
from amr.runtime.runtime import Runtime

from .errors import ApiError, install_error_handlers, request_id_of
from .examples import (
    INFER_EXAMPLES,
    INFER_RESPONSE_EXAMPLE,
    REGISTER_FORM_EXAMPLES,
    REGISTER_JSON_EXAMPLES,
    REGISTER_RESPONSE_EXAMPLE,
    error_responses,
)
from .inference import INFER_INPUTS, infer_outputs, infer_response, parse_infer_body
from .metrics import ApiMetrics
from .middleware import PUBLIC_PREFIX, STARTED_KEY, ApiGuard
from .payloads import parse_register_body, points_from_upload
from .schemas import (
    InferenceRequest,
    InferenceResponse,
    InputContract,
    Liveness,
    ModelList,
    ModelMetadata,
    ModelReadiness,
    Readiness,
    RegisterFilesForm,
    RegisterRequest,
    RegisterResponse,
    ServerMetadata,
    TensorSpec,
)
from .settings import ApiSettings
from .state import DecodedPair, ModelState, RuntimeLoader, ServedModels

SERVER_NAME = "amr-registration"

DESCRIPTION = """\
Rigid registration of two point clouds (AMR: a GeoTransformer-style network refined in K steps,
on onnxruntime). A registration returns the 4x4 transform that maps **source** points into the
**target** frame, row-major: `p_target = R @ p_source + t`, with `t` in the clouds' units.

- `POST /v1/register`: JSON, clouds as (N, 3) rows or base64 float32 with a shape.
- `POST /v2/models/{name}/infer`: Open Inference Protocol inference, inputs SOURCE and TARGET
  ([N, 3] FP32 or FP64), options as parameters, outputs TRANSFORM, REGISTERED, CONFIDENCE.
- `POST /v1/register/files`: multipart upload of two cloud files (PLY, PCD, XYZ, NPY, KITTI .bin,
  LAS/LAZ, E57, or 16-bit depth PNG with the `intrinsics` field).
- Health and metadata follow the Open Inference Protocol (`/v2/health/*`, `/v2/models`,
  `/v2/models/{name}`); a server serves every bundle of its model repository, and a registration
  picks one with `model` (default `indoor`, or the only one served).

Errors are `{"error": {"code", "message", "request_id"}}`; every response carries `X-Request-ID`.
When the server sets `AMR_API_KEY`, every route but `/v2/health/*` needs `X-API-Key: KEY` or
`Authorization: Bearer KEY`.
"""

TAGS = [
    {"name": "registration", "description": "register a source cloud onto a target cloud"},
    {"name": "inference", "description": "registration as Open Inference Protocol (KServe v2) inference"},
    {"name": "health", "description": "liveness and readiness, never behind the API key"},
    {"name": "metadata", "description": "the server and its models (Open Inference Protocol style)"},
    {"name": "monitoring", "description": "Prometheus metrics"},
]


def _example(value: Any, media_type: str = "application/json") -> dict:
    return {"content": {media_type: {"example": value}}}


def check_media_type(request: Request, expected: str) -> None:
    """Refuses any other Content-Type, and any Content-Encoding, with 415."""
    declared = request.headers.get("content-type", "")
    media_type = declared.split(";", 1)[0].strip().lower()
    if media_type != expected:
        raise ApiError(415, "unsupported_media_type",
                       f"{request.url.path} takes Content-Type {expected}, got {declared or 'none'}")
    check_media_type_encoding(request)


def check_media_type_encoding(request: Request) -> None:
    """Refuses any Content-Encoding but identity with 415."""
    encoding = request.headers.get("content-encoding", "identity").strip().lower()
    if encoding != "identity":
        raise ApiError(415, "unsupported_media_type",
                       f"Content-Encoding {encoding} is not supported; send the body uncompressed")


def route_taking(media_type: str) -> type[APIRoute]:
    """A route class that checks the media type before FastAPI reads and parses the body (a
    dependency would run only after, and gzip bytes would come back as invalid JSON)."""

    class MediaTypeRoute(APIRoute):
        def get_route_handler(self) -> Callable:
            handler = super().get_route_handler()

            async def checked(request: Request) -> Response:
                check_media_type(request, media_type)
                return await handler(request)

            return checked

    return MediaTypeRoute


def _finite_or_none(value: Any) -> Any:
    """The response with NaN/inf floats as null (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _finite_or_none(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_finite_or_none(item) for item in value]
    return value


def create_app(settings: ApiSettings | None = None, runtime_loader: RuntimeLoader = Runtime.load) -> FastAPI:
    """The app for these settings (default: from the environment). runtime_loader(bundle, threads=,
    verify=) returns a model's Runtime; it runs in a background thread at start-up, model after model.

    Raises BundleError when the settings' model repository has no bundle or not a chosen model.
    """
    settings = settings or ApiSettings()
    metrics = ApiMetrics()
    state = ServedModels(settings, metrics, runtime_loader)

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        threading.Thread(target=state.load_all, name="amr-load-bundles", daemon=True).start()
        yield
        state.shutdown()

    app = FastAPI(title="AMR point cloud registration", version=__version__, description=DESCRIPTION,
                  openapi_tags=TAGS, lifespan=lifespan)
    app.state.settings, app.state.metrics, app.state.models = settings, metrics, state
    install_error_handlers(app)
    app.add_middleware(ApiGuard, settings=settings, metrics=metrics, state=state)
    _add_health_routes(app, state)
    _add_metadata_routes(app, state, settings)
    _add_registration_routes(app, state, metrics)
    _add_inference_routes(app, state, metrics)
    _document_auth(app, settings)
    return app


def _add_health_routes(app: FastAPI, state: ServedModels) -> None:
    @app.get("/v2/health/live", response_model=Liveness, tags=["health"], summary="The process is up",
             responses={200: _example({"live": True})})
    async def live() -> dict:
        return {"live": True}

    @app.get("/v2/health/ready", response_model=Readiness, tags=["health"],
             summary="Every model is loaded and warmed (503 until then, or if one failed to load)",
             responses={200: _example({"ready": True}), **error_responses(503)})
    async def ready() -> dict:
        if not state.ready:
            raise state.not_ready_error()
        return {"ready": True}


def _add_metadata_routes(app: FastAPI, state: ServedModels, settings: ApiSettings) -> None:
    def model_named(name: str, version: str | None = None) -> ModelState:
        """The loaded model (404 model_not_found, 503 while loading), of that version when given."""
        model = state.get(name)
        runtime = model.require_runtime()
        if version is not None and version != runtime.manifest.version:
            raise ApiError(404, "model_not_found", f"model {name!r} has no version {version!r}; it has "
                                                   f"{runtime.manifest.version!r}")
        return model

    def metadata(model: ModelState) -> dict:
        manifest, limits = model.require_runtime().manifest, model.limits
        cloud = ("[N, 3] x, y, z in the data's units, row-major (scale chosen from the clouds unless voxel_size or "
                 "unit_scale says); FP64 accepted")
        contract = InputContract(
            formats=list(SUPPORTED_FORMATS), encodings=["rows", "base64 float32", "base64 float64"],
            units="any: the scale is chosen from the clouds unless a request gives voxel_size or unit_scale",
            reference_voxel=manifest.reference_voxel, min_points=limits.min_points,
            max_points=limits.max_points, max_superpoints=manifest.limits.max_superpoints,
            max_body_bytes=settings.max_body_bytes)
        return ModelMetadata(
            name=manifest.name, versions=[manifest.version], platform="onnxruntime",
            inputs=[TensorSpec(name=name, datatype="FP32", shape=[-1, 3], description=cloud)
                    for name in INFER_INPUTS],
            outputs=infer_outputs(model.require_runtime().calibration is not None),
            mode=manifest.mode, default_steps=manifest.default_steps, num_step_models=manifest.num_step_models,
            model_voxel_size=manifest.preprocess.voxel_size, files=dict(manifest.files),
            verified=settings.verify_bundle,
            opset=manifest.provenance.get("opset"), input_contract=contract,
        ).model_dump()

    metadata_example = {
        "name": "indoor", "versions": ["2026-12-14"], "platform": "onnxruntime",
        "inputs": [{"name": name, "datatype": "FP32", "shape": [-1, 3], "description": "[N, 3] x, y, z"}
                   for name in INFER_INPUTS],
        "outputs": [spec.model_dump() for spec in infer_outputs(True)],
        "mode": "amr", "default_steps": 2, "num_step_models": 2, "model_voxel_size": 0.025,
        "files": {"backbone.onnx": "9f2c...e1", "step_0.onnx": "51aa...07", "step_1.onnx": "c0de...42"}, "opset": None,
        "input_contract": {"formats": list(SUPPORTED_FORMATS), "encodings": ["rows", "base64 float32"],
                           "units": "any: the scale is chosen from the clouds unless a request gives voxel_size "
                                    "or unit_scale",
                           "reference_voxel": 0.025, "min_points": 100, "max_points": 2000000,
                           "max_superpoints": 1200, "max_body_bytes": 67108864},
    }
    model_errors = error_responses(401, 404, 422, 503)

    @app.get("/v2", response_model=ServerMetadata, tags=["metadata"], summary="Server metadata",
             responses={200: _example({"name": SERVER_NAME, "version": __version__, "extensions": []}),
                        **error_responses(401)})
    async def server_metadata() -> dict:
        return {"name": SERVER_NAME, "version": __version__, "extensions": []}

    @app.get("/v2/models", response_model=ModelList, tags=["metadata"],
             summary="Every model served: name, versions, ready state; and the default model",
             responses={200: _example({"default_model": "indoor", "models": [
                 {"name": "indoor", "versions": ["2026-12-14"], "ready": True, "state": "ready"},
                 {"name": "indoor-peal", "versions": ["2026-12-20"], "ready": False, "state": "loading"}]}),
                 **error_responses(401)})
    async def list_models() -> dict:
        return {"default_model": state.default_name,
                "models": [{"name": model.name, "versions": model.versions, "ready": model.ready,
                            "state": model.phase} for model in state.models.values()]}

    @app.get("/v2/models/{name}", response_model=ModelMetadata, tags=["metadata"],
             summary="A model: K, voxel size, input contract, sha256 of its files",
             responses={200: _example(metadata_example), **model_errors})
    async def model_metadata(name: str) -> dict:
        return metadata(model_named(name))

    @app.get("/v2/models/{name}/versions/{version}", response_model=ModelMetadata, tags=["metadata"],
             summary="One version of a model", responses={200: _example(metadata_example), **model_errors})
    async def model_version_metadata(name: str, version: str) -> dict:
        return metadata(model_named(name, version))

    ready_responses = {200: _example({"name": "indoor", "ready": True}), **model_errors}

    @app.get("/v2/models/{name}/ready", response_model=ModelReadiness, tags=["metadata"],
             summary="The model is ready (503 while it loads, or if it failed to)", responses=ready_responses)
    async def model_ready(name: str) -> dict:
        model_named(name)
        return {"name": name, "ready": True}

    @app.get("/v2/models/{name}/versions/{version}/ready", response_model=ModelReadiness, tags=["metadata"],
             summary="That version of the model is ready", responses=ready_responses)
    async def model_version_ready(name: str, version: str) -> dict:
        model_named(name, version)
        return {"name": name, "ready": True}


def _add_registration_routes(app: FastAPI, state: ServedModels, metrics: ApiMetrics) -> None:
    responses = {200: _example(REGISTER_RESPONSE_EXAMPLE),
                 **error_responses(400, 401, 408, 413, 415, 422, 503, 504)}

    async def registered(request: Request, decode: Callable[[], DecodedPair], model_name: str | None = None) -> dict:
        # From the request's arrival, so server_s includes reading and parsing the body.
        started = request.scope.get(STARTED_KEY, time.perf_counter())
        result, model, pair, stage_timings = await state.register(decode, model_name)
        payload = result.to_dict()
        payload["timings"] = {**stage_timings, **payload["timings"], "server_s": time.perf_counter() - started}
        payload["num_points"] = {"source": len(pair.source), "target": len(pair.target)}
        payload["request_id"] = request_id_of(request)
        metrics.observe_registration(model.name, payload["timings"], payload["steps"], payload["num_points"])
        return _finite_or_none(payload)

    json_routes = APIRouter(route_class=route_taking("application/json"))
    form_routes = APIRouter(route_class=route_taking("multipart/form-data"))

    @json_routes.post("/v1/register", response_model=RegisterResponse, tags=["registration"],
                      summary="Register two clouds sent as JSON",
                      description="Clouds as (N, 3) rows or as base64 of little-endian float32 (or float64) with "
                                  "their shape; `options` as in the schema. Returns the transform that maps source "
                                  "into target (row-major 4x4), R, its quaternion (x, y, z, w), t, every step, "
                                  "quality figures, timings per stage and the model's name and version.",
                      responses=responses, openapi_extra={"requestBody": {"required": True, "content": {
                          "application/json": {"schema": {"$ref": "#/components/schemas/RegisterRequest"},
                                               "examples": REGISTER_JSON_EXAMPLES}}}})
    async def register(request: Request) -> dict:
        # The body is read here and parsed in a worker thread by parse_register_body (not by
        # FastAPI on the event loop): see service/api/payloads.py. The schema is documented by
        # openapi_extra above.
        # The body names its model, perhaps after the clouds: they are read under the loosest
        # limits of the ready models, and the chosen model's are checked once it is known.
        limits = state.parse_limits()
        body = await request.body()

        def decode() -> DecodedPair:
            payload = parse_register_body(body, limits)
            return DecodedPair(payload.source, payload.target, payload.options, payload.model)

        return await registered(request, decode)

    @form_routes.post("/v1/register/files", response_model=RegisterResponse, tags=["registration"],
                      summary="Register two uploaded cloud files",
                      description="multipart/form-data with the files `source` and `target` (PLY, PCD, XYZ/TXT/CSV, "
                                  "NPY, KITTI .bin, LAS/LAZ, E57 or 16-bit depth PNG, by extension unless "
                                  "`source_format`/`target_format` say) and the options as form fields (`init` as "
                                  "JSON text; `intrinsics` and `depth_scale` for depth images). Same response as "
                                  "/v1/register.",
                      responses=responses)
    async def register_files(request: Request, form: Annotated[RegisterFilesForm, Form(
            media_type="multipart/form-data", openapi_examples=REGISTER_FORM_EXAMPLES)]) -> dict:
        limits = state.get(form.model).limits
        options = form.to_options()
        source_bytes, target_bytes = await form.source.read(), await form.target.read()

        def decode() -> DecodedPair:
            # malformed intrinsics are refused whatever the files are (a typed 422)
            camera = camera_from_text(form.intrinsics, form.depth_scale)
            return DecodedPair(
                points_from_upload(source_bytes, form.source.filename, form.source_format, "source", limits, camera),
                points_from_upload(target_bytes, form.target.filename, form.target_format, "target", limits, camera),
                options)

        return await registered(request, decode, form.model or state.default_name)

    app.include_router(json_routes)
    app.include_router(form_routes)

    @app.get("/metrics", tags=["monitoring"], summary="Prometheus metrics (text exposition format)",
             response_class=Response,
             responses={200: _example("# HELP amr_http_requests_total HTTP requests by route template, ...\n"
                                      'amr_http_requests_total{method="POST",route="/v1/register",'
                                      'status="200"} 42.0\n', "text/plain"), **error_responses(401)})
    async def prometheus_metrics() -> Response:
        body, content_type = metrics.render()
        return Response(body, media_type=content_type)


# The binary tensor extension: the JSON header's length, the tensors' bytes after it.
HEADER_LENGTH = "inference-header-content-length"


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


def _add_inference_routes(app: FastAPI, state: ServedModels, metrics: ApiMetrics) -> None:
    responses = {200: _example(INFER_RESPONSE_EXAMPLE), **error_responses(400, 401, 404, 408, 413, 415, 422, 503,
                                                                          504)}
    description = ("Open Inference Protocol (KServe v2) inference. Inputs SOURCE and TARGET: [N, 3] FP32 or FP64, "
                   "data row-major (flat or nested), or as binary tensors after a JSON header "
                   "(Inference-Header-Content-Length, `binary_data_size`); the registration options as the "
                   "request's `parameters` (unknown ones refused). Outputs TRANSFORM (FP64 [4, 4], row-major, "
                   "maps source into target), REGISTERED (BOOL [1]) and CONFIDENCE (FP64 [1]) when the model is "
                   "calibrated, INLIER_RATIO (FP64 [1]); steps, scale and timings as response parameters. "
                   "Errors have this API's one shape.")
    body_schema = {"requestBody": {"required": True, "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/InferenceRequest"},
                             "examples": INFER_EXAMPLES}}}}

    async def infer(request: Request, name: str, version: str | None = None) -> dict:
        header_length = check_infer_media_type(request)
        started = request.scope.get(STARTED_KEY, time.perf_counter())
        model = state.get(name)
        runtime = model.require_runtime()
        if version is not None and version != runtime.manifest.version:
            raise ApiError(404, "model_not_found", f"model {name!r} has no version {version!r}; it has "
                                                   f"{runtime.manifest.version!r}")
        limits = model.limits
        body = await request.body()
        parsed = {}

        def decode() -> DecodedPair:
            parsed["payload"] = parse_infer_body(body, limits, header_length)
            return parsed["payload"].pair

        result, model, pair, stage_timings = await state.register(decode, name)
        payload = result.to_dict()
        timings = {**stage_timings, **payload["timings"], "server_s": time.perf_counter() - started}
        metrics.observe_registration(model.name, timings, payload["steps"],
                                     {"source": len(pair.source), "target": len(pair.target)})
        return infer_response(result, parsed["payload"], timings, request_id_of(request))

    @app.post("/v2/models/{name}/infer", response_model=InferenceResponse, tags=["inference"],
              summary="Register two clouds: Open Inference Protocol inference", description=description,
              responses=responses, openapi_extra=body_schema)
    async def model_infer(request: Request, name: str) -> dict:
        return await infer(request, name)

    @app.post("/v2/models/{name}/versions/{version}/infer", response_model=InferenceResponse, tags=["inference"],
              summary="Register two clouds on one version of a model", description=description,
              responses=responses, openapi_extra=body_schema)
    async def model_version_infer(request: Request, name: str, version: str) -> dict:
        return await infer(request, name, version)


def _document_auth(app: FastAPI, settings: ApiSettings) -> None:
    """Adds the API key schemes to the OpenAPI schema, required on every route but health when
    the server has a key."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes, tags=app.openapi_tags)
            # /v1/register parses its own body (off the event loop), so FastAPI does not see its
            # model: its schema is added here, from the same RegisterRequest that validates it.
            _, request_schemas = models_json_schema([(RegisterRequest, "validation"),
                                                     (InferenceRequest, "validation")],
                                                    ref_template="#/components/schemas/{model}")
            components = schema.setdefault("components", {})
            for name, definition in request_schemas["$defs"].items():
                components.setdefault("schemas", {}).setdefault(name, definition)
            components["securitySchemes"] = {
                "ApiKeyHeader": {"type": "apiKey", "in": "header", "name": "X-API-Key",
                                 "description": "needed when the server sets AMR_API_KEY"},
                "BearerKey": {"type": "http", "scheme": "bearer", "description": "the same key as a bearer token"},
            }
            if settings.api_key is not None:
                for path, operations in schema["paths"].items():
                    if not path.startswith(PUBLIC_PREFIX):
                        for operation in operations.values():
                            operation["security"] = [{"ApiKeyHeader": []}, {"BearerKey": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
