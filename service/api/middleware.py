"""The ASGI layer in front of every route: request id, API key, body size limit, HTTP metrics,
and a last-resort structured 500.

It is plain ASGI (not a Starlette BaseHTTPMiddleware) because the body limit has to be counted
while the body is read, and the API key checked before a byte of it is read.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import re
import time
import uuid
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import REQUEST_ID_KEY, BodyTimeout, PayloadTooLarge, error_content
from .metrics import ApiMetrics
from .settings import ApiSettings

log = logging.getLogger("amr.api")

# Routes a load balancer or orchestrator probes without credentials.
# Never behind the API key: health, and the viewer's page, its static files and the shipped
# examples (the page asks for the key and sends it with its API calls).
def is_public(path: str) -> bool:
    return path.startswith("/v2/health/") or path == "/viewer" or path.startswith("/viewer/")

# Where the request's arrival time (time.perf_counter()) is kept in the ASGI scope.
STARTED_KEY = "amr.started"
# A client's X-Request-ID is kept when it is a sane token, so its logs and ours line up.
CLIENT_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


REGISTER_PREFIX = "/v1/register"
MODELS_PREFIX = "/v2/models/"


def is_registration(scope: Scope) -> bool:
    """A request that takes a registration slot: the register routes and the models' infer routes."""
    path = scope.get("path", "")
    return scope.get("method") == "POST" and (path.startswith(REGISTER_PREFIX) or
                                              (path.startswith(MODELS_PREFIX) and path.endswith("/infer")))


class ApiGuard:
    def __init__(self, app: ASGIApp, settings: ApiSettings, metrics: ApiMetrics, state: Any = None) -> None:
        # state: the app's ServedModels, asked whether a registration would be refused as overloaded
        self.app, self.settings, self.metrics, self.state = app, settings, metrics, state
        self.api_key = settings.api_key_value()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        client_id = _header(scope, b"x-request-id")
        request_id = client_id if client_id and CLIENT_REQUEST_ID.match(client_id) else uuid.uuid4().hex
        scope[REQUEST_ID_KEY] = request_id
        started = scope[STARTED_KEY] = time.perf_counter()
        status = {"code": 500, "sent": False}
        body_bytes = 0
        limit = self.settings.max_body_bytes

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"], status["sent"] = message["status"], True
                message = {**message, "headers": [*message.get("headers", []),
                                                  (b"x-request-id", request_id.encode())]}
            await send(message)

        body = {"done": False}

        async def counting_receive() -> Message:
            nonlocal body_bytes
            if body["done"]:  # later reads wait for a disconnect, which may take as long as it takes
                return await receive()
            # a client that stops sending mid-body must not hold a connection (and its buffers) forever
            try:
                message = await asyncio.wait_for(receive(), self.settings.body_timeout_s)
            except TimeoutError:
                raise BodyTimeout(self.settings.body_timeout_s) from None
            if message["type"] != "http.request" or not message.get("more_body", False):
                body["done"] = True
            if message["type"] == "http.request":
                body_bytes += len(message.get("body", b""))
                if body_bytes > limit:
                    raise PayloadTooLarge(limit)
            return message

        self.metrics.in_flight.inc()
        try:
            refusal = self._refusal(scope)
            if refusal is not None:
                await self._send_error(send_with_id, request_id, *refusal)
            else:
                await self.app(scope, counting_receive, send_with_id)
        except Exception:
            log.exception("request %s %s (%s) failed", scope.get("method"), scope.get("path"), request_id)
            if not status["sent"]:
                await self._send_error(send_with_id, request_id, 500, "internal_error",
                                       "the server failed on this request; it has been logged with its request id")
        finally:
            self.metrics.in_flight.dec()
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(template, scope.get("method", ""), str(status["code"])).inc()
            self.metrics.request_seconds.labels(template).observe(time.perf_counter() - started)
            self.metrics.request_bytes.labels(template).observe(body_bytes)

    def _refusal(self, scope: Scope) -> tuple[int, str, str, dict[str, str]] | None:
        """(status, code, message, headers) when the request is refused before its body is read."""
        if self.api_key is not None and not is_public(scope.get("path", "")):
            if not self._authorised(scope):
                return (401, "unauthorized", "this server needs an API key: send `X-API-Key: KEY` or "
                        "`Authorization: Bearer KEY`", {"WWW-Authenticate": "Bearer"})
        if self.state is not None and is_registration(scope):
            overloaded = self.state.overloaded_error()
            if overloaded is not None:
                return overloaded.status, overloaded.code, overloaded.message, overloaded.headers
        declared = _header(scope, b"content-length")
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                return 400, "bad_request", f"Content-Length {declared!r} is not a number", {}
            if length > self.settings.max_body_bytes:
                return (413, "payload_too_large", f"the request body ({length} bytes) exceeds the limit of "
                        f"{self.settings.max_body_bytes} bytes (AMR_MAX_BODY_BYTES)", {})
        return None

    def _authorised(self, scope: Scope) -> bool:
        offered = _header(scope, b"x-api-key")
        if offered is None:
            scheme, _, token = (_header(scope, b"authorization") or "").partition(" ")
            offered = token.strip() if scheme.lower() == "bearer" else None
        # compare_digest: the time taken must not tell how much of the key was right. Header values
        # arrive as bytes (decoded latin-1 above, which undoes exactly); a key is compared as its
        # UTF-8 bytes, so a non-ASCII key sent as UTF-8 matches.
        return offered is not None and hmac.compare_digest(offered.encode("latin-1"), self.api_key.encode("utf-8"))

    async def _send_error(self, send: Send, request_id: str, status: int, code: str, message: str,
                          headers: dict[str, str] | None = None) -> None:
        self.metrics.errors.labels(code).inc()
        body = json.dumps(error_content(code, message, request_id)).encode()
        raw_headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        raw_headers += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
        # The body of a refused request is left unread, so the connection cannot be reused.
        raw_headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": status, "headers": raw_headers})
        await send({"type": "http.response.body", "body": body})
