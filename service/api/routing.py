"""What the route modules share: media type checks, the route class that applies them, and the
OpenAPI example of a response."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import Request, Response
from fastapi.routing import APIRoute

from .errors import ApiError


def response_example(value: Any, media_type: str = "application/json") -> dict:
    """An OpenAPI `responses` entry's content: one example of that media type."""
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
