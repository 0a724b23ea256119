"""Points on a triangle mesh as (face index, barycentric coordinates), and evaluation at those points.

A surface point is ``p = b0 * v[f0] + b1 * v[f1] + b2 * v[f2]`` with ``b >= 0``, ``sum b = 1``. Because the
point is attached to the mesh, the same ``(face_idx, bary)`` evaluates on the rest mesh, on any posed
mesh and on any per-vertex quantity (features, skinning weights, local frames) - CloSET's continuous
surface (Eq. 2).
"""

from __future__ import annotations

import torch

from .mesh import face_areas, vertex_normals


def _faces_by_area(vertices: torch.Tensor, faces: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Invert the cumulative-area distribution at ``u`` in [0, 1) ``(M,)`` -> face indices ``(M,)``."""
    areas = face_areas(vertices.double(), faces)
    cdf = torch.cumsum(areas, 0)
    cdf = cdf / cdf[-1]
    return torch.searchsorted(cdf, u.double(), right=True).clamp_max(faces.shape[0] - 1)


def _fold_to_triangle(r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
    """Two uniform numbers in [0,1) -> uniform barycentric coordinates ``(M, 3)`` (parallelogram fold)."""
    flip = (r1 + r2) > 1.0
    r1 = torch.where(flip, 1.0 - r1, r1)
    r2 = torch.where(flip, 1.0 - r2, r2)
    return torch.stack([1.0 - r1 - r2, r1, r2], -1)


def sample_random(
    vertices: torch.Tensor, faces: torch.Tensor, n: int, seed: int | torch.Generator = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Area-uniform random points.

    Args:
        vertices: ``(V, 3)`` mesh (usually the rest template).
        faces: ``(F, 3)`` long.
        n: number of points.
        seed: an int seed or a ``torch.Generator`` (for a fresh draw every training step).
    Returns:
        face_idx ``(n,)`` long, bary ``(n, 3)`` float32.
    """
    gen = seed if isinstance(seed, torch.Generator) else torch.Generator().manual_seed(int(seed))
    u = torch.rand(n, generator=gen, dtype=torch.float64)
    r = torch.rand(n, 2, generator=gen, dtype=torch.float64)
    fidx = _faces_by_area(vertices, faces, u)
    return fidx, _fold_to_triangle(r[:, 0], r[:, 1]).float()


def sample_fixed(vertices: torch.Tensor, faces: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A deterministic, evenly spread set of ``n`` points (no RNG involved).

    Faces are chosen by stratified inversion of the area CDF at ``(i + 0.5) / n`` and positions inside a
    face by the R2 low-discrepancy sequence, so the set depends only on the mesh and ``n``.
    Returns face_idx ``(n,)`` long, bary ``(n, 3)`` float32.
    """
    i = torch.arange(n, dtype=torch.float64)
    fidx = _faces_by_area(vertices, faces, (i + 0.5) / n)
    g = 1.32471795724474602596  # plastic number: R2 sequence
    r1 = torch.frac(0.5 + i / g)
    r2 = torch.frac(0.5 + i / (g * g))
    return fidx, _fold_to_triangle(r1, r2).float()


def blend(values: torch.Tensor, corners: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """A weighted sum of three per-vertex values per point: the one gather behind every evaluation at points.

    Args:
        values: ``(..., V, C)``.
        corners: ``(M, 3)`` vertex indices per point (a face's corners, or a point's nearest vertices), or
            ``(B, M, 3)`` with ``values (B, V, C)`` for a different set per batch item.
        weights: ``(M, 3)`` or ``(B, M, 3)``, matching ``corners``.
    Returns:
        ``(..., M, C)``.
    """
    w = weights.to(values.dtype)[..., None]  # (..., M, 3, 1)
    if corners.dim() == 2:
        out = values.index_select(-2, corners[:, 0]) * w[:, 0]
        out = out + values.index_select(-2, corners[:, 1]) * w[:, 1]
        return out + values.index_select(-2, corners[:, 2]) * w[:, 2]
    B, M = corners.shape[:2]
    idx = corners.reshape(B, M * 3, 1).expand(-1, -1, values.shape[-1])
    picked = torch.gather(values.expand(B, -1, -1), 1, idx).reshape(B, M, 3, -1)
    return (picked * w).sum(2)


def interpolate(values: torch.Tensor, faces: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """Barycentric interpolation of per-vertex values.

    Args:
        values: ``(..., V, C)``.
        faces: ``(F, 3)``.
        face_idx: ``(M,)``; bary: ``(M, 3)``.
    Returns:
        ``(..., M, C...)``.
    """
    return blend(values, faces[face_idx], bary)


def three_nn(coarse, fine):
    """The 3 nearest ``coarse`` points of every ``fine`` point and their inverse-distance weights
    ``1/(d + 1e-8)``, normalised (PointNet++'s feature propagation): numpy ``coarse (N, 3)``, ``fine (M, 3)``
    -> indices ``(M, 3)`` int64, weights ``(M, 3)`` float64. With fewer than 3 coarse points the nearest
    repeats with weight 0."""
    import numpy as np
    from scipy.spatial import cKDTree

    k = min(3, coarse.shape[0])
    d, idx = cKDTree(coarse).query(fine, k=k)
    d = d.reshape(len(fine), k)
    idx = idx.reshape(len(fine), k)
    w = 1.0 / (d + 1e-8)
    w = w / w.sum(1, keepdims=True)
    if k < 3:
        idx = np.concatenate([idx, np.repeat(idx[:, :1], 3 - k, 1)], 1)
        w = np.concatenate([w, np.zeros((len(fine), 3 - k))], 1)
    return idx.astype(np.int64), w


def interpolate_matrices(values: torch.Tensor, faces: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """Barycentric blend of per-vertex matrices ``(..., V, R, C)`` -> ``(..., M, R, C)``."""
    flat = values.flatten(-2)
    return interpolate(flat, faces, face_idx, bary).unflatten(-1, values.shape[-2:])


def surface_points(
    vertices: torch.Tensor, faces: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions and smooth unit normals at surface points.

    Args:
        vertices: ``(..., V, 3)``.
    Returns:
        points ``(..., M, 3)``, normals ``(..., M, 3)`` (interpolated area-weighted vertex normals).
    """
    p = interpolate(vertices, faces, face_idx, bary)
    n = interpolate(vertex_normals(vertices, faces), faces, face_idx, bary)
    return p, n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def sample_surface_np(vertices, faces, n: int, seed: int = 0):
    """numpy in, numpy out: ``n`` area-uniform random points with smooth unit normals on a mesh,
    ``(n,3)`` and ``(n,3)`` float32 (:func:`sample_random` + :func:`surface_points`)."""
    import numpy as np

    if n <= 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    v = torch.as_tensor(np.asarray(vertices, np.float32))
    f = torch.as_tensor(np.asarray(faces, np.int64))
    fi, b = sample_random(v, f, n, seed)
    p, nn = surface_points(v, f, fi, b)
    return p.numpy(), nn.numpy()
