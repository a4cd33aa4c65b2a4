"""Every error the API returns has one shape: `{"error": {"code", "message", "request_id"}}`
(plus `details` for request validation), with the request id also in `X-Request-ID`.

The package's own errors (`amr.errors.AmrError` and its subclasses) carry a stable `code`; their
HTTP status is decided here alone (STATUS_BY_ERROR). FastAPI's and Starlette's errors get the same
shape. Anything else is a bug: the request middleware answers it with a 500 `internal_error` and
the request id (the traceback goes to the log under it), never advice about the client's data.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from amr.errors import AmrError, BundleError, InputError, OptionsError, RegistrationError
from amr.io.errors import UnsupportedFormatError

log = logging.getLogger("amr.api")

REQUEST_ID_KEY = "amr.request_id"
# At most this many validation problems are listed; a cloud of a million bad rows must not
# come back as a million-line answer.
MAX_DETAILS = 10

CODES_BY_STATUS = {
    400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
    408: "body_timeout", 413: "payload_too_large", 415: "unsupported_media_type", 422: "invalid_request",
    503: "unavailable", 504: "timeout",
}


# The status of each kind of package error, by its nearest class (see status_of).
STATUS_BY_ERROR: dict[type[AmrError], int] = {
    UnsupportedFormatError: 415, InputError: 422, OptionsError: 422, RegistrationError: 422, BundleError: 503,
}


def status_of(error: AmrError) -> int:
    for kind in type(error).__mro__:
        if kind in STATUS_BY_ERROR:
            return STATUS_BY_ERROR[kind]
    return 500  # an AmrError of no known kind is a bug of this table


class InvalidJsonBody(Exception):
    """A JSON request body that is not JSON, or nests deeper than the API reads (422 invalid_json)."""


class ApiError(Exception):
    """An error answer decided by the API itself (auth, limits, readiness, options)."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers or {}


class PayloadTooLarge(HTTPException):
    """Raised from inside the body reader once the limit is passed; an HTTPException so that
    FastAPI's body parsing lets it through instead of turning it into a 400."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request body exceeds the limit of {limit} bytes (AMR_MAX_BODY_BYTES)")


class BodyTimeout(HTTPException):
    """Raised from inside the body reader when a client stops sending in the middle of a body;
    an HTTPException for the same reason as PayloadTooLarge."""

    def __init__(self, seconds: float) -> None:
        super().__init__(408, f"no part of the request body arrived for {seconds:g} s (AMR_BODY_TIMEOUT_S)")


def request_id_of(scope_or_request: Any) -> str | None:
    scope = scope_or_request.scope if isinstance(scope_or_request, Request) else scope_or_request
    return scope.get(REQUEST_ID_KEY)


def error_content(code: str, message: str, request_id: str | None, details: list | None = None) -> dict:
    error: dict[str, Any] = {"code": code, "message": message, "request_id": request_id}
    if details:
        error["details"] = details
    return {"error": error}


def error_response(request: Request, status: int, code: str, message: str,
                   headers: dict[str, str] | None = None, details: list | None = None) -> JSONResponse:
    metrics = getattr(request.app.state, "metrics", None)
    if metrics is not None:
        metrics.errors.labels(code).inc()
    return JSONResponse(error_content(code, message, request_id_of(request), details), status_code=status,
                        headers=headers)


def describe_validation_errors(errors: list[dict]) -> tuple[str, list[dict]]:
    """A one-line message and a short list of {loc, msg} from pydantic's errors, without the
    offending input (which may be a whole cloud)."""
    details = []
    for error in errors[:MAX_DETAILS]:
        location = ".".join(str(part) for part in error.get("loc", ()))
        message = error.get("msg", "invalid")
        context = error.get("ctx") or {}
        if error.get("type") == "json_invalid":
            # FastAPI puts the character offset where a field name would be.
            position = error.get("loc", ("body", "?"))[-1]
            location, message = "body", f"not valid JSON at character {position}: {context.get('error', message)}"
        details.append({"loc": location, "msg": message})
    message = "; ".join(f"{d['loc']}: {d['msg']}" if d["loc"] else d["msg"] for d in details)
    if len(errors) > MAX_DETAILS:
        message += f"; and {len(errors) - MAX_DETAILS} more"
    return message or "invalid request", details


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(request, exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(AmrError)
    async def _amr_error(request: Request, exc: AmrError) -> JSONResponse:
        return error_response(request, status_of(exc), exc.code, str(exc))

    @app.exception_handler(InvalidJsonBody)
    async def _invalid_json(request: Request, exc: InvalidJsonBody) -> JSONResponse:
        return error_response(request, 422, "invalid_json", str(exc))

    @app.exception_handler(RequestValidationError)
    async def _request_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = list(exc.errors())
        message, details = describe_validation_errors(errors)
        code = "invalid_json" if any(e.get("type") == "json_invalid" for e in errors) else "invalid_request"
        return error_response(request, 422, code, message, details=details)

    @app.exception_handler(ValidationError)
    async def _model_validation(request: Request, exc: ValidationError) -> JSONResponse:
        # Raised where the API validates client input itself (the multipart options).
        message, details = describe_validation_errors(exc.errors())
        return error_response(request, 422, "invalid_request", message, details=details)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = CODES_BY_STATUS.get(exc.status_code, "http_error")
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no route {request.method} {request.url.path}; see /docs"
        elif exc.status_code == 405:
            message = f"{request.method} is not allowed on {request.url.path}"
        return error_response(request, exc.status_code, code, message, headers=getattr(exc, "headers", None))
