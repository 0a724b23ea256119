"""The data one clothe request carries through the service: the admitted request (and its chunks), the result
with the timings of its run. Data holders only; admission and the run are ``ServiceState.admit`` and
``ServiceState.clothe``, the compute path :class:`closet.service.outfit.Outfit`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..model.ops.frames import FitResidual
from .validation import ClotheInput


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class ClotheRequest:
    """A validated, admitted request: its body, the points per pose and, for a vertex input without joint
    transforms, the work of one transform recovery in points (``vertex_pose_points``; 0 otherwise).

    A chunk of a larger request (see ``ServiceState.clothe``) also knows its first pose's index in the
    request (``offset``) and the request's pose count (``total``), so that messages name the request's poses.
    """

    input: ClotheInput
    num_points: int
    recovery_points: int = 0
    offset: int = 0
    total: int | None = None

    @property
    def batch(self) -> int:
        return self.input.batch

    @property
    def work_points(self) -> int:
        """The work this request asks for, in output points: poses x (points + recovery points)."""
        return self.input.batch * (self.num_points + self.recovery_points)

    def pose_field(self, k: int, name: str) -> str:
        """The request field of pose field ``name`` of pose ``k``: ``poses.<k>.<name>`` in a list of poses,
        else ``<input field>.<name>``."""
        prefix = self.input.field
        return f"poses.{k + self.offset}.{name}" if prefix == "poses" else f"{prefix}.{name}"

    def where(self, k: int) -> str:
        """``"pose k of B: "`` for a request of several poses, else nothing."""
        total = self.input.batch if self.total is None else self.total
        return f"pose {k + self.offset} of {total}: " if total > 1 else ""

    def chunk(self, a: int, b: int) -> ClotheRequest:
        """Poses ``a:b`` as a request of their own (same point count, recovery work and field names)."""
        return ClotheRequest(self.input.rows(a, b), self.num_points, self.recovery_points, self.offset + a,
                             self.input.batch if self.total is None else self.total)


@dataclass
class RunTimings:
    """How a request ran, as one or more chunks: queue and compute seconds summed over its chunks, the most
    poses of any model call it ran in (``X-Batch-Size``) and the number of chunks."""

    queue_s: float = 0.0
    compute_s: float = 0.0
    batch_size: int = 0
    chunks: int = 0


@dataclass
class ClotheResult:
    """What clothing ``b`` poses gives: points and unit normals ``(b,n,3)``, the posed body's vertices
    ``(b,V,3)`` (float32), for vertex inputs the LBS fit residual per pose (metres), and the run's timings
    (filled in by ``ServiceState.clothe``; empty for the per-batch results of ``Outfit.run_batch``)."""

    points: np.ndarray
    normals: np.ndarray
    body_vertices: np.ndarray
    fit: FitResidual | None = None
    timings: RunTimings = field(default_factory=RunTimings)

    @staticmethod
    def concat(parts: list[ClotheResult]) -> ClotheResult:
        """The chunks' results as one, in pose order (their timings are not summed here)."""
        if len(parts) == 1:
            return parts[0]
        fit = None
        if parts[0].fit is not None:
            fit = FitResidual(np.concatenate([np.atleast_1d(p.fit.rms) for p in parts]),
                              np.concatenate([np.atleast_1d(p.fit.max) for p in parts]))
        return ClotheResult(np.concatenate([p.points for p in parts]), np.concatenate([p.normals for p in parts]),
                            np.concatenate([p.body_vertices for p in parts]), fit)
