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


def vertex_face_incidence(faces: torch.Tensor, num_vertices: int) -> torch.Tensor:
    """The faces around every vertex, ``(F, 3)`` -> ``(V, K)`` long, K the largest valence; empty slots hold
    ``F`` (one past the last face). A constant of the topology: build once, pass to :func:`vertex_normals`."""
    faces = torch.as_tensor(faces).long()
    F = faces.shape[0]
    vid = faces.reshape(-1)
    fid = torch.arange(F, device=faces.device).repeat_interleave(3)
    order = torch.argsort(vid, stable=True)
    vs, fs = vid[order], fid[order]
    counts = torch.bincount(vs, minlength=num_vertices)
    start = torch.cumsum(counts, 0) - counts
    pos = torch.arange(vs.numel(), device=faces.device) - start[vs]
    table = torch.full((num_vertices, max(int(counts.max()), 1)), F, dtype=torch.long, device=faces.device)
    table[vs, pos] = fs
    return table


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor, incidence: torch.Tensor | None = None) -> torch.Tensor:
    """Area-weighted vertex normals, ``(..., V, 3)`` -> ``(..., V, 3)`` unit vectors.

    Without ``incidence`` the face normals are scattered to their corners (``index_add``); with the
    ``(V, K)`` table of :func:`vertex_face_incidence` they are gathered per vertex instead -- the same sum,
    written with gathers only, which exports to ONNX with a dynamic batch (the scatter does not)."""
    fn = face_normals(vertices, faces, normalize=False)  # (..., F, 3)
    if incidence is not None:
        padded = torch.cat([fn, fn.new_zeros(fn.shape[:-2] + (1, 3))], -2)  # slot F: no face
        V, K = incidence.shape
        out = padded.index_select(-2, incidence.reshape(-1)).reshape(fn.shape[:-2] + (V, K, 3)).sum(-2)
    else:
        out = torch.zeros_like(vertices)
        idx = faces.reshape(-1)  # (3F,)
        contrib = fn.unsqueeze(-2).expand(fn.shape[:-1] + (3, 3)).reshape(fn.shape[:-2] + (-1, 3))
        out = out.index_add(-2, idx, contrib)
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def segment_crossings(p0: torch.Tensor, p1: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor,
                      chunk: int = 65536) -> torch.Tensor:
    """How many triangles each line segment passes through (Moller-Trumbore, both faces of a triangle).

    Args:
        p0, p1: ``(S, 3)`` segment end points.
        vertices: ``(V, 3)``; faces: ``(F, 3)`` long.
        chunk: faces per block (memory is ``S * chunk`` floats a few times over).
    Returns:
        ``(S,)`` long: the number of faces each segment meets between its end points. Segments parallel to a
        face's plane never meet it."""
    d = p1 - p0  # (S, 3)
    out = torch.zeros(p0.shape[0], dtype=torch.long)
    for s in range(0, faces.shape[0], chunk):
        a, b, c = face_vectors(vertices, faces[s:s + chunk])  # (F, 3) each
        e1, e2 = b - a, c - a
        pv = torch.linalg.cross(d[:, None].expand(-1, e2.shape[0], -1), e2[None].expand(d.shape[0], -1, -1))
        det = (e1[None] * pv).sum(-1)  # (S, F)
        ok = det.abs() > 1e-12 * (e1.norm(dim=-1) * e2.norm(dim=-1))[None] * d.norm(dim=-1)[:, None]
        inv = torch.where(ok, 1.0 / torch.where(ok, det, torch.ones_like(det)), torch.zeros_like(det))
        tv = p0[:, None] - a[None]  # (S, F, 3)
        u = (tv * pv).sum(-1) * inv
        qv = torch.linalg.cross(tv, e1[None].expand_as(tv))
        v = (d[:, None] * qv).sum(-1) * inv
        t = (e2[None] * qv).sum(-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1)
        out += hit.sum(1)
    return out
