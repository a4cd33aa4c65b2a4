"""A shipped step graph, exported again from the torch checkpoints committed beside it, is the
shipped graph: the same matching on a fixture pair. So the bundle can be rebuilt (and retrained)
from the repository alone. A bundle whose heads read projected codes gets the re-exported graph
projected onto the basis in its manifest, as bench/project_structure_codes.py did.

A bundle's manifest names the base and step checkpoints it was exported from (provenance) with
their sha256; bundles whose checkpoints are not committed (the shipped `indoor`, exported before
the checkpoints were kept) are skipped with that reason.
"""

from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT

from amr.runtime.bundle import load_manifest, sha256_of
from amr.runtime.chain import encode_cloud
from amr.runtime.onnx_networks import OnnxStepNetworks

pytest.importorskip("torch")
pytest.importorskip("onnx")

BUNDLES = sorted(path.parent.name for path in (REPO_ROOT / "models").glob("*/manifest.json"))
PAIR = REPO_ROOT / "examples" / "synth_room"


def _committed(entry: dict) -> Path | None:
    """The checkpoint a provenance entry names, when it is in the repository with that sha256."""
    path = REPO_ROOT / entry.get("checkpoint", "")
    if "sha256" not in entry or not path.is_file() or sha256_of(path) != entry["sha256"]:
        return None
    return path


def _project(path: Path, basis: np.ndarray) -> None:
    """The head graph at `path` rewritten as bench/project_structure_codes.py rewrites a bundle's."""
    import importlib.util

    import onnx

    spec = importlib.util.spec_from_file_location("project_structure_codes",
                                                  REPO_ROOT / "bench" / "project_structure_codes.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    model = onnx.load(str(path))
    tool.project_head(model, basis)
    onnx.save(onnx.shape_inference.infer_shapes(model), str(path))


@pytest.mark.parametrize("name", BUNDLES)
def test_a_step_graph_reexported_from_its_committed_checkpoint_matches_the_shipped_one(name, tmp_path):
    from amr.export.networks import head_inputs
    from amr.export.onnx_export import export_head
    from amr.export.train.steps import load_base, load_step_heads

    bundle = REPO_ROOT / "models" / name
    manifest = load_manifest(bundle)
    provenance = manifest.provenance
    steps = provenance.get("steps", [])
    base_path = _committed(provenance["base"])
    step_path = _committed(steps[0]) if steps else None
    if base_path is None or step_path is None:
        pytest.skip(f"models/{name} names no committed checkpoints with matching sha256 (exported before "
                    "step checkpoints were committed)")
    base, _ = load_base(base_path)
    heads, _ = load_step_heads(step_path.parent.parent, steps[0]["mode"])
    step_model = 1

    shipped = OnnxStepNetworks(bundle, manifest)
    src = encode_cloud(shipped, np.load(PAIR / "source.npy"), manifest.preprocess)
    tgt = encode_cloud(shipped, np.load(PAIR / "target.npy"), manifest.preprocess)
    (src_t, src_feats), (tgt_t, tgt_feats) = head_inputs(src), head_inputs(tgt)
    graph = next(spec.file for spec in manifest.steps if spec.step_model == step_model)
    export_head(heads[0], step_model, src_t, tgt_t, src_feats, tgt_feats, tmp_path / graph)
    if manifest.structure.code_basis is not None:  # the shipped heads read projected codes: project it too
        _project(tmp_path / graph, np.asarray(manifest.structure.code_basis, dtype=np.float32))

    # the same bundle with the re-exported graph in place of the shipped one
    for spec in [manifest.backbone, *manifest.steps]:
        if spec.file != graph:
            (tmp_path / spec.file).symlink_to(bundle / spec.file)
    rebuilt = OnnxStepNetworks(tmp_path, manifest)
    src_anchor_mask = np.arange(len(src.points_c)) % 2 == 0
    tgt_anchor_mask = np.arange(len(tgt.points_c)) % 3 != 0
    a = shipped.match(step_model, src, tgt, src_anchor_mask, tgt_anchor_mask)
    b = rebuilt.match(step_model, src, tgt, src_anchor_mask, tgt_anchor_mask)
    np.testing.assert_array_equal(a.src_node_corr, b.src_node_corr)
    np.testing.assert_array_equal(a.tgt_node_corr, b.tgt_node_corr)
    np.testing.assert_allclose(a.node_corr_scores, b.node_corr_scores, atol=1e-6)
    np.testing.assert_allclose(a.score_matrices, b.score_matrices, atol=1e-5)
    assert len(a.src_node_corr) > 10  # the graphs matched something: the comparison is not vacuous
