"""`amr export`: trained torch checkpoints -> a verified model bundle in the model repository.

Writes backbone.onnx, step_0.onnx (the base head), step_1..step_K.onnx, manifest.json (with
sha256 of every file and the structure-embedding settings the runtime computes the heads'
codes with) and MODEL_CARD.md, then checks each graph against torch on real pairs
and the whole chain (torch vs onnxruntime) on them, and records those figures in the
manifest's provenance.
"""

from __future__ import annotations

import datetime
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from amr.geometry import (
    LGRConfig,
    prepare_cloud,
    relative_rotation_error,
    relative_translation_error,
)
from amr.geometry.frames import REFERENCE_VOXEL, ScaledFrame
from amr.io.pairsets import load_pair_set
from amr.runtime.bundle import (
    MANIFEST_NAME,
    GraphSpec,
    Limits,
    Manifest,
    load_manifest,
    sha256_of,
    write_manifest,
)
from amr.runtime.chain import ChainConfig, encode_cloud, register_pair
from amr.runtime.onnx_networks import OnnxStepNetworks

from .networks import TorchStepNetworks, head_inputs
from .nn.model import CloudTensors
from .onnx_export import export_backbone, export_head, head_input_names
from .train.steps import file_sha256, load_base, load_step_heads

CARD_NAME = "MODEL_CARD.md"


def procedural_room(seed: int = 0, n: int = 20000) -> np.ndarray:
    """A 4 x 3 x 2.5 m room with boxes (N, 3 metres): a tracing example when no pair is given."""
    rng = np.random.default_rng(seed)
    faces = []
    for axis, value, (a, b), (sa, sb) in ((2, 0.0, (0, 1), (4, 3)), (0, 0.0, (1, 2), (3, 2.5)),
                                          (1, 0.0, (0, 2), (4, 2.5)), (0, 4.0, (1, 2), (3, 2.5))):
        face = np.zeros((n // 5, 3))
        face[:, a], face[:, b], face[:, axis] = rng.uniform(0, sa, n // 5), rng.uniform(0, sb, n // 5), value
        faces.append(face)
    box = rng.uniform(0, 1, (n - 4 * (n // 5), 3)) * [0.8, 0.6, 1.0] + [1.5, 1.2, 0.0]
    return np.concatenate([*faces, box])


TRAINING_DATA = {"indoor": "synthetic indoor scan pairs made by `amr synth`",
                 "outdoor": "synthetic 64-beam LiDAR sweeps made by `amr synth --domain outdoor`"}
VALIDATION_DATA = {"indoor": "synth-match val", "outdoor": "synth-kitti val"}


def _provenance(base_path: Path, step_configs, steps_dir: Path | None) -> dict:
    state = torch.load(base_path, map_location="cpu", weights_only=False)
    history = state.get("history", [])
    vals = [r for r in history if "val_rr" in r]
    provenance = {
        "exported": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "base": {"checkpoint": str(base_path), "sha256": file_sha256(base_path), "iterations": state["iteration"],
                 "hours": round(state["elapsed_s"] / 3600, 3), "config": state["config"]["name"],
                 "last_validation": vals[-1] if vals else None},
        "steps": [],
    }
    for config in step_configs:
        step_path = Path(steps_dir) / (f"step_{config.step_model}" if config.steps.mode == "amr" else "peal") / "latest.pt"
        step_state = torch.load(step_path, map_location="cpu", weights_only=False)
        step_vals = [r for r in step_state.get("history", []) if "val_rr" in r]
        provenance["steps"].append({
            # where the graph can be re-exported from (tests/test_reexport.py), when committed
            "checkpoint": str(step_path), "sha256": file_sha256(step_path),
            "step_model": config.step_model, "mode": config.steps.mode, "degradation": config.steps.degradation,
            "one_way": list(config.steps.one_way), "iterations": step_state["iteration"],
            "hours": round(step_state["elapsed_s"] / 3600, 3), "last_validation": step_vals[-1] if step_vals else None,
            "init_from": config.init_from,
        })
    return provenance


@torch.no_grad()
def graph_parity(torch_networks: TorchStepNetworks, onnx_networks: OnnxStepNetworks, clouds,
                 voxel_size: float = REFERENCE_VOXEL) -> dict[str, float]:
    """Largest |onnx - torch| per graph output group on encoded real clouds (same inputs to both).
    clouds: (source, target, preprocess) triples in metres; voxel_size: the model's reference voxel."""
    worst = {"backbone": 0.0, "heads_scores": 0.0, "heads_node_corr_mismatch": 0.0}
    for src_points, tgt_points, preprocess in clouds:
        prepared = prepare_cloud(ScaledFrame(src_points.mean(axis=0), REFERENCE_VOXEL / voxel_size).to_model(src_points),
                                 preprocess)
        t_c, t_f = torch_networks.encode(prepared)
        o_c, o_f = onnx_networks.encode(prepared)
        worst["backbone"] = max(worst["backbone"], float(np.abs(t_c - o_c).max()), float(np.abs(t_f - o_f).max()))
        src = encode_cloud(torch_networks, src_points, preprocess, voxel_size)
        tgt = encode_cloud(torch_networks, tgt_points, preprocess, voxel_size)
        for step_model in range(torch_networks.num_step_models + 1):
            anchors = (None, None)
            if step_model:
                anchors = (np.arange(len(src.points_c)) % 2 == 0, np.arange(len(tgt.points_c)) % 2 == 1)
            t = torch_networks.match(step_model, src, tgt, *anchors)
            o = onnx_networks.match(step_model, src, tgt, *anchors)
            same = (t.src_node_corr == o.src_node_corr) & (t.tgt_node_corr == o.tgt_node_corr)
            live = t.node_corr_scores > 0
            worst["heads_node_corr_mismatch"] = max(worst["heads_node_corr_mismatch"], float(1 - same[live].mean()))
            rows = same & live
            worst["heads_scores"] = max(worst["heads_scores"],
                                        float(np.abs(t.score_matrices[rows] - o.score_matrices[rows]).max()))
    return worst


def export_bundle(args) -> int:
    base_path = Path(args.base)
    base, base_config = load_base(base_path)
    heads, step_configs = ([], [])
    if args.steps:
        heads, step_configs = load_step_heads(args.steps, args.mode)
        base_sha = file_sha256(base_path)
        if any(c.base_sha256 != base_sha for c in step_configs):
            raise SystemExit(f"the step models in {args.steps} were trained over another base than {base_path}")
    preprocess = base_config.preprocess
    voxel = base_config.reference_voxel  # the validation pairs are in metres
    anchor_radius = step_configs[0].steps.anchor_radius if step_configs else 0.0375
    chain = ChainConfig(preprocess, LGRConfig(), anchor_radius=anchor_radius)
    torch_networks = TorchStepNetworks(base, heads)

    val_pairs = load_pair_set(args.val).pairs[: args.parity_pairs] if args.val else []
    example_points = val_pairs[0].load_source() if val_pairs else procedural_room()
    example_tgt = val_pairs[0].load_target() if val_pairs else procedural_room(1)

    out = Path(args.out)
    staging = Path(tempfile.mkdtemp(prefix=".export-", dir=out.parent if out.parent.exists() else None))
    try:
        start = time.perf_counter()
        if not val_pairs:  # the procedural rooms are at the indoor scale
            voxel = REFERENCE_VOXEL
        frame = ScaledFrame(example_points.mean(axis=0), REFERENCE_VOXEL / voxel)
        prepared = prepare_cloud(frame.to_model(example_points), preprocess)
        backbone_inputs = export_backbone(base, CloudTensors.from_prepared(prepared), staging / "backbone.onnx")
        src = encode_cloud(torch_networks, example_points, preprocess, voxel)
        tgt = encode_cloud(torch_networks, example_tgt, preprocess, voxel)
        (src_t, src_feats), (tgt_t, tgt_feats) = head_inputs(src), head_inputs(tgt)
        step_specs = []
        for step_model, head in enumerate([base, *heads]):
            name = f"step_{step_model}.onnx"
            export_head(head, step_model, src_t, tgt_t, src_feats, tgt_feats, staging / name)
            step_specs.append(GraphSpec(name, tuple(head_input_names(step_model > 0)), step_model))
        export_s = time.perf_counter() - start

        provenance = _provenance(base_path, step_configs, Path(args.steps) if args.steps else None)
        provenance["export_seconds"] = round(export_s, 1)
        provenance["domain"] = getattr(args, "domain", "indoor")
        provenance["parity_pairs"] = str(args.val) if args.val else None
        files = {spec.file: sha256_of(staging / spec.file) for spec in [GraphSpec("backbone.onnx", ()), *step_specs]}
        manifest = Manifest(
            name=args.name, version=args.version or provenance["exported"][:10], preprocess=preprocess, chain=chain,
            structure=base.transformer.embedding.structure,
            backbone=GraphSpec("backbone.onnx", tuple(backbone_inputs)), steps=tuple(step_specs),
            files=files,
            mode=args.mode, default_steps=len(heads) if args.mode == "amr" else (args.peal_steps if heads else 0),
            limits=Limits(), provenance=provenance, reference_voxel=base_config.reference_voxel,
            level_clouds=bool(getattr(args, "level_clouds", False)),
        )
        write_manifest(staging, manifest)
        onnx_networks = OnnxStepNetworks(staging, load_manifest(staging, verify=False))

        # parity: graphs on real inputs, then the whole chain, torch vs onnxruntime
        clouds = [(p.load_source(), p.load_target(), preprocess) for p in val_pairs[:3]]
        parity = graph_parity(torch_networks, onnx_networks, clouds, voxel) if clouds else {}
        chain_rows = []
        schedule = manifest.schedule(manifest.default_steps)
        for pair in val_pairs:
            s, t = pair.load_source(), pair.load_target()
            a = register_pair(torch_networks, chain, s, t, schedule, voxel_size=voxel)
            b = register_pair(onnx_networks, chain, s, t, schedule, voxel_size=voxel)
            chain_rows.append((relative_rotation_error(a.transform, b.transform),
                               relative_translation_error(a.transform, b.transform)))
        if chain_rows:
            rre, rte = np.array(chain_rows).T
            parity |= {"chain_pairs": len(chain_rows), "chain_rre_max_deg": float(rre.max()),
                       "chain_rte_max": float(rte.max()), "chain_rre_median_deg": float(np.median(rre)),
                       "chain_identical_share": float(np.mean((rre < 1e-3) & (rte < 1e-5)))}
        manifest.provenance["parity"] = parity
        print(json.dumps({"parity": parity}, indent=2))

        card = render_model_card(manifest, Path(args.results) if args.results else None)
        (staging / CARD_NAME).write_text(card)
        manifest.files[CARD_NAME] = sha256_of(staging / CARD_NAME)
        write_manifest(staging, manifest)
        load_manifest(staging)  # verify what we are about to publish
        if out.exists():
            shutil.rmtree(out)
        staging.rename(out)
        out.chmod(0o755)  # mkdtemp made it private; a bundle is read by the service's user
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    sizes = {p.name: p.stat().st_size for p in out.iterdir()}
    print(f"wrote {out}: " + ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sorted(sizes.items())))
    return 0


def rewrite_model_card(directory: Path, results: Path) -> int:
    """Re-renders MODEL_CARD.md of a verified bundle from new measured results and updates its
    sha256 in the manifest; the graphs and the rest of the manifest are left as they are."""
    directory = Path(directory)
    manifest = load_manifest(directory)
    (directory / CARD_NAME).write_text(render_model_card(manifest, Path(results), directory))
    manifest.files[CARD_NAME] = sha256_of(directory / CARD_NAME)
    write_manifest(directory, manifest)
    load_manifest(directory)
    print(f"rewrote {directory / CARD_NAME}")
    return 0


def refresh_model_card(directory: Path) -> None:
    """MODEL_CARD.md of a rewritten bundle rendered again from its manifest (new version, new
    rewrite sections), the measured results it had kept as they are."""
    import tempfile

    card = (Path(directory) / CARD_NAME).read_text()
    results = card.split("## Measured results", 1)[1].split("\n## Limits", 1)[0].strip()
    with tempfile.TemporaryDirectory() as scratch:
        path = Path(scratch) / "results.md"
        path.write_text(results + "\n")
        rewrite_model_card(directory, path)


def _calibration_lines(manifest: Manifest, directory: Path | None) -> list[str]:
    """The card's section on the bundle's calibration (see amr.runtime.verification)."""
    lines = ["", "## Verification, `registered` and scale", ""]
    if manifest.calibration is None or directory is None:
        return lines + ["No calibration: `registered` and `confidence` are null, scale is metres unless given,"
                        " and one chain runs per pair. Fit one on validation pairs with"
                        " `bench/fit_verification.py` (collect, fit, install); it must be refitted after every"
                        " re-export, since its features come from this model."]
    from amr.runtime.verification import VIEWPOINT_MAX_RADII, Calibration, TreeEnsembleModel

    c = Calibration.load(Path(directory) / manifest.calibration)
    p = c.provenance
    replay = p.get("search_replay", {})
    lines += [
        f"- `{manifest.calibration}` (sha256 in the manifest), fitted {p.get('date', '?')} on"
        f" {', '.join(p.get('fitted_on', []))} ({p.get('pairs', '?')} validation pairs with every hypothesis"
        f" refined, {p.get('flag_rows', '?')} returned results for the flag; never test pairs):"
        f" logistic models over {', '.join(c.verdict.features)}; label: {p.get('label', '?')}.",
        f"- `registered` = confidence >= {c.registered_threshold:.3f}, chosen for"
        f" {p.get('target_precision', 0):.0%} precision on those results out of fold"
        + (" and moved to the middle of the gap below the lowest right result it keeps" if p.get("threshold_rule") == "gap-middle" else "")
        + " (there: precision"
        f" {p.get('registered_precision', float('nan')):.3f}, recall {p.get('registered_recall', float('nan')):.3f}).",
    ]
    alternatives = int(c.search.get("alternatives", 0))
    screen = p.get("screen", {})
    if alternatives:
        replay = screen.get("search_replay", replay)
    lines.append(
        f"- Hypothesis search: up to {c.search.get('hypotheses')} source rotations (the tetrahedral group),"
        + (f" each with the base LGR's best pose and its {alternatives} best distinct runners-up (more than 10 deg"
           " or 0.5 m apart; the first chain's own included)," if alternatives else "")
        + f" screened by the base head and the screening model; the best {c.search.get('refine_top')} refined by"
        f" the chain; a candidate scoring >= {c.accept_threshold:g} ends the search. On the validation pairs:"
        f" {replay.get('selected_rr', float('nan')):.1%} selected against"
        f" {replay.get('oracle_rr', float('nan')):.1%} for the best of all hypotheses,"
        f" {replay.get('chains_per_pair', float('nan')):.2f} chains a pair"
        + (f" (screening model refitted {screen.get('date', '?')} on {screen.get('screened_priors', '?')} screened"
           f" priors of {screen.get('pairs', '?')} validation pairs)" if alternatives else "") + ".")
    if c.flag_free_space is not None or c.verdict_free_space is not None:
        fs = p.get("free_space", {})
        text = (f"- Free space: when both clouds' data origins are usable viewpoints (within"
                f" {VIEWPOINT_MAX_RADII:g} RMS radii of the cloud, hiding few of its own points: scans in their sensor's"
                " frame), each result is also checked for points that land where the other sensor saw empty space, and"
                " for the share that falls where it saw a surface at all")
        if c.verdict_free_space is not None:
            text += (f"; the search picks among its candidates by a verdict over those checks too (fitted on"
                     f" {fs.get('verdict_rows', '?')} refined validation candidates; the search replayed on pairs it was"
                     f" not fitted on, 10 folds: {fs.get('selected_rr_out_of_fold', float('nan')):.1%} selected against"
                     f" {fs.get('selected_rr_without', float('nan')):.1%} without them)")
        if c.flag_free_space is not None:
            flag = p.get("flag_free_space", fs)  # its own record since session 18's boosted flag
            kind = (f"gradient-boosted trees over all {len(c.flag_free_space.features)} figures,"
                    f" `{c.flag_free_space.file}` run by onnxruntime" if isinstance(c.flag_free_space, TreeEnsembleModel)
                    else "a logistic model")
            text += (f"; `confidence` comes from a flag over them ({kind}), `registered` = confidence >="
                     f" {c.registered_threshold_free_space:.3f}, fitted {flag.get('date', '?')} on"
                     f" {flag.get('rows', flag.get('flag_rows', '?'))} returned validation results (out of fold by scene:"
                     f" precision {flag.get('registered_precision', float('nan')):.3f}, recall"
                     f" {flag.get('registered_recall', float('nan')):.3f})")
        elif isinstance(fs.get("flag"), str):
            text += f"; a free-space flag was measured and {fs['flag']}"
        lines.append(text + ". Other clouds keep the models without them.")
    if c.flags:
        records = {r.get("file"): r for r in p.get("flags", [])}
        parts = []
        for flag in c.flags:
            record = records.get(getattr(flag.model, "file", None), {})
            views = "where both clouds have a viewpoint" if "free_space_src" in flag.model.features else "where they do not"
            parts.append(f"{views}, over {len(flag.model.features)} figures"
                         + (f" (`{flag.model.file}`)" if isinstance(flag.model, TreeEnsembleModel) else "")
                         + f", `registered` = confidence >= {flag.threshold:.3f}"
                         + (" (98% precision with 95% confidence)" if "Wilson" in record.get("threshold_rule", "") else "")
                         + f", fitted {record.get('date', '?')} on"
                         f" {record.get('rows', '?')} returned validation results (out of fold by scene: precision"
                         f" {record.get('registered_precision', float('nan')):.3f}, recall"
                         f" {record.get('registered_recall', float('nan')):.3f}"
                         + (f" at its fitted threshold {record['threshold_fitted']:.3f}; the threshold then set"
                            f" {record.get('date_threshold', '?')} on {record.get('threshold_rows', '?')} validation results of"
                            f" {record.get('threshold_scenes', '?')} scenes it was not fitted on, for 98% precision in"
                            f" {record.get('threshold_confidence', float('nan')):.0%} of"
                            f" resamplings of those scenes: precision {record.get('threshold_precision', float('nan')):.3f},"
                            f" recall {record.get('threshold_recall', float('nan')):.3f} there"
                            if "threshold_fitted" in record else "") + ")")
        lines.append("- The search's own evidence (whether the first chain was accepted, the chains refined, the best"
                     " verdict and screening scores of candidates more than 10 deg or 12 voxels from the result, the"
                     " screened priors that agree with it, how far the returned chain turned its prior)"
                     + (", with the common view's structure (of the points off a plane, the share that meets such a"
                        " point of the other cloud and their share of the overlap; how firmly the overlap's normals pin"
                        " the translation and its lever arms the rotation; how much of the overlap still meets the"
                        " other cloud under a quarter, half or three-quarter turn about its normals' principal"
                        " directions)," if c.uses_structure else "")
                     + " joins the figures above in the flags that judge a result"
                     " of the default search (its hypotheses and runners-up as above, from the base's prior): "
                     + "; ".join(parts) + ". A single chain (`hypotheses=1`), another search or a caller's `init`"
                     " keeps the flags above.")
    if c.scale_range is not None:
        r = c.scale_range
        lines.append(f"- Automatic scale aims for {r.low:.0f}-{r.high:.0f} superpoints a cloud (median {r.median:.0f}),"
                     f" the spread of the synthetic validation fragments at {manifest.reference_voxel:g} m, widened by half at each end.")
    return lines


def render_model_card(manifest: Manifest, results: Path | None, directory: Path | None = None) -> str:
    """MODEL_CARD.md from the manifest's provenance, an optional measured-results section and, when
    the bundle in `directory` has one, its calibration."""
    p = manifest.provenance
    base = p["base"]
    method = ("AMR (adaptive multi-step refinement: step model k refines at step k)" if manifest.mode == "amr" else
              "a PEAL-style refinement chain (one step model applied at every step: AMR's runtime in mode `peal`)")
    if manifest.num_step_models == 0:
        step_graphs = "; no step models yet (K = 0: the chain is the base model alone)"
    elif manifest.mode == "amr":
        step_graphs = f", `step_1..{manifest.num_step_models}.onnx` (step model k at step k, mode amr)"
    else:
        step_graphs = f", `step_1.onnx` (the step model, run at each of the K = {manifest.default_steps} steps of the default)"
    lines = [
        f"# Model card: {manifest.name} ({manifest.version})",
        "",
        f"Point cloud registration by {method} over a GeoTransformer-style base network, exported to ONNX",
        "for the torch-free runtime in `service/runtime`.",
        "",
        "## What it is",
        "",
        f"- Graphs: `{manifest.backbone.file}` once per cloud (with the structure-embedding codes, computed"
        " in numpy from the manifest's `structure` settings); `step_0.onnx` (the base estimate X_0)" + step_graphs,
        f"- Input scale: scans in metres are registered at a {manifest.reference_voxel} m reference voxel (automatic"
        f" scale searches its powers of ten); data is scaled by {REFERENCE_VOXEL} / the voxel into model units.",
        ("- Levelling: a scan tilted more than 5 degrees is turned upright by its ground (the most common"
         " normal direction) before the networks read it; they were trained on upright scans turned about z."
         if manifest.level_clouds else "- Levelling: none; scans are read in their own orientation."),
        f"- Preprocessing (model units): input voxel {manifest.preprocess.voxel_size}, {manifest.preprocess.num_stages} stages,"
        f" neighbour limits {list(manifest.preprocess.neighbor_limits)}, patch size {manifest.preprocess.patch_size}.",
        f"- Anchors: fine points matched within {manifest.chain.anchor_radius} model units under the previous estimate.",
        "",
        "## Training",
        "",
        f"- Base network: config `{base['config']}`, {base['iterations']} iterations, {base['hours']} h on one"
        f" CPU thread, {TRAINING_DATA[p.get('domain', 'indoor')]} (docs/DATA.md); no real scan was used"
        " for training.",
    ]
    if base.get("last_validation"):
        v = base["last_validation"]
        lines.append(f"- Base validation at iteration {v['iteration']}: RR {v['val_rr']:.1%} on {v['val_pairs']}"
                     f" {VALIDATION_DATA[p.get('domain', 'indoor')]} pairs.")
    for s in p["steps"]:
        started = f", started from `{s['init_from']}`" if s.get("init_from") else ""
        lines.append(f"- Step model {s['step_model']} ({s['mode']}, {s['degradation']}, one-way {s['one_way']}):"
                     f" {s['iterations']} iterations, {s['hours']} h{started}.")
    lines += ["", "## Export parity (torch vs onnxruntime)", ""]
    for key, value in p.get("parity", {}).items():
        lines.append(f"- {key}: {value:.3g}" if isinstance(value, float) else f"- {key}: {value}")
    rewrites = []
    if "split_kpconv_distances" in p:
        r = p["split_kpconv_distances"]
        rewrites.append(f"- KPConv's kernel distances computed one coordinate at a time ({r['rewritten']} blocks): {r['check']}.")
    if "shared_initializers" in p:
        r = p["shared_initializers"]
        rewrites.append(f"- Equal constants made one ({r['removed']} removed), so that each stage's kernel distances are"
                        f" computed once, not once per KPConv block: {r['check']}.")
    if rewrites:
        rewrites = ["- bench/split_kpconv_distances.py, the same numbers bit for bit:", *("  " + line for line in rewrites)]
    if "gram_kpconv_distances" in p:
        r = p["gram_kpconv_distances"]
        rewrites.append(f"- bench/gram_kpconv_distances.py, not bit for bit: KPConv's kernel influences from one matrix"
                        f" product a stage, |o - k|^2 = |o|^2 - 2 o.k + |k|^2 ({r['rewritten']} blocks): {r['check']}.")
    if rewrites:
        lines += ["", "## Backbone rewrites (faster)", "", *rewrites]
    if "projected_structure_codes" in p:
        r = p["projected_structure_codes"]
        fit = r["fit"]
        lines += ["", "## Head rewrites (bench/project_structure_codes.py; faster, the same scores to float32 rounding)", "",
                  f"- The heads read the structure codes projected onto {r['rank']} of their {r['code_dim']} principal"
                  f" directions (`structure.code_basis` in the manifest), fitted on {fit['clouds']} clouds of"
                  f" {', '.join(fit['pair_sets'])} (validation pairs), and the runtime computes the projected codes"
                  " from tables of the projected sinusoids. What each head reads of the codes through its embedding"
                  f" weight is off by at most {max(r['read_error'].values()):.1g} relative (tolerance"
                  f" {r['tolerance']:g}); {r.get('check', 'not checked')}."]
    lines += _calibration_lines(manifest, directory)
    lines += ["", "## Measured results", ""]
    lines += [results.read_text().strip()] if results else ["See docs/RESULTS.md for the measured tables."]
    lines += ["", "## Limits", "",
              f"- Trained only on {TRAINING_DATA[p.get('domain', 'indoor')]}; transfer to real sensors is measured in docs/RESULTS.md,"
              " not assumed.",
              f"- Clouds above {manifest.limits.max_points} points are refused. Above"
              f" {manifest.limits.max_superpoints} superpoints (the transformer's pairwise embedding grows with their"
              " square) the scale is coarsened until both clouds fit, which loses detail on very large scans.",
              "- `registered` is calibrated on synthetic pairs; its precision on real scans is measured in"
              " docs/RESULTS.md, not guaranteed. The step models were trained on pairs in their native relative"
              " poses only.", ""]
    return "\n".join(lines)


__all__ = ["export_bundle", "refresh_model_card", "render_model_card", "rewrite_model_card", "MANIFEST_NAME"]
