"""The model registry held as app state: one :class:`Outfit` per bundle (its batcher and batch function),
readiness (warm-up, draining) and the meshing stage."""

from __future__ import annotations

import asyncio
import logging
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..export.bundle import Bundle, load_bundle
from ..model.body.pose import POSE_FIELDS, SMPLXPose, concat_poses
from ..model.ops.frames import FitResidual
from . import meshing
from .auth import KeyStore
from .batcher import DeadlineExceeded, Draining, MicroBatcher, Overloaded
from .errors import ApiError
from .metrics import Metrics
from .settings import Settings, resolve_bundle_dirs
from .validation import ClotheInput, Limits

log = logging.getLogger("closet.service")

@dataclass
class ClotheJob:
    """One request's work for the batch function. ``field`` names the request's input in error messages:
    for vertex inputs the vertex field (``vertices``, ``body``, ``inputs.body_vertices``; default
    ``vertices``), for pose inputs the prefix of the pose fields (``pose``, ``poses`` for a list, where
    fields are named ``poses.<k>.<name>``, or ``inputs``; default ``poses`` for batched inputs, else ``pose``).
    ``transforms_field`` names given joint transforms."""

    input: ClotheInput
    num_points: int
    field: str | None = None
    transforms_field: str = "joint_transforms"
    #: a chunk of a larger request (see ``ServiceState.clothe``): its first pose's index in the request, and
    #: the request's pose count, so that messages name the request's poses
    offset: int = 0
    total: int | None = None
    recovery_points: int = 0  # work of one joint-transform recovery, in points (set by ServiceState)

    @property
    def input_field(self) -> str:
        if self.field is not None:
            return self.field
        if self.input.kind == "vertices":
            return "vertices"
        return "poses" if self.input.batched else "pose"

    def pose_field(self, k: int, name: str) -> str:
        prefix = self.input_field
        return f"poses.{k + self.offset}.{name}" if prefix == "poses" else f"{prefix}.{name}"

    def where(self, k: int) -> str:
        """``"pose k of B: "`` for a request of several poses, else nothing."""
        total = self.input.batch if self.total is None else self.total
        return f"pose {k + self.offset} of {total}: " if total > 1 else ""

    @property
    def work_points(self) -> int:
        """The work this job asks for, in output points: poses x points, plus ``vertex_pose_points`` per pose
        of a vertex input without transforms (its joint-transform recovery)."""
        return self.input.batch * (self.num_points + self.recovery_points)

    def chunk(self, a: int, b: int) -> ClotheJob:
        """Poses ``a:b`` of this job as a job of their own (same point count and field names)."""
        i = self.input
        part = ClotheInput(i.kind, b - a, i.batched,
                           vertices=None if i.vertices is None else i.vertices[a:b],
                           joint_transforms=None if i.joint_transforms is None else i.joint_transforms[a:b],
                           pose=None if i.pose is None else i.pose[a:b])
        job = ClotheJob(part, self.num_points, self.field, self.transforms_field, self.offset + a,
                        self.input.batch if self.total is None else self.total)
        job.recovery_points = self.recovery_points
        return job


@dataclass
class ClotheResult:
    points: np.ndarray  # (b,n,3)
    normals: np.ndarray  # (b,n,3)
    body_vertices: np.ndarray  # (b,V,3)
    fit: FitResidual | None = None  # vertex inputs: the LBS fit residual per pose (metres)

    @staticmethod
    def concat(parts: list[ClotheResult]) -> ClotheResult:
        if len(parts) == 1:
            return parts[0]
        fit = None
        if parts[0].fit is not None:
            fit = FitResidual(np.concatenate([np.atleast_1d(p.fit.rms) for p in parts]),
                              np.concatenate([np.atleast_1d(p.fit.max) for p in parts]))
        return ClotheResult(np.concatenate([p.points for p in parts]), np.concatenate([p.normals for p in parts]),
                            np.concatenate([p.body_vertices for p in parts]), fit)


@dataclass
class RunInfo:
    """Timings of a request that ran as one or more chunks: queue and compute seconds summed over its
    chunks, and the most poses of any model call it ran in (``X-Batch-Size``)."""

    queue_s: float = 0.0
    compute_s: float = 0.0
    batch_size: int = 0
    chunks: int = 0


#: pose fields that are axis-angle rotations (radians)
ROTATION_FIELDS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
                   "reye_pose")
#: magnitudes beyond which a field is implausible: axis-angle beyond two full turns; shape/expression
#: coefficients are a few standard deviations (transl: the coordinate bound itself)
IMPLAUSIBLE = {**dict.fromkeys(ROTATION_FIELDS, 4 * np.pi), "betas": 10.0, "expression": 10.0}


def pose_suspects(pose: SMPLXPose, row: int, max_abs_coordinate: float) -> list[tuple[str, float]]:
    """The fields of pose ``row`` to look at when its body is non-finite or out of range, largest first:
    every field beyond its plausible magnitude, or else the one closest to it. ``[(name, max |value|)]``."""
    scored = []
    for name in POSE_FIELDS:
        a = getattr(pose, name)[row]
        m = float(np.abs(a).max()) if a.size else 0.0
        if m > 0:
            scored.append((m / IMPLAUSIBLE.get(name, max_abs_coordinate), name, m))
    scored.sort(key=lambda x: -x[0])  # stable: ties in the SMPL-X field order
    out = [(name, m) for score, name, m in scored if score > 1] or [(name, m) for _, name, m in scored[:1]]
    return out


class BlasLimit:
    """numpy's BLAS thread count, limited while the service runs (threadpoolctl, when installed).

    Joint-transform recovery is many small matrix products and solves, which multi-threaded OpenBLAS makes
    much slower, not faster, when the cores are shared with onnxruntime (``bench/bench_recovery.py``)."""

    def __init__(self, threads: int):
        self.threads = threads
        self._limits = None

    def apply(self) -> None:
        if self.threads <= 0:
            return
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            log.warning("threadpoolctl is not installed: numpy BLAS threads are not limited (set "
                        "OPENBLAS_NUM_THREADS=%d, or pip install threadpoolctl)", self.threads)
            return
        self._limits = threadpool_limits(limits=self.threads, user_api="blas")

    def restore(self) -> None:
        if self._limits is not None:
            self._limits.restore_original_limits()
            self._limits = None


class Outfit:
    """A served bundle: metadata, limits and the batched compute path."""

    def __init__(self, bundle: Bundle, settings: Settings, metrics: Metrics):
        self.bundle = bundle
        bundle.configure(settings.onnx_threads, settings.onnx_spinning)  # for bundles opened elsewhere
        # created now, before warm-up and requests run in their threads
        bundle.open_sessions()
        bundle.recovery()
        self.name = bundle.name
        self.settings = settings
        self.version = bundle.network_digest[:12]
        self.limits = Limits(settings.max_request_batch, settings.max_abs_coordinate)
        self.metrics = metrics
        self.warm = False
        self.batcher = MicroBatcher(self.run_batch, max_batch=settings.max_batch, max_wait_s=settings.max_wait_ms / 1000,
                                    queue_size=settings.queue_size, workers=settings.workers_threads,
                                    observer=metrics.observer(self.name), name=f"outfit-{self.name}",
                                    max_batch_points=settings.max_batch_points)
        metrics.queue_depth.labels(self.name).set_function(lambda: self.batcher.qsize)

    @property
    def body(self):
        return self.bundle.body

    @property
    def max_points(self) -> int:
        return self.bundle.max_points

    # ---- compute (worker thread) ---------------------------------------------------------------
    def run_batch(self, jobs: list[ClotheJob]) -> list:
        """Body from pose parameters in one call, joint transforms recovered for vertex inputs, then one
        ``clothe`` call per distinct point count. Per-job exceptions are returned in place of results: a
        job whose posed body is non-finite or out of range, whose vertices the transforms do not fit, or
        whose model output is non-finite gets its 422 and leaves the other jobs of the batch untouched."""
        out: list = [None] * len(jobs)
        verts: dict[int, np.ndarray] = {}
        trans: dict[int, np.ndarray] = {}
        fits: dict[int, FitResidual] = {}
        pose_idx = [i for i, j in enumerate(jobs) if j.input.kind == "pose"]
        if pose_idx:
            try:
                v, t = self.bundle.pose_to_body(concat_poses([jobs[i].input.pose for i in pose_idx]))
                a = 0
                for i in pose_idx:
                    b = a + jobs[i].input.batch
                    err = self.check_posed_body(jobs[i], v[a:b], t[a:b])
                    if err is None:
                        verts[i], trans[i] = v[a:b], t[a:b]
                    else:
                        out[i] = err
                    a = b
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("pose_to_body failed")
                for i in pose_idx:
                    out[i] = exc
        for i, j in enumerate(jobs):
            if j.input.kind != "vertices":
                continue
            try:
                given = j.input.joint_transforms is not None
                if given:
                    t = j.input.joint_transforms
                    fit = self.bundle.fit_residual(j.input.vertices, t)
                else:
                    t, fit = self.bundle.transforms_from_vertices(j.input.vertices)
                err = self.check_fit(j, fit, given)
                if err is None:
                    verts[i], trans[i], fits[i] = j.input.vertices, t, fit
                else:
                    out[i] = err
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("transform recovery failed")
                out[i] = exc
        groups: dict[int, list[int]] = defaultdict(list)
        for i in verts:
            groups[jobs[i].num_points].append(i)
        for n, idx in groups.items():
            try:
                v = np.concatenate([verts[i] for i in idx]) if len(idx) > 1 else verts[idx[0]]
                t = np.concatenate([trans[i] for i in idx]) if len(idx) > 1 else trans[idx[0]]
                pts, nrm = self.bundle.clothe(v, t, n)
                a = 0
                for i in idx:
                    b = a + jobs[i].input.batch
                    err = self.check_output(jobs[i], pts[a:b], nrm[a:b])
                    out[i] = err if err is not None else ClotheResult(pts[a:b], nrm[a:b], verts[i], fits.get(i))
                    a = b
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("clothe failed")
                for i in idx:
                    out[i] = exc
        return out

    def check_posed_body(self, job: ClotheJob, vertices: np.ndarray, transforms: np.ndarray) -> ApiError | None:
        """The bounds vertex inputs get (finite, within ``max_abs_coordinate``), applied to the body that the
        body graph posed from a job's pose parameters; the 422 names the pose fields to look at."""
        lim = self.settings.max_abs_coordinate
        for k in range(job.input.batch):
            finite = bool(np.isfinite(vertices[k]).all() and np.isfinite(transforms[k]).all())
            m = float(np.abs(vertices[k]).max()) if finite else float("inf")
            if finite and m <= lim:
                continue
            suspects = pose_suspects(job.input.pose, k, lim)
            problem = (f"reaches {m:.3g} m from the origin" if finite else
                       "is not finite (NaN or infinite: the pose overflows inside the body model)")
            look = (", ".join(f"{name} (|value| up to {v:.3g})" for name, v in suspects)
                    or "the body model (all fields are 0)")
            amass = any(name in ROTATION_FIELDS for name, _ in suspects)
            msg = (f"{job.where(k)}the body posed from these parameters {problem}; posed bodies must be finite and "
                   f"within {lim:g} m of the origin (units are metres). Look at {look}"
                   + (" (if you sent AMASS poses: it fills global_orient, body_pose and the hand, jaw and eye poses)"
                      if amass else "")
                   + ": axis-angle fields are radians (a few pi at most), transl is metres.")
            field = job.pose_field(k, suspects[0][0]) if suspects else job.input_field
            return ApiError(422, f"{field}: {msg}", field=field, code="pose_out_of_range")
        return None

    def check_fit(self, job: ClotheJob, fit: FitResidual, given: bool) -> ApiError | None:
        """Refuse a vertex input whose joint transforms (recovered, or given with it) do not reproduce its
        vertices by linear blend skinning of this body to ``max_fit_residual_m`` (RMS over vertices)."""
        tol = self.settings.max_fit_residual_m
        bad = np.flatnonzero(~(np.asarray(fit.rms) <= tol))  # NaN-safe
        if not len(bad):
            return None
        k = int(bad[0])
        rms, mx = float(fit.rms[k]), float(fit.max[k])
        if given:
            field = job.transforms_field
            what = f"skinning body {self.body.name!r} with the given joint transforms misses the given vertices by"
            causes = ("transforms of another pose than the vertices, transforms that are not rest-to-posed (e.g. "
                      "world joint frames), another body shape, another vertex order, or a mesh that is not an LBS "
                      "posing of this body")
        else:
            field = job.input_field
            what = f"the joint transforms recovered from the vertices reproduce them (LBS of body {self.body.name!r}) only to"
            causes = ("another body shape or scale (another person, betas, units), another vertex order than the "
                      "outfit's body topology, or a mesh that is not an LBS posing of this body (pose correctives, "
                      "cloth, a scan, noise)")
        msg = (f"{field}: {job.where(k)}{what} {rms:.3g} m RMS (max {mx:.3g} m), above the tolerance of {tol:g} m. "
               f"Likely causes: {causes}. Send pose parameters instead; if the mesh is right, raise the server's "
               "max_fit_residual_m (config file or CLOSET_MAX_FIT_RESIDUAL_M).")
        return ApiError(422, msg, field=field, code="fit_residual_too_large")

    def check_output(self, job: ClotheJob, points: np.ndarray, normals: np.ndarray) -> ApiError | None:
        """Non-finite model output is that job's 422 (never a 200 full of NaN, never a 500)."""
        for k in range(job.input.batch):
            bad = [name for name, a in (("points", points[k]), ("normals", normals[k])) if not np.isfinite(a).all()]
            if not bad:
                continue
            field = job.input_field
            if job.input.kind == "pose":
                suspects = pose_suspects(job.input.pose, k, self.settings.max_abs_coordinate)
                look = "look at " + ", ".join(name for name, _ in suspects) if suspects else "look at the pose"
            else:
                look = "look at the body: its shape and pose must be ones the outfit's body can take"
            msg = (f"{field}: {job.where(k)}the model produced non-finite {' and '.join(bad)} (NaN or infinite) from "
                   f"an input that passed validation; nothing is returned for this request ({look}).")
            return ApiError(422, msg, field=field, code="non_finite_output")
        return None

    def warm_up(self) -> None:
        t0 = time.perf_counter()
        pose = SMPLXPose.zeros(1, self.body.body_joints)
        res = self.run_batch([ClotheJob(ClotheInput("pose", 1, False, pose=pose), self.max_points)])[0]
        if isinstance(res, Exception):
            raise res
        if not (np.isfinite(res.points).all() and np.isfinite(res.normals).all()):
            raise RuntimeError(f"outfit {self.name}: warm-up produced non-finite points")
        vin = ClotheInput("vertices", 1, False, vertices=res.body_vertices)
        res2 = self.run_batch([ClotheJob(vin, min(16, self.max_points))])[0]
        if isinstance(res2, Exception):
            raise res2
        self.warm = True
        log.info("outfit %s warm in %.2f s", self.name, time.perf_counter() - t0)

    # ---- metadata ------------------------------------------------------------------------------
    def summary(self) -> dict:
        return {"name": self.name, "body": self.body.name, "num_vertices": self.body.num_vertices,
                "max_points": self.max_points, "version": self.version, "url": f"/v1/outfits/{self.name}"}

    def detail(self) -> dict:
        d = self.bundle.describe()
        d["version"] = self.version
        d["limits"] = {"max_points": self.max_points, "max_request_batch": self.settings.max_request_batch,
                       "json_max_points": self.settings.json_max_points,
                       "max_body_bytes": self.settings.body_limit("clothe"),
                       "max_abs_coordinate_m": self.settings.max_abs_coordinate,
                       "max_fit_residual_m": self.settings.max_fit_residual_m,
                       "poisson_depth": [meshing.MIN_DEPTH, self.settings.poisson_max_depth]}
        d["formats"] = {"input": ["application/json", "application/octet-stream", "application/x-npy"],
                        "points": ["application/x-npz", "application/x-ply", "model/gltf-binary", "application/json"],
                        "mesh": ["application/x-ply", "model/gltf-binary", "model/obj", "application/x-npz"]}
        d["mesh_available"] = meshing.available()
        return d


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
        self._mesh_executor: ThreadPoolExecutor | None = None
        self._mesh_slots = 0
        self.metrics.ready.set_function(lambda: 1.0 if self.ready else 0.0)
        self.jobs = None  # the animation jobs' store and runner (closet.service.jobs)
        if settings.jobs_enabled:
            from .jobs import JobRunner

            self.jobs = JobRunner(settings, self.outfits)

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
        self._mesh_executor = ThreadPoolExecutor(1, thread_name_prefix="closet-mesh")
        self.started = True
        if self.settings.warmup:
            self._warm_task = asyncio.create_task(self._warm_up())
        else:
            for o in self.outfits.values():
                o.warm = True

    async def _warm_up(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, _preload_encoders)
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
        if self._mesh_executor is not None:
            self._mesh_executor.shutdown(wait=True, cancel_futures=True)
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
            why = ("the request did not finish within the shutdown timeout" if str(exc) == "shutdown timeout"
                   else "not accepting new work")
            raise ApiError(503, f"shutting down: {why}; retry on another instance",
                           headers={"Retry-After": "1"}) from None
        except DeadlineExceeded:
            self.metrics.rejected.labels(outfit.name, "deadline").inc()
            raise ApiError(504, f"no result within the {self.settings.request_timeout_s:g} s deadline") from None

    async def mesh(self, points: np.ndarray, normals: np.ndarray, depth: int, trim: float, deadline: float, encode):
        """Poisson reconstruction + encoding on the single mesh thread; bounded (429), with the deadline."""
        meshing.require()
        if self._mesh_slots >= self.settings.mesh_queue_size:
            raise ApiError(429, "mesh reconstruction busy; retry later", headers={"Retry-After": "2"})
        if self._mesh_executor is None:
            raise ApiError(503, "shutting down", headers={"Retry-After": "1"})
        loop = asyncio.get_running_loop()

        def work():
            t0 = time.perf_counter()
            v, f, n = meshing.reconstruct(points, normals, depth, trim)
            if len(f) == 0:
                raise ApiError(422, "Poisson reconstruction produced no surface (too few points or too much "
                                    "trimming)", field="output")
            t1 = time.perf_counter()
            blob = encode(v, f, n)
            return blob, t1 - t0, time.perf_counter() - t1, len(v), len(f)

        self._mesh_slots += 1
        fut = loop.run_in_executor(self._mesh_executor, work)
        fut.add_done_callback(lambda _f: setattr(self, "_mesh_slots", self._mesh_slots - 1))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), max(0.0, deadline - loop.time()))
        except TimeoutError:
            raise ApiError(504, f"mesh not ready within the {self.settings.request_timeout_s:g} s deadline") from None


def _preload_encoders() -> None:
    """Import the mesh-path libraries now rather than in the first mesh request (about 1 s)."""
    try:
        import trimesh  # noqa: F401

        if not meshing.available():
            log.warning("output=mesh answers 501 on this server: %s", meshing.unavailable_reason())
    except Exception:  # pragma: no cover - the mesh path reports its own errors
        log.exception("preloading the mesh libraries failed")
