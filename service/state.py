"""The model registry held as app state: one :class:`~closet.service.outfit.Outfit` per bundle, readiness
(warm-up, draining), request admission and chunking; it owns the meshing stage (:mod:`.mesh_stage`)."""

from __future__ import annotations

import asyncio
import logging

from ..export.bundle import Bundle, load_bundle
from .auth import KeyStore
from .batcher import DeadlineExceeded, Draining, Overloaded
from .body import read_body
from .errors import ApiError
from .mesh_stage import MeshStage
from .mesh_stage import preload as preload_mesh_libraries
from .metrics import Metrics
from .outfit import Outfit
from .runtime import BlasLimit
from .settings import Settings, resolve_bundle_dirs
from .work import ClotheJob, ClotheResult, RunInfo

log = logging.getLogger("closet.service")
#: request bodies larger than this are decoded in a worker thread, not on the event loop
OFFLOAD_BYTES = 256 * 1024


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

    def check_work(self, outfit: Outfit, job: ClotheJob) -> None:
        """Refuse (422 ``request_too_large``) a request asking for more than ``max_request_points`` of work:
        poses x points, plus ``vertex_pose_points`` per pose whose joint transforms must be recovered."""
        job.recovery_points = self.recovery_points(job)
        cap = self.settings.max_request_points
        work = job.work_points
        if cap and work > cap:
            i = job.input
            field = "num_points" if i.batch == 1 else job.input_field
            extra = f" + {job.recovery_points} per pose for the joint-transform recovery" if job.recovery_points else ""
            raise ApiError(422, f"this request asks for {i.batch} pose(s) x ({job.num_points} points{extra}) = {work} "
                                f"points of work; at most {cap} per request on this server: send fewer poses per "
                                "request or fewer points (?num_points=)", field=field, code="request_too_large")

    async def clothe_request(self, outfit: Outfit, request, limit: int, parse, make_job):
        """The request pipeline of every clothe route, written once: the deadline starts at arrival; the body
        is read within ``limit`` bytes and decoded by ``parse(raw)`` (off the event loop when large, so
        probes and other requests keep being answered); ``make_job(parsed)`` validates it into a
        :class:`ClotheJob`, which is admitted (:meth:`check_work`) and run (:meth:`clothe`).

        Returns ``(parsed, job, ClotheResult, RunInfo, deadline)``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.settings.request_timeout_s
        with outfit.batcher.arrival() as arrival:
            raw = await read_body(request, limit)
            parsed = await asyncio.to_thread(parse, raw) if len(raw) > OFFLOAD_BYTES else parse(raw)
            job = make_job(parsed)
            self.check_work(outfit, job)
            res, info = await self.clothe(outfit, job, deadline, arrival)
        return parsed, job, res, info, deadline

    def recovery_points(self, job: ClotheJob) -> int:
        i = job.input
        return self.settings.vertex_pose_points if i.kind == "vertices" and i.joint_transforms is None else 0

    async def clothe(self, outfit: Outfit, job: ClotheJob, deadline: float, arrival=None):
        """Run a validated job and return ``(ClotheResult, RunInfo)``.

        A job larger than ``max_batch_points`` (poses x points) runs as chunks of as many poses as fit (at
        least one), one after the other, each queued behind whatever is already waiting: one request never
        holds the worker for longer than one chunk while others wait, and no model call is larger than a
        chunk (so neither is the memory it takes). Later chunks of an admitted request are not refused by a
        full queue."""
        job.recovery_points = self.recovery_points(job)
        cap = self.settings.max_batch_points
        per_pose = job.num_points + job.recovery_points
        step = job.input.batch if not cap else max(1, cap // max(1, per_pose))
        info = RunInfo()
        parts: list[ClotheResult] = []
        for a in range(0, job.input.batch, step):
            part = job if step >= job.input.batch else job.chunk(a, min(job.input.batch, a + step))
            res, j = await self._submit(outfit, part, deadline, arrival if a == 0 else None, continuation=a > 0)
            parts.append(res)
            info.queue_s += j.queue_s
            info.compute_s += j.compute_s
            info.batch_size = max(info.batch_size, j.batch_size)
            info.chunks += 1
        return ClotheResult.concat(parts), info

    async def _submit(self, outfit: Outfit, job: ClotheJob, deadline: float, arrival, continuation: bool):
        try:
            return await outfit.batcher.submit(job, job.input.batch, deadline, arrival,
                                               points=job.input.batch * (job.num_points + job.recovery_points),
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
