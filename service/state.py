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
from ..model.body.pose import SMPLXPose
from . import meshing
from .auth import KeyStore
from .batcher import DeadlineExceeded, Draining, MicroBatcher, Overloaded
from .errors import ApiError
from .metrics import Metrics
from .settings import Settings, resolve_bundle_dirs
from .validation import ClotheInput, Limits

log = logging.getLogger("closet.service")

POSE_KEYS = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose",
             "reye_pose", "transl", "betas", "expression")


@dataclass
class ClotheJob:
    """One request's work for the batch function."""

    input: ClotheInput
    num_points: int


@dataclass
class ClotheResult:
    points: np.ndarray  # (b,n,3)
    normals: np.ndarray  # (b,n,3)
    body_vertices: np.ndarray  # (b,V,3)


def concat_poses(poses: list[SMPLXPose]) -> SMPLXPose:
    width = max(p.betas.shape[1] for p in poses)
    out = {}
    for k in POSE_KEYS:
        parts = [getattr(p, k) for p in poses]
        if k == "betas" and width:
            parts = [np.pad(a, ((0, 0), (0, width - a.shape[1]))) for a in parts]
        out[k] = np.concatenate(parts).astype(np.float32)
    return SMPLXPose(**out)


class BlasLimit:
    """numpy's BLAS thread count, limited while the service runs (threadpoolctl, when installed).

    Joint-transform recovery is hundreds of small matrix products and solves; multi-threaded OpenBLAS
    turns them 20x slower when the cores are shared (measured: 560 ms vs 29 ms per pose, decimated body)."""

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
        self.name = bundle.name
        self.settings = settings
        self.version = bundle.manifest["files"]["clothe.onnx"][:12]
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
        ``clothe`` call per distinct point count. Per-job exceptions are returned in place of results."""
        out: list = [None] * len(jobs)
        verts: dict[int, np.ndarray] = {}
        trans: dict[int, np.ndarray] = {}
        pose_idx = [i for i, j in enumerate(jobs) if j.input.kind == "pose"]
        if pose_idx:
            try:
                v, t = self.bundle.pose_to_body(concat_poses([jobs[i].input.pose for i in pose_idx]))
                a = 0
                for i in pose_idx:
                    b = a + jobs[i].input.batch
                    verts[i], trans[i] = v[a:b], t[a:b]
                    a = b
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("pose_to_body failed")
                for i in pose_idx:
                    out[i] = exc
        for i, j in enumerate(jobs):
            if j.input.kind != "vertices":
                continue
            try:
                verts[i] = j.input.vertices
                trans[i] = (j.input.joint_transforms if j.input.joint_transforms is not None
                            else self.bundle.transforms_from_vertices(j.input.vertices))
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("transform recovery failed")
                verts.pop(i, None)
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
                    out[i] = ClotheResult(pts[a:b], nrm[a:b], verts[i])
                    a = b
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("clothe failed")
                for i in idx:
                    out[i] = exc
        return out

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

    async def shutdown(self) -> None:
        self.begin_drain()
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

    async def clothe(self, outfit: Outfit, job: ClotheJob, deadline: float, arrival=None):
        try:
            return await outfit.batcher.submit(job, job.input.batch, deadline, arrival,
                                               points=job.input.batch * job.num_points)
        except Overloaded as exc:
            self.metrics.rejected.labels(outfit.name, "queue_full").inc()
            raise ApiError(429, f"server busy: {outfit.batcher.qsize} requests queued; retry after "
                                f"{exc.retry_after} s", headers={"Retry-After": str(exc.retry_after)}) from None
        except Draining:
            self.metrics.rejected.labels(outfit.name, "draining").inc()
            raise ApiError(503, "shutting down: not accepting new work", headers={"Retry-After": "1"}) from None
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

        meshing.available()
    except Exception:  # pragma: no cover - the mesh path reports its own errors
        log.exception("preloading the mesh libraries failed")
