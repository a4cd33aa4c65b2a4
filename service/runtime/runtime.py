"""The runtime the CLI, the batch command and the HTTP API share: a verified bundle, its ONNX
sessions and the K-step chain, from raw points to a result a caller can act on.

validate -> scale to model units -> voxelise -> pyramid -> backbone (once per cloud; an
`EncodedCloud` can be kept and reused) -> prior -> steps with anchors -> LGR -> optional
classical refinement -> result.
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amr.errors import OptionsError, RegistrationError
from amr.geometry import matrix_to_quaternion
from amr.geometry.frames import REFERENCE_VOXEL, transform_to_model_units
from amr.geometry.levelling import estimate_up
from amr.geometry.subsampling import grid_subsample
from amr.io.errors import InvalidPointCloudError
from amr.io.validate import validate_points
from amr.options import REFINE_METHODS, RegistrationOptions, missing_refine_library

from .allocator import keep_freed_memory
from .bundle import DEFAULT_BUNDLE, BundleError, Manifest, load_manifest
from .chain import ChainResult, EncodedCloud, encode_cloud, transform_change
from .hypotheses import HypothesisSearch, search_hypotheses
from .onnx_networks import OnnxStepNetworks
from .scale import ScaleChoice, choose_voxel
from .verification import (
    Calibration,
    CalibrationError,
    encoded_free_space,
    prepare_cloud_checks,
    search_evidence,
    structure_checks,
)

# A model that levels clouds (`Manifest.level_clouds`) turns a scan upright when its estimated up
# direction is further than this from +z; the outdoor networks were trained with tilts up to 10.
LEVEL_TOLERANCE_DEG = 5.0
OVERFLOW_RETRIES = 3
OVERFLOW_COARSENING = 1.15


class TooManySuperpointsError(InvalidPointCloudError):
    """A cloud has more superpoints at the chosen scale than the bundle admits."""


@dataclass(frozen=True)
class RegistrationResult:
    """transform: (4, 4) source into target in the caller's units; chain: every step of the chosen
    hypothesis; quality: figures to threshold on; registered / confidence: the calibrated verdict
    (None when the bundle has no calibration); search: the hypotheses tried; scale: the voxel
    used and why; levelling: each cloud's estimated tilt and whether it was turned upright
    (None unless the model levels clouds, `Manifest.level_clouds`); timings in s."""

    transform: np.ndarray
    chain: ChainResult
    quality: dict[str, float | None]
    timings: dict[str, float]
    model: dict[str, str]
    refinement: dict[str, Any] = field(default_factory=dict)
    registered: bool | None = None
    confidence: float | None = None
    search: HypothesisSearch | None = None
    scale: ScaleChoice | None = None
    levelling: dict[str, Any] | None = None

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) rotation of `transform`."""
        return self.transform[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) translation of `transform`, in the caller's units."""
        return self.transform[:3, 3]

    @property
    def steps(self) -> tuple:
        """Every X_k of the chosen hypothesis (`StepResult`: transform, inlier ratio, anchors, time)."""
        return self.chain.steps

    def to_dict(self) -> dict:
        rotation = self.transform[:3, :3]
        return {
            "transform": self.transform.tolist(),
            "rotation": rotation.tolist(),
            "quaternion_xyzw": matrix_to_quaternion(rotation).tolist(),
            "translation": self.transform[:3, 3].tolist(),
            "registered": self.registered,
            "confidence": self.confidence,
            "steps": [step.to_dict() for step in self.chain.steps],
            "stopped_early": self.chain.stopped_early,
            "quality": self.quality,
            "hypotheses": None if self.search is None else self.search.summary(),
            "scale": None if self.scale is None else self.scale.to_dict(),
            "levelling": self.levelling,
            "timings": self.timings,
            "model": self.model,
            "refinement": self.refinement,
        }


class Runtime:
    """A loaded bundle. `threads`: onnxruntime intra-op threads per session."""

    def __init__(self, directory: Path, manifest: Manifest, networks: OnnxStepNetworks,
                 calibration: Calibration | None = None) -> None:
        self.directory, self.manifest, self.networks = Path(directory), manifest, networks
        self.calibration = calibration

    @classmethod
    def load(cls, directory: Path | str | None = None, threads: int = 1, verify: bool = True,
             tune_allocator: bool = True) -> Runtime:
        """tune_allocator: keep freed memory in the process for the next pass (process-wide glibc
        malloc thresholds, see amr.runtime.allocator): about 0.95x the time of a registration
        (docs/RESULTS.md, "Issue 22: speed, session 15")."""
        if tune_allocator:
            keep_freed_memory()
        directory = Path(directory) if directory is not None else DEFAULT_BUNDLE
        manifest = load_manifest(directory, verify=verify)
        networks = OnnxStepNetworks(directory, manifest, threads)
        return cls(directory, manifest, networks, load_calibration(directory, manifest))

    def default_hypotheses(self) -> int:
        return 1 if self.calibration is None else int(self.calibration.search.get("hypotheses", 1))

    def choose_scale(self, src_points: np.ndarray, tgt_points: np.ndarray,
                     options: RegistrationOptions) -> ScaleChoice:
        """The voxel the pair is registered at (see amr.runtime.scale), both clouds (N, 3)
        validated and in the caller's units."""
        return choose_voxel(src_points, tgt_points, self.manifest.preprocess, self.manifest.limits.max_superpoints,
                            None if self.calibration is None else self.calibration.scale_range,
                            options.voxel_size, options.unit_scale, reference_voxel=self.manifest.reference_voxel)

    @property
    def model_info(self) -> dict[str, str]:
        return {"name": self.manifest.name, "version": self.manifest.version}

    def check_cloud(self, points: np.ndarray, name: str) -> np.ndarray:
        limits = self.manifest.limits
        return validate_points(points, name, min_points=limits.min_points, max_points=limits.max_points)

    def check_options(self, options: RegistrationOptions) -> tuple[int, ...]:
        """What RegistrationOptions cannot check alone, against this bundle and this install:
        the step schedule (returned) and the refinement's library. Raises OptionsError."""
        steps = self.manifest.default_steps if options.steps is None else int(options.steps)
        schedule = self.manifest.schedule(steps)
        missing = missing_refine_library(options.refine)
        if missing is not None:
            raise OptionsError(missing)
        return schedule

    def encode(self, points: np.ndarray, voxel_size: float, name: str = "cloud",
               validated: bool = False) -> EncodedCloud:
        """Validates (unless already done) and encodes one cloud (N, 3, data units); the result
        can be reused in any pair."""
        if not validated:
            points = self.check_cloud(points, name)
        rotation = tilt = None
        if self.manifest.level_clouds:
            up = estimate_up(grid_subsample(points, voxel_size))
            if up is not None:
                tilt = up.tilt_deg
                # a scan already upright within what the networks were trained on is read as it is
                rotation = up.levelling_rotation() if tilt > LEVEL_TOLERANCE_DEG else None
        cloud = encode_cloud(self.networks, points, self.manifest.preprocess, voxel_size, rotation)
        cloud = dataclasses.replace(cloud, tilt_deg=tilt)
        limit = self.manifest.limits.max_superpoints
        if len(cloud.points_c) > limit:
            raise TooManySuperpointsError(
                f"{name}: {len(cloud.points_c)} superpoints at this scale, above the bundle's limit of {limit}; "
                "the cloud is too large in model units: check voxel_size / unit_scale, or crop it"
            )
        if len(cloud.points_c) < 2:
            raise InvalidPointCloudError(f"{name}: fewer than 2 superpoints at this scale; check voxel_size")
        # what every registration reads of this cloud alone, the heads' structure codes and what
        # verifying its first chain needs, is made here: in this cloud's thread when two clouds
        # are encoded at once
        self.networks.structure_codes(cloud)
        prepare_cloud_checks(cloud, self.calibration is not None and self.calibration.uses_free_space)
        return cloud

    def register_encoded(self, src: EncodedCloud, tgt: EncodedCloud, options: RegistrationOptions,
                         src_points: np.ndarray | None = None, tgt_points: np.ndarray | None = None,
                         timings: dict[str, float] | None = None, scale: ScaleChoice | None = None,
                         exhaustive: bool = False, alternatives: int | None = None) -> RegistrationResult:
        """Runs the hypothesis search and its chains on two encoded clouds (refinement needs the
        raw points too). exhaustive: refine every hypothesis (measuring the oracle; slow);
        alternatives: base-LGR runners-up screened per frame (None: the calibration's search)."""
        manifest = self.manifest
        schedule = self.check_options(options)
        prior: str | np.ndarray = "base"
        if options.init is not None:
            prior = options.init_matrix  # validated rigid by RegistrationOptions
        hypotheses = self.default_hypotheses() if options.hypotheses is None else int(options.hypotheses)
        search_settings = {} if self.calibration is None else self.calibration.search
        refine_top = int(search_settings.get("refine_top", 2))
        if alternatives is None:
            alternatives = int(search_settings.get("alternatives", 0))
        start = time.perf_counter()
        try:
            search = search_hypotheses(self.networks, manifest.chain, src, tgt, schedule, prior, hypotheses,
                                       refine_top, self.calibration, manifest.preprocess.fine_stage, exhaustive,
                                       alternatives)
        except np.linalg.LinAlgError as exc:  # an SVD or solve that the clouds' geometry defeats
            raise RegistrationError(f"these clouds cannot be registered ({exc}); check their units "
                                    "(voxel_size or unit_scale) and extent") from exc
        chain = search.best.chain
        if not np.all(np.isfinite(chain.transform)):
            raise RegistrationError("the registration gave a non-finite transform; check the clouds' units "
                                    "(voxel_size or unit_scale)")
        timings = {**(timings or {}), "chain_s": time.perf_counter() - start,
                   **{f"hypotheses_{k}": v for k, v in search.timings.items()}}
        transform, refinement = chain.transform, {}
        if options.refine is not None:
            if options.refine not in REFINE_METHODS:
                raise OptionsError(f"refine must be one of {REFINE_METHODS}, got {options.refine!r}")
            if src_points is None or tgt_points is None:
                raise OptionsError("refinement needs the raw points")
            start = time.perf_counter()
            voxel = scale.voxel_size if scale is not None else REFERENCE_VOXEL / src.frame.scale
            transform, refinement = refine_transform(src_points, tgt_points, transform, options.refine, voxel)
            timings["refine_s"] = time.perf_counter() - start
        confidence = registered = None
        features = dict(search.best.features or {})
        if self.calibration is not None and search.best.features is not None:
            if self.calibration.uses_free_space and "free_space_src" not in features:
                # the search computes them when its verdict reads them; else the result alone is checked
                features.update(encoded_free_space(src, tgt, transform_to_model_units(
                    chain.transform, src.frame, tgt.frame)) or {})
            if self.calibration.uses_search_evidence and self._default_search(options, hypotheses, alternatives, exhaustive):
                # the flags that read it were fitted on this search's results alone
                features.update(search_evidence(search.summary(), src.frame.centre,
                                                REFERENCE_VOXEL / src.frame.scale))
            if self.calibration.uses_structure:
                features.update(structure_checks(src, tgt, transform_to_model_units(chain.transform, src.frame, tgt.frame),
                                                 manifest.chain.anchor_radius))
            confidence, registered = self.calibration.registered(features)
        quality = {"inlier_ratio": chain.inlier_ratio, "estimated_overlap": chain.estimated_overlap,
                   "num_inliers": chain.steps[-1].num_inliers, **features}
        levelling = None
        if manifest.level_clouds:
            levelling = {"source_tilt_deg": src.tilt_deg, "target_tilt_deg": tgt.tilt_deg,
                         "source_levelled": src.frame.rotation is not None,
                         "target_levelled": tgt.frame.rotation is not None}
        return RegistrationResult(transform, chain, quality, timings, self.model_info, refinement, registered,
                                  confidence, search, scale, levelling)

    def _default_search(self, options: RegistrationOptions, hypotheses: int, alternatives: int,
                        exhaustive: bool) -> bool:
        """Whether a search ran as the calibration measured it, from the base's prior (what its
        search-evidence flags were fitted on)."""
        settings = self.calibration.search if self.calibration is not None else {}
        return (not exhaustive and options.init is None and hypotheses == settings.get("hypotheses")
                and alternatives == settings.get("alternatives", 0))

    def encode_pair(self, src_points: np.ndarray, tgt_points: np.ndarray, options: RegistrationOptions
                    ) -> tuple[EncodedCloud, EncodedCloud, ScaleChoice]:
        """Both validated clouds encoded at the scale `register` chooses for them (coarsened when a
        full cloud has more superpoints than the sample the choice counted)."""
        scale = self.choose_scale(src_points, tgt_points, options)
        for attempt in range(OVERFLOW_RETRIES + 1):
            try:
                src, tgt = self._encode_both(src_points, tgt_points, scale.voxel_size)
                break
            except TooManySuperpointsError:
                # the scale was chosen on a sample of the points; the full cloud has a few more
                if attempt == OVERFLOW_RETRIES:
                    raise
                scale = ScaleChoice(scale.voxel_size * OVERFLOW_COARSENING, "coarsened", scale.superpoints)
        # report what the network saw (the choice counted on a sample of at most 100k points)
        return src, tgt, dataclasses.replace(scale, superpoints=(len(src.points_c), len(tgt.points_c)))

    def _encode_both(self, src_points: np.ndarray, tgt_points: np.ndarray, voxel_size: float
                     ) -> tuple[EncodedCloud, EncodedCloud]:
        """Both clouds encoded; with more than one thread, at once (the voxel grid, neighbour
        searches, backbone, structure codes and verification inputs release the GIL; each stage
        takes 0.7-0.9x of one after the other on this 2-core machine, docs/RESULTS.md, "Issue 22
        ... session 17")."""
        if int(getattr(self.networks, "threads", 1)) < 2:
            return (self.encode(src_points, voxel_size, "source", validated=True),
                    self.encode(tgt_points, voxel_size, "target", validated=True))
        with ThreadPoolExecutor(2) as pool:
            src = pool.submit(self.encode, src_points, voxel_size, "source", validated=True)
            tgt = pool.submit(self.encode, tgt_points, voxel_size, "target", validated=True)
            return src.result(), tgt.result()

    def register(self, src_points: np.ndarray, tgt_points: np.ndarray,
                 options: RegistrationOptions | None = None, exhaustive: bool = False,
                 alternatives: int | None = None) -> RegistrationResult:
        """Registers source (N, 3) onto target (M, 3), both in the caller's units (exhaustive,
        alternatives: see `register_encoded`; for measurements)."""
        start = time.perf_counter()
        options = options or RegistrationOptions()
        self.check_options(options)  # before any work: a refused option costs nothing
        src_points = self.check_cloud(src_points, "source")
        tgt_points = self.check_cloud(tgt_points, "target")
        src, tgt, scale = self.encode_pair(src_points, tgt_points, options)
        timings = {"encode_s": time.perf_counter() - start}
        result = self.register_encoded(src, tgt, options, src_points, tgt_points, timings, scale, exhaustive,
                                       alternatives)
        result.timings["total_s"] = time.perf_counter() - start
        return result


def load_calibration(directory: Path, manifest: Manifest) -> Calibration | None:
    """The bundle's calibration (verified with the other files by load_manifest), or None."""
    if manifest.calibration is None:
        return None
    try:
        calibration = Calibration.load(Path(directory) / manifest.calibration)
    except (OSError, CalibrationError) as exc:
        raise BundleError(f"the bundle's calibration cannot be used: {exc}") from exc
    unlisted = sorted(set(calibration.files) - set(manifest.files))
    if unlisted:  # what load_manifest did not checksum must not be read
        raise BundleError(f"the calibration reads {unlisted}, for which the manifest lists no sha256")
    return calibration


def refine_transform(src_points: np.ndarray, tgt_points: np.ndarray, init: np.ndarray, method: str,
                     voxel_size: float) -> tuple[np.ndarray, dict]:
    """Classical local refinement from init (4, 4) at the data's voxel: ICP or VGICP."""
    from amr.baselines import ClassicalConfig
    from amr.baselines.classical import gicp_refine, icp_refine

    config = ClassicalConfig(voxel_size=voxel_size)
    refine = icp_refine if method == "icp" else gicp_refine
    transform, info = refine(src_points, tgt_points, init, config)
    moved_rotation, moved_translation = transform_change(transform, init)
    return transform, {"method": method, **info, "moved_rotation_deg": moved_rotation,
                       "moved_translation": moved_translation}
