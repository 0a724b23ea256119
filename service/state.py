"""The model registry held as app state: one :class:`~closet.service.outfit.Outfit` per bundle, readiness
(warm-up, draining), request admission (:meth:`ServiceState.admit`) and the run of a request in chunks
(:meth:`ServiceState.clothe`); it owns the meshing stage (:mod:`.mesh_stage`).

Every clothe route (v1, v2, the stream) takes the same path: the route validates the request into a
:class:`~closet.service.validation.ClotheInput`, :meth:`ServiceState.admit` makes it a
:class:`~closet.service.work.ClotheRequest` within the work bound, and one ``await state.clothe(...)``
returns its :class:`~closet.service.work.ClotheResult`, which the route encodes."""

from __future__ import annotations

import asyncio
import logging

from ..export.bundle import Bundle, load_bundle
from .auth import KeyStore
from .batcher import Arrival, BatchItem, DeadlineExceeded, Draining, Overloaded
from .errors import ApiError
from .mesh_stage import MeshStage
from .mesh_stage import preload as preload_mesh_libraries
from .metrics import Metrics
from .outfit import Outfit
from .runtime import BlasLimit
from .settings import Settings, resolve_bundle_dirs
from .validation import ClotheInput
from .work import ClotheRequest, ClotheResult, RunTimings

log = logging.getLogger("closet.service")


class ServiceState:
    """Everything a request needs, built once by ``create_app`` and reached through ``Depends``."""

    def __init__(self, settings: Settings, bundles: list[Bundle] | None = None):
        self.settings = settings
        self.metrics = Metrics(settings.max_batch)
        self.keys = KeyStore(settings.api_keys)
        if bundles is None:
            bundles = [load_bundle(p, threads=settings.onnx_threads, spinning=settings.onnx_spinning) for p in resolve_bundle_dirs(settings.bundles)]
        self.outfits: dict[str, Outfit] = {}
        for b in bundles:
            if b.name in self.outfits:
                raise ValueError(f"two bundles serve the outfit name {b.name!r} ({self.outfits[b.name].bundle.path}, "
                                 f"{b.path})")
            self.outfits[b.name] = Outfit(b, settings, self.metrics)
        if not self.outfits:
            raise ValueError("no bundles to serve")
        self.blas = BlasLimit(settings.blas_threads)
        self.started = False
        self.draining = False
        self.warm_error: str | None = None
        self._warm_task: asyncio.Task | None = None
        self.mesh_stage = MeshStage(settings.mesh_queue_size, settings.request_timeout_s)
        self.metrics.ready.set_function(lambda: 1.0 if self.ready else 0.0)
        self.jobs = None  # the animation jobs' store and runner (closet.service.jobs)
        if settings.jobs_enabled:
            from .jobs import JobRunner

            self.jobs = JobRunner(settings, self.outfits, metrics=self.metrics)

    # ---- readiness -----------------------------------------------------------------------------
    @property
    def warm(self) -> bool:
        return all(o.warm for o in self.outfits.values())

    @property
    def ready(self) -> bool:
        return self.started and self.warm and not self.draining and self.warm_error is None

    def not_ready_reason(self) -> str | None:
        if self.draining:
            return "draining"
        if self.warm_error:
            return f"warm-up failed: {self.warm_error}"
        if not self.started or not self.warm:
            return "warming up"
        return None

    def begin_drain(self) -> None:
        """Readiness false from now on (called from the SIGTERM handler, before the server stops)."""
        if not self.draining:
            log.info("draining: readiness is now false")
        self.draining = True

    # ---- lifecycle -----------------------------------------------------------------------------
    async def startup(self) -> None:
        self.blas.apply()
        for o in self.outfits.values():
            await o.batcher.start()
        if self.jobs is not None:
            await self.jobs.start()
        self.mesh_stage.start()
        self.started = True
        if self.settings.warmup:
            self._warm_task = asyncio.create_task(self._warm_up())
        else:
            for o in self.outfits.values():
                o.warm = True

    async def _warm_up(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, preload_mesh_libraries)
        for o in self.outfits.values():
            try:
                await loop.run_in_executor(None, o.warm_up)
            except Exception as exc:
                log.exception("warm-up of outfit %s failed", o.name)
                self.warm_error = f"{o.name}: {exc}"[:300]
                return

    def abort_waiting(self) -> None:
        """The graceful-shutdown timeout is nearly over: every request still waiting for a result gets the JSON
        503 now, instead of being cancelled by the server (see ``server.ClosetServer.shutdown``)."""
        n = sum(o.batcher.abort() for o in self.outfits.values())
        if n:
            log.warning("shutdown timeout: answered %d waiting request(s) with 503", n)

    async def shutdown(self) -> None:
        self.begin_drain()
        if self.jobs is not None:
            await self.jobs.stop()
        timeout = self.settings.shutdown_timeout_s
        await asyncio.gather(*(o.batcher.close(timeout) for o in self.outfits.values()))
        if self._warm_task is not None and not self._warm_task.done():
            self._warm_task.cancel()
        self.mesh_stage.shutdown()
        self.blas.restore()
        self.started = False

    # ---- requests ------------------------------------------------------------------------------
    def outfit(self, name: str) -> Outfit:
        o = self.outfits.get(name)
        if o is None:
            raise ApiError(404, f"no outfit {name[:100]!r}; served: {sorted(self.outfits)}", field="name")
        return o

    def deadline(self) -> float:
        """The event-loop time by which a request arriving now must be answered (``request_timeout_s``)."""
        return asyncio.get_running_loop().time() + self.settings.request_timeout_s

    def admit(self, inp: ClotheInput, num_points: int) -> ClotheRequest:
        """The validated input as a request of ``num_points`` points per pose, refused (422
        ``request_too_large``) when it asks for more than ``max_request_points`` of work: poses x points,
        plus ``vertex_pose_points`` per pose whose joint transforms must be recovered."""
        recovery = self.settings.vertex_pose_points if inp.kind == "vertices" and inp.joint_transforms is None else 0
        req = ClotheRequest(inp, num_points, recovery)
        cap = self.settings.max_request_points
        if cap and req.work_points > cap:
            field = "num_points" if inp.batch == 1 else inp.field
            extra = f" + {recovery} per pose for the joint-transform recovery" if recovery else ""
            raise ApiError(422, f"this request asks for {inp.batch} pose(s) x ({num_points} points{extra}) = "
                                f"{req.work_points} points of work; at most {cap} per request on this server: send "
                                "fewer poses per request or fewer points (?num_points=)", field=field,
                           code="request_too_large")
        return req

    async def clothe(self, outfit: Outfit, req: ClotheRequest, deadline: float,
                     arrival: Arrival | None = None) -> ClotheResult:
        """Clothe an admitted request before the loop time ``deadline``: its result, with the run's timings.
        ``arrival`` (from ``outfit.batcher.arrival()``, opened when the request began to arrive) is closed
        when the request is queued.

        A request larger than ``max_batch_points`` (poses x points) runs as chunks of as many poses as fit
        (at least one), one after the other, each queued behind whatever is already waiting: one request
        never holds the worker for longer than one chunk while others wait, and no model call is larger than
        a chunk (so neither is the memory it takes). Later chunks of an admitted request are not refused by
        a full queue."""
        cap = self.settings.max_batch_points
        B = req.batch
        step = B if not cap else max(1, cap // max(1, req.num_points + req.recovery_points))
        timings = RunTimings()
        parts: list[ClotheResult] = []
        for a in range(0, B, step):
            part = req if step >= B else req.chunk(a, min(B, a + step))
            item = await self._submit(outfit, part, deadline, arrival if a == 0 else None, continuation=a > 0)
            parts.append(item.result)
            timings.queue_s += item.queue_s
            timings.compute_s += item.compute_s
            timings.batch_size = max(timings.batch_size, item.batch_size)
            timings.chunks += 1
        res = ClotheResult.concat(parts)
        res.timings = timings
        return res

    async def _submit(self, outfit: Outfit, req: ClotheRequest, deadline: float, arrival: Arrival | None,
                      continuation: bool) -> BatchItem:
        """One chunk through the outfit's batcher, finished (its ``result`` and timings); the batcher's
        refusals as the service's errors (429, 503, 504)."""
        try:
            return await outfit.batcher.submit(req, req.batch, deadline, arrival, points=req.work_points,
                                               continuation=continuation)
        except Overloaded as exc:
            self.metrics.rejected.labels(outfit.name, "queue_full").inc()
            raise ApiError(429, f"server busy: {outfit.batcher.qsize} requests queued; retry after "
                                f"{exc.retry_after} s", headers={"Retry-After": str(exc.retry_after)}) from None
        except Draining as exc:
            self.metrics.rejected.labels(outfit.name, "draining").inc()
            why = "the request did not finish within the shutdown timeout" if exc.timed_out else "not accepting new work"
            raise ApiError(503, f"shutting down: {why}; retry on another instance",
                           headers={"Retry-After": "1"}) from None
        except DeadlineExceeded:
            self.metrics.rejected.labels(outfit.name, "deadline").inc()
            raise ApiError(504, f"no result within the {self.settings.request_timeout_s:g} s deadline") from None
