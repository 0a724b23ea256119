"""Binary little-endian PLY point clouds (x y z [nx ny nz] float32, optionally a ``label`` uchar): scans given to ``closet fit-outfit``,
the bundle's ``template.ply`` and the service's PLY output. Plain functions over numpy arrays; no mesh
library needed."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class PlyError(ValueError):
    """A PLY file this reader cannot take: the message says why."""


#: the PLY property types these functions read and write, as little-endian numpy types
_TYPES = {"float": "<f4", "float32": "<f4", "uchar": "u1", "uint8": "u1"}


def _read_vertices(path: str | Path) -> np.ndarray:
    """The vertex element of a binary little-endian PLY whose properties are ``float`` or ``uchar``: a
    structured array with one field per property."""
    with open(path, "rb") as fh:
        header = []
        while True:
            line = fh.readline()
            if not line:
                raise PlyError(f"{path}: truncated PLY header")
            header.append(line.decode("ascii").strip())
            if header[-1] == "end_header":
                break
        if "format binary_little_endian 1.0" not in header:
            raise PlyError(f"{path}: not a binary little-endian PLY")
        n = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
        props = [h.split()[1:3] for h in header if h.startswith("property ")]
        if any(t not in _TYPES for t, _ in props):
            raise PlyError(f"{path}: vertex properties must be float or uchar, got {[t for t, _ in props]}")
        dtype = np.dtype([(name, _TYPES[t]) for t, name in props])
        raw = fh.read()
    if len(raw) != n * dtype.itemsize:
        raise PlyError(f"{path}: expected {n} vertices of {dtype.itemsize} bytes, found {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dtype, count=n)


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a binary little-endian PLY point cloud (x y z [nx ny nz] float32) as written by ``write_ply_points``
    (a ``label`` property is skipped: :func:`read_ply_labels`)."""
    v = _read_vertices(path)
    names = v.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise PlyError(f"{path}: no x y z vertex properties")
    pts = np.stack([v[c] for c in "xyz"], 1).astype(np.float32)
    nrm = np.stack([v[c] for c in ("nx", "ny", "nz")], 1).astype(np.float32) if "nx" in names else None
    return np.ascontiguousarray(pts), (None if nrm is None else np.ascontiguousarray(nrm))


def read_ply_labels(path: str | Path) -> np.ndarray | None:
    """The ``label`` vertex property ``(N,)`` uint8 of a PLY written by ``write_ply_points`` (None without one)."""
    v = _read_vertices(path)
    return np.array(v["label"], np.uint8) if "label" in v.dtype.names else None


def write_ply_points(path_or_file, points: np.ndarray, normals: np.ndarray | None = None,
                     labels: np.ndarray | None = None) -> bytes:
    """Binary PLY with x y z (+ nx ny nz) float32 (+ a ``label`` uchar per point); returns the bytes (and writes
    them when given a path)."""
    p = np.asarray(points, "<f4").reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if labels is not None:
        fields.append(("label", "u1"))
    rec = np.empty(len(p), np.dtype(fields))
    for i, c in enumerate("xyz"):
        rec[c] = p[:, i]
    if normals is not None:
        n = np.asarray(normals, "<f4").reshape(-1, 3)
        for i, c in enumerate(("nx", "ny", "nz")):
            rec[c] = n[:, i]
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != (len(p),) or lab.min(initial=0) < 0 or lab.max(initial=0) > 255:
            raise ValueError(f"labels must be ({len(p)},) integers in [0, 255], got shape {lab.shape}")
        rec["label"] = lab
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(p)}\n"
    header += "".join(f"property {'uchar' if t == 'u1' else 'float'} {n}\n" for n, t in fields) + "end_header\n"
    blob = header.encode("ascii") + rec.tobytes()
    if path_or_file is not None:
        Path(path_or_file).write_bytes(blob)
    return blob
