"""Triangle-mesh helpers (numpy/scipy) for building garment templates: edges, areas and normals, vertex
adjacency, boundary loops and components, conforming midpoint refinement (also to a target vertex count),
tangential relaxation, Taubin smoothing, loop smoothing and per-vertex weight diffusion.

Normals come from the shared torch ops in :mod:`closet.model.ops.mesh` (one concept, one place); closest
points on a mesh are in :mod:`closet.model.data.proximity`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """``(F,3)`` -> unique undirected edges ``(E,2)``, each row sorted, rows sorted."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    v = np.asarray(vertices, np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def face_normals_np(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit face normals through the shared torch op (float64)."""
    import torch

    from ..ops.mesh import face_normals

    return face_normals(torch.as_tensor(np.asarray(vertices, np.float64)), torch.as_tensor(np.asarray(faces, np.int64))).numpy()


def vertex_normals_np(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals through the shared torch op (one concept, one place)."""
    import torch

    from ..ops.mesh import vertex_normals

    return vertex_normals(torch.as_tensor(np.asarray(vertices, np.float64)), torch.as_tensor(np.asarray(faces, np.int64))).numpy()


def adjacency(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency ``(n,n)``."""
    e = unique_edges(faces)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n))
    return A.tocsr()


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Vertex indices of each boundary loop (edges used by one face), as connected components."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    b = uniq[counts == 1]
    if len(b) == 0:
        return []
    verts = np.unique(b)
    remap = -np.ones(int(f.max()) + 1, np.int64)
    remap[verts] = np.arange(len(verts))
    g = sp.coo_matrix((np.ones(len(b)), (remap[b[:, 0]], remap[b[:, 1]])), shape=(len(verts), len(verts)))
    ncomp, lab = sp.csgraph.connected_components(g, directed=False)
    return [verts[lab == k] for k in range(ncomp)]


def largest_component(faces: np.ndarray) -> np.ndarray:
    """Boolean mask over faces of the largest face-connected (through shared vertices) component."""
    f = np.asarray(faces, np.int64)
    n = int(f.max()) + 1
    A = adjacency(f, n)
    _, lab = sp.csgraph.connected_components(A, directed=False)
    counts = np.bincount(lab[f[:, 0]], minlength=lab.max() + 1)
    return lab[f[:, 0]] == int(np.argmax(counts))


def compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop unreferenced vertices: returns (vertices, faces, kept original indices)."""
    used = np.unique(faces)
    remap = -np.ones(len(vertices), np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[faces], used


def refine(vertices: np.ndarray, faces: np.ndarray, max_edge: float, max_rounds: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Split every edge longer than ``max_edge`` at its midpoint until none is left (conforming: a face
    with 1, 2 or 3 split edges becomes 2, 3 or 4 faces, so no T-junctions). Orientation is kept."""
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    for _ in range(max_rounds):
        e = np.sort(np.stack([F, np.roll(F, -1, axis=1)], -1).reshape(-1, 2), axis=1)  # (3F,2): (v_k, v_k+1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        L = np.linalg.norm(V[uniq[:, 0]] - V[uniq[:, 1]], axis=1)
        split = L > max_edge
        if not split.any():
            break
        mid_id = -np.ones(len(uniq), np.int64)
        mid_id[split] = len(V) + np.arange(int(split.sum()))
        V = np.concatenate([V, 0.5 * (V[uniq[split, 0]] + V[uniq[split, 1]])])
        M = mid_id[inv].reshape(-1, 3)  # midpoint of edge k (v_k -> v_k+1) or -1
        marks = M >= 0
        nm = marks.sum(1)
        out = [F[nm == 0]]
        # one split edge: roll so it is edge 0
        sel = np.nonzero(nm == 1)[0]
        if len(sel):
            s = np.argmax(marks[sel], 1)
            idx = (s[:, None] + np.arange(3)[None]) % 3
            f = np.take_along_axis(F[sel], idx, 1)
            m0 = np.take_along_axis(M[sel], idx, 1)[:, 0]
            out += [np.stack([f[:, 0], m0, f[:, 2]], 1), np.stack([m0, f[:, 1], f[:, 2]], 1)]
        # two split edges: roll so the unsplit one is edge 2
        sel = np.nonzero(nm == 2)[0]
        if len(sel):
            u = np.argmin(marks[sel], 1)
            s = (u + 1) % 3
            idx = (s[:, None] + np.arange(3)[None]) % 3
            f = np.take_along_axis(F[sel], idx, 1)
            m = np.take_along_axis(M[sel], idx, 1)
            a, b, c, m0, m1 = f[:, 0], f[:, 1], f[:, 2], m[:, 0], m[:, 1]
            # split the quad (a, m0, m1, c) along its shorter diagonal
            d1 = np.linalg.norm(V[a] - V[m1], axis=1)
            d2 = np.linalg.norm(V[m0] - V[c], axis=1)
            q = d1 <= d2
            t1 = np.where(q[:, None], np.stack([a, m0, m1], 1), np.stack([a, m0, c], 1))
            t2 = np.where(q[:, None], np.stack([a, m1, c], 1), np.stack([m0, m1, c], 1))
            out += [np.stack([m0, b, m1], 1), t1, t2]
        sel = np.nonzero(nm == 3)[0]
        if len(sel):
            f, m = F[sel], M[sel]
            out += [
                np.stack([f[:, 0], m[:, 0], m[:, 2]], 1),
                np.stack([m[:, 0], f[:, 1], m[:, 1]], 1),
                np.stack([m[:, 2], m[:, 1], f[:, 2]], 1),
                np.stack([m[:, 0], m[:, 1], m[:, 2]], 1),
            ]
        F = np.concatenate(out)
    return V, F


def relax(vertices: np.ndarray, faces: np.ndarray, iterations: int = 5, step: float = 0.5, fixed: np.ndarray | None = None) -> np.ndarray:
    """Tangential Laplacian relaxation: evens out the triangles without shrinking the surface."""
    V = np.asarray(vertices, np.float64).copy()
    n = len(V)
    A = adjacency(faces, n)
    deg = np.asarray(A.sum(1)).reshape(-1)
    W = sp.diags(1.0 / np.maximum(deg, 1)) @ A
    keep = np.zeros(n, bool)
    if fixed is not None:
        keep[fixed] = True
    for loop in boundary_loops(faces):
        keep[loop] = True
    for _ in range(iterations):
        nrm = vertex_normals_np(V, faces)
        d = W @ V - V
        d -= (d * nrm).sum(1, keepdims=True) * nrm
        d[keep] = 0.0
        V += step * d
    return V


def taubin(vertices: np.ndarray, faces: np.ndarray, iterations: int = 10, lamb: float = 0.5, mu: float = -0.53,
           fixed: np.ndarray | None = None) -> np.ndarray:
    """Taubin (lambda|mu) smoothing with uniform weights; ``fixed`` vertices do not move."""
    V = np.asarray(vertices, np.float64).copy()
    n = len(V)
    A = adjacency(faces, n)
    deg = np.asarray(A.sum(1)).reshape(-1)
    W = sp.diags(1.0 / np.maximum(deg, 1)) @ A
    mask = np.ones((n, 1))
    if fixed is not None:
        mask[fixed] = 0.0
    for _ in range(iterations):
        V += lamb * mask * (W @ V - V)
        V += mu * mask * (W @ V - V)
    return V


def smooth_loop(vertices: np.ndarray, loop_order: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Smooth the positions of an ordered closed loop of vertices along the loop (1-2-1 filter)."""
    V = np.asarray(vertices, np.float64).copy()
    p = V[loop_order]
    for _ in range(iterations):
        p = 0.25 * np.roll(p, 1, 0) + 0.5 * p + 0.25 * np.roll(p, -1, 0)
    V[loop_order] = p
    return V


def order_loop(faces: np.ndarray, loop: np.ndarray) -> np.ndarray:
    """Order the vertices of one boundary loop by walking its boundary edges."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    b = uniq[counts == 1]
    inloop = np.isin(b[:, 0], loop) & np.isin(b[:, 1], loop)
    b = b[inloop]
    nbr: dict[int, list[int]] = {}
    for a, c in b.tolist():
        nbr.setdefault(a, []).append(c)
        nbr.setdefault(c, []).append(a)
    start = int(min(nbr))
    order, prev, cur = [start], -1, start
    while True:
        nxt = [x for x in nbr[cur] if x != prev]
        if not nxt or nxt[0] == start or len(order) > len(nbr):
            break
        prev, cur = cur, nxt[0]
        order.append(cur)
    return np.asarray(order, np.int64)


def refine_to_count(V: np.ndarray, F: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Refine by bisection on the edge length so the vertex count lands near ``target``."""
    if target <= len(V):
        return V, F
    e = unique_edges(F)
    L = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    lo, hi = np.log(L.max() * 0.05), np.log(L.max() * 1.0001)
    best = (abs(len(V) - target), V, F)
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        V2, F2 = refine(V, F, float(np.exp(mid)))
        err = abs(len(V2) - target)
        if err < best[0]:
            best = (err, V2, F2)
        if len(V2) > target:
            lo = mid
        else:
            hi = mid
        if err <= 0.01 * target:
            break
    return best[1], best[2]


def diffuse_weights(weights: np.ndarray, vertices: np.ndarray, faces: np.ndarray, sigma: float,
                    fixed: np.ndarray | None = None) -> np.ndarray:
    """Heat-diffuse per-vertex weights over the garment by about ``sigma`` metres (Jacobi averaging;
    the iteration count follows from the mean edge length, so the result barely depends on resolution)."""
    if sigma <= 0:
        return weights
    e = unique_edges(faces)
    h = float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean())
    iters = int(np.ceil(2.0 * (sigma / max(h, 1e-6)) ** 2))
    A = adjacency(faces, len(vertices))
    deg = np.asarray(A.sum(1)).reshape(-1)
    Wm = sp.diags(1.0 / np.maximum(deg, 1)) @ A
    w = np.asarray(weights, np.float64).copy()
    w0 = w.copy()
    for _ in range(iters):
        w = 0.5 * w + 0.5 * (Wm @ w)
        if fixed is not None:
            w[fixed] = w0[fixed]
    return w / np.maximum(w.sum(1, keepdims=True), 1e-12)
