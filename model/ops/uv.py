"""UV layouts: rasterising a body's UV charts, UV position maps and sampling UV feature maps (POP baseline).

A UV layout is ``uv (T, 2)`` (u, v in [0, 1]) and ``uv_faces (F, 3)``: per triangle of the mesh, the UV index
of each corner (same triangle order as ``faces``; a vertex on a seam has several UVs).

Pixel convention (shared by every function here): a ``size x size`` UV image has **row 0 at v = 1** (v up,
image-style) and column 0 at u = 0. Pixel ``[row, col]`` covers ``u in [col, col+1] / W`` and
``v in [1 - (row+1)/H, 1 - row/H]``; its centre is::

    u = (col + 0.5) / W,    v = 1 - (row + 0.5) / H.

Surface points are ``(face_idx (M,), bary (M, 3))`` as in :mod:`closet.model.ops.sampling`. The UV map is
affine per triangle, so the barycentrics of a pixel centre inside a UV triangle are also the barycentrics of
the corresponding 3D surface point.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def pixel_centres(pixel, size: int) -> np.ndarray:
    """``pixel (P, 2)`` int ``[row, col]`` -> UV coordinates of the pixel centres ``(P, 2)`` float64."""
    p = _np(pixel).astype(np.float64)
    return np.stack([(p[:, 1] + 0.5) / size, 1.0 - (p[:, 0] + 0.5) / size], -1)


def rasterize_uv(uv, uv_faces, size: int, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pixel centre of a ``size x size`` UV image that lies inside a UV triangle.

    Vectorised over triangles: each triangle tests the pixel centres of its bounding box; a centre is
    inside when all three barycentrics are ``>= -eps`` (centres on a shared edge go to one triangle).
    Where triangles overlap (or share an edge) the lowest face index wins. Degenerate (zero-area) UV
    triangles cover nothing. Deterministic; the output is sorted by ``row * size + col``.

    Args:
        uv: ``(T, 2)`` UV coordinates in [0, 1] (numpy or torch).
        uv_faces: ``(F, 3)`` UV indices per triangle.
        size: image side in pixels.
    Returns:
        pixel ``(P, 2)`` int64 ``[row, col]``, face_idx ``(P,)`` int64, bary ``(P, 3)`` float32 (the pixel
        centre is ``sum_k bary[:, k] * uv[uv_faces[face_idx, k]]``).
    """
    uv = _np(uv).astype(np.float64)
    tri = uv[_np(uv_faces).astype(np.int64)]  # (F, 3, 2)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    e1, e2 = b - a, c - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # twice the signed UV area
    lo, hi = tri.min(1), tri.max(1)
    # pixel centres inside the box: (col + .5)/size in [umin, umax], 1 - (row + .5)/size in [vmin, vmax]
    c0 = np.maximum(np.ceil(lo[:, 0] * size - 0.5 - 1e-6), 0).astype(np.int64)
    c1 = np.minimum(np.floor(hi[:, 0] * size - 0.5 + 1e-6), size - 1).astype(np.int64)
    r0 = np.maximum(np.ceil((1.0 - hi[:, 1]) * size - 0.5 - 1e-6), 0).astype(np.int64)
    r1 = np.minimum(np.floor((1.0 - lo[:, 1]) * size - 0.5 + 1e-6), size - 1).astype(np.int64)
    nw, nh = np.maximum(c1 - c0 + 1, 0), np.maximum(r1 - r0 + 1, 0)
    n = np.where(np.abs(det) > 1e-20, nw * nh, 0)
    fid = np.repeat(np.arange(len(tri), dtype=np.int64), n)
    if fid.size == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0,), np.int64), np.zeros((0, 3), np.float32)
    local = np.arange(fid.size, dtype=np.int64) - np.repeat(np.cumsum(n) - n, n)  # index inside each box
    w = nw[fid]
    row = r0[fid] + local // w
    col = c0[fid] + local % w
    pu, pv = (col + 0.5) / size, 1.0 - (row + 0.5) / size
    du, dv = pu - a[fid, 0], pv - a[fid, 1]
    d = det[fid]
    b1 = (du * e2[fid, 1] - dv * e2[fid, 0]) / d
    b2 = (e1[fid, 0] * dv - e1[fid, 1] * du) / d
    b0 = 1.0 - b1 - b2
    inside = (b0 >= -eps) & (b1 >= -eps) & (b2 >= -eps)
    lin = (row * size + col)[inside]
    fid, bary = fid[inside], np.stack([b0, b1, b2], -1)[inside]
    order = np.lexsort((fid, lin))  # by pixel, then by face index
    lin, fid, bary = lin[order], fid[order], bary[order]
    first = np.ones(lin.size, bool)
    first[1:] = lin[1:] != lin[:-1]
    lin, fid, bary = lin[first], fid[first], bary[first]
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    return np.stack([lin // size, lin % size], -1), fid, bary.astype(np.float32)


def points_uv(uv, uv_faces, face_idx, bary):
    """UV coordinates of surface points.

    Args:
        uv: ``(T, 2)``; uv_faces: ``(F, 3)``; face_idx: ``(M,)``; bary: ``(M, 3)`` (numpy or torch, all alike).
    Returns:
        ``(M, 2)`` in ``uv``'s dtype (``sum_k bary[:, k] * uv[uv_faces[face_idx, k]]``).
    """
    if isinstance(uv, torch.Tensor):
        corners = uv[torch.as_tensor(uv_faces, device=uv.device).long()[torch.as_tensor(face_idx).long()]]
        return (corners * torch.as_tensor(bary, device=uv.device).to(uv.dtype)[..., None]).sum(-2)
    uv = np.asarray(uv)
    corners = uv[np.asarray(uv_faces, np.int64)[np.asarray(face_idx, np.int64)]]  # (M, 3, 2)
    return (corners * np.asarray(bary, uv.dtype)[..., None]).sum(-2)


def position_map(
    vertices: torch.Tensor, faces: torch.Tensor, pixel: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor,
    size: int,
) -> torch.Tensor:
    """The UV position map of a (posed) mesh: each covered pixel holds its surface point, zeros elsewhere.

    Dense and differentiable w.r.t. ``vertices``; no data-dependent control flow (traces with
    ``torch.export``): the points are scattered into a flat ``(B, 3, size*size)`` tensor.

    Args:
        vertices: ``(B, V, 3)``.
        faces: ``(F, 3)`` long (the mesh's faces; ``uv_faces`` are not needed here).
        pixel: ``(P, 2)`` long ``[row, col]``; face_idx: ``(P,)`` long; bary: ``(P, 3)`` (from :func:`rasterize_uv`).
        size: image side.
    Returns:
        ``(B, 3, size, size)`` in ``vertices``' dtype.
    """
    corners = faces[face_idx]  # (P, 3)
    b = bary.to(vertices.dtype)
    pts = (vertices[:, corners[:, 0]] * b[:, 0:1] + vertices[:, corners[:, 1]] * b[:, 1:2]
           + vertices[:, corners[:, 2]] * b[:, 2:3])  # (B, P, 3)
    B = vertices.shape[0]
    lin = (pixel[:, 0] * size + pixel[:, 1]).long()  # (P,)
    src = pts.transpose(1, 2)  # (B, 3, P)
    out = vertices.new_zeros(B, 3, size * size).scatter(2, lin[None, None].expand_as(src), src)
    return out.reshape(B, 3, size, size)


def uv_to_grid(uv: torch.Tensor) -> torch.Tensor:
    """UV in [0, 1] -> ``grid_sample`` coordinates in [-1, 1] (``align_corners=False``): ``x = 2u - 1``,
    ``y = 1 - 2v`` (v = 1 is the top row). A pixel centre maps exactly onto that pixel."""
    return torch.stack([2.0 * uv[..., 0] - 1.0, 1.0 - 2.0 * uv[..., 1]], -1)


def sample_uv_map(feature_map: torch.Tensor, uv: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Bilinear sampling of a UV feature map at UV coordinates (pixel convention of this module).

    Args:
        feature_map: ``(B, C, H, W)``.
        uv: ``(M, 2)`` (the same points for every batch item) or ``(B, M, 2)``.
        padding_mode: ``grid_sample``'s, for points within half a pixel of the image border.
    Returns:
        ``(B, M, C)``.
    """
    B = feature_map.shape[0]
    if uv.dim() == 2:
        uv = uv[None].expand(B, -1, -1)
    grid = uv_to_grid(uv.to(feature_map.dtype))[:, None]  # (B, 1, M, 2)
    out = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
    return out[:, :, 0].transpose(1, 2)  # (B, M, C)
