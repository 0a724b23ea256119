"""Triangle-mesh quantities in torch: face normals, areas, vertex normals. Batched, traceable."""

from __future__ import annotations

import torch


def face_vectors(vertices: torch.Tensor, faces: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Corner positions of every face: ``(..., V, 3)``, ``(F, 3)`` -> three ``(..., F, 3)`` tensors."""
    return vertices[..., faces[:, 0], :], vertices[..., faces[:, 1], :], vertices[..., faces[:, 2], :]


def face_normals(vertices: torch.Tensor, faces: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """``(..., V, 3)`` -> ``(..., F, 3)``; unnormalised normals have length ``2 * area``."""
    a, b, c = face_vectors(vertices, faces)
    n = torch.linalg.cross(b - a, c - a)
    if normalize:
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    return n


def face_areas(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """``(..., V, 3)`` -> ``(..., F)``."""
    return 0.5 * face_normals(vertices, faces, normalize=False).norm(dim=-1)


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals, ``(..., V, 3)`` -> ``(..., V, 3)`` unit vectors."""
    fn = face_normals(vertices, faces, normalize=False)  # (..., F, 3)
    out = torch.zeros_like(vertices)
    idx = faces.reshape(-1)  # (3F,)
    contrib = fn.unsqueeze(-2).expand(fn.shape[:-1] + (3, 3)).reshape(fn.shape[:-2] + (-1, 3))
    out = out.index_add(-2, idx, contrib)
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-20)
