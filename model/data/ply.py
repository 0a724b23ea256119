"""Binary little-endian PLY point clouds (x y z [nx ny nz] float32): scans given to ``closet fit-outfit``,
the bundle's ``template.ply`` and the service's PLY output. Plain functions over numpy arrays; no mesh
library needed."""

from __future__ import annotations

from pathlib import Path

import numpy as np


class PlyError(ValueError):
    """A PLY file this reader cannot take: the message says why."""


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a binary little-endian PLY point cloud (x y z [nx ny nz] float32) as written by ``write_ply_points``."""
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
        props = [h.split()[2] for h in header if h.startswith("property float")]
        data = np.frombuffer(fh.read(), dtype="<f4")
    if data.size != n * len(props):
        raise PlyError(f"{path}: expected {n} x {len(props)} floats, found {data.size}")
    data = data.reshape(n, len(props))
    pts = data[:, [props.index(c) for c in "xyz"]]
    nrm = data[:, [props.index(c) for c in ("nx", "ny", "nz")]] if "nx" in props else None
    return np.ascontiguousarray(pts), (None if nrm is None else np.ascontiguousarray(nrm))


def write_ply_points(path_or_file, points: np.ndarray, normals: np.ndarray | None = None) -> bytes:
    """Binary PLY with x y z (+ nx ny nz) float32; returns the bytes (and writes them when given a path)."""
    p = np.asarray(points, "<f4").reshape(-1, 3)
    cols = [p] if normals is None else [p, np.asarray(normals, "<f4").reshape(-1, 3)]
    names = ["x", "y", "z"] + ([] if normals is None else ["nx", "ny", "nz"])
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {len(p)}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    blob = header.encode("ascii") + np.ascontiguousarray(np.concatenate(cols, 1)).tobytes()
    if path_or_file is not None:
        Path(path_or_file).write_bytes(blob)
    return blob
