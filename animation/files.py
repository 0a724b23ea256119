"""A run's folder on disk: atomic writes, the per-frame files and ``state.json``.

Every file is written under a temporary name (``.<name>.<pid>.tmp``) and renamed into place after an fsync,
so a reader or a resumed run sees a whole file or none, and a killed run leaves only temporaries, which the
next run removes. A frame file ``frames/<t>.npz`` holds what the sequence outputs are assembled from: the
frame's ``points`` and ``normals`` (and for vertex inputs ``fit_rms``), not the body, which the statistics
recompute from the motion.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

STATE_FILE = "state.json"
MANIFEST_FILE = "sequence.json"


class AtomicFile:
    """A file written through a temporary name: :meth:`commit` fsyncs it and renames it into place,
    :meth:`abort` removes it; outputs written frame by frame stay invisible until they are whole."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self.fh = open(self.tmp, "w+b")

    def commit(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())
        self.fh.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        self.fh.close()
        self.tmp.unlink(missing_ok=True)


def spool(path: Path, tag: str):
    """A scratch file next to ``path`` (``.<name>.<tag>.<pid>.tmp``, so a killed run's is removed like any
    temporary), opened for writing and reading back."""
    return open(path.with_name(f".{path.name}.{tag}.{os.getpid()}.tmp"), "w+b")


def close_spool(fh) -> None:
    fh.close()
    Path(fh.name).unlink(missing_ok=True)


def copy_file(src, dst, nbytes: int | None = None, block: int = 1 << 18) -> None:
    """Copy ``src`` from its start to ``dst`` in blocks (memory independent of the size)."""
    src.seek(0)
    left = nbytes
    while left is None or left > 0:
        b = src.read(block if left is None else min(block, left))
        if not b:
            break
        dst.write(b)
        if left is not None:
            left -= len(b)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsync and a rename: readers see all or nothing."""
    f = AtomicFile(path)
    try:
        f.fh.write(data)
    except BaseException:
        f.abort()
        raise
    f.commit()


def frame_path(out: Path, t: int) -> Path:
    return Path(out) / "frames" / f"{t:06d}.npz"


def read_frame(out: Path, t: int, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Frame ``t``'s arrays (``keys`` only, when given; frame files of older runs also hold the body's
    vertices, which are skipped unless named)."""
    with np.load(frame_path(out, t), allow_pickle=False) as z:
        return {k: z[k] for k in (z.files if keys is None else keys)}


def frames_done(out: str | Path, total: int) -> list[int]:
    d = Path(out) / "frames"
    if not d.is_dir():
        return []
    have = {int(p.stem) for p in d.glob("[0-9]*.npz") if p.stem.isdigit()}
    return sorted(t for t in have if t < total)


@dataclass
class RunState:
    """``state.json``: the run's fingerprint and shape, and once done its outputs, statistics and placement."""

    fingerprint: str
    frames: int
    fps: float
    name: str
    kind: str
    num_points: int
    formats: list[str]
    mesh: bool
    done: bool = False
    outputs: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    placement: dict = field(default_factory=dict)


def read_state(out: str | Path) -> RunState | None:
    p = Path(out) / STATE_FILE
    if not p.is_file():
        return None
    return RunState(**json.loads(p.read_text()))


def write_state(out: Path, st: RunState) -> None:
    atomic_write(out / STATE_FILE, json.dumps(asdict(st), indent=1, sort_keys=True).encode())
