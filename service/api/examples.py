"""Examples for the OpenAPI schema: request bodies, and a response for every status a route gives.

The clouds are cut to a few points to stay readable; real requests need the model's
`min_points` (see /v2/models/{name}) or they get 422 invalid_point_cloud.
"""

from __future__ import annotations

import base64

import numpy as np

from .schemas import CONVENTION

_EXAMPLE_POINTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.2, 0.3, 1.0]])
_EXAMPLE_BASE64 = base64.b64encode(_EXAMPLE_POINTS.astype("<f4").tobytes()).decode()
_IDENTITY = np.eye(4).tolist()
_TRANSFORM = [[0.866, -0.5, 0.0, 0.12], [0.5, 0.866, 0.0, -0.03], [0.0, 0.0, 1.0, 0.4], [0.0, 0.0, 0.0, 1.0]]

REGISTER_JSON_EXAMPLES = {
    "rows": {
        "summary": "clouds as rows of x, y, z (metres)",
        "value": {"source": _EXAMPLE_POINTS.tolist(), "target": _EXAMPLE_POINTS.tolist()},
    },
    "base64": {
        "summary": "clouds as base64 little-endian float32, in millimetres, two steps, ICP after",
        "value": {
            "source": {"data": _EXAMPLE_BASE64, "shape": [4, 3], "dtype": "float32"},
            "target": {"data": _EXAMPLE_BASE64, "shape": [4, 3], "dtype": "float32"},
            "options": {"steps": 2, "unit_scale": 0.001, "refine": "icp"},
        },
    },
    "initial transform": {
        "summary": "refine from a known initial transform instead of the base model's estimate",
        "value": {"source": _EXAMPLE_POINTS.tolist(), "target": _EXAMPLE_POINTS.tolist(),
                  "options": {"init": _IDENTITY, "steps": 1}},
    },
}

REGISTER_FORM_EXAMPLES = {
    "files": {
        "summary": "two files, the model's default steps, metres",
        "value": {"source": "(binary: scan_a.ply)", "target": "(binary: scan_b.npy)"},
    },
    "options": {
        "summary": "two files in millimetres, one step from an initial transform, then ICP",
        "value": {"source": "(binary: scan_a.pcd)", "target": "(binary: scan_b.pcd)", "steps": 1,
                  "unit_scale": 0.001, "init": "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]", "refine": "icp"},
    },
}

REGISTER_RESPONSE_EXAMPLE = {
    "request_id": "4f1c2b9e8a7d4c3b9a1e2f3d4c5b6a79",
    "convention": CONVENTION,
    "transform": _TRANSFORM,
    "rotation": [row[:3] for row in _TRANSFORM[:3]],
    "quaternion_xyzw": [0.0, 0.0, 0.2588, 0.9659],
    "translation": [0.12, -0.03, 0.4],
    "registered": True,
    "confidence": 0.997,
    "steps": [
        {"step": 0, "model": 0, "transform": _TRANSFORM, "inlier_ratio": 0.41, "num_inliers": 105,
         "num_correspondences": 256, "src_anchors": None, "tgt_anchors": None, "time_s": 0.05,
         "moved_rotation_deg": None, "moved_translation": None, "failure": None},
        {"step": 1, "model": 1, "transform": _TRANSFORM, "inlier_ratio": 0.55, "num_inliers": 141,
         "num_correspondences": 256, "src_anchors": 88, "tgt_anchors": 91, "time_s": 0.04,
         "moved_rotation_deg": 0.8, "moved_translation": 0.01, "failure": None},
    ],
    "stopped_early": False,
    "quality": {"inlier_ratio": 0.55, "estimated_overlap": 0.37, "num_inliers": 141},
    "timings": {"decode_s": 0.002, "queue_s": 0.0001, "encode_s": 0.07, "chain_s": 0.09, "total_s": 0.16,
                "server_s": 0.165},
    "model": {"name": "indoor", "version": "2026-12-14"},
    "refinement": {},
    "num_points": {"source": 6990, "target": 4967},
}


def error_example(code: str, message: str) -> dict:
    return {"error": {"code": code, "message": message, "request_id": "4f1c2b9e8a7d4c3b9a1e2f3d4c5b6a79"}}


def error_responses(*statuses: int) -> dict:
    """OpenAPI `responses` entries, each with an ErrorResponse example, for these statuses."""
    from .schemas import ErrorResponse

    catalogue = {
        400: ("a body that cannot be parsed at all (not UTF-8, nested past the parser)", error_example(
            "bad_request", "There was an error parsing the body")),
        408: ("a body that stopped arriving", error_example(
            "body_timeout", "no part of the request body arrived for 30 s (AMR_BODY_TIMEOUT_S)")),
        401: ("missing or wrong API key", error_example(
            "unauthorized", "this server needs an API key: send `X-API-Key: KEY` or `Authorization: Bearer KEY`")),
        404: ("no such model or route", error_example("not_found", "no model 'outdoor'; this server has 'indoor'")),
        413: ("body over the limit", error_example(
            "payload_too_large", "the request body exceeds the limit of 67108864 bytes (AMR_MAX_BODY_BYTES)")),
        415: ("unsupported content type or file format", error_example(
            "unsupported_format", "source (scan.las): unsupported point cloud format '.las', expected one of "
                                  ".ply, .pcd, .xyz, .txt, .csv, .npy")),
        422: ("invalid cloud or options", error_example(
            "invalid_point_cloud", "source: 12 of 5000 points are NaN or infinite")),
        503: ("not ready, or too many registrations queued (see Retry-After)", error_example(
            "overloaded", "10 registrations are running or queued, the most this server takes; retry after "
                          "the Retry-After seconds")),
        504: ("the registration took longer than the request timeout", error_example(
            "timeout", "the registration did not finish within 120 s (AMR_REQUEST_TIMEOUT_S)")),
    }
    return {status: {"model": ErrorResponse, "description": catalogue[status][0],
                     "content": {"application/json": {"example": catalogue[status][1]}}}
            for status in statuses}
