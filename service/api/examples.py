"""Examples for the OpenAPI schema: request bodies, and a response for every status a route gives.

Every request example is one the server accepts (tests/test_api.py and tests/test_models_api.py post each): the JSON
clouds are a small synthetic room corner of EXAMPLE_POINTS points (a model's `min_points`, see
/v2/models/{name}, is 100), the target that corner turned 10 degrees and moved; the upload
examples name the committed pair in examples/synth_room.
"""

from __future__ import annotations

import base64

import numpy as np

from .schemas import CONVENTION

EXAMPLE_POINTS = 120
EXAMPLE_PAIR = "examples/synth_room"


def _room_corner(count: int) -> np.ndarray:
    """(count, 3) metres, millimetre precision: a floor, two walls and a box on the floor, so
    that the pair is well posed (no symmetry turns it into itself)."""
    rng = np.random.default_rng(7)
    quarter = count // 4
    floor = np.c_[rng.uniform(0, 3, (quarter, 2)), np.zeros(quarter)]
    wall_y = np.c_[rng.uniform(0, 3, quarter), np.zeros(quarter), rng.uniform(0, 2, quarter)]
    wall_x = np.c_[np.zeros(quarter), rng.uniform(0, 2, quarter), rng.uniform(0, 2, quarter)]
    size = np.array([0.6, 0.4, 0.8])
    box = rng.uniform(0, 1, (count - 3 * quarter, 3)) * size
    face = rng.integers(0, 3, len(box))  # each box point onto one of its faces
    box[np.arange(len(box)), face] = np.where(rng.random(len(box)) < 0.5, 0.0, size[face])
    return np.concatenate([floor, wall_y, wall_x, box + [1.5, 1.0, 0.0]]).round(3)


_TURN = np.radians(10.0)
_ROTATION = np.array([[np.cos(_TURN), -np.sin(_TURN), 0.0], [np.sin(_TURN), np.cos(_TURN), 0.0], [0.0, 0.0, 1.0]])
_SOURCE = _room_corner(EXAMPLE_POINTS)
_TARGET = (_SOURCE @ _ROTATION.T + [0.1, -0.05, 0.02]).round(3)


def _base64_mm(points: np.ndarray) -> dict:
    data = base64.b64encode((points * 1000.0).astype("<f4").tobytes()).decode()
    return {"data": data, "shape": list(points.shape), "dtype": "float32"}


_IDENTITY = np.eye(4).tolist()
_TRANSFORM = [[0.866, -0.5, 0.0, 0.12], [0.5, 0.866, 0.0, -0.03], [0.0, 0.0, 1.0, 0.4], [0.0, 0.0, 0.0, 1.0]]

REGISTER_JSON_EXAMPLES = {
    "rows": {
        "summary": "clouds as rows of x, y, z (metres)",
        "value": {"source": _SOURCE.tolist(), "target": _TARGET.tolist(), "options": {"unit_scale": 1.0}},
    },
    "base64": {
        "summary": "clouds as base64 little-endian float32, in millimetres, two steps, ICP after",
        "value": {
            "source": _base64_mm(_SOURCE),
            "target": _base64_mm(_TARGET),
            "options": {"steps": 2, "unit_scale": 0.001, "refine": "icp"},
        },
    },
    "initial transform": {
        "summary": "refine from a known initial transform instead of the base model's estimate",
        "value": {"source": _SOURCE.tolist(), "target": _TARGET.tolist(),
                  "options": {"init": _IDENTITY, "steps": 1, "unit_scale": 1.0}},
    },
}

# File fields name a file of the repository, "(binary: PATH)"; the test uploads those files.
REGISTER_FORM_EXAMPLES = {
    "files": {
        "summary": "two files, the model's default steps, the scale chosen from the clouds",
        "value": {"source": f"(binary: {EXAMPLE_PAIR}/source.npy)", "target": f"(binary: {EXAMPLE_PAIR}/target.npy)"},
    },
    "options": {
        "summary": "two files in metres, one step from an initial transform, one hypothesis, then ICP",
        "value": {"source": f"(binary: {EXAMPLE_PAIR}/source.npy)", "target": f"(binary: {EXAMPLE_PAIR}/target.npy)",
                  "steps": 1, "unit_scale": 1.0, "init": "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]",
                  "hypotheses": 1, "refine": "icp"},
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


def _tensor(name: str, points: np.ndarray) -> dict:
    return {"name": name, "shape": list(points.shape), "datatype": "FP32", "data": points.reshape(-1).tolist()}


# Open Inference Protocol requests: the same room corner, data flattened row-major.
INFER_EXAMPLES = {
    "tensors": {
        "summary": "SOURCE and TARGET as FP32 [N, 3] in metres, the model's default steps",
        "value": {"id": "pair-17", "inputs": [_tensor("SOURCE", _SOURCE), _tensor("TARGET", _TARGET)],
                  "parameters": {"unit_scale": 1.0}},
    },
    "options and outputs": {
        "summary": "one step from an initial transform (JSON text), one hypothesis, the transform alone back",
        "value": {"inputs": [_tensor("SOURCE", _SOURCE), _tensor("TARGET", _TARGET)],
                  "parameters": {"steps": 1, "unit_scale": 1.0, "hypotheses": 1,
                                 "init": "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"},
                  "outputs": [{"name": "TRANSFORM"}]},
    },
}

INFER_RESPONSE_EXAMPLE = {
    "model_name": "indoor", "model_version": "2026-12-14", "id": "pair-17",
    "parameters": {"request_id": "4f1c2b9e8a7d4c3b9a1e2f3d4c5b6a79", "steps": 2, "stopped_early": False,
                   "voxel_size": 0.025, "scale_strategy": "unit_scale", "decode_s": 0.001, "queue_s": 0.0001,
                   "encode_s": 0.07, "chain_s": 0.09, "total_s": 0.16, "server_s": 0.165},
    "outputs": [
        {"name": "TRANSFORM", "datatype": "FP64", "shape": [4, 4], "data": [v for row in _TRANSFORM for v in row]},
        {"name": "REGISTERED", "datatype": "BOOL", "shape": [1], "data": [True]},
        {"name": "CONFIDENCE", "datatype": "FP64", "shape": [1], "data": [0.997]},
        {"name": "INLIER_RATIO", "datatype": "FP64", "shape": [1], "data": [0.55]},
    ],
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
        404: ("no such model, version or route", error_example(
            "model_not_found", "no model 'outdoor'; this server has 'indoor', 'indoor-peal' (see /v2/models)")),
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
