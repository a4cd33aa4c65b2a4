"""The FastAPI application: registration routes, Open Inference Protocol style health and
metadata, Prometheus metrics.

The routes are module-level routers, one module per concern (routes_health, routes_models,
routes_registration, routes_monitoring, routes_inference); what they need from the app (the
served models, the settings, the metrics) comes through the dependencies of deps.py, from
`app.state`, where create_app() keeps it.

`create_app()` reads its settings from the environment (see settings.py); uvicorn runs it as a
factory: `uvicorn --factory amr.api.app:create_app`, or `amr serve`.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from amr import __version__
from amr.runtime.runtime import Runtime

from . import (
    routes_health,
    routes_inference,
    routes_models,
    routes_monitoring,
    routes_registration,
    routes_viewer,
)
from .errors import install_error_handlers
from .metrics import ApiMetrics
from .middleware import ApiGuard, is_public
from .schemas import InferenceRequest, RegisterRequest
from .settings import ApiSettings
from .state import RuntimeLoader, ServedModels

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
    {"name": "viewer", "description": "GET /viewer: a page that registers and draws two clouds; its examples"},
]


def create_app(settings: ApiSettings | None = None, runtime_loader: RuntimeLoader = Runtime.load) -> FastAPI:
    """The app for these settings (default: from the environment). runtime_loader(bundle, threads=,
    verify=) returns a model's Runtime; it runs in a background thread at start-up, model after model.

    Raises BundleError when the settings' model repository has no bundle or not a chosen model.
    """
    settings = settings or ApiSettings()
    metrics = ApiMetrics()
    models = ServedModels(settings, metrics, runtime_loader)
    app = FastAPI(title="AMR point cloud registration", version=__version__, description=DESCRIPTION,
                  openapi_tags=TAGS, lifespan=lifespan)
    # What the routes' dependencies (deps.py) hand them; the error handlers read the metrics too.
    app.state.settings, app.state.metrics, app.state.models = settings, metrics, models
    install_error_handlers(app)
    app.add_middleware(ApiGuard, settings=settings, metrics=metrics, state=models)
    for routes in (routes_health, routes_models, routes_registration, routes_monitoring, routes_inference,
                   routes_viewer):
        app.include_router(routes.router)
    routes_viewer.mount_static(app)
    _document_auth(app, settings)
    return app


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Loads the models in a background thread, so the health routes answer while they load."""
    models: ServedModels = app.state.models
    threading.Thread(target=models.load_all, name="amr-load-bundles", daemon=True).start()
    yield
    models.shutdown()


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
                    if not is_public(path):
                        for operation in operations.values():
                            operation["security"] = [{"ApiKeyHeader": []}, {"BearerKey": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi
