"""PLY point clouds: scans given to ``closet fit-outfit``, the bundle's ``template.ply`` and the service's PLY
output. Reading goes through trimesh's PLY loader (ASCII and binary of either byte order, any numeric
property type, point clouds and meshes); writing is binary little-endian x y z [nx ny nz] float32 with an
optional ``label`` uchar, the layout the service streams."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np


class PlyError(ValueError):
    """A PLY file this reader cannot take: the message says why."""


def _load(path: str | Path):
    """The trimesh geometry of a PLY file (a ``PointCloud`` or a ``Trimesh``, never processed or merged)."""
    import trimesh

    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise PlyError(f"{path}: cannot read the file ({exc.strerror or exc})") from exc
    if not data.startswith(b"ply"):
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic)")
    try:
        geom = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    except Exception as exc:  # trimesh raises ValueError, KeyError, IndexError... on malformed files
        raise PlyError(f"{path}: malformed PLY ({type(exc).__name__}: {exc})") from exc
    if not hasattr(geom, "vertices"):
        raise PlyError(f"{path}: no vertex element")
    return geom


def _read_vertices(path: str | Path) -> tuple[dict[str, np.ndarray], object]:
    """The vertex element of a PLY file, one array per property, and its geometry."""
    geom = _load(path)
    raw = geom.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if isinstance(raw, np.ndarray) and raw.dtype.names:  # binary: one structured array
        return {k: raw[k] for k in raw.dtype.names}, geom
    if isinstance(raw, dict) and raw:  # ASCII: one (N, 1) array per scalar property
        return {k: np.asarray(a).reshape(len(a), -1)[:, 0] for k, a in raw.items()}, geom
    raise PlyError(f"{path}: no vertex element")


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read the points ``(N,3)`` and normals ``(N,3)`` float32 of a PLY point cloud or mesh.

    Normals are the ``nx ny nz`` vertex properties; a mesh without them gets its vertex normals (trimesh's, angle-weighted)
    (a scanner's triangulated output); a bare point cloud has None. Other properties (``label``,
    colours) are skipped: :func:`read_ply_labels`."""
    v, geom = _read_vertices(path)
    names = set(v)
    if not {"x", "y", "z"} <= names:
        raise PlyError(f"{path}: no x y z vertex properties")
    pts = np.stack([v[c] for c in "xyz"], 1).astype(np.float32)
    if {"nx", "ny", "nz"} <= names:
        nrm = np.stack([v[c] for c in ("nx", "ny", "nz")], 1).astype(np.float32)
    elif len(getattr(geom, "faces", ())) > 0:
        nrm = np.asarray(geom.vertex_normals, np.float32)
    else:
        nrm = None
    return np.ascontiguousarray(pts), (None if nrm is None else np.ascontiguousarray(nrm))


def read_ply_labels(path: str | Path) -> np.ndarray | None:
    """The ``label`` vertex property ``(N,)`` uint8 of a PLY written by ``write_ply_points`` (None without one)."""
    v, _ = _read_vertices(path)
    return np.array(v["label"], np.uint8) if "label" in v else None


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
