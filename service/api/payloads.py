"""From request payloads to validated (N, 3) float64 point arrays, through amr.io.

JSON clouds come as rows or as base64 of little-endian float32/float64 with a shape; uploads
are files decoded by their extension (or an explicit format). Validation is amr.io's
`validate_points`, under the server's limits.

A JSON body is read as a stream of parser events (ijson, on yajl), never as one Python
object tree: a cloud's rows go straight into float64 blocks, counted as they arrive, and the
read stops at the first row past the point limit. Everything else in the body (options, a
base64 cloud) is small and is validated by the RegisterRequest model itself, so the schema has
one implementation. This runs in a worker thread (see ModelState.register): the event loop
keeps answering while a large body is parsed.
"""

from __future__ import annotations

import base64
import binascii
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import ijson
import numpy as np
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from amr.io import (
    DepthCamera,
    decode_point_cloud,
    format_from_path,
    normalize_format,
    validate_points,
)
from amr.io.errors import InvalidPointCloudError, PointCloudDecodeError
from amr.options import RegistrationOptions

from .errors import InvalidJsonBody
from .schemas import EncodedPoints, RegisterRequest

ELEMENT_TYPES = {"float32": np.dtype("<f4"), "float64": np.dtype("<f8")}
# Deepest nesting of arrays and objects a register body may have: (N, 3) rows are depth 3 and
# options depth 4 (an init matrix); a deeper body is not a request, and refusing it bounds the
# parser's and pydantic's stacks.
MAX_JSON_DEPTH = 32
# Rows gathered as Python floats before they become one float64 block: bounds that list to a
# few MB whatever the cloud's size.
ROWS_PER_BLOCK = 65536
# Most parser events any other field's value may take (options, a base64 cloud's object: tens):
# a field that is not a cloud's rows is built as Python objects, so it must stay small.
MAX_VALUE_EVENTS = 4096
CLOUD_FIELDS = ("source", "target")


@dataclass(frozen=True)
class CloudLimits:
    """Points per cloud this server accepts (raw points, before voxelisation)."""

    min_points: int
    max_points: int


@dataclass(frozen=True)
class RegisterPayload:
    """A parsed /v1/register body: both clouds validated, (N, 3) and (M, 3) float64 in the
    caller's units, the options and the model it names (None: the default)."""

    source: np.ndarray
    target: np.ndarray
    options: RegistrationOptions
    model: str | None = None
    display_points: int | None = None


def decode_encoded_points(cloud: EncodedPoints, name: str) -> np.ndarray:
    """The array of `cloud.shape` (rows, columns) behind the base64 text, in its element type."""
    try:
        raw = base64.b64decode(cloud.data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise PointCloudDecodeError(f"{name}.data is not valid base64 ({exc})") from exc
    dtype = ELEMENT_TYPES[cloud.dtype]
    rows, columns = cloud.shape
    needed = rows * columns * dtype.itemsize
    if len(raw) != needed:
        raise PointCloudDecodeError(f"{name}: shape {cloud.shape} of {cloud.dtype} needs {needed} bytes, "
                                    f"the base64 data holds {len(raw)}")
    return np.frombuffer(raw, dtype=dtype).reshape(rows, columns)


def parse_register_body(body: bytes, limits: CloudLimits) -> RegisterPayload:
    """The JSON body of /v1/register as validated clouds and options.

    Raises:
        InvalidJsonBody: not JSON, or nested deeper than MAX_JSON_DEPTH.
        RequestValidationError: the body does not match RegisterRequest (locations as FastAPI's).
        PointCloudError: a cloud that is not usable (too many rows is found while reading them).
    """
    if not body.strip():
        raise RequestValidationError([{"type": "missing", "loc": ("body",), "msg": "Field required"}])
    events = _JsonEvents(body)
    document, rows = events.register_document(limits.max_points)
    try:
        request = RegisterRequest.model_validate(document)
    except ValidationError as exc:
        raise RequestValidationError([{**error, "loc": ("body", *error["loc"])}
                                      for error in exc.errors(include_url=False, include_input=False)]) from None
    clouds = []
    for name in CLOUD_FIELDS:
        cloud = getattr(request, name)
        points = decode_encoded_points(cloud, name) if isinstance(cloud, EncodedPoints) else rows[name]
        clouds.append(validate_points(points, name, min_points=limits.min_points, max_points=limits.max_points))
    return RegisterPayload(source=clouds[0], target=clouds[1], options=request.options, model=request.model,
                           display_points=request.display_points)


class _JsonEvents:
    """ijson's events of one body, with its errors as InvalidJsonBody."""

    def __init__(self, body: bytes) -> None:
        self._events: Iterator[tuple[str, Any]] = ijson.basic_parse(body, use_float=True)

    def next(self) -> tuple[str, Any]:
        try:
            return next(self._events)
        except ijson.JSONError as exc:
            raise InvalidJsonBody(f"the body is not valid JSON: {_first_line(exc)}") from None
        except StopIteration:
            raise InvalidJsonBody("the body is not valid JSON: it ends early") from None

    def register_document(self, max_points: int) -> tuple[Any, dict[str, np.ndarray]]:
        """The body as a JSON value in which each cloud sent as rows is replaced by [] (so the
        model validates everything else), and those clouds' rows as (N, 3) float64."""
        event, value = self.next()
        if event != "start_map":
            return self.value(event, value, depth=0, field=()), {}
        document: dict[str, Any] = {}
        rows: dict[str, np.ndarray] = {}
        while True:
            event, key = self.next()
            if event == "end_map":
                break
            event, value = self.next()
            if key in CLOUD_FIELDS and event == "start_array":
                rows[key], document[key] = self.rows(key, max_points), []
            else:
                document[key] = self.value(event, value, depth=1, field=(key,))
        self.end()
        return document, rows

    def end(self) -> None:
        try:
            event = next(self._events, None)
        except ijson.JSONError as exc:
            raise InvalidJsonBody(f"the body is not valid JSON: {_first_line(exc)}") from None
        if event is not None:
            raise InvalidJsonBody("the body is not valid JSON: more follows the object")

    def value(self, event: str, value: Any, depth: int, field: tuple[str, ...]) -> Any:
        """The JSON value that starts with (event, value), `depth` levels inside the body, at
        `field` (its location, for errors)."""
        if event not in ("start_map", "start_array"):
            return value
        builder = ijson.ObjectBuilder()
        level = 0
        for _ in range(MAX_VALUE_EVENTS):
            builder.event(event, value)
            if event in ("start_map", "start_array"):
                level += 1
                if depth + level > MAX_JSON_DEPTH:
                    raise InvalidJsonBody(f"the body nests arrays and objects deeper than {MAX_JSON_DEPTH} "
                                          "levels; a register request needs 4")
            elif event in ("end_map", "end_array"):
                level -= 1
                if level == 0:
                    return builder.value
            event, value = self.next()
        raise RequestValidationError([{"type": "too_long", "loc": ("body", *field),
                                       "msg": f"more than {MAX_VALUE_EVENTS} values; only a cloud's rows may be "
                                              "that long"}])

    def infer_document(self, max_values: int) -> tuple[Any, list[np.ndarray | None]]:
        """An inference request body as a JSON value in which each input's `data` array is
        replaced by [] (so the model validates everything else), and those arrays' numbers as
        flat float64, one per input in order (None where an input has no data array)."""
        event, value = self.next()
        if event != "start_map":
            return self.value(event, value, depth=0, field=()), []
        document: dict[str, Any] = {}
        data: list[np.ndarray | None] = []
        while True:
            event, key = self.next()
            if event == "end_map":
                break
            event, value = self.next()
            if key == "inputs" and event == "start_array":
                document[key] = self._tensors(data, max_values)
            else:
                document[key] = self.value(event, value, depth=1, field=(key,))
        self.end()
        return document, data

    def _tensors(self, data: list[np.ndarray | None], max_values: int) -> list[Any]:
        """After the "[" of `inputs`: its tensors, each data array read into `data`."""
        tensors: list[Any] = []
        while True:
            event, value = self.next()
            if event == "end_array":
                return tensors
            index = len(tensors)
            if event != "start_map":
                tensors.append(self.value(event, value, depth=2, field=("inputs", index)))
                data.append(None)
                continue
            tensor: dict[str, Any] = {}
            numbers = None
            while True:
                event, key = self.next()
                if event == "end_map":
                    break
                event, value = self.next()
                if key == "data" and event == "start_array":
                    numbers, tensor[key] = self.numbers(("inputs", index, "data"), max_values), []
                else:
                    tensor[key] = self.value(event, value, depth=3, field=("inputs", index, key))
            tensors.append(tensor)
            data.append(numbers)

    def numbers(self, field: tuple[Any, ...], max_values: int) -> np.ndarray:
        """After a tensor's opening "[": its numbers, flat or nested (row-major either way), as
        float64, at most max_values of them."""
        blocks: list[np.ndarray] = []
        numbers: list[float] = []
        count, level = 0, 1
        while level:
            event, value = self.next()
            if event == "start_array":
                level += 1
                if 3 + level > MAX_JSON_DEPTH:
                    raise InvalidJsonBody(f"the body nests arrays and objects deeper than {MAX_JSON_DEPTH} levels")
            elif event == "end_array":
                level -= 1
            elif event == "number":
                if count == max_values:
                    raise InvalidPointCloudError(f"{field[0]}[{field[1]}]: more than {max_values} values exceed the "
                                                 f"limit of {max_values // 3} points of 3 coordinates")
                numbers.append(value)
                count += 1
                if len(numbers) >= 3 * ROWS_PER_BLOCK:
                    blocks.append(np.array(numbers, dtype=np.float64))
                    numbers = []
            else:  # true/false, a string, null or an object: an FP32/FP64 tensor holds numbers only
                raise RequestValidationError([{"type": "float_type", "loc": ("body", *field, count),
                                               "msg": "Input should be a valid number"}])
        blocks.append(np.array(numbers, dtype=np.float64))
        return np.concatenate(blocks) if len(blocks) > 1 else blocks[0]

    def rows(self, name: str, max_points: int) -> np.ndarray:
        """After a cloud's opening "[": its [x, y, z] rows as (N, 3) float64, N <= max_points."""
        blocks: list[np.ndarray] = []
        numbers: list[float] = []
        row = 0
        while True:
            event, value = self.next()
            if event == "end_array":
                break
            if event != "start_array":
                _not_a(name, (row,), "valid list", "list_type")
            if row == max_points:
                raise InvalidPointCloudError(f"{name}: more than {max_points} points exceed the limit of "
                                             f"{max_points} (stopped reading at row {row + 1})")
            columns = 0
            while True:
                event, value = self.next()
                if event == "end_array":
                    break
                # int or float only (a bool is its own event): as the model's Strict float
                if event != "number":
                    _not_a(name, (row, columns), "valid number", "float_type")
                numbers.append(value)
                columns += 1
            if columns != 3:
                raise InvalidPointCloudError(f"{name}: row {row} has {columns} values; a cloud is (N, 3) rows "
                                             "of x, y, z")
            row += 1
            if len(numbers) >= 3 * ROWS_PER_BLOCK:
                blocks.append(np.array(numbers, dtype=np.float64).reshape(-1, 3))
                numbers = []
        blocks.append(np.array(numbers, dtype=np.float64).reshape(-1, 3))
        return np.concatenate(blocks) if len(blocks) > 1 else blocks[0]


def _not_a(name: str, where: tuple[int, ...], kind: str, error_type: str) -> None:
    raise RequestValidationError([{"type": error_type, "loc": ("body", name, *where),
                                   "msg": f"Input should be a {kind}"}])


def _first_line(error: Exception) -> str:
    # yajl's message is the error, then the text around it with a pointer on later lines
    text = error.args[0] if error.args else str(error)
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    return str(text).strip().splitlines()[0] if str(text).strip() else "unreadable"


def points_from_upload(data: bytes, filename: str | None, file_format: str | None, name: str,
                       limits: CloudLimits, camera: DepthCamera | None = None) -> np.ndarray:
    """An uploaded file (any format of amr.io) as validated (N, 3) float64 in its units.

    file_format: overrides the format the file name's extension gives. camera: the intrinsics
    and depth scale of a depth image (its points come out in metres).
    """
    label = f"{name} ({filename})" if filename else name
    fmt = normalize_format(file_format) if file_format else format_from_path(filename or label)
    return decode_point_cloud(data, fmt, name=label, min_points=limits.min_points, max_points=limits.max_points,
                              camera=camera)
