"""Open Inference Protocol (KServe v2) inference: POST /v2/models/{name}[/versions/{v}]/infer.

A request's inputs are the tensors SOURCE and TARGET, FP32 or FP64 of shape [N, 3], their data
row-major (flat or nested); its `parameters` are the registration options. The answer's outputs
are TRANSFORM (FP64 [4, 4], row-major, source into target), REGISTERED (BOOL [1]), CONFIDENCE
(FP64 [1]) and INLIER_RATIO (FP64 [1]); an output the result does not have (no calibration,
no inlier ratio) is left out. Scalars of the rest (steps, scale, timings) are the response's
`parameters`; the whole record is /v1/register's.

The body is read as /v1/register's is (payloads.py): a stream of parser events in a worker
thread, each tensor's numbers into float64 blocks, stopping at the first value past the point
limit. The binary tensor extension is read too: with `Inference-Header-Content-Length: L`
the first L bytes are the JSON header, and each input with `parameters.binary_data_size`
takes its bytes, little-endian, from what follows, in the inputs' order. Outputs always come
back as JSON, which stock clients (tritonclient) read as well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from amr.io import validate_points
from amr.io.errors import PointCloudDecodeError
from amr.runtime.runtime import RegistrationResult

from .errors import InvalidJsonBody
from .payloads import CloudLimits, _JsonEvents
from .schemas import InferenceRequest, InferInputTensor, TensorSpec
from .state import DecodedPair

INFER_INPUTS = ("SOURCE", "TARGET")
INPUT_DTYPES = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
# Tensor parameters of the protocol this server reads; any other is refused, as an unknown option is.
INPUT_TENSOR_PARAMETERS = {"binary_data_size"}
OUTPUT_TENSOR_PARAMETERS = {"binary_data"}
OUTPUT_SPECS = {
    "TRANSFORM": TensorSpec(name="TRANSFORM", datatype="FP64", shape=[4, 4],
                            description="row-major, maps source points into the target frame: "
                                        "p_target = R @ p_source + t"),
    "REGISTERED": TensorSpec(name="REGISTERED", datatype="BOOL", shape=[1],
                             description="the calibrated verdict (confidence >= the model's threshold); absent "
                                         "when the model has no calibration"),
    "CONFIDENCE": TensorSpec(name="CONFIDENCE", datatype="FP64", shape=[1],
                             description="calibrated probability that the transform is right; absent when the "
                                         "model has no calibration"),
    "INLIER_RATIO": TensorSpec(name="INLIER_RATIO", datatype="FP64", shape=[1],
                               description="the last step's inlier ratio; absent when it has none"),
}


def infer_outputs(calibrated: bool) -> list[TensorSpec]:
    """The outputs a model gives: REGISTERED and CONFIDENCE only with a calibration."""
    return [spec for name, spec in OUTPUT_SPECS.items()
            if calibrated or name not in ("REGISTERED", "CONFIDENCE")]


@dataclass(frozen=True)
class InferPayload:
    pair: DecodedPair
    id: str | None
    outputs: tuple[str, ...]  # the outputs asked for, in OUTPUT_SPECS' order


def _invalid(location: tuple[Any, ...], message: str, kind: str = "value_error") -> RequestValidationError:
    return RequestValidationError([{"type": kind, "loc": ("body", *location), "msg": message}])


def parse_infer_body(body: bytes, limits: CloudLimits, header_length: int | None = None) -> InferPayload:
    """An inference request (JSON, or a JSON header of header_length bytes and binary tensors)
    as the validated pair, the request's id and the outputs asked for.

    Raises:
        InvalidJsonBody: the JSON is not JSON, or nests too deep.
        RequestValidationError: the request does not match the protocol or this model's inputs
            (a missing or unknown input, a shape that is not [N, 3], a datatype other than FP32
            and FP64, data that does not fill the shape, an unknown parameter or output).
        PointCloudError: a cloud that is not usable (too many values is found while reading).
    """
    if header_length is not None and not 0 < header_length <= len(body):
        raise InvalidJsonBody(f"Inference-Header-Content-Length {header_length} does not fit the body's "
                              f"{len(body)} bytes")
    header, binary = (body, b"") if header_length is None else (body[:header_length], body[header_length:])
    if not header.strip():
        raise RequestValidationError([{"type": "missing", "loc": ("body",), "msg": "Field required"}])
    document, numbers = _JsonEvents(header).infer_document(3 * limits.max_points)
    try:
        request = InferenceRequest.model_validate(document)
    except ValidationError as exc:
        raise RequestValidationError([{**error, "loc": ("body", *error["loc"])}
                                      for error in exc.errors(include_url=False, include_input=False)]) from None
    clouds: dict[str, np.ndarray] = {}
    offset = 0
    for index, tensor in enumerate(request.inputs):
        if tensor.name not in INFER_INPUTS:
            raise _invalid(("inputs", index, "name"), f"unknown input {tensor.name!r}; the inputs are SOURCE and "
                                                      "TARGET")
        if tensor.name in clouds:
            raise _invalid(("inputs", index, "name"), f"input {tensor.name} is given twice")
        points, offset = _tensor_points(tensor, index, numbers[index], binary, offset)
        clouds[tensor.name] = validate_points(points, tensor.name, min_points=limits.min_points,
                                              max_points=limits.max_points)
    if offset != len(binary):
        raise PointCloudDecodeError(f"{len(binary) - offset} bytes follow the JSON header beyond the inputs' "
                                    "binary_data_size")
    missing = [name for name in INFER_INPUTS if name not in clouds]
    if missing:
        raise _invalid(("inputs",), f"input {' and '.join(missing)} is missing; the inputs are SOURCE and TARGET",
                       "missing")
    outputs = tuple(OUTPUT_SPECS)
    if request.outputs is not None:
        for index, output in enumerate(request.outputs):
            if output.name not in OUTPUT_SPECS:
                raise _invalid(("outputs", index, "name"), f"unknown output {output.name!r}; the outputs are "
                                                           f"{', '.join(OUTPUT_SPECS)}")
            _check_parameters(output.parameters, OUTPUT_TENSOR_PARAMETERS, ("outputs", index))
        asked = {output.name for output in request.outputs}
        outputs = tuple(name for name in OUTPUT_SPECS if name in asked)
    pair = DecodedPair(clouds["SOURCE"], clouds["TARGET"], request.parameters.to_options())
    return InferPayload(pair=pair, id=request.id, outputs=outputs)


def _check_parameters(parameters: dict[str, Any] | None, known: set[str], location: tuple[Any, ...]) -> None:
    for key in parameters or {}:
        if key not in known:
            raise _invalid((*location, "parameters", key), f"unknown tensor parameter {key!r}", "extra_forbidden")


def _tensor_points(tensor: InferInputTensor, index: int, numbers: np.ndarray | None, binary: bytes,
                   offset: int) -> tuple[np.ndarray, int]:
    """The tensor as (N, 3) in its datatype, from its JSON numbers or its bytes at `offset` of the
    binary part; and the offset after it."""
    _check_parameters(tensor.parameters, INPUT_TENSOR_PARAMETERS, ("inputs", index))
    dtype = INPUT_DTYPES.get(tensor.datatype)
    if dtype is None:
        raise _invalid(("inputs", index, "datatype"), f"{tensor.name}: datatype {tensor.datatype!r}; a cloud is "
                                                      "FP32 or FP64")
    if len(tensor.shape) != 2 or tensor.shape[1] != 3:
        raise _invalid(("inputs", index, "shape"), f"{tensor.name}: shape {tensor.shape}; a cloud is [N, 3]")
    count = tensor.shape[0] * 3
    binary_size = (tensor.parameters or {}).get("binary_data_size")
    if binary_size is None:
        if numbers is None:
            raise _invalid(("inputs", index, "data"), f"{tensor.name}: no data (nor binary_data_size)", "missing")
        if len(numbers) != count:
            raise _invalid(("inputs", index, "data"), f"{tensor.name}: shape {tensor.shape} holds {count} values, "
                                                      f"data has {len(numbers)}")
        # FP32 data are FP32 values: the numbers a client printed from float32 come back exactly
        return numbers.astype(dtype).reshape(-1, 3), offset
    if numbers is not None and len(numbers):
        raise _invalid(("inputs", index, "data"), f"{tensor.name}: both data and binary_data_size")
    if not isinstance(binary_size, int) or isinstance(binary_size, bool) or binary_size != count * dtype.itemsize:
        raise _invalid(("inputs", index, "parameters", "binary_data_size"),
                       f"{tensor.name}: binary_data_size {binary_size!r}; shape {tensor.shape} of "
                       f"{tensor.datatype} is {count * dtype.itemsize} bytes")
    if offset + binary_size > len(binary):
        raise PointCloudDecodeError(f"{tensor.name}: binary_data_size {binary_size} runs past the body's "
                                    f"{len(binary)} binary bytes")
    points = np.frombuffer(binary, dtype=dtype, count=count, offset=offset).reshape(-1, 3)
    return points, offset + binary_size


def _scalar(value: Any) -> bool:
    return isinstance(value, str | bool | int) or (isinstance(value, float) and math.isfinite(value))


def infer_response(result: RegistrationResult, payload: InferPayload, timings: dict[str, float],
                   request_id: str | None) -> dict:
    """The protocol's response: the outputs asked for that the result has, its scalars as parameters."""
    values: dict[str, Any] = {
        "TRANSFORM": np.asarray(result.transform, dtype=np.float64).reshape(-1).tolist(),
        "REGISTERED": None if result.registered is None else [bool(result.registered)],
        "CONFIDENCE": None if result.confidence is None else [float(result.confidence)],
        "INLIER_RATIO": None if result.quality.get("inlier_ratio") is None
        else [float(result.quality["inlier_ratio"])],
    }
    outputs = []
    for name in payload.outputs:
        data = values[name]
        if data is None or not all(_scalar(value) for value in data):  # NaN is no JSON number
            continue
        spec = OUTPUT_SPECS[name]
        outputs.append({"name": name, "datatype": spec.datatype, "shape": spec.shape, "data": data})
    scale = result.scale
    parameters = {"request_id": request_id, "steps": max(len(result.chain.steps) - 1, 0),
                  "stopped_early": bool(result.chain.stopped_early),
                  "voxel_size": None if scale is None else float(scale.voxel_size),
                  "scale_strategy": None if scale is None else scale.strategy,
                  **{key: float(seconds) for key, seconds in timings.items()}}
    response = {"model_name": result.model["name"], "model_version": result.model["version"],
                "parameters": {key: value for key, value in parameters.items() if _scalar(value)},
                "outputs": outputs}
    if payload.id is not None:
        response["id"] = payload.id
    return response
