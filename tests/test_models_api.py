"""Several models served from one repository, and Open Inference Protocol inference, over real HTTP.

The repository holds two copies of the tiny bundle: `indoor` (the default by name) and `twin`,
whose manifest runs one step by default instead of two, so a response shows which runtime ran.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import threading
import types
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
from conftest import REPO_ROOT
from live_server import serving, wait_ready
from test_api import _free_port, assert_error, b64, scrape

from amr.api import ApiSettings, create_app
from amr.api.examples import INFER_EXAMPLES
from amr.errors import BundleError
from amr.runtime.bundle import load_manifest, write_manifest
from amr.runtime.repository import bundle_named, discover_bundles
from amr.runtime.runtime import Runtime

pytest.importorskip("onnx")


def copy_bundle(source, destination, name: str, **changes):
    """A copy of a bundle under another manifest name (and other manifest fields), resealed."""
    shutil.copytree(source, destination)
    manifest = load_manifest(destination)
    write_manifest(destination, dataclasses.replace(manifest, name=name, **changes))  # reseals the bundle
    return destination


@pytest.fixture(scope="module")
def repository(shared_tiny_bundle, tmp_path_factory):
    root = tmp_path_factory.mktemp("repository")
    copy_bundle(shared_tiny_bundle.dir, root / "indoor", "indoor")
    copy_bundle(shared_tiny_bundle.dir, root / "twin-folder", "twin", default_steps=1)
    (root / "__pycache__").mkdir()  # not a bundle: skipped
    return root


@pytest.fixture(scope="module")
def pair(shared_tiny_bundle):
    first = shared_tiny_bundle.pair_set.pairs[0]
    return types.SimpleNamespace(source=first.load_source().astype(np.float32),
                                 target=first.load_target().astype(np.float32))


@contextmanager
def amr_serve_repository(repository, log_path, *flags: str):
    """`amr serve --model-repository DIR` on a free loopback port, in its own process."""
    port = _free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name in ("AMR_API_KEY", "AMR_BUNDLE", "AMR_MODELS"):
        env.pop(name, None)
    with open(log_path, "w") as log:
        process = subprocess.Popen([sys.executable, "-m", "amr.cli", "serve", "--port", str(port),
                                    "--model-repository", str(repository), *flags], cwd=REPO_ROOT, env=env,
                                   stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, process=process)
        with httpx.Client(base_url=url, timeout=60) as client:
            yield client
    finally:
        process.terminate()
        process.wait(timeout=30)


@pytest.fixture(scope="module")
def server(repository, tmp_path_factory):
    with amr_serve_repository(repository, tmp_path_factory.mktemp("models_server") / "server.log") as client:
        yield client


def tensor(name: str, points: np.ndarray, datatype: str = "FP32", nested: bool = False) -> dict:
    data = points.astype(np.float32 if datatype == "FP32" else np.float64)
    return {"name": name, "shape": list(points.shape), "datatype": datatype,
            "data": data.tolist() if nested else data.reshape(-1).tolist()}


def infer_body(pair, **extra) -> dict:
    return {"inputs": [tensor("SOURCE", pair.source), tensor("TARGET", pair.target)], **extra}


def outputs_of(response: httpx.Response) -> dict:
    assert response.status_code == 200, response.text
    return {output["name"]: output for output in response.json()["outputs"]}


# the repository


def test_both_models_are_listed_ready_and_a_request_picks_its_model(server, pair):
    listing = server.get("/v2/models").json()
    assert listing["default_model"] == "indoor"
    assert listing["models"] == [{"name": "indoor", "versions": ["test"], "ready": True, "state": "ready"},
                                 {"name": "twin", "versions": ["test"], "ready": True, "state": "ready"}]
    for name in ("indoor", "twin"):
        assert server.get(f"/v2/models/{name}/ready").json() == {"name": name, "ready": True}
        assert server.get(f"/v2/models/{name}/versions/test/ready").json() == {"name": name, "ready": True}
    assert server.get("/v2/models/twin").json()["default_steps"] == 1
    assert server.get("/v2/models/indoor").json()["default_steps"] == 2

    clouds = {"source": b64(pair.source), "target": b64(pair.target)}
    default = server.post("/v1/register", json=clouds).json()
    twin = server.post("/v1/register", json={**clouds, "model": "twin"}).json()
    assert default["model"]["name"] == "indoor" and len(default["steps"]) == 3  # X_0 and two steps
    assert twin["model"]["name"] == "twin" and len(twin["steps"]) == 2  # twin's default: one step
    files = {"source": ("a.npy", _npy(pair.source)), "target": ("b.npy", _npy(pair.target))}
    uploaded = server.post("/v1/register/files", files=files, data={"model": "twin"}).json()
    assert uploaded["model"]["name"] == "twin" and np.allclose(uploaded["transform"], twin["transform"], atol=1e-9)

    assert_error(server.post("/v1/register", json={**clouds, "model": "outdoor"}), 404, "model_not_found", "outdoor")
    assert_error(server.post("/v1/register/files", files=files, data={"model": "outdoor"}), 404,
                 "model_not_found", "outdoor")
    for path in ("/v2/models/outdoor", "/v2/models/outdoor/ready", "/v2/models/twin/versions/9"):
        assert_error(server.get(path), 404, "model_not_found")


def _npy(points: np.ndarray) -> bytes:
    from amr.io import encode_npy

    return encode_npy(points.astype(np.float64))


def test_the_metrics_carry_the_model_label(server, pair):
    before = scrape(server)
    body = infer_body(pair)
    assert server.post("/v2/models/twin/infer", json=body).status_code == 200
    assert server.post("/v1/register", json={"source": b64(pair.source), "target": b64(pair.target)}
                       ).status_code == 200
    assert server.post("/v2/models/twin/infer", json={**body, "parameters": {"steps": 9}}).status_code == 422
    after = scrape(server)

    def gain(name: str, **labels) -> float:
        key = (name, frozenset(labels.items()))
        return after.get(key, 0.0) - before.get(key, 0.0)

    assert gain("amr_registration_stage_seconds_count", model="twin", stage="total") == 1
    assert gain("amr_registration_stage_seconds_count", model="indoor", stage="total") == 1
    assert gain("amr_registration_step_seconds_count", model="twin", step="1") == 1
    assert gain("amr_registration_points_count", model="twin", cloud="target") == 1
    assert gain("amr_registrations_total", model="twin", outcome="ok") == 1
    assert gain("amr_registrations_total", model="twin", outcome="invalid_options") == 1
    assert gain("amr_registrations_total", model="indoor", outcome="ok") == 1
    assert after[("amr_model_ready", frozenset({("model", "indoor")}))] == 1
    assert after[("amr_model_ready", frozenset({("model", "twin")}))] == 1
    assert gain("amr_http_requests_total", route="/v2/models/{name}/infer", method="POST", status="200") == 1


def test_a_repository_is_refused_when_it_has_no_bundle_a_name_twice_or_not_the_chosen_model(repository, tmp_path):
    assert [ref.name for ref in discover_bundles(repository)] == ["indoor", "twin"]
    assert bundle_named("twin", repository) == repository / "twin-folder"
    with pytest.raises(BundleError, match="holds no bundle"):
        discover_bundles(tmp_path)
    with pytest.raises(BundleError, match="no model 'outdoor'"):
        create_app(ApiSettings(model_repository=repository, models="twin,outdoor"))
    shutil.copytree(repository / "twin-folder", tmp_path / "again")
    shutil.copytree(repository / "twin-folder", tmp_path / "twin")
    with pytest.raises(BundleError, match="named 'twin'"):
        discover_bundles(tmp_path)
    with pytest.raises(ValueError, match="AMR_BUNDLE serves one bundle"):
        ApiSettings(bundle=repository / "indoor", model_repository=repository)


def test_a_chosen_model_alone_is_the_default_and_each_model_is_ready_on_its_own(repository, pair):
    gate = threading.Event()

    def twin_waits(directory, **kwargs):
        if directory.name == "twin-folder":
            gate.wait(60)
        return Runtime.load(directory, **kwargs)

    clouds = {"source": b64(pair.source), "target": b64(pair.target)}
    with serving(ApiSettings(model_repository=repository), runtime_loader=twin_waits) as client:
        deadline = 100
        while not client.get("/v2/models/indoor/ready").status_code == 200 and deadline:
            threading.Event().wait(0.1)
            deadline -= 1
        states = {model["name"]: model["state"] for model in client.get("/v2/models").json()["models"]}
        assert states == {"indoor": "ready", "twin": "loading"}
        assert_error(client.get("/v2/health/ready"), 503, "model_not_ready", "twin")
        assert_error(client.get("/v2/models/twin/ready"), 503, "model_not_ready", "loading")
        assert_error(client.post("/v2/models/twin/infer", json=infer_body(pair)), 503, "model_not_ready")
        assert_error(client.post("/v1/register", json={**clouds, "model": "twin"}), 503, "model_not_ready")
        assert client.post("/v1/register", json=clouds).json()["model"]["name"] == "indoor"  # served meanwhile
        gate.set()
        wait_ready(str(client.base_url))
    with serving(ApiSettings(model_repository=repository, models="twin")) as client:
        wait_ready(str(client.base_url))
        listing = client.get("/v2/models").json()
        assert listing["default_model"] == "twin" and [m["name"] for m in listing["models"]] == ["twin"]
        assert client.post("/v1/register", json=clouds).json()["model"]["name"] == "twin"


def test_the_cli_picks_a_bundle_of_the_repository_by_name(repository, pair, tmp_path, monkeypatch, capsys):
    from amr.cli import main

    np.save(tmp_path / "source.npy", pair.source)
    np.save(tmp_path / "target.npy", pair.target)
    monkeypatch.setenv("AMR_MODEL_REPOSITORY", str(repository))
    out = tmp_path / "result.json"
    assert main(["register", str(tmp_path / "source.npy"), str(tmp_path / "target.npy"), "--model", "twin",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["model"]["name"] == "twin"
    assert main(["register", str(tmp_path / "source.npy"), str(tmp_path / "target.npy"), "--model", "outdoor"]) == 2
    assert "no model 'outdoor'" in capsys.readouterr().err


# Open Inference Protocol inference


def test_infer_returns_the_transform_of_v1_register_on_the_same_model(server, pair):
    for model in ("indoor", "twin"):
        registered = server.post("/v1/register", json={"source": pair.source.tolist(), "target": pair.target.tolist(),
                                                       "model": model}).json()
        expected = np.array(registered["transform"])
        for body in (infer_body(pair, id="pair-1"),
                     {"inputs": [tensor("TARGET", pair.target, "FP64", nested=True),
                                 tensor("SOURCE", pair.source, "FP64", nested=True)]}):
            response = server.post(f"/v2/models/{model}/infer", json=body)
            outputs = outputs_of(response)
            answer = response.json()
            assert answer["model_name"] == model and answer["model_version"] == "test"
            assert outputs["TRANSFORM"]["datatype"] == "FP64" and outputs["TRANSFORM"]["shape"] == [4, 4]
            assert np.allclose(np.reshape(outputs["TRANSFORM"]["data"], (4, 4)), expected, atol=1e-9, rtol=0)
            assert outputs["INLIER_RATIO"]["data"] == [registered["quality"]["inlier_ratio"]]
            assert "REGISTERED" not in outputs and "CONFIDENCE" not in outputs  # the tiny bundle has no calibration
            assert answer["parameters"]["steps"] == len(registered["steps"]) - 1
            assert answer["parameters"]["request_id"] == response.headers["x-request-id"]
            assert {"decode_s", "total_s", "server_s", "voxel_size"} <= set(answer["parameters"])
        assert response.json().get("id") is None and server.post(
            f"/v2/models/{model}/infer", json=infer_body(pair, id="pair-1")).json()["id"] == "pair-1"
    # protocol clients may send no Content-Type: the body is JSON all the same
    untyped = server.post("/v2/models/twin/infer", content=json.dumps(infer_body(pair)).encode())
    assert "TRANSFORM" in outputs_of(untyped)
    # the options as parameters, one output asked for, a version in the path
    response = server.post("/v2/models/indoor/versions/test/infer",
                           json=infer_body(pair, parameters={"steps": 0, "init": json.dumps(np.eye(4).tolist())},
                                           outputs=[{"name": "TRANSFORM", "parameters": {"binary_data": False}}]))
    assert list(outputs_of(response)) == ["TRANSFORM"] and response.json()["parameters"]["steps"] == 0
    assert np.allclose(np.reshape(outputs_of(response)["TRANSFORM"]["data"], (4, 4)), np.eye(4))


def test_infer_reads_the_binary_tensor_extension(server, pair):
    source, target = pair.source.astype("<f4"), pair.target.astype("<f8")
    header = json.dumps({"inputs": [
        {"name": "SOURCE", "shape": list(source.shape), "datatype": "FP32",
         "parameters": {"binary_data_size": source.nbytes}},
        {"name": "TARGET", "shape": list(target.shape), "datatype": "FP64",
         "parameters": {"binary_data_size": target.nbytes}}],
        "parameters": {"binary_data_output": True}}).encode()
    response = server.post("/v2/models/twin/infer", content=header + source.tobytes() + target.tobytes(),
                           headers={"Content-Type": "application/octet-stream",
                                    "Inference-Header-Content-Length": str(len(header))})
    binary = np.reshape(outputs_of(response)["TRANSFORM"]["data"], (4, 4))
    plain = outputs_of(server.post("/v2/models/twin/infer", json={"inputs": [
        tensor("SOURCE", pair.source), tensor("TARGET", pair.target, "FP64")]}))["TRANSFORM"]["data"]
    assert np.allclose(binary, np.reshape(plain, (4, 4)), atol=1e-9, rtol=0)
    short = server.post("/v2/models/twin/infer", content=header + source.tobytes(),
                        headers={"Inference-Header-Content-Length": str(len(header))})
    assert_error(short, 422, "decode_error", "runs past")


def test_bad_infer_requests_get_the_documented_4xx(server, pair):
    source, target = tensor("SOURCE", pair.source), tensor("TARGET", pair.target)
    few = pair.source[:10]
    cases = [
        ("wrong shape", {"inputs": [{**source, "shape": [len(pair.source) * 3]}, target]}, 422, "invalid_request",
         "[N, 3]"),
        ("four columns", {"inputs": [{**source, "shape": [len(pair.source) * 3 // 4, 4]}, target]}, 422,
         "invalid_request", "[N, 3]"),
        ("wrong datatype", {"inputs": [{**source, "datatype": "INT32"}, target]}, 422, "invalid_request",
         "FP32 or FP64"),
        ("missing input", {"inputs": [source]}, 422, "invalid_request", "TARGET is missing"),
        ("unknown input", {"inputs": [source, target, {**target, "name": "NORMALS"}]}, 422, "invalid_request",
         "NORMALS"),
        ("input twice", {"inputs": [source, source, target]}, 422, "invalid_request", "twice"),
        ("data shorter than the shape", {"inputs": [{**source, "data": source["data"][:-1]}, target]}, 422,
         "invalid_request", "holds"),
        ("data that are not numbers", {"inputs": [{**source, "data": [True] * len(source["data"])}, target]}, 422,
         "invalid_request", "number"),
        ("unknown parameter", {"inputs": [source, target], "parameters": {"stepz": 1}}, 422, "invalid_request",
         "stepz"),
        ("bad option", {"inputs": [source, target], "parameters": {"steps": 99}}, 422, "invalid_request", "steps"),
        ("unknown output", {"inputs": [source, target], "outputs": [{"name": "POSE"}]}, 422, "invalid_request",
         "POSE"),
        ("unknown tensor parameter", {"inputs": [{**source, "parameters": {"shared_memory_region": "x"}}, target]},
         422, "invalid_request", "shared_memory_region"),
        ("too few points", {"inputs": [tensor("SOURCE", few), target]}, 422, "invalid_point_cloud", "at least"),
        ("NaN in JSON", None, 422, "invalid_json", "not valid JSON"),
        ("no inputs", {"inputs": []}, 422, "invalid_request", "inputs"),
    ]
    for label, body, status, code, fragment in cases:
        if body is None:
            response = server.post("/v2/models/indoor/infer", content=b'{"inputs": [NaN]}',
                                   headers={"Content-Type": "application/json"})
        else:
            response = server.post("/v2/models/indoor/infer", json=body)
        assert response.status_code == status, (label, response.text)
        assert_error(response, status, code, fragment)
    body = {"inputs": [source, target]}
    assert_error(server.post("/v2/models/outdoor/infer", json=body), 404, "model_not_found", "outdoor")
    assert_error(server.post("/v2/models/indoor/versions/9/infer", json=body), 404, "model_not_found", "'9'")
    assert_error(server.post("/v2/models/indoor/infer", content=json.dumps(body), headers={"Content-Type": "text/plain"}),
                 415, "unsupported_media_type")
    assert_error(server.get("/v2/models/indoor/infer"), 405, "method_not_allowed")
    assert server.get("/v2/health/live").status_code == 200


def test_infer_past_the_point_limit_is_refused_while_it_is_read(repository, pair):
    body = {"inputs": [tensor("SOURCE", pair.source), tensor("TARGET", pair.target)]}
    with serving(ApiSettings(model_repository=repository, models="twin", max_points=500)) as client:
        wait_ready(str(client.base_url))
        assert len(pair.source) > 500
        assert_error(client.post("/v2/models/twin/infer", json=body), 422, "invalid_point_cloud",
                     "exceed the limit of 500 points")
        # the infer route is a registration: the API key guards it
    with serving(ApiSettings(model_repository=repository, models="twin", api_key="k")) as client:
        wait_ready(str(client.base_url))
        assert_error(client.post("/v2/models/twin/infer", json=body), 401, "unauthorized")
        assert client.post("/v2/models/twin/infer", json=body, headers={"X-API-Key": "k"}).status_code == 200


def test_every_infer_example_of_the_openapi_schema_is_accepted(server):
    schema = server.get("/openapi.json").json()
    examples = schema["paths"]["/v2/models/{name}/infer"]["post"]["requestBody"]["content"]["application/json"][
        "examples"]
    assert examples.keys() == INFER_EXAMPLES.keys() and "InferenceRequest" in schema["components"]["schemas"]
    for name, example in examples.items():
        response = server.post("/v2/models/indoor/infer", json=example["value"])
        assert response.status_code == 200, (name, response.text[:500])
    assert "model" in schema["components"]["schemas"]["RegisterRequest"]["properties"]


def test_the_stock_tritonclient_registers_the_bunny_through_infer(tmp_path):
    """examples/tritonclient/register.py, NVIDIA's own OIP client with binary tensors, against a
    live `amr serve` of the shipped bundle: the bunny pair comes back right and registered."""
    pytest.importorskip("tritonclient.http")
    sys.path.insert(0, str(REPO_ROOT / "examples" / "tritonclient"))
    from register import register

    from amr.geometry import relative_rotation_error, relative_translation_error

    port = _free_port()
    log = open(tmp_path / "serve.log", "w")
    server = subprocess.Popen([sys.executable, "-m", "amr.cli", "serve", "--port", str(port)], stdout=log,
                              stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        wait_ready(f"http://127.0.0.1:{port}")
        bunny = REPO_ROOT / "examples" / "bunny"
        answer = register(f"127.0.0.1:{port}", "indoor", np.load(bunny / "source.npy"), np.load(bunny / "target.npy"),
                          voxel_size=0.002)
    finally:
        server.terminate()
        server.wait(timeout=30)
        log.close()
    truth = np.loadtxt(bunny / "T_target_source.txt")
    transform = np.array(answer["transform"])
    assert relative_rotation_error(transform, truth) < 5.0 and relative_translation_error(transform, truth) < 0.01
    assert answer["registered"] is True and answer["confidence"] > 0.9
