"""The server's models and their registration slots.

Every model (one bundle each, see amr.runtime.repository) loads in a background thread at
start-up, so the health routes answer (503 on ready) while they load and warm; a bundle that
cannot load leaves the server up and that model not ready, with the reason in the log and on
the readiness routes.

Registrations of every model share one pool of `max_concurrency` threads with at most
`max_queue` more waiting: the cap is about the machine's cores, which the models share. A
request that times out stops waiting, but its computation cannot be interrupted: it keeps its
slot until it finishes, so the number computing never exceeds the cap.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from amr.io.errors import InvalidPointCloudError, PointCloudError
from amr.runtime.bundle import BundleError
from amr.runtime.repository import (
    BundleRef,
    default_model,
    discover_bundles,
    parse_model_list,
    read_bundle_ref,
)
from amr.runtime.runtime import RegistrationOptions, RegistrationResult, Runtime

from .errors import ApiError
from .metrics import ApiMetrics
from .payloads import CloudLimits
from .settings import ApiSettings

log = logging.getLogger("amr.api")

RuntimeLoader = Callable[..., Runtime]


def warm_up(runtime: Runtime) -> None:
    """Runs the backbone and every step head once, on a synthetic 1 m box surface (model units),
    so the first request does not pay onnxruntime's first-run allocations."""
    rng = np.random.default_rng(0)
    points = rng.uniform(0.0, 1.0, (3000, 3))
    face = rng.integers(0, 3, len(points))
    points[np.arange(len(points)), face] = rng.integers(0, 2, len(points))  # onto the box's faces
    cloud = runtime.encode(points, runtime.manifest.reference_voxel, "warm-up cloud")
    anchors = np.ones(len(cloud.points_c), dtype=bool)
    for step_model in range(runtime.networks.num_step_models + 1):
        mask = None if step_model == 0 else anchors
        runtime.networks.match(step_model, cloud, cloud, mask, mask)


@dataclass(frozen=True)
class DecodedPair:
    """A parsed registration request: both clouds validated, (N, 3) and (M, 3) float64 in the
    caller's units, the options, and the model the body names (None: the route's or the default);
    display_points: the response should carry the clouds for display, up to this many points each."""

    source: np.ndarray
    target: np.ndarray
    options: RegistrationOptions
    model: str | None = None
    display_points: int | None = None


class ModelState:
    """One model: its runtime once loaded; `phase` is starting, loading, warming, ready or failed."""

    def __init__(self, ref: BundleRef, settings: ApiSettings, metrics: ApiMetrics,
                 loader: RuntimeLoader = Runtime.load) -> None:
        self.ref, self.name = ref, ref.name
        self.settings, self.metrics, self.loader = settings, metrics, loader
        self.runtime: Runtime | None = None
        self.phase = "starting"
        self.error: str | None = None
        metrics.ready.labels(self.name).set(0)

    # loading

    def load(self) -> None:
        """Loads and warms the bundle; meant for a background thread. Never raises."""
        where = self.ref.directory
        try:
            self.phase = "loading"
            log.info("loading the model %s from %s", self.name, where)
            start = time.perf_counter()
            runtime = self.loader(where, threads=self.settings.threads, verify=self.settings.verify_bundle)
            if not self.settings.verify_bundle:
                log.warning("AMR_VERIFY_BUNDLE=false: the files of %s were NOT checked against their sha256; "
                            "a corrupt or edited graph would be served (/v2/models says verified: false)", where)
            if self.settings.warmup:
                self.phase = "warming"
                try:
                    warm_up(runtime)
                except PointCloudError as exc:  # the synthetic cloud does not suit this bundle's scale
                    log.warning("warm-up of %s skipped: %s", self.name, exc)
            self.runtime, self.phase = runtime, "ready"
            self.metrics.ready.labels(self.name).set(1)
            log.info("model %s %s ready in %.1f s", runtime.manifest.name, runtime.manifest.version,
                     time.perf_counter() - start)
        # The details (paths, onnxruntime's text) go to the log only: the readiness route is open
        # to anyone, so it says what kind of failure and where to look.
        except BundleError as exc:
            self.phase = "failed"
            self.error = f"the model bundle of {self.name!r} cannot be used; the server's log says why"
            log.error("the model bundle %s cannot be used: %s; the server stays up and reports it not ready",
                      where, exc)
        except Exception as exc:  # any other failure must also leave a server that says why
            self.phase = "failed"
            self.error = f"loading the model {self.name!r} failed; the server's log says why"
            log.exception("loading the model %s from %s failed: %s: %s; the server stays up and reports it not "
                          "ready", self.name, where, type(exc).__name__, exc)

    @property
    def ready(self) -> bool:
        return self.phase == "ready"

    @property
    def versions(self) -> list[str]:
        if self.runtime is not None:
            return [self.runtime.manifest.version]
        return [] if self.ref.version is None else [self.ref.version]

    def not_ready_error(self) -> ApiError:
        if self.phase == "failed":
            return ApiError(503, "model_unavailable", self.error or f"the model {self.name!r} failed to load")
        return ApiError(503, "model_not_ready", f"the model {self.name!r} is {self.phase}; retry shortly",
                        {"Retry-After": str(self.settings.retry_after_s)})

    def require_runtime(self) -> Runtime:
        if self.runtime is None:
            raise self.not_ready_error()
        return self.runtime

    @property
    def limits(self) -> CloudLimits:
        bundle_limits = self.require_runtime().manifest.limits
        cap = self.settings.max_points or bundle_limits.max_points
        return CloudLimits(min_points=bundle_limits.min_points, max_points=min(cap, bundle_limits.max_points))

    def check_counts(self, pair: DecodedPair) -> None:
        """This model's point limits, for clouds parsed under looser ones (a JSON body is read
        before the model it names is known)."""
        limits = self.limits
        for name, points in (("source", pair.source), ("target", pair.target)):
            if len(points) < limits.min_points:
                raise InvalidPointCloudError(f"{name}: {len(points)} points, at least {limits.min_points} are "
                                             f"required by the model {self.name!r}")
            if len(points) > limits.max_points:
                raise InvalidPointCloudError(f"{name}: {len(points)} points exceed the limit of "
                                             f"{limits.max_points} of the model {self.name!r}")

    def check_options(self, options: RegistrationOptions) -> None:
        """Refuses, before any work, options this bundle or this installation cannot honour."""
        self.require_runtime().check_options(options)  # OptionsError: a 422 invalid_options


def _outcome(error: BaseException) -> str:
    """The metrics' outcome label of a registration that failed: the error code the client gets."""
    if isinstance(error, TimeoutError | asyncio.CancelledError):  # asyncio.timeout cancels the awaited task
        return "timeout"
    code = getattr(error, "code", None)
    return code if isinstance(code, str) else "internal_error"


def model_refs(settings: ApiSettings) -> list[BundleRef]:
    """The bundles these settings serve: AMR_BUNDLE alone, or the repository's (all, or AMR_MODELS).

    Raises BundleError for a repository without bundles or without a chosen model; a single
    AMR_BUNDLE that cannot be read is still served (not ready), as before repositories.
    """
    if settings.bundle is not None:
        return [read_bundle_ref(settings.bundle)]
    return discover_bundles(settings.model_repository, parse_model_list(settings.models))


class ServedModels:
    """Every model of the server by name, the default one, and the registration slots they share."""

    def __init__(self, settings: ApiSettings, metrics: ApiMetrics, loader: RuntimeLoader = Runtime.load,
                 refs: list[BundleRef] | None = None) -> None:
        self.settings, self.metrics = settings, metrics
        refs = model_refs(settings) if refs is None else refs
        self.models = {ref.name: ModelState(ref, settings, metrics, loader) for ref in refs}
        self.default_name = default_model(list(self.models))
        self.executor = ThreadPoolExecutor(max_workers=settings.max_concurrency, thread_name_prefix="amr-register")
        self._pending = 0
        self._lock = threading.Lock()

    # models

    def load_all(self) -> None:
        """Loads every model, one after the other (they share the cores); for a background thread."""
        for model in self.models.values():
            model.load()

    def get(self, name: str | None) -> ModelState:
        """The model called `name` (None: the default), or a 404 model_not_found."""
        name = self.default_name if name is None else name
        model = self.models.get(name)
        if model is None:
            raise ApiError(404, "model_not_found", f"no model {name!r}; this server has "
                                                   f"{', '.join(map(repr, self.models))} (see /v2/models)")
        return model

    @property
    def ready(self) -> bool:
        return all(model.ready for model in self.models.values())

    def not_ready_error(self) -> ApiError:
        """The error of the first model not ready (a failed one before one still loading)."""
        waiting = [model for model in self.models.values() if not model.ready]
        failed = [model for model in waiting if model.phase == "failed"]
        return (failed or waiting)[0].not_ready_error()

    def parse_limits(self) -> CloudLimits:
        """The loosest point limits of the ready models, for a body read before it names its
        model; the chosen model's own are checked after (ModelState.check_counts). With no model
        ready, the default model's 503 (nothing is read)."""
        ready = [model.limits for model in self.models.values() if model.ready]
        if not ready:
            raise self.get(None).not_ready_error()
        return CloudLimits(min_points=min(limits.min_points for limits in ready),
                           max_points=max(limits.max_points for limits in ready))

    # registration slots

    def overloaded_error(self) -> ApiError | None:
        """The 503 a registration gets now, or None while a slot or a queue place is free. The
        middleware asks this before reading a body, so a full server does not read and parse
        what it will refuse (a client ignoring Retry-After then costs a header, not a body)."""
        with self._lock:
            if self._pending < self.settings.max_concurrency + self.settings.max_queue:
                return None
            pending = self._pending
        self.metrics.rejected.inc()
        return self._overloaded(pending)

    def _overloaded(self, pending: int) -> ApiError:
        return ApiError(503, "overloaded", f"{pending} registrations are running or queued, the most this server "
                                           "takes; retry after the Retry-After seconds",
                        {"Retry-After": str(self.settings.retry_after_s)})

    def _admit(self) -> None:
        with self._lock:
            if self._pending >= self.settings.max_concurrency + self.settings.max_queue:
                self.metrics.rejected.inc()
                raise self._overloaded(self._pending)
            self._pending += 1
            self.metrics.pending.set(self._pending)

    def _release(self, _: Any = None) -> None:
        with self._lock:
            self._pending -= 1
            self.metrics.pending.set(self._pending)

    def _run(self, runtime: Runtime, pair: DecodedPair, queued_at: float) -> tuple[RegistrationResult, float]:
        queue_s = time.perf_counter() - queued_at
        self.metrics.running.inc()
        try:
            return runtime.register(pair.source, pair.target, pair.options), queue_s
        finally:
            self.metrics.running.dec()

    async def register(self, decode: Callable[[], DecodedPair], model_name: str | None = None
                       ) -> tuple[RegistrationResult, ModelState, DecodedPair, dict]:
        """Decodes (in a thread, off the event loop: parsing a large body must not stall the
        health routes) and registers on the model, within the request timeout and an admitted slot.

        decode: parses the request, returning the validated clouds, the options (checked here
        against the model before any work) and the model the body names, if it names one.
        model_name: the model the route or the form names (checked before decoding); a JSON body
        names its own (pair.model), as no route does both. Returns the result, the model, the decoded pair and the timings of the
        stages before the runtime's (decode_s, queue_s).
        """
        if model_name is not None:
            self.get(model_name).require_runtime()  # unknown or not ready: refused before parsing
        self._admit()
        future: Future | None = None
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(self.settings.request_timeout_s):
                start = time.perf_counter()
                pair = await loop.run_in_executor(None, decode)
                decode_s = time.perf_counter() - start
                model = self.get(pair.model or model_name)
                try:
                    runtime = model.require_runtime()
                    model.check_counts(pair)
                    model.check_options(pair.options)
                    future = self.executor.submit(self._run, runtime, pair, time.perf_counter())
                    future.add_done_callback(self._release)
                    result, queue_s = await asyncio.wrap_future(future)
                except BaseException as exc:
                    self.metrics.registrations.labels(model.name, _outcome(exc)).inc()
                    raise
                self.metrics.registrations.labels(model.name, "ok").inc()
        except TimeoutError:
            raise ApiError(504, "timeout", f"the registration did not finish within "
                                           f"{self.settings.request_timeout_s:g} s (AMR_REQUEST_TIMEOUT_S)") from None
        finally:
            if future is None:
                self._release()
            elif not future.done():
                future.cancel()  # drops it if still queued; if computing, it frees its slot when done
        return result, model, pair, {"decode_s": decode_s, "queue_s": queue_s}

    def shutdown(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
