"""Request and response models of the HTTP API; their descriptions are the OpenAPI schema's."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import UploadFile
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Strict,
    Tag,
    field_validator,
)

from amr.geometry.transforms import check_rigid
from amr.options import Matrix4, RegistrationOptions

CONVENTION = ("row-major 4x4 that maps source points into the target frame: p_target = R @ p_source + t, "
              "translation in the clouds' units")

# Strict: a coordinate is a JSON number (integers included), never true/false or "1.5".
PointRows = Annotated[list[list[Annotated[float, Strict()]]], Field(
    description="(N, 3) rows of x, y, z in the data's units; N within the model's min/max points",
    examples=[[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]])]


class EncodedPoints(BaseModel):
    """An (N, 3) array as base64 of its little-endian bytes: 4x smaller and ~20x faster to decode
    than JSON numbers."""

    model_config = ConfigDict(extra="forbid")

    data: str = Field(description="base64 (RFC 4648, with padding) of the array's bytes, row after row")
    shape: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=2, max_length=2,
                                                               description="[N, 3]")]
    dtype: Literal["float32", "float64"] = Field("float32", description="little-endian element type")


def _cloud_kind(value: Any) -> str:
    # Picks the one union member to validate against, so errors speak of that one only.
    return "rows" if isinstance(value, list) else "base64"


Cloud = Annotated[Annotated[PointRows, Tag("rows")] | Annotated[EncodedPoints, Tag("base64")],
                  Discriminator(_cloud_kind),
                  Field(description="a cloud: (N, 3) rows, or base64 with a shape")]


MODEL_FIELD_DESCRIPTION = ("the model to register with, by name (see /v2/models); default `indoor`, or the only "
                           "model when the server has one")
ModelName = Annotated[str, Field(min_length=1, max_length=128, examples=["indoor"])]

MAX_DISPLAY_POINTS = 200_000
DisplayPoints = Annotated[int, Field(ge=1, le=MAX_DISPLAY_POINTS, description=(
    "also return both clouds, each subsampled to at most this many points, and every step's anchor "
    "superpoints, as `display` (what the viewer draws); default: not returned"))]


class RegisterRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    source: Cloud = Field(description="the cloud to move")
    target: Cloud = Field(description="the cloud to align it to")
    options: RegistrationOptions = Field(default_factory=RegistrationOptions)
    model: ModelName | None = Field(None, description=MODEL_FIELD_DESCRIPTION)
    display_points: DisplayPoints | None = None


class RegisterFilesForm(RegistrationOptions):
    """The multipart/form-data fields of /v1/register/files: two files and the options."""

    source: UploadFile = Field(description="the cloud to move: .ply, .pcd, .xyz/.txt/.csv, .npy, KITTI .bin, "
                                           ".las/.laz, .e57 or a 16-bit depth .png (with `intrinsics`)")
    target: UploadFile = Field(description="the cloud to align it to, same formats")
    model: ModelName | None = Field(None, description=MODEL_FIELD_DESCRIPTION)
    display_points: DisplayPoints | None = None
    init: str | None = Field(None, description="initial transform X_0 as JSON of a row-major 4x4 rigid "
                                               "matrix (source into target)",
                             examples=["[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"])
    source_format: str | None = Field(None, description="ply, pcd, xyz, txt, csv, npy, bin, las, laz, e57 or "
                                                        "png; default: the file name's extension")
    target_format: str | None = Field(None, description="as source_format, for the target")
    intrinsics: str | None = Field(None, max_length=1024,
                                   description="pinhole intrinsics of depth images (png) in pixels: `fx,fy,cx,cy`, "
                                               "or the nine numbers of the 3x3 camera matrix; one camera for both "
                                               "files; points come out in metres in the camera frame",
                                   examples=["585,585,320,240"])
    depth_scale: str | None = Field(None, max_length=32,
                                    description="raw depth units per metre of depth images: a number, or tum "
                                                "(5000), 7scenes or 3dmatch (1000); default 1000 (millimetres)",
                                    examples=["1000"])

    @field_validator("init", mode="before")
    @classmethod
    def _array_init(cls, value: Any) -> Any:
        return value  # replaces RegistrationOptions' conversion: a form field is text

    @field_validator("init")
    @classmethod
    def _rigid_init(cls, value: str | None) -> str | None:
        # Replaces RegistrationOptions' check: a form field carries the matrix as JSON text.
        if value is not None:
            check_rigid(_matrix_json(value), "init")
        return value

    def to_options(self) -> RegistrationOptions:
        fields = self.model_dump(include=set(RegistrationOptions.model_fields) - {"init"})
        init = None if self.init is None else _matrix_json(self.init)
        return RegistrationOptions(**fields, init=init)


def _matrix_json(text: str) -> object:
    """A form field's JSON; nesting too deep for the parser (RecursionError) is bad input too."""
    if len(text) > MAX_INIT_CHARS:
        raise ValueError(f"init is {len(text)} characters; a 4x4 matrix as JSON needs far fewer")
    try:
        return json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"init is not JSON of a 4x4 matrix ({type(exc).__name__})") from None


MAX_INIT_CHARS = 4096


class StepReport(BaseModel):
    step: int = Field(description="0: the prior X_0; k: after step model f_k")
    model: int | None = Field(description="the step model that ran (None for a caller's init)")
    transform: Matrix4 = Field(description="X_k, " + CONVENTION)
    inlier_ratio: float | None = Field(description="share of the step's correspondences within the "
                                                   "acceptance radius under X_k")
    num_inliers: int | None
    num_correspondences: int
    src_anchors: int | None = Field(description="source superpoints used as anchors (None at step 0)")
    tgt_anchors: int | None
    time_s: float = Field(description="seconds this step took")
    moved_rotation_deg: float | None = Field(None, description="rotation change from X_{k-1}, degrees")
    moved_translation: float | None = Field(None, description="translation change from X_{k-1}, data units")
    failure: str | None = Field(None, description="why the step kept the previous estimate, if it did")


class Quality(BaseModel):
    inlier_ratio: float | None = Field(description="final step's inlier ratio")
    estimated_overlap: float | None = Field(description="share of source points with a target point near "
                                                        "them under the final transform")
    num_inliers: int | None
    log_inliers: float | None = Field(None, description="verification feature: log(1 + num_inliers) of the "
                                                        "last network step")
    overlap_src: float | None = Field(None, description="verification feature: share of source fine points "
                                                        "with a target fine point within 3.75 cm (model scale)")
    overlap_tgt: float | None = Field(None, description="verification feature: the same, target to source")
    residual: float | None = Field(None, description="verification feature: mean distance of those "
                                                     "neighbours, in radii")
    normal_agreement: float | None = Field(None, description="verification feature: mean |cos| between "
                                                             "the neighbours' normals")
    feature_agreement: float | None = Field(None, description="verification feature: mean cosine between the "
                                                              "neighbours' backbone descriptors")
    free_space_src: float | None = Field(None, description="verification feature of the returned result: share "
                                                           "of source points that land where the target's sensor "
                                                           "saw empty space (null: a cloud has no viewpoint)")
    free_space_tgt: float | None = Field(None, description="the same, target points in the source's free space")
    seen_src: float | None = Field(None, description="verification feature of the returned result: share of source "
                                                     "points that fall where the target's sensor saw a surface at "
                                                     "all (null: a cloud has no viewpoint)")
    seen_tgt: float | None = Field(None, description="the same, target points in the source's view")
    first_accepted: float | None = Field(None, description="search evidence (default searches of a calibrated "
                                                           "bundle; else null): 1 when the first chain was "
                                                           "accepted at once")
    chains_refined: float | None = Field(None, description="search evidence: chains the search refined")
    rival_score: float | None = Field(None, description="search evidence: best verdict score of a refined "
                                                        "candidate more than 10 degrees or 12 voxels from the result")
    rival_screen_score: float | None = Field(None, description="search evidence: best screening score of such "
                                                               "a screened prior")
    agreeing_priors: float | None = Field(None, description="search evidence: screened priors that agree with "
                                                            "the result")
    chain_turn_deg: float | None = Field(None, description="search evidence: how far the returned chain's steps "
                                                           "turned its prior, degrees")


class ScaleReport(BaseModel):
    voxel_size: float = Field(description="the data voxel used, in the clouds' units")
    strategy: str = Field(description="given, unit_scale, auto-units (a power of ten of the model's reference voxel), "
                                      "auto-fitted (fitted to the clouds), coarsened (a given scale made "
                                      "coarser to stay under the superpoint limit)")
    superpoints: list[int] = Field(description="source and target superpoints at that voxel")


class LevellingReport(BaseModel):
    source_tilt_deg: float | None = Field(description="angle of the source's estimated up direction from +z "
                                                      "(null: no dominant ground to estimate it from)")
    target_tilt_deg: float | None
    source_levelled: bool = Field(description="the source was turned upright before the networks read it "
                                              "(tilted more than 5 degrees); the transform is in the "
                                              "clouds' own frames either way")
    target_levelled: bool


class CandidateReport(BaseModel):
    rotation_index: int = Field(description="the source frame's turn (0: none)")
    alternative: int = Field(0, description="0: the base head's best pose in that frame; k: its k-th distinct "
                                            "runner-up (screened when the bundle's search asks for them)")
    screen_inliers: int | None = Field(description="the base head's inliers in that frame (None: not screened)")
    refined: bool
    num_inliers: int
    score: float | None = Field(description="the candidate score the search picks by (the calibration's "
                                            "verdict model; `confidence` is the returned result's)")
    features: dict[str, float] | None
    transform: Matrix4 | None = Field(description="the refined estimate, when refined")
    screen_transform: Matrix4 | None = Field(description="the base head's estimate in that frame")
    screen_score: float | None = Field(None, description="the screening model's score of that estimate (the "
                                                         "base head's inliers without one)")
    prior_transform: Matrix4 | None = Field(None, description="what the refined chain started from: its base "
                                                              "step's estimate")


class HypothesesReport(BaseModel):
    tried: int
    refined: int
    chosen: int = Field(description="index into candidates of the result returned")
    chosen_rotation_index: int
    chosen_alternative: int = Field(0, description="the returned candidate's `alternative`")
    stopped_after_first: bool = Field(description="the first chain was confidently right, nothing else ran")
    candidates: list[CandidateReport]


class ModelRef(BaseModel):
    name: str
    version: str


class PointCounts(BaseModel):
    source: int
    target: int


class DisplayStep(BaseModel):
    step: int
    source_anchors: EncodedPoints | None = Field(description="the source superpoints step k read as anchors, "
                                                            "in the source's frame (None at step 0)")
    target_anchors: EncodedPoints | None = Field(description="the same on the target, in its frame")


class DisplayReport(BaseModel):
    """The clouds as registered, for drawing them: source points move with a step's transform."""

    source: EncodedPoints = Field(description="the source, float32 in its own frame, subsampled")
    target: EncodedPoints = Field(description="the target, float32, subsampled")
    source_total: int = Field(description="points in the source as sent (source.shape[0] of them are here)")
    target_total: int
    steps: list[DisplayStep] = Field(description="one per entry of `steps`, in the same order")


class RegisterResponse(BaseModel):
    request_id: str
    convention: str = Field(CONVENTION, description="how to read `transform`")
    transform: Matrix4 = Field(description="the estimate: " + CONVENTION)
    rotation: Annotated[list[list[float]], Field(min_length=3, max_length=3)] = Field(
        description="R, the 3x3 upper-left block of transform, row-major")
    quaternion_xyzw: Annotated[list[float], Field(min_length=4, max_length=4)] = Field(
        description="R as a unit quaternion, scalar last (x, y, z, w)")
    translation: Annotated[list[float], Field(min_length=3, max_length=3)] = Field(
        description="t, in the clouds' units")
    registered: bool | None = Field(description="the calibrated verdict: true when confidence reaches the "
                                                "model's threshold (chosen for 98% precision on validation "
                                                "pairs); null when the model has no calibration")
    confidence: float | None = Field(description="calibrated probability that the transform is right "
                                                 "(RMSE < 0.2 m at room scale)")
    steps: list[StepReport] = Field(description="X_0 .. X_k as run for the chosen hypothesis (the chain may "
                                                "stop early)")
    stopped_early: bool
    quality: Quality
    hypotheses: HypothesesReport | None = Field(None, description="the hypotheses tried and how each verified")
    scale: ScaleReport | None = Field(None, description="the scale the pair was registered at, and why")
    levelling: LevellingReport | None = Field(None, description="models trained on upright scans (outdoor): "
                                                                "each cloud's tilt and whether it was levelled")
    timings: dict[str, float] = Field(description="seconds per stage: decode_s, queue_s, encode_s, chain_s, "
                                                  "refine_s (when refined), total_s (encode to end), server_s "
                                                  "(the whole request in the server)")
    model: ModelRef
    refinement: dict[str, Any] = Field(default_factory=dict, description="what the classical refinement "
                                                                          "did, when asked for")
    num_points: PointCounts
    display: DisplayReport | None = Field(None, description="the clouds and anchors, when `display_points` "
                                                            "asked for them")


class ExampleFiles(BaseModel):
    source: str = Field(description="URL of the source cloud (.npy, float32 metres)")
    target: str


class Example(BaseModel):
    name: str
    summary: str = Field(description="the first line of the example's README")
    files: ExampleFiles


class ExampleList(BaseModel):
    examples: list[Example]


class ErrorDetail(BaseModel):
    loc: str
    msg: str


class ErrorBody(BaseModel):
    code: str = Field(description="stable, machine-readable: invalid_point_cloud, decode_error, "
                                  "unsupported_format, unsupported_media_type, invalid_request, invalid_json, "
                                  "invalid_options, payload_too_large, unauthorized, not_found, overloaded, "
                                  "timeout, model_not_ready, model_unavailable, internal_error, ...")
    message: str = Field(description="what is wrong and what to do, for a person")
    request_id: str | None = Field(description="also in the X-Request-ID header")
    details: list[ErrorDetail] | None = Field(None, description="request validation problems (at most 10)")


class ErrorResponse(BaseModel):
    error: ErrorBody


class Liveness(BaseModel):
    live: bool


class Readiness(BaseModel):
    ready: bool


class ModelReadiness(BaseModel):
    name: str
    ready: bool


class ModelStatus(BaseModel):
    name: str
    versions: list[str] = Field(description="the versions served (one per bundle); empty when its manifest "
                                            "cannot be read")
    ready: bool
    state: str = Field(description="starting, loading, warming, ready or failed")


class ModelList(BaseModel):
    default_model: str = Field(description="the model of a request that names none")
    models: list[ModelStatus]


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class TensorSpec(BaseModel):
    name: str
    datatype: str
    shape: list[int] = Field(description="-1: any length")
    description: str


class InputContract(BaseModel):
    formats: list[str] = Field(description="file types of /v1/register/files, by extension")
    encodings: list[str] = Field(description="cloud encodings of /v1/register")
    units: str
    reference_voxel: float = Field(description="metres: the data voxel that maps to the model's scale")
    min_points: int
    max_points: int = Field(description="per cloud, this server's limit")
    max_superpoints: int = Field(description="coarse points per cloud after voxelisation, at model scale")
    max_body_bytes: int


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorSpec]
    outputs: list[TensorSpec]
    mode: str = Field(description="amr: step model k runs at step k; peal: one step model at every step")
    default_steps: int = Field(description="K when a request does not say")
    num_step_models: int = Field(description="the largest K a request may ask for (amr mode)")
    model_voxel_size: float = Field(description="the first voxel grid, in model units (metres)")
    files: dict[str, str] = Field(description="sha256 of every bundle file (the ONNX graphs among them), as "
                                              "the manifest lists them")
    verified: bool = Field(True, description="whether the server checked every file against these sha256 at "
                                             "load (false only with AMR_VERIFY_BUNDLE=false)")
    opset: int | None = Field(None, description="ONNX opset, when the bundle records it")
    input_contract: InputContract


# Open Inference Protocol (KServe v2) inference: POST /v2/models/{name}/infer

# A parameter's value, as the protocol has it: a string, a number or a boolean.
ParameterValue = Annotated[str, Strict()] | Annotated[bool, Strict()] | Annotated[int, Strict()] | float
TENSOR_PARAMETERS_DESCRIPTION = ("`binary_data_size` on an input whose bytes follow the JSON header (the binary "
                                 "tensor extension); nothing else")


class InferInputTensor(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="SOURCE (the cloud to move) or TARGET (the cloud to align it to)",
                      examples=["SOURCE"])
    shape: Annotated[list[Annotated[int, Strict(), Field(ge=0)]], Field(
        description="[N, 3]: N points of x, y, z", examples=[[120, 3]])]
    datatype: str = Field(description="FP32 or FP64", examples=["FP32"])
    parameters: dict[str, ParameterValue] | None = Field(None, description=TENSOR_PARAMETERS_DESCRIPTION)
    data: list[Any] = Field(default_factory=list, description="the N x 3 numbers in row-major order, flat "
                                                              "([x0, y0, z0, x1, ...]) or nested as the shape; "
                                                              "absent with binary_data_size")


class InferRequestedOutput(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="TRANSFORM, REGISTERED, CONFIDENCE or INLIER_RATIO")
    parameters: dict[str, ParameterValue] | None = Field(
        None, description="`binary_data` is accepted and the output comes back as JSON all the same")


class InferParameters(RegistrationOptions):
    """The registration options as the request's parameters (the protocol's values are scalars,
    so `init` comes as JSON text of the 4x4 matrix)."""

    init: Any = Field(None, description="initial transform X_0 as JSON text of a row-major 4x4 rigid matrix "
                                        "(source into target)",
                      examples=["[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"])
    binary_data_output: bool | None = Field(None, description="accepted for stock clients; outputs always come "
                                                              "back as JSON")

    @field_validator("init", mode="before")
    @classmethod
    def _array_init(cls, value: Any) -> Any:
        # Replaces RegistrationOptions' conversion: a parameter carries the matrix as JSON text.
        return _matrix_json(value) if isinstance(value, str) else value

    @field_validator("init")
    @classmethod
    def _rigid_init(cls, value: Any) -> Any:
        if value is not None:
            check_rigid(value, "init")
        return value

    def to_options(self) -> RegistrationOptions:
        return RegistrationOptions(**self.model_dump(include=set(RegistrationOptions.model_fields)))


class InferenceRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str | None = Field(None, max_length=256, description="echoed in the response")
    parameters: InferParameters = Field(default_factory=InferParameters,
                                        description="the registration options (the fields of /v1/register's "
                                                    "`options`); unknown ones are refused")
    inputs: list[InferInputTensor] = Field(min_length=1, description="SOURCE and TARGET")
    outputs: list[InferRequestedOutput] | None = Field(None, description="the outputs wanted; default all")


class InferOutputTensor(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    data: list[Any] = Field(description="row-major, flat")


class InferenceResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = Field(None, description="the request's id, when it gave one")
    parameters: dict[str, ParameterValue] = Field(
        description="request_id, steps (steps run after X_0), stopped_early, voxel_size, scale_strategy, and the "
                    "timings in seconds (decode_s, queue_s, encode_s, chain_s, total_s, server_s, ...)")
    outputs: list[InferOutputTensor]
