"""A finished run's sequence outputs and statistics, assembled from its frame files one frame at a time.

Frame ``t`` is at ``t / fps`` seconds, scene frame ``t`` and USD time code ``t`` in every output
(docs/animation.md); point ``i`` is the same surface sample in every frame (the bundle's fixed query
points). The outputs (one writer per format, :mod:`closet.animation.formats`) and ``sequence.json``, which
says what each holds, its axes, units and frame timing, are written in the output world
(:class:`~closet.animation.placement.Placement`). Each frame file is read once and handed to every writer,
so memory does not grow with the frame count; the temporal statistics stream likewise.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from ..model.ops.axes import check_up
from ..model.ops.labels import GARMENT_THRESHOLD_M, LABEL_NAMES
from .files import MANIFEST_FILE, atomic_write, read_frame
from .formats import FORMATS, Sequence, open_writer
from .motion import AnimationError, MotionInput
from .options import AnimateOptions
from .placement import Placement


def assemble(out: Path, motion: MotionInput, opts: AnimateOptions, place: Placement | None = None,
             labels: np.ndarray | None = None) -> dict[str, str]:
    """Write the sequence outputs of a finished run from its frame files in the output world ``place``
    (default: the input's own axes, no floor), and ``sequence.json`` describing them; returns ``{format:
    relative path}``. ``labels (M,)`` uint8 (0 body, 1 garment; ``Bundle.point_labels``) go into every point
    output: ``labels`` in the npz, ``_LABEL`` in the GLB, ``primvars:label`` in the USD, a ``label`` property
    in the per-frame PLY files."""
    out = Path(out)
    T = motion.num_frames
    place = place or Placement(check_up(opts.up or motion.up))
    first = read_frame(out, 0, ("points", "normals"))
    M = int(first["points"].shape[0])
    fps = float(motion.fps)
    world = place.describe()
    manifest: dict = {"name": motion.name, "points": M, **world, "fps": fps, "frames": T, "first_frame": 0,
                      "frame_time": "frame t is at t / fps seconds, scene frame t, USD time code t",
                      "input": {"kind": motion.kind, "up": motion.up}, "outputs": {}}
    if labels is not None:
        labels = np.asarray(labels, np.uint8)
        if labels.shape != (M,):
            raise AnimationError(f"labels must be ({M},), got {labels.shape}", field="labels", code="invalid_option")
        manifest["labels"] = {"values": {str(k): v for k, v in LABEL_NAMES.items()},
                              "counts": {v: int((labels == k).sum()) for k, v in LABEL_NAMES.items()},
                              "threshold_m": GARMENT_THRESHOLD_M,
                              "rule": "garment where the point's rest-space template point lies farther than "
                                      "threshold_m from the rest body's surface, else body"}
    seq = Sequence(frames=T, points=M, fps=fps, up=place.up, offset=place.offset, world=world, labels=labels)
    outputs: dict[str, str] = {}
    with ExitStack() as undo:
        writers = []
        for fmt in FORMATS:
            if fmt in opts.formats:
                w = open_writer(fmt, out, seq)
                undo.callback(w.abort)
                writers.append((fmt, w))
        for t in range(T):
            f = first if t == 0 else read_frame(out, t, ("points", "normals"))
            pts, nrm = place.points(f["points"]), place.directions(f["normals"])
            for _, w in writers:
                w.add(t, pts, nrm)
        first = None
        for fmt, w in writers:
            outputs[fmt], manifest["outputs"][fmt] = w.finish()
        undo.pop_all()
    if opts.mesh:
        outputs["mesh"] = "mesh/"
        manifest["outputs"]["mesh"] = {"file": "mesh/", "axes": world["axes"]}
    atomic_write(out / MANIFEST_FILE, json.dumps(manifest, indent=1, sort_keys=True).encode())
    return outputs


# ---- temporal statistics ------------------------------------------------------------------------------
#: the acceleration histogram's range (m/s^2) and bin ratio: quantiles are read from it to 0.05 % relative
ACCEL_LO, ACCEL_HI, ACCEL_RATIO = 1e-6, 1e6, 1.001
_NBINS = math.ceil(math.log(ACCEL_HI / ACCEL_LO) / math.log(ACCEL_RATIO))


class _Acceleration:
    """Per-point acceleration magnitudes (central second differences, m/s^2) of a sequence given frame by
    frame: their exact mean, and quantiles from a log-spaced histogram (a bounded summary instead of every
    value)."""

    def __init__(self, fps: float):
        self.k = float(fps) ** 2
        self.prev: list[np.ndarray] = []
        self.total, self.count = 0.0, 0
        self.hist = np.zeros(_NBINS + 2, np.int64)  # [0]: below ACCEL_LO, [-1]: at or above ACCEL_HI

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        if len(self.prev) == 2:
            a = np.linalg.norm(x - 2 * self.prev[1] + self.prev[0], axis=-1).reshape(-1) * self.k
            self.total += float(a.sum())
            self.count += a.size
            b = np.where(a < ACCEL_LO, 0, _NBINS + 1)
            inside = (a >= ACCEL_LO) & (a < ACCEL_HI)
            b[inside] = np.clip(np.floor(np.log(a[inside] / ACCEL_LO) / math.log(ACCEL_RATIO)).astype(np.int64) + 1,
                                1, _NBINS)
            self.hist += np.bincount(b, minlength=_NBINS + 2)
        self.prev = [*self.prev[-1:], x]

    def mean(self) -> float:
        return self.total / self.count

    def quantile(self, q: float) -> float:
        """The ``q`` quantile (linear between order statistics, as ``np.percentile``), each order statistic
        read as its bin's geometric centre."""
        cum = np.cumsum(self.hist)
        pos = q * (self.count - 1)
        lo = math.floor(pos)

        def value(rank: int) -> float:
            b = int(np.searchsorted(cum, rank, side="right"))
            if b == 0:
                return 0.0
            return ACCEL_HI if b > _NBINS else ACCEL_LO * ACCEL_RATIO ** (b - 0.5)

        v0 = value(lo)
        return v0 + (pos - lo) * (value(min(lo + 1, self.count - 1)) - v0)


def sequence_stats(out: Path, T: int, fps: float, body: Callable[[int], np.ndarray]) -> dict:
    """Temporal jitter: mean and 95th percentile of the per-point acceleration magnitude (m/s^2, central
    second differences at the run's frame rate) of the clothed points and of the body's own vertices
    (``body(t)``, frame ``t``'s ``(V,3)`` vertices, recomputed from the motion rather than stored), and the
    ratio of the means. Reads one frame at a time."""
    if T < 3:
        return {}
    clothed, bodies = _Acceleration(fps), _Acceleration(fps)
    for t in range(T):
        clothed.add(read_frame(out, t, ("points",))["points"])
        bodies.add(body(t))
    return {"accel_clothed_mean": clothed.mean(), "accel_clothed_p95": clothed.quantile(0.95),
            "accel_body_mean": bodies.mean(), "accel_body_p95": bodies.quantile(0.95),
            "accel_ratio": clothed.mean() / max(bodies.mean(), 1e-12)}
