"""Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response

from .deps import MetricsDep
from .examples import error_responses
from .routing import response_example

router = APIRouter(tags=["monitoring"])

METRICS_EXAMPLE = ("# HELP amr_http_requests_total HTTP requests by route template, ...\n"
                   'amr_http_requests_total{method="POST",route="/v1/register",status="200"} 42.0\n')


@router.get("/metrics", summary="Prometheus metrics (text exposition format)", response_class=Response,
            responses={200: response_example(METRICS_EXAMPLE, "text/plain"), **error_responses(401)})
async def prometheus_metrics(metrics: MetricsDep) -> Response:
    body, content_type = metrics.render()
    return Response(body, media_type=content_type)
