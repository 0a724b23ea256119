"""Where the outputs put a run's frames: the output world's up axis and, with ``floor``, the offset that puts
the first frame's lowest body vertex on the ground plane. Frames are computed in the body's Y-up world;
every output is written in the :class:`Placement`'s world."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..export.bundle import Bundle
from ..model.ops.axes import UP_INDEX, axes_description, check_up, convert_up
from .motion import AnimationError, MotionInput
from .options import AnimateOptions


@dataclass(frozen=True)
class Placement:
    """Where the outputs put the run's frames (computed in the body's Y-up world): turned into a world
    whose up axis is ``up`` (``ops.axes.convert_up``, exact), then moved by ``offset`` (metres, output axes;
    nonzero only along ``up``, with ``floor``)."""

    up: str = "y"
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor: bool = False

    def points(self, p: np.ndarray) -> np.ndarray:
        q = convert_up(np.asarray(p, np.float32), "y", self.up)
        return q + np.asarray(self.offset, np.float32) if any(self.offset) else q

    def directions(self, n: np.ndarray) -> np.ndarray:
        return convert_up(np.asarray(n, np.float32), "y", self.up)

    def describe(self) -> dict:
        return {"up": self.up, "axes": axes_description(self.up), "units": "metres", "meters_per_unit": 1.0,
                "floor": self.floor, "offset_m": [float(x) for x in self.offset]}



def body_vertices(bundle: Bundle, motion: MotionInput, t: int = 0) -> np.ndarray:
    """Frame ``t``'s posed body vertices ``(V,3)`` float32 (body world): the same values the frame's
    clothing was computed from, so they need not be stored with it."""
    if motion.pose is not None:
        return np.asarray(bundle.pose_to_body(motion.frame(t))[0][0], np.float32)
    return np.asarray(motion.vertices[t], np.float32)


def placement(bundle: Bundle, motion: MotionInput, opts: AnimateOptions) -> Placement:
    """The run's :class:`Placement`: ``opts.up`` (default the input's own up axis) and, with ``opts.floor``,
    the offset along it that puts the lowest vertex of the first frame's body at height 0."""
    try:
        up = check_up(opts.up or motion.up)
    except ValueError as exc:
        raise AnimationError(str(exc), field="up", code="invalid_option") from None
    off = [0.0, 0.0, 0.0]
    if opts.floor:
        v0 = convert_up(body_vertices(bundle, motion, 0), "y", up)
        off[UP_INDEX[up]] = 0.0 - float(v0[:, UP_INDEX[up]].min())  # 0.0 - x: no -0.0 when already on the floor
    return Placement(up, tuple(np.float32(off).tolist()), bool(opts.floor))

