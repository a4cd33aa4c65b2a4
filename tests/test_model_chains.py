"""The shipped model repository: the default `indoor` beside the two chains of issue 19,
`indoor-amr` (the paper's five step models f_1..f_5) and `indoor-peal` (one step model applied
K times), served together and picked per request, over real HTTP.
"""

from __future__ import annotations

import base64

import numpy as np
import pytest
from conftest import REPO_ROOT
from test_models_api import amr_serve_repository

from amr.runtime.bundle import DEFAULT_BUNDLE, load_manifest
from amr.runtime.repository import discover_bundles

REPOSITORY = DEFAULT_BUNDLE.parent
CHAINS = ("indoor-amr", "indoor-peal")
# a pair on which the AMR chain runs all five steps before its early stop (the bunny scans of
# examples/bunny_flip, 180 degrees apart; checked below, not assumed)
PAIR = REPO_ROOT / "examples" / "bunny_flip"


def _b64(points: np.ndarray) -> dict:
    array = np.ascontiguousarray(points, dtype="<f4")
    return {"data": base64.b64encode(array.tobytes()).decode(), "shape": list(array.shape), "dtype": "float32"}


def test_the_shipped_repository_holds_the_default_and_both_chains():
    names = {ref.name for ref in discover_bundles()}
    assert {"indoor", *CHAINS} <= names
    amr, peal = (load_manifest(REPOSITORY / name) for name in CHAINS)
    assert amr.mode == "amr" and amr.default_steps == 5 and len(amr.steps) == 6  # the base head and f_1..f_5
    step_graphs = {amr.files[spec.file] for spec in amr.steps}
    assert len(step_graphs) == 6  # six different graphs, by sha256
    assert peal.mode == "peal" and len(peal.steps) == 2 and peal.default_steps == 5
    # both over the same base, the newest: the base graphs are the same file
    assert amr.files["backbone.onnx"] == peal.files["backbone.onnx"]
    assert amr.provenance["base"]["sha256"] == peal.provenance["base"]["sha256"]


@pytest.fixture(scope="module")
def repository_server(tmp_path_factory):
    with amr_serve_repository(REPOSITORY, tmp_path_factory.mktemp("chains") / "server.log",
                              "--models", ",".join(CHAINS)) as client:
        yield client


def test_v2_models_lists_both_chains_and_a_request_picks_indoor_amr_with_five_step_graphs(repository_server):
    listing = repository_server.get("/v2/models").json()
    assert {m["name"] for m in listing["models"]} == set(CHAINS)
    assert all(m["ready"] for m in listing["models"])
    source, target = (np.load(PAIR / f"{side}.npy") for side in ("source", "target"))
    runs = {}
    for name in CHAINS:
        response = repository_server.post("/v1/register", json={
            "source": _b64(source), "target": _b64(target), "model": name,
            "options": {"hypotheses": 1, "voxel_size": 0.0025}}, timeout=120)
        assert response.status_code == 200, response.text
        runs[name] = response.json()
        assert runs[name]["model"]["name"] == name
    amr_steps = [step["model"] for step in runs["indoor-amr"]["steps"]]
    peal_steps = [step["model"] for step in runs["indoor-peal"]["steps"]]
    assert amr_steps[0] == 0 and peal_steps[0] == 0  # X_0 from the base head
    # f_1, f_2, ... in order: step k runs step model k; PEAL runs its one model at every step
    assert amr_steps[1:] == list(range(1, len(amr_steps)))
    assert len(amr_steps) == 6, f"the chain stopped early after {len(amr_steps) - 1} steps on this pair"
    assert set(peal_steps[1:]) == {1}
