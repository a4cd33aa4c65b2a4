"""The server and its models (Open Inference Protocol metadata): /v2, /v2/models and each
model's metadata and readiness, by name and by version."""

from __future__ import annotations

from fastapi import APIRouter

from amr import __version__
from amr.io import SUPPORTED_FORMATS

from .deps import ServedModelsDep, SettingsDep
from .errors import ApiError
from .examples import error_responses
from .inference import INFER_INPUTS, infer_outputs
from .routing import response_example
from .schemas import (
    InputContract,
    ModelList,
    ModelMetadata,
    ModelReadiness,
    ServerMetadata,
    TensorSpec,
)
from .settings import ApiSettings
from .state import ModelState, ServedModels

SERVER_NAME = "amr-registration"

router = APIRouter(tags=["metadata"])

METADATA_EXAMPLE = {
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
MODEL_ERRORS = error_responses(401, 404, 422, 503)
READY_RESPONSES = {200: response_example({"name": "indoor", "ready": True}), **MODEL_ERRORS}


def model_named(models: ServedModels, name: str, version: str | None = None) -> ModelState:
    """The loaded model (404 model_not_found, 503 while loading), of that version when given."""
    model = models.get(name)
    runtime = model.require_runtime()
    if version is not None and version != runtime.manifest.version:
        raise ApiError(404, "model_not_found", f"model {name!r} has no version {version!r}; it has "
                                               f"{runtime.manifest.version!r}")
    return model


def metadata(model: ModelState, settings: ApiSettings) -> dict:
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


@router.get("/v2", response_model=ServerMetadata, summary="Server metadata",
            responses={200: response_example({"name": SERVER_NAME, "version": __version__, "extensions": []}),
                       **error_responses(401)})
async def server_metadata() -> dict:
    return {"name": SERVER_NAME, "version": __version__, "extensions": []}


@router.get("/v2/models", response_model=ModelList,
            summary="Every model served: name, versions, ready state; and the default model",
            responses={200: response_example({"default_model": "indoor", "models": [
                {"name": "indoor", "versions": ["2026-12-14"], "ready": True, "state": "ready"},
                {"name": "indoor-peal", "versions": ["2026-12-20"], "ready": False, "state": "loading"}]}),
                **error_responses(401)})
async def list_models(models: ServedModelsDep) -> dict:
    return {"default_model": models.default_name,
            "models": [{"name": model.name, "versions": model.versions, "ready": model.ready,
                        "state": model.phase} for model in models.models.values()]}


@router.get("/v2/models/{name}", response_model=ModelMetadata,
            summary="A model: K, voxel size, input contract, sha256 of its files",
            responses={200: response_example(METADATA_EXAMPLE), **MODEL_ERRORS})
async def model_metadata(name: str, models: ServedModelsDep, settings: SettingsDep) -> dict:
    return metadata(model_named(models, name), settings)


@router.get("/v2/models/{name}/versions/{version}", response_model=ModelMetadata, summary="One version of a model",
            responses={200: response_example(METADATA_EXAMPLE), **MODEL_ERRORS})
async def model_version_metadata(name: str, version: str, models: ServedModelsDep, settings: SettingsDep) -> dict:
    return metadata(model_named(models, name, version), settings)


@router.get("/v2/models/{name}/ready", response_model=ModelReadiness,
            summary="The model is ready (503 while it loads, or if it failed to)", responses=READY_RESPONSES)
async def model_ready(name: str, models: ServedModelsDep) -> dict:
    model_named(models, name)
    return {"name": name, "ready": True}


@router.get("/v2/models/{name}/versions/{version}/ready", response_model=ModelReadiness,
            summary="That version of the model is ready", responses=READY_RESPONSES)
async def model_version_ready(name: str, version: str, models: ServedModelsDep) -> dict:
    model_named(models, name, version)
    return {"name": name, "ready": True}
