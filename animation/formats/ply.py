"""``ply/<t>.ply``: one binary PLY point cloud per frame (points, normals, and with labels a ``label`` uchar)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...model.data.ply import write_ply_points
from ..files import atomic_write
from . import Sequence


class PlyWriter:
    """Writes each frame's PLY as it arrives (every file atomic)."""

    def __init__(self, out: Path, seq: Sequence):
        self.out, self.seq = out, seq

    def add(self, t: int, points: np.ndarray, normals: np.ndarray) -> None:
        atomic_write(self.out / "ply" / f"{t:06d}.ply", write_ply_points(None, points, normals, self.seq.labels))

    def finish(self) -> tuple[str, dict]:
        entry = {"file": "ply/", "axes": self.seq.world["axes"]}
        if self.seq.labels is not None:
            entry["labels"] = "vertex property label (uchar)"
        return "ply/", entry

    def abort(self) -> None:
        pass
