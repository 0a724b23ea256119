"""The sequence outputs, one module per file format, each written frame by frame.

Every format has a writer: constructed with the output folder and a :class:`Sequence` (what is known before
the first frame), given each frame in order with ``add(t, points, normals)`` (``(M,3)`` float32 in the
output world), then ``finish()``, which makes the file whole and returns its entry in ``sequence.json``, or
``abort()``, which removes what it wrote. A writer holds a bounded number of frames (at most two), so the
memory an assembly takes does not grow with the frame count; what a file format needs before its frames
(GLB's JSON header) is sized after the last one from spooled scratch files.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMATS = ("npz", "pc2", "glb", "usd", "ply")
#: the files each sequence output writes (folders end in '/')
OUTPUT_FILES = {"npz": ("sequence.npz",), "pc2": ("sequence.pc2", "sequence_base.ply"), "glb": ("sequence.glb",),
                "usd": ("sequence.usd",), "ply": ("ply/",)}


@dataclass(frozen=True)
class Sequence:
    """What a writer knows before the first frame: ``frames`` and ``points`` per frame, the frame rate,
    the output world (``up``, ``offset``, its ``world`` description), and the per-point ``labels`` (or None)."""

    frames: int
    points: int
    fps: float
    up: str
    offset: tuple[float, float, float]
    world: dict
    labels: np.ndarray | None = None


def open_writer(fmt: str, out: Path, seq: Sequence):
    """The writer of format ``fmt`` (one of :data:`FORMATS`) into the folder ``out``."""
    if fmt == "npz":
        from .npz import NpzWriter as W
    elif fmt == "pc2":
        from .pc2 import Pc2Writer as W
    elif fmt == "glb":
        from .glb import GlbWriter as W
    elif fmt == "usd":
        from .usd import UsdWriter as W
    elif fmt == "ply":
        from .ply import PlyWriter as W
    else:
        raise ValueError(f"unknown format {fmt!r}")
    return W(Path(out), seq)
