"""``sequence.pc2``: a PC2 point cache, and ``sequence_base.ply``, frame 0 in the same point order (the mesh
a point cache drives).

PC2 is ``POINTCACHE2\\0``, version 1, point count, start frame, sample rate (frames per sample), sample
count, then ``(T,M,3)`` little-endian float32: the header depends only on the frame and point counts, so the
file is written frame by frame.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from ...model.data.ply import write_ply_points
from ..files import AtomicFile, atomic_write
from . import Sequence

HEADER = "<12siiffi"


def pc2_header(frames: int, points: int, start_frame: float = 0.0) -> bytes:
    return struct.pack(HEADER, b"POINTCACHE2\0", 1, points, float(start_frame), 1.0, frames)


def encode_pc2(points: np.ndarray, fps: float, start_frame: float = 0.0) -> bytes:
    """A whole PC2 file of ``(T,M,3)`` points (``fps`` is not stored: a sample is a frame)."""
    p = np.ascontiguousarray(points, "<f4")
    T, M = p.shape[:2]
    return pc2_header(T, M, start_frame) + p.tobytes()


def decode_pc2(blob: bytes) -> np.ndarray:
    """The ``(T,M,3)`` float32 points of a PC2 file (the inverse of :func:`encode_pc2`)."""
    sig, ver, M, _start, _rate, T = struct.unpack_from(HEADER, blob)
    if sig != b"POINTCACHE2\0" or ver != 1:
        raise ValueError("not a PC2 file")
    return np.frombuffer(blob, "<f4", count=T * M * 3, offset=32).reshape(T, M, 3)


class Pc2Writer:
    """Appends each frame's points to the cache; frame 0 also becomes the base PLY."""

    def __init__(self, out: Path, seq: Sequence):
        self.out, self.seq = out, seq
        self.file = AtomicFile(out / "sequence.pc2")
        self.file.fh.write(pc2_header(seq.frames, seq.points))

    def add(self, t: int, points: np.ndarray, normals: np.ndarray) -> None:
        self.file.fh.write(np.ascontiguousarray(points, "<f4").tobytes())
        if t == 0:
            atomic_write(self.out / "sequence_base.ply", write_ply_points(None, points, normals))

    def finish(self) -> tuple[str, dict]:
        self.file.commit()
        return "sequence.pc2", {"file": "sequence.pc2", "base": "sequence_base.ply", "axes": self.seq.world["axes"],
                                "start_frame": 0, "sample_rate": 1,
                                "note": "sample t is frame t; the base PLY is frame 0 in the same point order"}

    def abort(self) -> None:
        self.file.abort()
