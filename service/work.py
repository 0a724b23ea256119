"""The data a request carries through the service: a validated job (and its chunks), its result, and the
timings of its run. Data holders only; the compute path is :class:`closet.service.outfit.Outfit`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.ops.frames import FitResidual
from .validation import ClotheInput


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
