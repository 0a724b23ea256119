"""The service's meshing stage: Poisson reconstruction of a clothed point cloud on one dedicated thread,
with a bounded number of requests in it (429 beyond) and the request's deadline (504)."""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import meshing
from .errors import ApiError

log = logging.getLogger("closet.service")


class MeshStage:
    """``MeshStage(queue_size, timeout_s)``; :meth:`start` / :meth:`shutdown` with the app, :meth:`run` per
    ``output=mesh`` request (``timeout_s`` only names the deadline in its 504 message)."""

    def __init__(self, queue_size: int, timeout_s: float):
        self.queue_size = int(queue_size)
        self.timeout_s = float(timeout_s)
        self._executor: ThreadPoolExecutor | None = None
        self._slots = 0

    def start(self) -> None:
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="closet-mesh")

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    async def run(self, points: np.ndarray, normals: np.ndarray, depth: int, trim: float, deadline: float, encode):
        """Reconstruct ``points, normals (N, 3)`` and ``encode(vertices, faces, normals)`` on the mesh thread
        before the loop time ``deadline``. Returns ``(blob, reconstruct_s, encode_s, num_vertices, num_faces)``."""
        meshing.require()
        if self._slots >= self.queue_size:
            raise ApiError(429, "mesh reconstruction busy; retry later", headers={"Retry-After": "2"})
        if self._executor is None:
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

        self._slots += 1
        fut = loop.run_in_executor(self._executor, work)
        fut.add_done_callback(lambda _f: setattr(self, "_slots", self._slots - 1))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), max(0.0, deadline - loop.time()))
        except TimeoutError:
            raise ApiError(504, f"mesh not ready within the {self.timeout_s:g} s deadline") from None


def preload() -> None:
    """Import the mesh-path libraries now rather than in the first mesh request (about 1 s)."""
    try:
        import trimesh  # noqa: F401

        if not meshing.available():
            log.warning("output=mesh answers 501 on this server: %s", meshing.unavailable_reason())
    except Exception:  # pragma: no cover - the mesh path reports its own errors
        log.exception("preloading the mesh libraries failed")
