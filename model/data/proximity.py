"""Closest points on triangles and on a fixed triangle mesh (numpy; no rtree needed).

The point-triangle kernel is trimesh's (:func:`trimesh.triangles.closest_point`, Ericson's Real-Time
Collision Detection 5.1.5), with the barycentric coordinates of its answer; :class:`MeshProximity` adds
the candidate search (a KD-tree over vertices and face centroids) and the inside/outside sign.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .mesh import face_normals_np


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of ``p (...,3)`` on triangles ``a, b, c (...,3)`` (broadcast against each other).
    Returns points ``(...,3)`` and barycentric coordinates ``(...,3)`` (float64, rows summing to 1).

    The points are trimesh's; the coordinates are those of the point in its triangle, clipped to the
    triangle (they are exact up to rounding) and, for a degenerate triangle whose coordinates are not
    defined, those of the triangle corner nearest the point."""
    from trimesh.triangles import closest_point, points_to_barycentric

    p, a, b, c = np.broadcast_arrays(*(np.asarray(x, np.float64) for x in (p, a, b, c)))
    shape = p.shape
    tri = np.stack([a, b, c], -2).reshape(-1, 3, 3)
    pts = p.reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(shape), np.zeros(shape)
    q = closest_point(tri, pts)
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = points_to_barycentric(tri, q)
    bad = ~np.isfinite(bary).all(1)
    bary = np.clip(np.nan_to_num(bary), 0.0, 1.0)
    if bad.any():  # zero-area triangle: the nearest corner
        corner = np.linalg.norm(tri[bad] - q[bad, None], axis=-1).argmin(1)
        bary[bad] = np.eye(3)[corner]
    bary /= bary.sum(1, keepdims=True)
    return q.reshape(shape), bary.reshape(shape)


class MeshProximity:
    """Closest points on a fixed triangle mesh: candidates from a KD-tree over vertices and face
    centroids, exact point-triangle distances over those candidates."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 12):
        self.V = np.asarray(vertices, np.float64)
        self.F = np.asarray(faces, np.int64)
        self.k = int(k)
        self.centroids = self.V[self.F].mean(1)
        self.tree_c = cKDTree(self.centroids)
        self.tree_v = cKDTree(self.V)
        # vertex -> incident faces, padded with -1
        vf = np.concatenate([np.stack([self.F[:, i], np.arange(len(self.F))], 1) for i in range(3)])
        vf = vf[np.argsort(vf[:, 0], kind="stable")]
        cnt = np.bincount(vf[:, 0], minlength=len(self.V))
        width = int(cnt.max())
        start = np.r_[0, np.cumsum(cnt)[:-1]]
        self.vface = -np.ones((len(self.V), width), np.int64)
        col = np.arange(len(vf)) - start[vf[:, 0]]
        self.vface[vf[:, 0], col] = vf[:, 1]
        self.fnormals = face_normals_np(self.V, self.F)

    def query(self, points: np.ndarray, chunk: int = 20000) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``points (n,3)`` -> (face_idx (n,), bary (n,3), closest (n,3), signed distance (n,)).

        The sign is negative inside: the face whose normal is most aligned with ``p - q`` among the
        faces sharing the closest point decides (a pseudo-normal test that is right at edges and
        vertices of a closed, consistently oriented mesh)."""
        P = np.asarray(points, np.float64)
        out_f = np.empty(len(P), np.int64)
        out_b = np.empty((len(P), 3))
        out_q = np.empty((len(P), 3))
        out_s = np.empty(len(P))
        for s in range(0, len(P), chunk):
            p = P[s : s + chunk]
            _, ic = self.tree_c.query(p, k=min(self.k, len(self.F)))
            ic = ic.reshape(len(p), -1)
            _, iv = self.tree_v.query(p, k=1)
            cand = np.concatenate([ic, self.vface[iv]], 1)
            cand = np.where(cand < 0, ic[:, :1], cand)
            tri = self.V[self.F[cand]]  # (m, K, 3, 3)
            q, b = closest_point_on_triangles(p[:, None], tri[:, :, 0], tri[:, :, 1], tri[:, :, 2])
            d = np.linalg.norm(q - p[:, None], axis=-1)  # (m, K)
            dmin = d.min(1, keepdims=True)
            # among (near-)ties, take the face whose normal best explains the offset
            diff = p[:, None] - q
            cosv = (diff * self.fnormals[cand]).sum(-1) / np.maximum(d, 1e-12)
            tie = d <= dmin + 1e-7
            score = np.where(tie, np.abs(cosv), -1.0)
            j = np.argmax(score, 1)
            r = np.arange(len(p))
            out_f[s : s + chunk] = cand[r, j]
            out_b[s : s + chunk] = b[r, j]
            out_q[s : s + chunk] = q[r, j]
            sign = np.where(cosv[r, j] < 0, -1.0, 1.0)
            out_s[s : s + chunk] = sign * d[r, j]
        return out_f, out_b, out_q, out_s
