"""Joint transforms recovered from posed vertices alone (numpy; the serving path has no torch).

A request may carry only posed body vertices ``(V,3)``. CloSET needs the body's local frames, i.e. the
rest-to-posed joint transforms ``A_j`` that LBS would have used. We recover them in two steps:

1. per-joint weighted Procrustes (Kabsch) between the rest and posed positions of the vertices the joint
   dominates, which is exact for rigidly attached vertices and a good start for the rest;
2. Gauss-Newton on all rigid transforms at once, minimising ``sum_v || sum_j w_vj A_j [r_v;1] - y_v ||^2``,
   with a small Levenberg damping so joints that their vertices do not constrain stay near the start.

On meshes posed by LBS (no correctives) the recovered transforms reproduce the vertices to ~1e-6 m; the
frames are then ``sum_j w_vj R_j`` exactly as for pose-parameter requests (``ops.lbs.vertex_rotations``).

Nothing in the fit says whether the mesh *was* an LBS posing of this body: another body shape, another
vertex order, noise or pose correctives still give transforms, just wrong ones. :func:`lbs_residual` (the
LBS reconstruction error of transforms against vertices) is what tells them apart, for recovered and for
given transforms alike.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import sparse


class FitResidual(NamedTuple):
    """How far ``sum_j w_vj A_j [r_v;1]`` lies from the given vertices, in metres, per pose: ``rms`` is the
    root mean square over vertices of the per-vertex distance, ``max`` the largest distance. Arrays ``(B,)``,
    or 0-d for unbatched input."""

    rms: np.ndarray
    max: np.ndarray


def lbs_residual(posed: np.ndarray, rest: np.ndarray, weights: np.ndarray, joint_transforms: np.ndarray) -> FitResidual:
    """The LBS reconstruction error of ``joint_transforms`` against ``posed`` (float64).

    Args:
        posed: ``(B,V,3)`` or ``(V,3)`` posed vertices.
        rest: ``(V,3)`` rest vertices; ``weights``: ``(V,J)`` skinning weights.
        joint_transforms: ``(B,J,4,4)`` or ``(J,4,4)`` rest-to-posed transforms ``A_j``.
    Returns:
        :class:`FitResidual` of the per-vertex distances ``|| sum_j w_vj A_j [r_v;1] - y_v ||``.
    """
    y = np.asarray(posed, np.float64)
    A = np.asarray(joint_transforms, np.float64)
    single = y.ndim == 2
    if single:
        y, A = y[None], A[None]
    r = np.asarray(rest, np.float64)
    W = np.asarray(weights, np.float64)
    V, J = W.shape
    if y.shape[1:] != (V, 3) or r.shape != (V, 3) or A.shape != (y.shape[0], J, 4, 4):
        raise ValueError(f"lbs_residual: vertices {y.shape}, rest {r.shape}, weights {W.shape} and transforms "
                         f"{A.shape} do not fit together")
    with np.errstate(over="ignore", invalid="ignore"):
        T = (W @ A[:, :, :3, :].reshape(A.shape[0], J, 12)).reshape(A.shape[0], V, 3, 4)  # (B,V,3,4)
        pred = np.einsum("bvij,vj->bvi", T[..., :3], r) + T[..., 3]
        d2 = ((pred - y) ** 2).sum(-1)  # (B,V)
        rms, mx = np.sqrt(d2.mean(-1)), np.sqrt(d2.max(-1))
    rms = np.where(np.isnan(rms), np.inf, rms)  # non-finite transforms fit nothing
    mx = np.where(np.isnan(mx), np.inf, mx)
    return FitResidual(rms[0], mx[0]) if single else FitResidual(rms, mx)


def kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted rigid fit ``dst ≈ R src + t``. ``src, dst (N,3)``, ``w (N,)`` -> ``R (3,3)``, ``t (3,)``."""
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cd - R @ cs


def _so3_exp(w: np.ndarray) -> np.ndarray:
    """``(J,3)`` -> ``(J,3,3)`` Rodrigues."""
    th = np.linalg.norm(w, axis=-1)[:, None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-12
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


def _skew(q: np.ndarray) -> np.ndarray:
    K = np.zeros(q.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -q[..., 2], q[..., 1], -q[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = q[..., 2], -q[..., 1], q[..., 0]
    return K


def recover_joint_transforms(
    posed: np.ndarray,
    rest: np.ndarray,
    weights: np.ndarray,
    parents: list[int] | np.ndarray,
    iterations: int = 8,
    damping: float = 1e-6,
    tol: float = 1e-7,
    return_residual: bool = False,
) -> np.ndarray | tuple[np.ndarray, FitResidual]:
    """Rigid rest-to-posed joint transforms from posed vertices.

    Args:
        posed: ``(B,V,3)`` or ``(V,3)`` posed vertices (same topology as ``rest``).
        rest: ``(V,3)`` rest vertices (after shape; for SMPL-X the shaped template).
        weights: ``(V,J)`` skinning weights.
        parents: ``(J,)`` joint tree (a joint with no vertex of its own inherits its parent's transform).
        iterations: at most this many Gauss-Newton steps. They stop once every residual is below ``tol``
            metres, or once a step changes no joint by more than ``tol`` (radians / metres). From float32
            vertices the residual cannot fall below their rounding (~1e-7 m), so before the step test the
            8 steps always ran; measured on the full Anny body, 5 now reach the same transforms (steps
            shrink ~10x per iteration: 0.38, 0.05, 7e-4, 2e-6, 2e-8). A residual floor alone stops too
            early: rotations of joints with few vertices barely move them.
        return_residual: also return the :class:`FitResidual` of the recovered transforms against ``posed``
            (:func:`lbs_residual`): the fit succeeds on any mesh, and only the residual says whether the mesh
            was an LBS posing of this body.
    Returns:
        ``(B,J,4,4)`` (or ``(J,4,4)`` for unbatched input) float64 rigid transforms, and with
        ``return_residual`` the residual per pose.
    """
    posed = np.asarray(posed, np.float64)
    single = posed.ndim == 2
    if single:
        posed = posed[None]
    rest = np.asarray(rest, np.float64)
    W = np.asarray(weights, np.float64)
    V, J = W.shape
    if posed.shape[1:] != (V, 3) or rest.shape != (V, 3):
        raise ValueError(f"posed vertices must be (B,{V},3) for this body, got {posed.shape}")
    # sparse weights: the K largest per vertex
    K = int(min(J, max(1, (W > 0).sum(1).max())))
    idx = np.argsort(-W, axis=1)[:, :K]  # (V,K)
    wk = np.take_along_axis(W, idx, 1)  # (V,K)
    # sparsity pattern of the (3V, 6J) Jacobian: row 3v+a, column 6j+i for the K joints of vertex v
    r6 = np.arange(6)
    nz = np.broadcast_to((wk > 0)[:, :, None, None], (V, K, 3, 6)).reshape(-1)
    jac_rows = np.broadcast_to((np.arange(V)[:, None, None, None] * 3 + np.arange(3)[:, None]), (V, K, 3, 6)).reshape(-1)[nz]
    jac_cols = np.broadcast_to(idx[:, :, None, None] * 6 + r6, (V, K, 3, 6)).reshape(-1)[nz]

    out = np.zeros((posed.shape[0], J, 4, 4))
    for b, y in enumerate(posed):
        R = np.repeat(np.eye(3)[None], J, 0)
        t = np.zeros((J, 3))
        have = np.zeros(J, bool)
        for j in range(J):
            for thr in (0.5, 0.2, 0.05):
                m = W[:, j] > thr
                if m.sum() >= 4:
                    R[j], t[j] = kabsch(rest[m], y[m], W[m, j])
                    have[j] = True
                    break
            if not have[j] and j > 0:
                R[j], t[j] = R[parents[j]], t[parents[j]]
        for _ in range(iterations):
            q = np.einsum("vkab,vb->vka", R[idx], rest)  # (V,K,3) R_j r_v
            pred = (wk[..., None] * (q + t[idx])).sum(1)
            e = y - pred  # (V,3)
            if np.abs(e).max() < tol:
                break
            # Jacobian blocks: d pred_v / d (omega_j, delta_j) = w_vj [-[q_vj]x, I]  (V,K,3,6)
            Jb = np.concatenate([-_skew(q), np.broadcast_to(np.eye(3), q.shape + (3,))], -1) * wk[..., None, None]
            Jm = sparse.csr_matrix((Jb.reshape(-1)[nz], (jac_rows, jac_cols)), shape=(3 * V, 6 * J))
            H = (Jm.T @ Jm).toarray()
            g = Jm.T @ e.reshape(-1)
            lam = damping * max(np.trace(H) / (6 * J), 1e-12)
            step = np.linalg.solve(H + lam * np.eye(6 * J), g).reshape(J, 6)
            R = _so3_exp(step[:, :3]) @ R
            t = t + step[:, 3:]
            if np.abs(step).max() < tol:  # converged (radians / metres): one more residual would not move
                break
        out[b, :, :3, :3] = R
        out[b, :, :3, 3] = t
        out[b, :, 3, 3] = 1.0
    if return_residual:
        res = lbs_residual(posed, rest, W, out)
        return (out[0], FitResidual(res.rms[0], res.max[0])) if single else (out, res)
    return out[0] if single else out
