"""The HTTP API, served by a real uvicorn on a loopback port, over a real tiny bundle.

`server` is `amr serve` in its own process (auth off); the readiness, auth, overload and
missing-bundle tests run the app in a uvicorn thread with the settings they need.
"""

import base64
import io
import json
import os
import socket
import subprocess
import sys
import threading
import time
import types
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
from conftest import REPO_ROOT
from live_server import serving, wait_ready
from prometheus_client.parser import text_string_to_metric_families

from amr.api import ApiSettings
from amr.geometry import quaternion_to_matrix
from amr.io import encode_npy, encode_pcd, encode_ply, encode_xyz
from amr.runtime.bundle import load_manifest
from amr.runtime.runtime import RegistrationOptions, Runtime

pytest.importorskip("onnx")

BODY_LIMIT = 1_000_000  # bytes: small, so the 413 cases stay cheap
MAX_POINTS = 20_000  # below the bundle's 2M, to show the server's own cap applies
ROOMY_MAX_POINTS = 600_000  # the 64 MiB server's: a body past it is cheap to make, one under it quick to parse
RSS_BOUND_MIB = 300  # the most one request may grow the server's resident memory by
IDENTITY = np.eye(4).tolist()


@pytest.fixture(scope="module")
def tiny(shared_tiny_bundle):
    return shared_tiny_bundle


@pytest.fixture(scope="module")
def pair():
    """A real pair: two Kinect frames of the 7-Scenes kitchen (../shared/data), source (N, 3) and
    target (M, 3) float32 metres, and the truth (4, 4)."""
    from conftest import SHARED_DATA

    from amr.geometry import grid_subsample
    from amr.io.pairsets import load_pair_set

    if not SHARED_DATA.is_dir():
        pytest.skip(f"needs the project's real scans in {SHARED_DATA}, absent beside this clone")
    first = load_pair_set(SHARED_DATA / "7scenes_redkitchen_kinect_frames").pairs[0]
    # thinned to 4 cm (a few thousand points) so the JSON bodies stay under the test server's 1 MB
    return types.SimpleNamespace(source=grid_subsample(first.load_source().astype(np.float32), 0.04),
                                 target=grid_subsample(first.load_target().astype(np.float32), 0.04),
                                 truth=first.T_target_source)


@pytest.fixture(scope="module")
def runtime(tiny):
    return Runtime.load(tiny.dir)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextmanager
def amr_serve(bundle, log_path, **settings: str):
    """`amr serve` on a free loopback port, in its own process, with these AMR_* settings."""
    port = _free_port()
    env = {**os.environ, **{f"AMR_{name.upper()}": value for name, value in settings.items()},
           "OMP_NUM_THREADS": "1"}
    env.pop("AMR_API_KEY", None)
    with open(log_path, "w") as log:
        process = subprocess.Popen([sys.executable, "-m", "amr.cli", "serve", "--port", str(port),
                                    "--bundle", str(bundle)], cwd=REPO_ROOT, env=env, stdout=log,
                                   stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, process=process)
        with httpx.Client(base_url=url, timeout=60) as client:
            yield types.SimpleNamespace(url=url, port=port, process=process, client=client, log=log_path)
    finally:
        process.terminate()
        process.wait(timeout=30)


@pytest.fixture(scope="module")
def server(tiny, tmp_path_factory):
    """`amr serve` with a 1 MB body limit and a point limit of MAX_POINTS."""
    with amr_serve(tiny.dir, tmp_path_factory.mktemp("server") / "server.log", max_body_bytes=str(BODY_LIMIT),
                   max_points=str(MAX_POINTS)) as running:
        yield running


@pytest.fixture(scope="module")
def roomy_server(tiny, tmp_path_factory):
    """`amr serve` with the default 64 MiB body limit and a point limit of ROOMY_MAX_POINTS."""
    with amr_serve(tiny.dir, tmp_path_factory.mktemp("roomy_server") / "server.log",
                   max_points=str(ROOMY_MAX_POINTS)) as running:
        yield running


def b64(points: np.ndarray, dtype: str = "float32") -> dict:
    """An (N, C) array as the API's base64 cloud."""
    array = np.ascontiguousarray(points, dtype="<f4" if dtype == "float32" else "<f8")
    return {"data": base64.b64encode(array.tobytes()).decode(), "shape": list(array.shape), "dtype": dtype}


def assert_error(response: httpx.Response, status: int, code: str, fragment: str = "") -> dict:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert error["code"] == code, error
    assert fragment.lower() in error["message"].lower(), error
    assert error["request_id"] and error["request_id"] == response.headers["x-request-id"]
    return error


def scrape(client: httpx.Client) -> dict:
    """/metrics as {(sample name, frozenset of labels): value}."""
    response = client.get("/metrics")
    assert response.status_code == 200
    return {(sample.name, frozenset(sample.labels.items())): sample.value
            for family in text_string_to_metric_families(response.text) for sample in family.samples}


# registering real pairs


def test_register_json_rows_and_base64_equal_the_in_process_runtime(server, pair, runtime):
    expected = runtime.register(pair.source, pair.target)
    for cloud in (lambda a: a.tolist(), b64):
        response = server.client.post("/v1/register", json={"source": cloud(pair.source), "target": cloud(pair.target)},
                                      headers={"X-Request-ID": "client-id-42"})
        assert response.status_code == 200, response.text
        body = response.json()
        transform = np.array(body["transform"])
        assert np.allclose(transform, expected.transform, atol=1e-9)
        assert np.allclose(body["rotation"], transform[:3, :3]) and np.allclose(body["translation"], transform[:3, 3])
        assert np.allclose(quaternion_to_matrix(np.array(body["quaternion_xyzw"])), transform[:3, :3], atol=1e-9)
        assert "maps source points into the target frame" in body["convention"]
        assert [s["step"] for s in body["steps"]] == [s.step for s in expected.chain.steps]
        assert body["quality"]["inlier_ratio"] == pytest.approx(expected.quality["inlier_ratio"])
        assert body["model"] == {"name": "tiny", "version": "test"}
        assert {"decode_s", "queue_s", "encode_s", "chain_s", "total_s", "server_s"} <= set(body["timings"])
        assert body["num_points"] == {"source": len(pair.source), "target": len(pair.target)}
        assert body["request_id"] == response.headers["x-request-id"] == "client-id-42"


def test_register_files_equal_the_in_process_runtime_and_pass_the_options(server, pair, runtime):
    options = RegistrationOptions(steps=1, init=np.eye(4))
    expected = runtime.register(pair.source, pair.target, options)
    response = server.client.post(
        "/v1/register/files", data={"steps": "1", "init": json.dumps(IDENTITY)},
        files={"source": ("scan_a.ply", encode_ply(pair.source)), "target": ("scan_b.pcd", encode_pcd(pair.target))})
    assert response.status_code == 200, response.text
    body = response.json()
    assert np.allclose(body["transform"], expected.transform, atol=1e-9)
    assert body["steps"][0]["model"] is None and len(body["steps"]) <= 2  # the caller's init, then f_1

    # The same scans in 1/1024 m, said with unit_scale, as text and NPY with an explicit format.
    metres = runtime.register(pair.source, pair.target, RegistrationOptions(steps=0))
    response = server.client.post(
        "/v1/register/files", data={"steps": "0", "unit_scale": str(1 / 1024), "target_format": "npy"},
        files={"source": ("a.xyz", encode_xyz(1024 * pair.source.astype(np.float64))),
               "target": ("b.bin", encode_npy(1024 * pair.target.astype(np.float64)))})
    assert response.status_code == 200, response.text
    scaled = np.array(response.json()["transform"])
    assert np.allclose(scaled[:3, :3], metres.transform[:3, :3], atol=1e-6)
    assert np.allclose(scaled[:3, 3], 1024 * metres.transform[:3, 3], atol=1e-3)


def test_register_with_icp_refinement_reports_it(server, pair):
    response = server.client.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target),
                                                        "options": {"steps": 1, "refine": "icp"}})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["refinement"]["method"] == "icp" and "refine_s" in body["timings"]


def test_model_and_server_metadata(server, tiny):
    manifest = load_manifest(tiny.dir)
    model = server.client.get("/v2/models/tiny").json()
    assert model["files"] == manifest.files and "backbone.onnx" in model["files"]
    assert model["default_steps"] == 2 and model["num_step_models"] == 2
    assert model["model_voxel_size"] == manifest.preprocess.voxel_size
    contract = model["input_contract"]
    assert contract["max_points"] == MAX_POINTS and contract["min_points"] == manifest.limits.min_points
    assert contract["max_body_bytes"] == BODY_LIMIT and "ply" in contract["formats"]
    assert model["verified"] is True
    assert server.client.get("/v2/models/tiny/versions/test").json() == model
    assert server.client.get("/v2/models/tiny/ready").json() == {"name": "tiny", "ready": True}
    assert server.client.get("/v2").json()["name"] == "amr-registration"
    assert server.client.get("/v2/health/live").json() == {"live": True}


def test_metrics_increase(server, pair):
    before = scrape(server.client)
    body = json.dumps({"source": b64(pair.source), "target": b64(pair.target)}).encode()
    response = server.client.post("/v1/register", content=body, headers={"content-type": "application/json"})
    assert response.status_code == 200
    steps = [str(step["step"]) for step in response.json()["steps"]]
    assert server.client.post("/v1/register", json={"source": [[0, 0, 0]] * 5, "target": [[0, 0, 0]]}
                              ).status_code == 422
    after = scrape(server.client)

    def gain(name: str, **labels) -> float:
        key = (name, frozenset(labels.items()))
        return after.get(key, 0.0) - before.get(key, 0.0)

    route = "/v1/register"
    assert gain("amr_http_requests_total", route=route, method="POST", status="200") == 1
    assert gain("amr_http_requests_total", route=route, method="POST", status="422") == 1
    assert gain("amr_http_errors_total", code="invalid_point_cloud") == 1
    assert gain("amr_http_request_body_bytes_count", route=route) == 2
    assert gain("amr_http_request_body_bytes_sum", route=route) >= len(body)
    assert gain("amr_http_request_duration_seconds_count", route=route) == 2
    for stage in ("decode", "queue", "encode", "chain", "total", "server"):
        assert gain("amr_registration_stage_seconds_count", model="tiny", stage=stage) == 1, stage
    for step in steps:
        assert gain("amr_registration_step_seconds_count", model="tiny", step=step) == 1, step
    assert gain("amr_registration_points_count", model="tiny", cloud="source") == 1
    assert gain("amr_registrations_total", model="tiny", outcome="ok") == 1
    assert after[("amr_http_requests_in_flight", frozenset())] == 1  # the scrape itself
    assert after[("amr_model_ready", frozenset({("model", "tiny")}))] == 1


def test_openapi_has_examples_everywhere_and_states_the_convention(server):
    schema = server.client.get("/openapi.json").json()
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            for status, response in operation["responses"].items():
                contents = response.get("content", {}).values()
                assert contents and all("example" in c or "examples" in c for c in contents), (method, path, status)
            for content in operation.get("requestBody", {}).get("content", {}).values():
                assert "examples" in content or "example" in content, (method, path)
    assert "multipart/form-data" in schema["paths"]["/v1/register/files"]["post"]["requestBody"]["content"]
    transform = schema["components"]["schemas"]["RegisterResponse"]["properties"]["transform"]
    assert "row-major" in transform["description"] and "maps source points into the target" in transform["description"]
    assert {"ApiKeyHeader", "BearerKey"} <= set(schema["components"]["securitySchemes"])


# bad input: every case gets its 4xx with a clear message, and the server stays up


def _line(n: int) -> list:
    return (np.linspace(0, 1, n)[:, None] * [1.0, 2.0, 3.0]).tolist()


def _npy_pickled() -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    return buffer.getvalue()


def _npz(points) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, points=points)
    return buffer.getvalue()


def _json(body: bytes, content_type: str | None = "application/json", **headers) -> dict:
    if content_type:
        headers["content-type"] = content_type
    return {"content": body, "headers": headers}


def _chunks(body: bytes):
    for start in range(0, len(body), 64 * 1024):
        yield body[start:start + 64 * 1024]


def bad_requests(p) -> list[tuple[str, str, str, dict, int, str, str]]:
    """(case, method, path, httpx arguments, status, code, message fragment); p: the pair."""
    src, tgt = p.source, p.target
    ok = {"source": b64(src), "target": b64(tgt)}
    raw_nan = b'{"source": [[NaN, 0, 0], [1, 0, 0], [0, 1, 0]], "target": [[1, 2, 3]]}'
    raw_inf = b'{"source": [[Infinity, 0, 0], [1, 0, 0], [0, 1, 0]], "target": [[1, 2, 3]]}'
    src_nan = src.copy()
    src_nan[7] = np.nan
    big = json.dumps({"source": np.zeros((BODY_LIMIT // 10, 3)).tolist(), "target": []}).encode()
    assert len(big) > BODY_LIMIT
    files = {"source": ("a.npy", encode_npy(src)), "target": ("b.npy", encode_npy(tgt))}

    def options(**values):
        return {"json": {**ok, "options": values}}

    def upload(**changes):
        return {"files": {**files, **changes}}

    R, F = "/v1/register", "/v1/register/files"
    return [
        ("not JSON", "POST", R, _json(b"{bad"), 422, "invalid_json", "not valid JSON"),
        ("a JSON array", "POST", R, {"json": [1, 2]}, 422, "invalid_request", "body"),
        ("no body", "POST", R, _json(b""), 422, "invalid_request", "field required"),
        ("no target", "POST", R, {"json": {"source": ok["source"]}}, 422, "invalid_request", "target"),
        ("no source", "POST", R, {"json": {"target": ok["target"]}}, 422, "invalid_request", "source"),
        ("unknown field", "POST", R, {"json": {**ok, "sauce": 1}}, 422, "invalid_request", "sauce"),
        ("empty cloud", "POST", R, {"json": {"source": [], "target": ok["target"]}}, 422, "invalid_point_cloud",
         "no points"),
        ("two columns", "POST", R, {"json": {"source": src[:, :2].tolist(), "target": ok["target"]}}, 422,
         "invalid_point_cloud", "(N, 3)"),
        ("ragged rows", "POST", R, {"json": {"source": [[0, 0, 0], [1, 2]] * 60, "target": ok["target"]}}, 422,
         "invalid_point_cloud", "row 1 has 2 values"),
        ("text coordinates", "POST", R, {"json": {"source": [["a", "b", "c"]], "target": ok["target"]}}, 422,
         "invalid_request", "number"),
        ("boolean coordinates", "POST", R, {"json": {"source": [[True, False, True]] * 200, "target": ok["target"]}},
         422, "invalid_request", "number"),
        ("numbers as strings", "POST", R, {"json": {"source": [["1.5", "2", "3"]] * 200, "target": ok["target"]}},
         422, "invalid_request", "number"),
        # NaN and Infinity are not JSON (RFC 8259), whatever Python's json module writes
        ("NaN", "POST", R, _json(raw_nan), 422, "invalid_json", "not valid JSON"),
        ("Infinity", "POST", R, _json(raw_inf), 422, "invalid_json", "not valid JSON"),
        ("too few points", "POST", R, {"json": {"source": src[:10].tolist(), "target": ok["target"]}}, 422,
         "invalid_point_cloud", "at least 100"),
        ("points on a line", "POST", R, {"json": {"source": _line(500), "target": ok["target"]}}, 422,
         "invalid_point_cloud", "one line"),
        ("identical points", "POST", R, {"json": {"source": [[1.0, 2.0, 3.0]] * 500, "target": ok["target"]}}, 422,
         "invalid_point_cloud", "identical"),
        ("too many points", "POST", R,
         {"json": {"source": b64(np.tile(src, (MAX_POINTS // len(src) + 2, 1))[: MAX_POINTS + 1]),
                   "target": ok["target"]}}, 422, "invalid_point_cloud",
         f"limit of {MAX_POINTS}"),
        ("bad base64", "POST", R, {"json": {"source": {"data": "not*base64!", "shape": [2, 3]}, "target": ok["target"]}},
         422, "decode_error", "base64"),
        ("base64 shorter than its shape", "POST", R, {"json": {"source": {**b64(src), "shape": [len(src) + 1, 3]},
                                                               "target": ok["target"]}}, 422, "decode_error", "needs"),
        ("base64 four columns", "POST", R, {"json": {"source": b64(np.c_[src, src[:, :1]]), "target": ok["target"]}},
         422, "invalid_point_cloud", "(N, 3)"),
        ("base64 unknown dtype", "POST", R, {"json": {"source": {**b64(src), "dtype": "int8"}, "target": ok["target"]}},
         422, "invalid_request", "dtype"),
        ("base64 negative shape", "POST", R, {"json": {"source": {**b64(src), "shape": [-1, 3]}, "target": ok["target"]}},
         422, "invalid_request", "shape"),
        ("base64 NaN", "POST", R, {"json": {"source": b64(src_nan), "target": ok["target"]}}, 422,
         "invalid_point_cloud", "1 of"),
        ("negative steps", "POST", R, options(steps=-1), 422, "invalid_request", "steps"),
        ("steps beyond any chain", "POST", R, options(steps=400000000), 422, "invalid_request", "steps"),
        ("files: steps beyond any chain", "POST", F, {**upload(), "data": {"steps": "1000000000000000"}}, 422,
         "invalid_request", "steps"),
        ("more steps than step models", "POST", R, options(steps=9), 422, "invalid_options", "2 step models"),
        ("negative voxel size", "POST", R, options(voxel_size=-0.1), 422, "invalid_request", "voxel_size"),
        ("voxel size and unit scale", "POST", R, options(voxel_size=0.1, unit_scale=1.0), 422, "invalid_request",
         "not both"),
        ("init 3x3", "POST", R, options(init=np.eye(3).tolist()), 422, "invalid_request", "init"),
        ("init scaled, not rigid", "POST", R, options(init=(2 * np.eye(4)).tolist()), 422, "invalid_request",
         "not [0, 0, 0, 1]"),
        ("unknown refinement", "POST", R, options(refine="ndt"), 422, "invalid_request", "refine"),
        ("unknown option", "POST", R, options(voxel=0.1), 422, "invalid_request", "voxel"),
        ("no hypotheses", "POST", R, options(hypotheses=0), 422, "invalid_request", "hypotheses"),
        ("more hypotheses than rotations", "POST", R, options(hypotheses=25), 422, "invalid_request", "hypotheses"),
        ("coordinates beyond any grid", "POST", R, {"json": {"source": b64(src * 1e30), "target": ok["target"]}},
         422, "registration_failed", "cannot be registered"),
        ("text/plain", "POST", R, _json(json.dumps(ok).encode(), "text/plain"), 415, "unsupported_media_type",
         "application/json"),
        ("no content type", "POST", R, _json(json.dumps(ok).encode(), None), 415, "unsupported_media_type", "none"),
        ("gzip encoding", "POST", R, _json(b"\x1f\x8b...", **{"content-encoding": "gzip"}), 415,
         "unsupported_media_type", "gzip"),
        ("body over the limit", "POST", R, _json(big), 413, "payload_too_large", "limit"),
        ("chunked body over the limit", "POST", R, {"content": _chunks(big), "headers":
                                                    {"content-type": "application/json"}}, 413,
         "payload_too_large", "limit"),
        ("GET on register", "GET", R, {}, 405, "method_not_allowed", "GET"),
        ("unknown route", "GET", "/v1/align", {}, 404, "not_found", "/v1/align"),
        ("unknown model", "GET", "/v2/models/outdoor", {}, 404, "model_not_found", "outdoor"),
        ("unknown model version", "GET", "/v2/models/tiny/versions/9", {}, 404, "model_not_found", "'9'"),
        ("files: no target", "POST", F, {"files": {"source": files["source"]}}, 422, "invalid_request", "target"),
        ("files: a body that is not multipart", "POST", F,
         {"content": b"--x\r\nno headers, no end", "headers": {"content-type": "multipart/form-data; boundary=x"}},
         400, "bad_request", ""),
        ("files: .obj", "POST", F, upload(source=("scan.obj", b"v 0 0 0\n")), 415, "unsupported_format", ".obj"),
        ("files: no extension", "POST", F, upload(source=("scan", b"1 2 3\n")), 415, "unsupported_format",
         "(none)"),
        ("files: unknown format field", "POST", F, {**upload(), "data": {"source_format": "obj"}}, 415,
         "unsupported_format", "obj"),
        ("files: corrupt PLY", "POST", F, upload(source=("a.ply", b"ply\nformat ascii 1.0\nend_header\n")), 422,
         "decode_error", "a.ply"),
        ("files: empty file", "POST", F, upload(target=("b.pcd", b"")), 422, "decode_error", "empty"),
        ("files: pickled NPY", "POST", F, upload(source=("a.npy", _npy_pickled())), 415, "unsupported_format",
         "pickled"),
        ("files: NPZ archive", "POST", F, upload(source=("a.npy", _npz(src))), 415, "unsupported_format", "npz"),
        ("files: text garbage as XYZ", "POST", F, upload(source=("a.xyz", b"one two three\n" * 200)), 422,
         "decode_error", "a.xyz"),
        ("files: init not JSON", "POST", F, {**upload(), "data": {"init": "[[1, 0"}}, 422, "invalid_request", "init"),
        ("files: init nested 5000 deep", "POST", F, {**upload(), "data": {"init": "[" * 5000 + "]" * 5000}},
         422, "invalid_request", "init"),
        ("files: init nested past the parser", "POST", F, {**upload(), "data": {"init": "[" * 2000 + "]" * 2000}},
         422, "invalid_request", "init"),
        ("files: steps not a number", "POST", F, {**upload(), "data": {"steps": "two"}}, 422, "invalid_request",
         "steps"),
        ("files: unknown form field", "POST", F, {**upload(), "data": {"voxel": "0.1"}}, 422, "invalid_request",
         "voxel"),
        ("files: sent as JSON", "POST", F, {"json": ok}, 415, "unsupported_media_type", "multipart/form-data"),
    ]


def test_a_voxel_too_fine_for_the_superpoint_limit_is_coarsened_not_refused(server, pair):
    response = server.client.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target),
                                                         "options": {"voxel_size": 1e-4, "steps": 0}})
    assert response.status_code == 200, response.text
    scale = response.json()["scale"]
    assert scale["strategy"] == "coarsened" and scale["voxel_size"] > 1e-4
    assert max(scale["superpoints"]) <= 1200


def test_bad_inputs_get_a_clear_4xx_and_the_server_stays_up(server, pair):
    cases = bad_requests(pair)
    assert len({case[0] for case in cases}) == len(cases) >= 30
    failures = []
    for name, method, path, arguments, status, code, fragment in cases:
        response = server.client.request(method, path, **arguments)
        try:
            assert_error(response, status, code, fragment)
        except (AssertionError, KeyError, ValueError) as exc:
            failures.append(f"{name}: {response.status_code} {response.text[:300]} ({exc})")
    assert not failures, "\n".join(failures)
    assert server.process.poll() is None
    assert server.client.get("/v2/health/live").status_code == 200
    ok = server.client.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target)})
    assert ok.status_code == 200
    server_errors = {labels: value for (name, labels), value in scrape(server.client).items()
                     if name == "amr_http_requests_total" and dict(labels)["status"] == "500"}
    assert not server_errors


# lifecycle, auth and limits (the app under uvicorn in a thread, with its own settings)


def test_readiness_before_and_after_the_bundle_loads(tiny, pair):
    gate = threading.Event()

    def gated_load(*args, **kwargs):
        gate.wait(60)
        return Runtime.load(*args, **kwargs)

    with serving(ApiSettings(bundle=tiny.dir), runtime_loader=gated_load) as client:
        assert client.get("/v2/health/live").status_code == 200
        response = client.get("/v2/health/ready")
        assert_error(response, 503, "model_not_ready", "loading")
        assert response.headers["retry-after"]
        assert_error(client.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target)}),
                     503, "model_not_ready")
        assert_error(client.get("/v2/models/tiny"), 503, "model_not_ready")
        gate.set()
        wait_ready(str(client.base_url))
        assert client.get("/v2/health/ready").json() == {"ready": True}
        response = client.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target)})
        assert response.status_code == 200, response.text


def test_a_missing_bundle_leaves_the_server_up_and_not_ready(tmp_path, pair, caplog):
    missing = tmp_path / "no_bundle"
    with serving(ApiSettings(bundle=missing)) as client:
        deadline = time.monotonic() + 30
        while client.get("/v2/health/ready").json()["error"]["code"] != "model_unavailable":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        error = assert_error(client.get("/v2/health/ready"), 503, "model_unavailable", "cannot be used")
        assert str(missing) not in error["message"] and "log" in error["message"]  # no paths to strangers
        assert_error(client.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target)}),
                     503, "model_unavailable", "cannot be used")
        assert client.get("/v2/health/live").status_code == 200
    assert any("no manifest.json" in record.getMessage() and str(missing) in record.getMessage()
               for record in caplog.records if record.levelname == "ERROR")


def test_api_key_guards_every_route_but_health(tiny, pair):
    body = {"source": b64(pair.source), "target": b64(pair.target)}
    with serving(ApiSettings(bundle=tiny.dir, api_key="s3cret")) as client:
        wait_ready(str(client.base_url))
        assert client.get("/v2/health/live").status_code == 200
        assert client.get("/v2/health/ready").status_code == 200
        for method, path in (("POST", "/v1/register"), ("POST", "/v1/register/files"), ("GET", "/metrics"),
                             ("GET", "/v2/models/tiny"), ("GET", "/v2"), ("GET", "/openapi.json"),
                             ("GET", "/no/such/route")):
            response = client.request(method, path)
            assert_error(response, 401, "unauthorized", "API key")
            assert response.headers["www-authenticate"] == "Bearer"
        assert_error(client.post("/v1/register", json=body, headers={"X-API-Key": "wrong"}), 401, "unauthorized")
        assert_error(client.post("/v1/register", json=body, headers={"Authorization": "Basic s3cret"}), 401,
                     "unauthorized")
        assert client.post("/v1/register", json=body, headers={"X-API-Key": "s3cret"}).status_code == 200
        assert client.post("/v1/register", json=body, headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert client.get("/metrics", headers={"X-API-Key": "s3cret"}).status_code == 200
        schema = client.get("/openapi.json", headers={"X-API-Key": "s3cret"}).json()
        assert schema["paths"]["/v1/register"]["post"]["security"]
        assert "security" not in schema["paths"]["/v2/health/ready"]["get"]
    # AMR_MAX_POINTS above the bundle's own limit is capped at it, never raised past it
    with serving(ApiSettings(bundle=tiny.dir, max_points=10**9)) as client:
        wait_ready(str(client.base_url))
        contract = client.get("/v2/models/tiny").json()["input_contract"]
        assert contract["max_points"] == load_manifest(tiny.dir).limits.max_points
    # an unverified bundle says so
    with serving(ApiSettings(bundle=tiny.dir, verify_bundle=False)) as client:
        wait_ready(str(client.base_url))
        assert client.get("/v2/models/tiny").json()["verified"] is False
    # a key with non-ASCII characters matches when a client sends it as UTF-8 bytes
    key = "clé-ß-🔑"
    with serving(ApiSettings(bundle=tiny.dir, api_key=key)) as client:
        wait_ready(str(client.base_url))
        assert client.get("/v2", headers={"X-API-Key": key.encode("utf-8")}).status_code == 200
        assert client.get("/v2", headers={"X-API-Key": "cle"}).status_code == 401


def test_past_the_queue_503_with_retry_after_and_past_the_timeout_504(tiny, pair):
    body = {"source": b64(pair.source), "target": b64(pair.target)}
    settings = ApiSettings(bundle=tiny.dir, max_concurrency=1, max_queue=0, request_timeout_s=0.05,
                           retry_after_s=3)
    with serving(settings) as client:
        wait_ready(str(client.base_url))
        with ThreadPoolExecutor(4) as pool:
            responses = list(pool.map(lambda _: client.post("/v1/register", json=body), range(4)))
        statuses = sorted(r.status_code for r in responses)
        assert set(statuses) == {503, 504}, [r.text for r in responses]
        for response in responses:
            if response.status_code == 503:
                assert_error(response, 503, "overloaded", "retry")
                assert response.headers["retry-after"] == "3"
            else:
                assert_error(response, 504, "timeout", "0.05 s")
        # The timed-out computation keeps its slot until it ends, then frees it.
        deadline = time.monotonic() + 30
        while scrape(client)[("amr_registrations_pending", frozenset())] != 0:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert_error(client.post("/v1/register", json=body), 504, "timeout")
        assert client.get("/v2/health/live").status_code == 200


def test_the_shipped_bundle_over_http_says_registered_and_how(tmp_path):
    """The verdict, the hypotheses and the scale reach an HTTP client: the real bundle, real HTTP,
    a committed real bunny pair the single chain gets upside down, with no options."""
    from amr.geometry import relative_rotation_error

    folder = REPO_ROOT / "examples" / "bunny_flip"
    truth = np.loadtxt(folder / "T_target_source.txt")
    files = {"source": ("top3.npy", (folder / "source.npy").read_bytes()),
             "target": ("bun090.npy", (folder / "target.npy").read_bytes())}
    with serving(ApiSettings(bundle=REPO_ROOT / "models" / "indoor")) as client:
        wait_ready(str(client.base_url), 60)
        body = client.post("/v1/register/files", files=files).json()
        single = client.post("/v1/register/files", files=files, data={"hypotheses": "1"}).json()
    # the verification that ranks the candidates reaches the client and prefers the right one (the
    # flag's `confidence` of this object pair is low for both answers: docs/RESULTS.md, session 18)
    candidates = body["hypotheses"]["candidates"]
    assert isinstance(body["registered"], bool) and 0.0 <= body["confidence"] <= 1.0
    assert candidates[body["hypotheses"]["chosen"]]["score"] > candidates[0]["score"]
    assert body["hypotheses"]["chosen"] != 0 and body["hypotheses"]["tried"] > 1
    assert body["scale"]["strategy"].startswith("auto") and body["scale"]["voxel_size"] < 0.01
    assert relative_rotation_error(np.array(body["transform"]), truth) < 5.0
    assert single["registered"] is False and single["hypotheses"]["tried"] == 1
    # every figure the flag read reaches the client: the search's evidence only for the default search
    search_evidence = ("first_accepted", "chains_refined", "rival_score", "rival_screen_score", "agreeing_priors")
    assert all(body["quality"][name] is not None for name in search_evidence)
    assert body["quality"]["chains_refined"] >= 2 and body["quality"]["first_accepted"] == 0.0
    assert all(single["quality"][name] is None for name in search_evidence)


def test_a_body_that_stops_arriving_gets_408_and_the_connection_is_closed(tiny):
    with serving(ApiSettings(bundle=tiny.dir, body_timeout_s=1.0)) as client:
        wait_ready(str(client.base_url))
        host, port = client.base_url.host, client.base_url.port
        with socket.create_connection((host, port), timeout=10) as raw:
            raw.sendall(b"POST /v1/register HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                        b"Content-Length: 1000\r\n\r\n{\"source\": [[0, 0, 0]")
            started = time.monotonic()
            answer = b""
            while chunk := raw.recv(65536):  # the server answers, then closes
                answer += chunk
            waited = time.monotonic() - started
        head, _, payload = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 408"), head
        assert json.loads(payload)["error"]["code"] == "body_timeout"
        assert 0.9 < waited < 8.0
        assert client.get("/v2/health/live").status_code == 200


def test_a_full_server_refuses_a_registration_before_reading_its_body(tiny, pair):
    body = {"source": b64(pair.source), "target": b64(pair.target), "options": {"hypotheses": 24}}
    settings = ApiSettings(bundle=tiny.dir, max_concurrency=1, max_queue=0, retry_after_s=5, body_timeout_s=20)
    with serving(settings) as client:
        wait_ready(str(client.base_url))
        with ThreadPoolExecutor(1) as pool:
            busy = pool.submit(client.post, "/v1/register", json=body)  # 24 hypotheses hold the one slot
            deadline = time.monotonic() + 30
            while scrape(client)[("amr_registrations_pending", frozenset())] < 1:
                assert time.monotonic() < deadline and not busy.done()
                time.sleep(0.02)
            with socket.create_connection((client.base_url.host, client.base_url.port), timeout=10) as raw:
                # a body that would take its time to arrive: the answer must not wait for it
                raw.sendall(b"POST /v1/register HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                            b"Content-Length: 50000000\r\n\r\n{\"source\": ")
                started = time.monotonic()
                answer = b""
                while chunk := raw.recv(65536):  # headers and body may come in two packets; then it closes
                    answer += chunk
                waited = time.monotonic() - started
            assert busy.result().status_code == 200
        assert answer.startswith(b"HTTP/1.1 503"), answer[:200]
        assert b"overloaded" in answer and b"retry-after: 5" in answer.lower()
        assert waited < 5.0


def test_schemathesis_finds_no_server_error_and_no_schema_violation(tiny):
    """A bounded, seeded schemathesis run against the live server over HTTP: schema-valid and
    schema-invalid requests for every operation (25 of each), and every answer must be no 5xx,
    a documented status and content type, and a body that matches the documented schema."""
    schemathesis = pytest.importorskip("schemathesis")
    from hypothesis import HealthCheck, given, settings
    from hypothesis.errors import Unsatisfiable
    from schemathesis import checks

    validations = [checks.not_a_server_error, checks.status_code_conformance, checks.content_type_conformance,
                   checks.response_schema_conformance]
    failures, calls = [], 0
    with serving(ApiSettings(bundle=tiny.dir)) as client:
        url = str(client.base_url).rstrip("/")
        wait_ready(url)
        schema = schemathesis.openapi.from_url(f"{url}/openapi.json")
        def checked(operation, mode):
            @settings(max_examples=25, derandomize=True, deadline=None, database=None,
                      suppress_health_check=list(HealthCheck))
            @given(operation.as_strategy(generation_mode=mode))
            def check(case):
                nonlocal calls
                calls += 1
                try:
                    case.call_and_validate(base_url=url, checks=validations)
                except Exception as exc:  # collected, so one run reports every operation's failures
                    failures.append(f"{operation.method.upper()} {operation.path} ({mode.value}): "
                                    f"{type(exc).__name__}: {str(exc)[:300]}")

            return check

        for result in schema.get_all_operations():
            for mode in schemathesis.GenerationMode:
                try:
                    checked(result.ok(), mode)()
                except Unsatisfiable:  # no invalid request exists for an operation without inputs
                    assert mode is schemathesis.GenerationMode.NEGATIVE
        assert client.get("/v2/health/live").status_code == 200
    assert calls >= 150  # operations with few inputs have fewer distinct cases than max_examples
    assert not failures, "\n".join(failures[:10])


# memory and the event loop: bodies are parsed in a worker thread, the point limit applies while
# a cloud is read, and the server's peak RSS (VmHWM, reset before each request) stays bounded


def _status_kib(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith(field + ":"))


@contextmanager
def rss_growth(pid: int):
    """Yields a namespace whose `mib`, after the block, is the server's peak resident memory
    during it less its resident memory before it."""
    measured = types.SimpleNamespace(mib=None)
    with open(f"/proc/{pid}/clear_refs", "w") as clear:
        clear.write("5")  # resets VmHWM to the current RSS
    before = _status_kib(pid, "VmRSS")
    yield measured
    measured.mib = (_status_kib(pid, "VmHWM") - before) / 1024


@contextmanager
def liveness_probe(url: str):
    """Polls /v2/health/live every 20 ms from its own thread; yields a namespace whose `slowest_s`
    (after the block) is the longest any answer took, and `answers` how many came."""
    seen = types.SimpleNamespace(slowest_s=0.0, answers=0, failures=[])
    stop = threading.Event()

    def poll() -> None:
        with httpx.Client(base_url=url, timeout=30) as client:
            while not stop.is_set():
                started = time.monotonic()
                status = client.get("/v2/health/live").status_code
                seen.slowest_s = max(seen.slowest_s, time.monotonic() - started)
                seen.answers += 1
                if status != 200:
                    seen.failures.append(status)
                stop.wait(0.02)

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        yield seen
    finally:
        stop.set()
        thread.join(timeout=30)


def _rows_json(rows: int, row: bytes = b"[0.125,1.5,2.25]") -> bytes:
    """A /v1/register body whose source is `rows` copies of `row` (the target a valid small cloud)."""
    target = json.dumps(np.random.default_rng(0).uniform(0, 1, (200, 3)).round(3).tolist()).encode()
    return b'{"source":[' + b",".join([row] * rows) + b'],"target":' + target + b"}"


def _ascii_ply(rows: int, row: bytes, declared: int | None = None) -> bytes:
    """An ASCII PLY of `rows` copies of `row`, its header declaring `declared` vertices (default: rows)."""
    width = len(row.split())
    properties = b"".join(b"property float p%d\n" % k for k in range(width - 3))
    return (b"ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\nproperty float z\n"
            % (rows if declared is None else declared) + properties + b"end_header\n" + row * rows)


def test_a_large_json_body_past_the_point_limit_is_refused_while_it_is_read(roomy_server):
    body = _rows_json(5_000_000, b"[0,0,0]")  # 40 MB, eight times the server's point limit
    with rss_growth(roomy_server.process.pid) as growth, liveness_probe(roomy_server.url) as live:
        started = time.monotonic()
        response = roomy_server.client.post("/v1/register", content=body,
                                            headers={"content-type": "application/json"})
        took = time.monotonic() - started
    assert_error(response, 422, "invalid_point_cloud", f"limit of {ROOMY_MAX_POINTS}")
    assert took < 10.0, took
    assert growth.mib < RSS_BOUND_MIB, growth.mib  # the whole tree of Python lists took 3 GB
    assert live.answers and not live.failures and live.slowest_s < 1.0, vars(live)


def test_a_large_json_body_is_parsed_off_the_event_loop_in_bounded_memory(roomy_server):
    body = _rows_json(500_000)  # 9 MB of rows under the point limit, all of them parsed
    with rss_growth(roomy_server.process.pid) as growth, liveness_probe(roomy_server.url) as live:
        response = roomy_server.client.post("/v1/register", content=body,
                                            headers={"content-type": "application/json"})
    assert_error(response, 422, "invalid_point_cloud", "all 500000 points are identical")  # read to the end
    assert growth.mib < RSS_BOUND_MIB, growth.mib
    assert live.answers >= 3 and not live.failures and live.slowest_s < 1.0, vars(live)


def test_large_ascii_uploads_are_read_in_blocks_and_stop_at_the_point_limit(roomy_server):
    over = b"0.125 1.5 2.25\n" * 3_000_000  # 45 MB of XYZ, five times the point limit
    # an ASCII PLY under the limit with ten values a row (58 MB): read whole, one block at a time
    wide = _ascii_ply(ROOMY_MAX_POINTS - 1, b"0.125 1.5 2.25 0.5 0.5 0.5 0.25 0.25 0.25 1.0\n")
    target = ("b.npy", encode_npy(np.random.default_rng(0).uniform(0, 1, (200, 3))))
    for name, upload, status, code, fragment in [
        ("a.xyz", over, 422, "invalid_point_cloud", f"limit of {ROOMY_MAX_POINTS}"),
        ("a.ply", wide, 422, "invalid_point_cloud", "identical"),
    ]:
        with rss_growth(roomy_server.process.pid) as growth, liveness_probe(roomy_server.url) as live:
            started = time.monotonic()
            response = roomy_server.client.post("/v1/register/files",
                                                files={"source": (name, upload), "target": target})
            took = time.monotonic() - started
        assert_error(response, status, code, fragment)
        assert took < 15.0, (name, took)
        # the old readers held a Python object per value: 40 times the file
        assert growth.mib < RSS_BOUND_MIB, (name, growth.mib)
        assert not live.failures and live.slowest_s < 1.0, (name, vars(live))


def test_no_request_of_at_most_1_mb_grows_the_servers_memory_by_300_mb(server, pair):
    limit = BODY_LIMIT - 20_000  # room for the multipart framing and the other file
    rng = np.random.default_rng(3)
    scattered = rng.uniform(0, 2, (MAX_POINTS, 3))
    bomb = (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2000000\nHEIGHT 1\n"
            b"POINTS 2000000\nDATA binary_compressed\n" + np.array([6000, 24_000_000], dtype="<u4").tobytes()
            + bytes(6000))
    small = ("b.npy", encode_npy(pair.target[:: len(pair.target) // 300]))  # about 10 KB
    cases = {
        "JSON rows past the limit": {"content": _rows_json(limit // 8, b"[0,0,0]"),
                                     "headers": {"content-type": "application/json"}},
        "JSON nested deep": {"content": b'{"options": ' + b"[" * (limit // 2) + b"]" * (limit // 2) + b"}",
                             "headers": {"content-type": "application/json"}},
        "JSON steps 4e8": {"json": {"source": b64(pair.source), "target": b64(pair.target),
                                    "options": {"steps": 400000000}}},
        "XYZ past the limit": {"files": {"source": ("a.xyz", b"1 2 3\n" * (limit // 6)), "target": small}},
        "ASCII PLY": {"files": {"source": ("a.ply", encode_ply(scattered[: limit // 60], "ascii")),
                                "target": small}},
        "ASCII PCD": {"files": {"source": ("a.pcd", encode_pcd(scattered[: limit // 60], "ascii")),
                                "target": small}},
        "compressed PCD declaring 2M points": {"files": {"source": ("a.pcd", bomb), "target": small}},
        "PLY declaring 1e20 vertices": {"files": {"source": ("a.ply", _ascii_ply(2, b"0 0 0\n", declared=10**20)),
                                                  "target": small}},
    }
    grown = {}
    for name, arguments in cases.items():
        with rss_growth(server.process.pid) as growth:
            response = server.client.post("/v1/register/files" if "files" in arguments else "/v1/register",
                                          **arguments)
        assert response.status_code < 500 and response.request.headers.get("content-length") and \
            int(response.request.headers["content-length"]) <= BODY_LIMIT, (name, response.text[:300])
        grown[name] = growth.mib
    assert max(grown.values()) < RSS_BOUND_MIB, grown


def test_a_malformed_content_length_gets_the_json_error_shape(server):
    for length in (b"12abc", b"-1", b"1, 2"):
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as raw:
            raw.sendall(b"POST /v1/register HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                        b"Content-Length: " + length + b"\r\n\r\n{}")
            answer = b""
            while chunk := raw.recv(65536):  # the server answers, then closes
                answer += chunk
        head, _, payload = answer.partition(b"\r\n\r\n")
        headers = dict(line.split(b": ", 1) for line in head.split(b"\r\n")[1:])
        assert head.startswith(b"HTTP/1.1 400"), head
        assert headers[b"content-type"] == b"application/json"
        error = json.loads(payload)["error"]
        assert error["code"] == "bad_request" and "Content-Length" in error["message"]
        assert error["request_id"] == headers[b"x-request-id"].decode()
    assert server.client.get("/v2/health/live").status_code == 200


def test_every_openapi_example_is_a_request_the_server_accepts(server):
    operations = server.client.get("/openapi.json").json()["paths"]
    json_examples = operations["/v1/register"]["post"]["requestBody"]["content"]["application/json"]["examples"]
    form_examples = operations["/v1/register/files"]["post"]["requestBody"]["content"]["multipart/form-data"][
        "examples"]
    assert len(json_examples) >= 3 and len(form_examples) >= 2
    for name, example in json_examples.items():
        response = server.client.post("/v1/register", json=example["value"])
        assert response.status_code == 200, (name, response.text[:500])
    for name, example in form_examples.items():
        fields = dict(example["value"])
        files = {}
        for field in ("source", "target"):
            path = fields.pop(field).removeprefix("(binary: ").removesuffix(")")
            files[field] = (os.path.basename(path), (REPO_ROOT / path).read_bytes())
        response = server.client.post("/v1/register/files", files=files,
                                      data={key: str(value) for key, value in fields.items()})
        assert response.status_code == 200, (name, response.text[:500])


def test_an_internal_error_is_a_500_with_the_request_id_not_advice_about_units(tiny, monkeypatch, caplog):
    """A bug deep in the runtime (here a ValueError raised where the chain runs) must not read as
    the client's fault: 500 internal_error with the request id, the traceback in the log."""
    import amr.runtime.runtime as runtime_module

    def broken(*args, **kwargs):
        raise ValueError("an index went out of step (a deliberate bug)")

    source = tiny.pair_set.pairs[0]
    body = {"source": b64(source.load_source()), "target": b64(source.load_target())}
    with serving(ApiSettings(bundle=tiny.dir)) as client:
        wait_ready(str(client.base_url))
        monkeypatch.setattr(runtime_module, "search_hypotheses", broken)
        response = client.post("/v1/register", json=body, headers={"X-Request-ID": "bug-hunt-1"})
        error = assert_error(response, 500, "internal_error", "logged with its request id")
        assert error["request_id"] == "bug-hunt-1"
        assert "units" not in error["message"] and "deliberate" not in error["message"]  # no internals either
        assert response.headers["x-request-id"] == "bug-hunt-1"
        assert client.get("/v2/health/live").status_code == 200
        # the package's own errors keep their statuses: an option the bundle cannot honour is a 422
        monkeypatch.undo()
        assert_error(client.post("/v1/register", json={**body, "options": {"steps": 9}}), 422, "invalid_options",
                     "step models")
    assert any("bug-hunt-1" in record.getMessage() and record.exc_info for record in caplog.records)  # the traceback
