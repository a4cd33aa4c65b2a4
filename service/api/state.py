"""The server's model and its registration slots.

The bundle loads in a background thread at start-up, so the health routes answer (503 on
ready) while it loads and warms; a bundle that cannot load leaves the server up and not ready,
with the reason in the log and on /v2/health/ready.

Registrations run on a pool of `max_concurrency` threads with at most `max_queue` more waiting.
A request that times out stops waiting, but its computation cannot be interrupted: it keeps
its slot until it finishes, so the number computing never exceeds the cap.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from amr.io.errors import PointCloudError
from amr.runtime.bundle import BundleError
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


class ModelState:
    """Holds the runtime once loaded; `phase` is starting, loading, warming, ready or failed."""

    def __init__(self, settings: ApiSettings, metrics: ApiMetrics, loader: RuntimeLoader = Runtime.load) -> None:
        self.settings, self.metrics, self.loader = settings, metrics, loader
        self.runtime: Runtime | None = None
        self.phase = "starting"
        self.error: str | None = None
        self.executor = ThreadPoolExecutor(max_workers=settings.max_concurrency, thread_name_prefix="amr-register")
        self._pending = 0
        self._lock = threading.Lock()

    # loading

    def load(self) -> None:
        """Loads and warms the bundle; meant for a background thread. Never raises."""
        where = self.settings.bundle or "models/indoor (the default bundle)"
        try:
            self.phase = "loading"
            log.info("loading the model bundle %s", where)
            start = time.perf_counter()
            runtime = self.loader(self.settings.bundle, threads=self.settings.threads,
                                  verify=self.settings.verify_bundle)
            if not self.settings.verify_bundle:
                log.warning("AMR_VERIFY_BUNDLE=false: the bundle's files were NOT checked against their sha256; "
                            "a corrupt or edited graph would be served (/v2/models says verified: false)")
            if self.settings.warmup:
                self.phase = "warming"
                try:
                    warm_up(runtime)
                except PointCloudError as exc:  # the synthetic cloud does not suit this bundle's scale
                    log.warning("warm-up skipped: %s", exc)
            self.runtime, self.phase = runtime, "ready"
            self.metrics.ready.set(1)
            log.info("model %s %s ready in %.1f s", runtime.manifest.name, runtime.manifest.version,
                     time.perf_counter() - start)
        # The details (paths, onnxruntime's text) go to the log only: the readiness route is open
        # to anyone, so it says what kind of failure and where to look.
        except BundleError as exc:
            self.phase, self.error = "failed", "the model bundle cannot be used; the server's log says why"
            log.error("the model bundle cannot be used: %s; the server stays up and reports not ready", exc)
        except Exception as exc:  # any other failure must also leave a server that says why
            self.phase, self.error = "failed", "loading the model failed; the server's log says why"
            log.exception("loading the model failed: %s: %s; the server stays up and reports not ready",
                          type(exc).__name__, exc)

    @property
    def ready(self) -> bool:
        return self.phase == "ready"

    def not_ready_error(self) -> ApiError:
        if self.phase == "failed":
            return ApiError(503, "model_unavailable", self.error or "the model failed to load")
        return ApiError(503, "model_not_ready", f"the model is {self.phase}; retry shortly",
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

    def check_options(self, options: RegistrationOptions) -> None:
        """Refuses, before any work, options this bundle or this installation cannot honour."""
        self.require_runtime().check_options(options)  # OptionsError: a 422 invalid_options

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
        return ApiError(503, "overloaded", f"{pending} registrations are running or queued, the most this server "
                                           "takes; retry after the Retry-After seconds",
                        {"Retry-After": str(self.settings.retry_after_s)})

    def _admit(self) -> None:
        with self._lock:
            if self._pending >= self.settings.max_concurrency + self.settings.max_queue:
                self.metrics.rejected.inc()
                raise ApiError(503, "overloaded",
                               f"{self._pending} registrations are running or queued, the most this server "
                               "takes; retry after the Retry-After seconds",
                               {"Retry-After": str(self.settings.retry_after_s)})
            self._pending += 1
            self.metrics.pending.set(self._pending)

    def _release(self, _: Any = None) -> None:
        with self._lock:
            self._pending -= 1
            self.metrics.pending.set(self._pending)

    def _run(self, runtime: Runtime, src: np.ndarray, tgt: np.ndarray, options: RegistrationOptions,
             queued_at: float) -> tuple[RegistrationResult, float]:
        queue_s = time.perf_counter() - queued_at
        self.metrics.running.inc()
        try:
            return runtime.register(src, tgt, options), queue_s
        finally:
            self.metrics.running.dec()

    async def register(self, decode: Callable[[], tuple[np.ndarray, np.ndarray, RegistrationOptions]]
                       ) -> tuple[RegistrationResult, np.ndarray, np.ndarray, dict]:
        """Decodes (in a thread, off the event loop: parsing a large body must not stall the
        health routes) and registers, within the request timeout and an admitted slot.

        decode: parses the request, returning the validated source (N, 3), target (M, 3) and
        the options (checked here against the bundle before any work). Returns the result, both
        clouds and the timings of the stages before the runtime's (decode_s, queue_s).
        """
        runtime = self.require_runtime()
        self._admit()
        future: Future | None = None
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(self.settings.request_timeout_s):
                start = time.perf_counter()
                src, tgt, options = await loop.run_in_executor(None, decode)
                decode_s = time.perf_counter() - start
                self.check_options(options)
                future = self.executor.submit(self._run, runtime, src, tgt, options, time.perf_counter())
                future.add_done_callback(self._release)
                result, queue_s = await asyncio.wrap_future(future)
        except TimeoutError:
            raise ApiError(504, "timeout", f"the registration did not finish within "
                                           f"{self.settings.request_timeout_s:g} s (AMR_REQUEST_TIMEOUT_S)") from None
        finally:
            if future is None:
                self._release()
            elif not future.done():
                future.cancel()  # drops it if still queued; if computing, it frees its slot when done
        return result, src, tgt, {"decode_s": decode_s, "queue_s": queue_s}

    def shutdown(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
