"""``output=mesh``: screened Poisson reconstruction of the predicted oriented points (open3d-cpu, an
optional extra). Depth bounded 6..10, single-threaded (it shares the cores with inference; Open3D's
Poisson is mostly serial anyway), optional density trimming by quantile (off by default: on a closed,
well-sampled garment it only opens holes), and always the largest (edge-)connected component only
(marching cubes leaves specks of a few faces)."""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.util
import logging
from functools import lru_cache

import numpy as np

from ..model.extras import install_hint
from .errors import ApiError

log = logging.getLogger("closet.service")

#: for the server log and the operator; never sent to clients (the 501 names no files or commands)
INSTALL_HINT = f"install the optional mesh extra: {install_hint('mesh')} (open3d-cpu 0.20 and libusb-package)"
MIN_DEPTH, MAX_DEPTH = 6, 10
UNAVAILABLE_MESSAGE = ("output=mesh is not available on this server: its optional Poisson meshing component is not "
                       "installed or cannot be loaded (the server log says why); ask for points instead")


def preload_libusb() -> str | None:
    """Make ``libusb-1.0.so.0`` loadable for open3d without a system package: when the system has none,
    load the copy that PyPI's ``libusb-package`` ships, globally (``RTLD_GLOBAL``), so the dynamic linker
    resolves open3d's dependency on it. Returns the file loaded, ``"system"``, or None when neither exists."""
    if ctypes.util.find_library("usb-1.0"):
        return "system"
    try:
        import libusb_package
    except ImportError:
        return None
    path = libusb_package.get_library_path() if hasattr(libusb_package, "get_library_path") else None
    if path is None:
        return None
    ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    return str(path)


@lru_cache(maxsize=1)
def _open3d():
    """The open3d module, or the reason it cannot be used (for the log: it names files)."""
    if importlib.util.find_spec("open3d") is None:
        return None, "open3d is not installed"
    try:
        preload_libusb()
    except OSError as exc:  # pragma: no cover - a broken libusb-package install
        log.warning("loading libusb-package's libusb failed: %s", exc)
    try:
        import open3d

        return open3d, None
    except (ImportError, OSError) as exc:  # e.g. libusb-1.0.so.0 missing
        return None, f"open3d is installed but cannot be imported ({exc})"


def available() -> bool:
    return _open3d()[0] is not None


def unavailable_reason() -> str | None:
    """Why ``output=mesh`` cannot run here (None when it can), with what to install: for logs and test skips."""
    mod, why = _open3d()
    return None if mod is not None else f"{why}; {INSTALL_HINT}"


def require() -> None:
    if _open3d()[0] is None:
        raise ApiError(501, UNAVAILABLE_MESSAGE, field="output", code="mesh_unavailable")


def reconstruct(points: np.ndarray, normals: np.ndarray, depth: int = 8, trim_quantile: float = 0.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Oriented points ``(n,3)`` -> ``vertices (m,3) float32``, ``faces (f,3) int32``, unit ``vertex normals``."""
    o3d, why = _open3d()
    if o3d is None:  # pragma: no cover - callers check require() first
        raise RuntimeError(why)
    if not MIN_DEPTH <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be in [{MIN_DEPTH}, {MAX_DEPTH}]")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64).reshape(-1, 3)))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64).reshape(-1, 3))
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=int(depth), scale=1.1,
                                                                           linear_fit=False, n_threads=1)
    dens = np.asarray(dens)
    if trim_quantile > 0 and len(dens):
        mesh.remove_vertices_by_mask(dens < np.quantile(dens, trim_quantile))
    return largest_component(np.asarray(mesh.vertices), np.asarray(mesh.triangles))


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge duplicate vertices, keep the largest edge-connected piece (Open3D's own clustering joins pieces
    that merely touch at a vertex), recompute area-weighted vertex normals."""
    import trimesh

    if len(faces) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32)
    tm = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    parts = tm.split(only_watertight=False)
    if len(parts) > 1:
        tm = max(parts, key=lambda m: len(m.faces))
    return (np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32),
            np.asarray(tm.vertex_normals, np.float32))
