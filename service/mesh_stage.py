"""The service's meshing stage: Poisson reconstruction of a clothed point cloud on one dedicated thread,
with a bounded number of requests in it (429 beyond) and the request's deadline (504)."""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from . import meshing
from .codecs import encode_mesh
from .errors import ApiError

log = logging.getLogger("closet.service")


@dataclass(frozen=True)
class MeshResult:
    """An encoded mesh: the response body, the seconds of reconstruction and of encoding, and its size."""

    blob: bytes
    reconstruct_s: float
    encode_s: float
    num_vertices: int
    num_faces: int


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

    async def run(self, points: np.ndarray, normals: np.ndarray, depth: int, trim: float, deadline: float,
                  fmt: str, extra: dict[str, np.ndarray]) -> MeshResult:
        """Reconstruct ``points, normals (N, 3)`` and encode the mesh as ``fmt`` (``codecs.encode_mesh``, with
        ``extra`` arrays for npz) on the mesh thread, before the loop time ``deadline``."""
        meshing.require()
        if self._slots >= self.queue_size:
            raise ApiError(429, "mesh reconstruction busy; retry later", headers={"Retry-After": "2"})
        if self._executor is None:
            raise ApiError(503, "shutting down", headers={"Retry-After": "1"})
        loop = asyncio.get_running_loop()
        self._slots += 1
        fut = loop.run_in_executor(self._executor, _mesh, points, normals, depth, trim, fmt, extra)
        fut.add_done_callback(lambda _f: setattr(self, "_slots", self._slots - 1))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), max(0.0, deadline - loop.time()))
        except TimeoutError:
            raise ApiError(504, f"mesh not ready within the {self.timeout_s:g} s deadline") from None


def _mesh(points: np.ndarray, normals: np.ndarray, depth: int, trim: float, fmt: str,
          extra: dict[str, np.ndarray]) -> MeshResult:
    """The mesh thread's work: Poisson reconstruction (422 when it gives no surface), then the encoding."""
    t0 = time.perf_counter()
    v, f, n = meshing.reconstruct(points, normals, depth, trim)
    if len(f) == 0:
        raise ApiError(422, "Poisson reconstruction produced no surface (too few points or too much trimming)",
                       field="output")
    t1 = time.perf_counter()
    blob = encode_mesh(fmt, v, f, n, extra=extra)
    return MeshResult(blob, t1 - t0, time.perf_counter() - t1, len(v), len(f))


def preload() -> None:
    """Import the mesh-path libraries now rather than in the first mesh request (about 1 s)."""
    try:
        import trimesh  # noqa: F401

        if not meshing.available():
            log.warning("output=mesh answers 501 on this server: %s", meshing.unavailable_reason())
    except Exception:  # pragma: no cover - the mesh path reports its own errors
        log.exception("preloading the mesh libraries failed")
