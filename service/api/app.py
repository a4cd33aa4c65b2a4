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

import numpy as np
from fastapi import APIRouter, FastAPI, Form, Request, Response
from fastapi.openapi.utils import get_openapi
from fastapi.routing import APIRoute
from pydantic.json_schema import models_json_schema

from amr import __version__
from amr.io import SUPPORTED_FORMATS, camera_from_text
from amr.runtime.runtime import RegistrationOptions, Runtime

from .errors import ApiError, install_error_handlers, request_id_of
from .examples import (
    REGISTER_FORM_EXAMPLES,
    REGISTER_JSON_EXAMPLES,
    REGISTER_RESPONSE_EXAMPLE,
    error_responses,
)
from .metrics import ApiMetrics
from .middleware import PUBLIC_PREFIX, STARTED_KEY, ApiGuard
from .payloads import parse_register_body, points_from_upload
from .schemas import (
    InputContract,
    Liveness,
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
from .state import ModelState, RuntimeLoader

SERVER_NAME = "amr-registration"

DESCRIPTION = """\
Rigid registration of two point clouds (AMR: a GeoTransformer-style network refined in K steps,
on onnxruntime). A registration returns the 4x4 transform that maps **source** points into the
**target** frame, row-major: `p_target = R @ p_source + t`, with `t` in the clouds' units.

- `POST /v1/register`: JSON, clouds as (N, 3) rows or base64 float32 with a shape.
- `POST /v1/register/files`: multipart upload of two cloud files (PLY, PCD, XYZ, NPY, KITTI .bin,
  LAS/LAZ, E57, or 16-bit depth PNG with the `intrinsics` field).
- Health and metadata follow the Open Inference Protocol (`/v2/health/*`, `/v2/models/{name}`).

Errors are `{"error": {"code", "message", "request_id"}}`; every response carries `X-Request-ID`.
When the server sets `AMR_API_KEY`, every route but `/v2/health/*` needs `X-API-Key: KEY` or
`Authorization: Bearer KEY`.
"""

TAGS = [
    {"name": "registration", "description": "register a source cloud onto a target cloud"},
    {"name": "health", "description": "liveness and readiness, never behind the API key"},
    {"name": "metadata", "description": "the server and its model (Open Inference Protocol style)"},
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
    verify=) returns the Runtime; it runs in a background thread at start-up."""
    settings = settings or ApiSettings()
    metrics = ApiMetrics()
    state = ModelState(settings, metrics, runtime_loader)

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        threading.Thread(target=state.load, name="amr-load-bundle", daemon=True).start()
        yield
        state.shutdown()

    app = FastAPI(title="AMR point cloud registration", version=__version__, description=DESCRIPTION,
                  openapi_tags=TAGS, lifespan=lifespan)
    app.state.settings, app.state.metrics, app.state.model = settings, metrics, state
    install_error_handlers(app)
    app.add_middleware(ApiGuard, settings=settings, metrics=metrics, state=state)
    _add_health_routes(app, state)
    _add_metadata_routes(app, state, settings)
    _add_registration_routes(app, state, metrics)
    _document_auth(app, settings)
    return app


def _add_health_routes(app: FastAPI, state: ModelState) -> None:
    @app.get("/v2/health/live", response_model=Liveness, tags=["health"], summary="The process is up",
             responses={200: _example({"live": True})})
    async def live() -> dict:
        return {"live": True}

    @app.get("/v2/health/ready", response_model=Readiness, tags=["health"],
             summary="The model is loaded and warmed (503 until then, or if it failed to load)",
             responses={200: _example({"ready": True}), **error_responses(503)})
    async def ready() -> dict:
        if not state.ready:
            raise state.not_ready_error()
        return {"ready": True}


def _add_metadata_routes(app: FastAPI, state: ModelState, settings: ApiSettings) -> None:
    def runtime_named(name: str, version: str | None = None) -> Runtime:
        runtime = state.require_runtime()
        manifest = runtime.manifest
        if name != manifest.name:
            raise ApiError(404, "not_found", f"no model {name!r}; this server has {manifest.name!r}")
        if version is not None and version != manifest.version:
            raise ApiError(404, "not_found", f"model {name!r} has no version {version!r}; it has "
                                             f"{manifest.version!r}")
        return runtime

    def metadata(runtime: Runtime) -> dict:
        manifest, limits = runtime.manifest, state.limits
        cloud = "(N, 3) x, y, z in the data's units (scale chosen from the clouds unless voxel_size or unit_scale says)"
        contract = InputContract(
            formats=list(SUPPORTED_FORMATS), encodings=["rows", "base64 float32", "base64 float64"],
            units="any: the scale is chosen from the clouds unless a request gives voxel_size or unit_scale",
            reference_voxel=manifest.reference_voxel, min_points=limits.min_points,
            max_points=limits.max_points, max_superpoints=manifest.limits.max_superpoints,
            max_body_bytes=settings.max_body_bytes)
        return ModelMetadata(
            name=manifest.name, versions=[manifest.version], platform="onnxruntime",
            inputs=[TensorSpec(name="source", datatype="FP32", shape=[-1, 3], description=cloud),
                    TensorSpec(name="target", datatype="FP32", shape=[-1, 3], description=cloud)],
            outputs=[TensorSpec(name="transform", datatype="FP64", shape=[4, 4],
                                description="row-major, maps source points into the target frame")],
            mode=manifest.mode, default_steps=manifest.default_steps, num_step_models=manifest.num_step_models,
            model_voxel_size=manifest.preprocess.voxel_size, files=dict(manifest.files),
            verified=settings.verify_bundle,
            opset=manifest.provenance.get("opset"), input_contract=contract,
        ).model_dump()

    metadata_example = {
        "name": "indoor", "versions": ["2026-12-14"], "platform": "onnxruntime",
        "inputs": [{"name": "source", "datatype": "FP32", "shape": [-1, 3], "description": "(N, 3) x, y, z"},
                   {"name": "target", "datatype": "FP32", "shape": [-1, 3], "description": "(N, 3) x, y, z"}],
        "outputs": [{"name": "transform", "datatype": "FP64", "shape": [4, 4],
                     "description": "row-major, maps source points into the target frame"}],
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

    @app.get("/v2/models/{name}", response_model=ModelMetadata, tags=["metadata"],
             summary="The model: K, voxel size, input contract, sha256 of its files",
             responses={200: _example(metadata_example), **model_errors})
    async def model_metadata(name: str) -> dict:
        return metadata(runtime_named(name))

    @app.get("/v2/models/{name}/versions/{version}", response_model=ModelMetadata, tags=["metadata"],
             summary="One version of the model", responses={200: _example(metadata_example), **model_errors})
    async def model_version_metadata(name: str, version: str) -> dict:
        return metadata(runtime_named(name, version))

    @app.get("/v2/models/{name}/ready", response_model=ModelReadiness, tags=["metadata"],
             summary="The model is ready", responses={200: _example({"name": "indoor", "ready": True}),
                                                      **model_errors})
    async def model_ready(name: str) -> dict:
        runtime_named(name)
        return {"name": name, "ready": True}


def _add_registration_routes(app: FastAPI, state: ModelState, metrics: ApiMetrics) -> None:
    responses = {200: _example(REGISTER_RESPONSE_EXAMPLE),
                 **error_responses(400, 401, 408, 413, 415, 422, 503, 504)}

    async def registered(request: Request,
                         decode: Callable[[], tuple[np.ndarray, np.ndarray, RegistrationOptions]]) -> dict:
        # From the request's arrival, so server_s includes reading and parsing the body.
        started = request.scope.get(STARTED_KEY, time.perf_counter())
        result, src, tgt, stage_timings = await state.register(decode)
        payload = result.to_dict()
        payload["timings"] = {**stage_timings, **payload["timings"], "server_s": time.perf_counter() - started}
        payload["num_points"] = {"source": len(src), "target": len(tgt)}
        payload["request_id"] = request_id_of(request)
        metrics.observe_registration(payload["timings"], payload["steps"], payload["num_points"])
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
        limits = state.limits
        body = await request.body()

        def decode() -> tuple[np.ndarray, np.ndarray, RegistrationOptions]:
            payload = parse_register_body(body, limits)
            return payload.source, payload.target, payload.options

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
        limits = state.limits
        options = form.to_options()
        source_bytes, target_bytes = await form.source.read(), await form.target.read()

        def decode() -> tuple[np.ndarray, np.ndarray, RegistrationOptions]:
            # malformed intrinsics are refused whatever the files are (a typed 422)
            camera = camera_from_text(form.intrinsics, form.depth_scale)
            return (points_from_upload(source_bytes, form.source.filename, form.source_format, "source", limits,
                                       camera),
                    points_from_upload(target_bytes, form.target.filename, form.target_format, "target", limits,
                                       camera),
                    options)

        return await registered(request, decode)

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


def _document_auth(app: FastAPI, settings: ApiSettings) -> None:
    """Adds the API key schemes to the OpenAPI schema, required on every route but health when
    the server has a key."""

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes, tags=app.openapi_tags)
            # /v1/register parses its own body (off the event loop), so FastAPI does not see its
            # model: its schema is added here, from the same RegisterRequest that validates it.
            _, request_schemas = models_json_schema([(RegisterRequest, "validation")],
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
