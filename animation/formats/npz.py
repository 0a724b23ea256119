"""``sequence.npz``: ``points``/``normals (T,M,3)``, ``fps``, ``times (T,)``, ``up``, ``offset`` (and with
labels ``labels (M,)``), an uncompressed zip of ``.npy`` members with fixed timestamps (the same arrays
always give the same bytes, as ``closet.service.codecs.encode_npz`` writes them).

The ``(T,M,3)`` members are written as frames arrive: a member's size is known from its shape, so its zip
entry is opened with that size (the same local header a whole-array write gives) and filled frame by frame;
the normals, which follow the points in the archive, wait in a scratch file until the points are complete.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from ..files import AtomicFile, close_spool, copy_file, spool
from . import Sequence

#: elements of a generated 1-D member (``times``) written at a time
CHUNK = 1 << 16


def npy_header(dtype, shape: tuple[int, ...]) -> bytes:
    """The ``.npy`` header ``np.save`` writes for a C-ordered array of ``dtype`` and ``shape``."""
    d = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": tuple(shape)}
    buf = io.BytesIO()
    try:
        np.lib.format.write_array_header_1_0(buf, d)
    except ValueError:  # a header over 64 KiB: format 2.0, as np.save chooses
        buf = io.BytesIO()
        np.lib.format.write_array_header_2_0(buf, d)
    return buf.getvalue()


def _info(name: str, size: int) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
    info.external_attr = 0o600 << 16
    info.file_size = size  # known before the data: the entry's header is the one a whole write gives
    return info


def open_member(zf: zipfile.ZipFile, name: str, dtype, shape: tuple[int, ...]):
    """A zip entry ``<name>.npy`` for an array of ``dtype`` and ``shape``, its header written; the caller
    writes the data (C order) and closes it."""
    header = npy_header(dtype, shape)
    w = zf.open(_info(name, len(header) + int(np.prod(shape)) * np.dtype(dtype).itemsize), "w")
    w.write(header)
    return w


def write_member(zf: zipfile.ZipFile, name: str, value) -> None:
    """A small array as one whole entry."""
    a = np.ascontiguousarray(value) if np.ndim(value) else np.asarray(value)  # keeps a 0-d array 0-d
    member = io.BytesIO()
    np.lib.format.write_array(member, a, allow_pickle=False)
    data = member.getvalue()
    zf.writestr(_info(name, len(data)), data)


class NpzWriter:
    def __init__(self, out: Path, seq: Sequence):
        self.seq = seq
        self.file = AtomicFile(out / "sequence.npz")
        self.normals = spool(self.file.path, "normals")
        self.zf = zipfile.ZipFile(self.file.fh, "w", zipfile.ZIP_STORED)
        self.shape = (seq.frames, seq.points, 3)
        self.points = open_member(self.zf, "points", np.float32, self.shape)

    def add(self, t: int, points: np.ndarray, normals: np.ndarray) -> None:
        self.points.write(np.ascontiguousarray(points, np.float32).tobytes())
        self.normals.write(np.ascontiguousarray(normals, np.float32).tobytes())

    def finish(self) -> tuple[str, dict]:
        s = self.seq
        self.points.close()
        with open_member(self.zf, "normals", np.float32, self.shape) as w:
            copy_file(self.normals, w)
        close_spool(self.normals)
        write_member(self.zf, "fps", np.float32(s.fps))
        with open_member(self.zf, "times", np.float32, (s.frames,)) as w:
            for a in range(0, s.frames, CHUNK):
                w.write((np.arange(a, min(a + CHUNK, s.frames)) / s.fps).astype(np.float32).tobytes())
        write_member(self.zf, "up", np.array(s.up))
        write_member(self.zf, "offset", np.asarray(s.offset, np.float32))
        if s.labels is not None:
            write_member(self.zf, "labels", s.labels)
        self.zf.close()
        self.file.commit()
        return "sequence.npz", {"file": "sequence.npz", "axes": s.world["axes"],
                                "arrays": "points, normals (T,M,3); fps; times (T,) s; up; offset (3,) m"
                                          + ("; labels (M,) uint8" if s.labels is not None else "")}

    def abort(self) -> None:
        try:
            self.points.close()  # an open entry would otherwise write itself into the closed file later
        except (OSError, ValueError, RuntimeError):
            pass
        close_spool(self.normals)
        self.file.abort()
