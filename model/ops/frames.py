"""Joint transforms recovered from posed vertices alone (numpy; the serving path has no torch).

A request may carry only posed body vertices ``(V,3)``. CloSET needs the body's local frames, i.e. the
rest-to-posed joint transforms ``A_j`` that LBS would have used. We recover them in two steps:

1. per-joint weighted Procrustes (Kabsch) between the rest and posed positions of the vertices the joint
   dominates, which is exact for rigidly attached vertices and a good start for the rest;
2. Gauss-Newton on all rigid transforms at once, minimising ``sum_v || sum_j w_vj A_j [r_v;1] - y_v ||^2``,
   with a small Levenberg damping so joints that their vertices do not constrain stay near the start.

Both steps are vectorised over joints and poses, and never touch a per-vertex Jacobian: with
``q_vj = R_j r_v`` every sum over vertices in the normal equations is a rotation of a pose-independent
moment of the rest mesh (``sum_v w_vj w_vk r_v r_v^T``, ``sum_v w_vj w_vk r_v``, ``sum_v w_vj w_vk``), computed
once per body by :class:`JointRecovery`, plus two per-pose moments of the posed vertices
(``sum_v w_vj r_v y_v^T``, ``sum_v w_vj y_v``). A Gauss-Newton step then costs O(J^2) work and one dense
(6J x 6J) solve per pose, whatever the vertex count.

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

from .rotation import axis_angle_to_matrix_np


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


def _skew(q: np.ndarray) -> np.ndarray:
    K = np.zeros(q.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -q[..., 2], q[..., 1], -q[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = q[..., 2], -q[..., 1], q[..., 0]
    return K


def _cross_of(M: np.ndarray) -> np.ndarray:
    """``(...,3,3)`` sums of outer products ``sum a b^T`` -> ``(...,3)`` the sums of ``a x b``."""
    return np.stack([M[..., 1, 2] - M[..., 2, 1], M[..., 2, 0] - M[..., 0, 2], M[..., 0, 1] - M[..., 1, 0]], -1)


def _outer_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a (V,3)``, ``b (V,3)`` or ``(B,V,3)`` -> ``(V, B*9)`` columns ``a_x b_y`` (row-major ``x,y`` per pose)."""
    b = b if b.ndim == 3 else b[None]
    prod = a[None, :, :, None] * b[:, :, None, :]  # (B,V,3,3)
    return prod.transpose(1, 0, 2, 3).reshape(a.shape[0], -1)


class JointRecovery:
    """Joint-transform recovery for one body, with everything that does not depend on the pose computed
    once (build it once per body and call :meth:`recover` per request; :func:`recover_joint_transforms` is
    the one-call form).

    Args:
        rest: ``(V,3)`` rest vertices (after shape; for SMPL-X the shaped template).
        weights: ``(V,J)`` skinning weights.
        parents: ``(J,)`` joint tree (a joint with no vertex of its own starts from its parent's transform).
    """

    #: Kabsch start: the vertices a joint dominates, at the first weight threshold leaving at least 4 of them
    THRESHOLDS = (0.5, 0.2, 0.05)

    def __init__(self, rest: np.ndarray, weights: np.ndarray, parents: list[int] | np.ndarray):
        r = np.asarray(rest, np.float64)
        W = np.asarray(weights, np.float64)
        V, J = W.shape
        if r.shape != (V, 3):
            raise ValueError(f"rest vertices {r.shape} and weights {W.shape} do not fit together")
        self.rest, self.weights, self.parents = r, W, [int(p) for p in parents]
        self.V, self.J = V, J
        self._WT = np.ascontiguousarray(W.T)  # (J,V): sums over vertices as matrix products (numpy only)
        # Kabsch: per joint, its dominated vertices with normalised weights
        rows, cols, vals = [], [], []
        self.have = np.zeros(J, bool)
        for j in range(J):
            col = W[:, j]
            for thr in self.THRESHOLDS:
                m = np.flatnonzero(col > thr)
                if len(m) >= 4:
                    rows.append(np.full(len(m), j))
                    cols.append(m)
                    vals.append(col[m] / col[m].sum())
                    self.have[j] = True
                    break
        self._K = np.zeros((J, V))  # (J,V) normalised Kabsch weights
        for j, m, w in zip(rows, cols, vals):
            self._K[j[0], m] = w
        self._cs = self._K @ r  # (J,3) weighted rest centroids
        # pose-independent moments of the Gauss-Newton normal equations
        self._s = self._WT @ W  # (J,J)      sum_v w_vj w_vk
        self._m = np.stack([(self._WT @ (W * r[:, a:a + 1])) for a in range(3)], -1)  # (J,J,3)  ... r_v
        C = np.empty((J, J, 3, 3))
        for a in range(3):
            for b in range(a, 3):
                C[:, :, a, b] = C[:, :, b, a] = self._WT @ (W * (r[:, a] * r[:, b])[:, None])
        self._C = C  # (J,J,3,3) sum_v w_vj w_vk r_v r_v^T
        self._mT = np.ascontiguousarray(self._m.transpose(0, 2, 1))  # (J,3,J)

    def initial(self, posed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-joint Kabsch for every pose at once: ``posed (B,V,3)`` -> ``R (B,J,3,3)``, ``t (B,J,3)``."""
        B, J = posed.shape[0], self.J
        cd = (self._K @ posed.transpose(1, 0, 2).reshape(self.V, -1)).reshape(J, B, 3).transpose(1, 0, 2)
        S = (self._K @ _outer_cols(self.rest, posed)).reshape(J, B, 3, 3).transpose(1, 0, 2, 3)
        H = S - self._cs[None, :, :, None] * cd[:, :, None, :]  # weighted cross-covariance (weights sum to 1)
        U, _, Vt = np.linalg.svd(H)
        Vm = np.swapaxes(Vt, -1, -2)
        d = np.sign(np.linalg.det(Vm @ np.swapaxes(U, -1, -2)))
        D = np.broadcast_to(np.eye(3), H.shape).copy()
        D[..., 2, 2] = d
        R = Vm @ D @ np.swapaxes(U, -1, -2)
        t = cd - np.einsum("bjxa,ja->bjx", R, self._cs)
        R[:, ~self.have] = np.eye(3)
        t[:, ~self.have] = 0.0
        for j in np.flatnonzero(~self.have):  # parents come first in the joint order
            if j > 0:
                R[:, j], t[:, j] = R[:, self.parents[j]], t[:, self.parents[j]]
        return R, t

    def _normal_equations(self, R: np.ndarray, t: np.ndarray, Y: np.ndarray, z: np.ndarray):
        """``H (B,6J,6J)`` and ``g (B,6J)`` of the Gauss-Newton step at ``R, t``, from the moments."""
        B, J = R.shape[0], self.J
        CR = self._C[None] @ np.swapaxes(R, -1, -2)[:, None]  # (B,J,J,3,3) C_jk R_k^T
        G = R[:, :, None] @ CR  # sum_v w w q_vj q_vk^T
        Rm = np.einsum("njxa,jka->njkx", R, self._m)  # sum_v w w q_vj
        I3 = np.eye(3)
        Hb = np.empty((B, J, J, 6, 6))
        Hb[..., :3, :3] = np.trace(G, axis1=-2, axis2=-1)[..., None, None] * I3 - np.swapaxes(G, -1, -2)
        Hb[..., :3, 3:] = _skew(Rm)
        Hb[..., 3:, :3] = -_skew(np.swapaxes(Rm, 1, 2))
        Hb[..., 3:, 3:] = self._s[None, :, :, None, None] * I3
        H = Hb.transpose(0, 1, 3, 2, 4).reshape(B, 6 * J, 6 * J)
        # sum_v w_vj r_v e_v^T and sum_v w_vj e_v with e_v = y_v - sum_k w_vk (R_k r_v + t_k)
        P = Y - CR.sum(2) - self._mT[None] @ t[:, None]  # sum_k m_jk t_k^T
        e_sum = z - self._s[None] @ t - Rm.sum(1)
        g = np.concatenate([_cross_of(R @ P), e_sum], -1).reshape(B, 6 * J)
        return H, g

    def recover(self, posed: np.ndarray, iterations: int = 8, damping: float = 1e-6, tol: float = 1e-7,
                return_residual: bool = False) -> np.ndarray | tuple[np.ndarray, FitResidual]:
        """Rigid rest-to-posed joint transforms from posed vertices; see :func:`recover_joint_transforms`."""
        posed = np.asarray(posed, np.float64)
        single = posed.ndim == 2
        if single:
            posed = posed[None]
        if posed.shape[1:] != (self.V, 3):
            raise ValueError(f"posed vertices must be (B,{self.V},3) for this body, got {posed.shape}")
        B, J = posed.shape[0], self.J
        R, t = self.initial(posed)
        Y = (self._WT @ _outer_cols(self.rest, posed)).reshape(J, B, 3, 3).transpose(1, 0, 2, 3)
        z = (self._WT @ posed.transpose(1, 0, 2).reshape(self.V, -1)).reshape(J, B, 3).transpose(1, 0, 2)
        active = np.arange(B)
        eye = np.eye(6 * J)
        for _ in range(iterations):
            H, g = self._normal_equations(R[active], t[active], Y[active], z[active])
            lam = damping * np.maximum(np.trace(H, axis1=1, axis2=2) / (6 * J), 1e-12)
            with np.errstate(over="ignore", invalid="ignore"):
                step = np.linalg.solve(H + lam[:, None, None] * eye, g[..., None])[..., 0].reshape(-1, J, 6)
            R[active] = axis_angle_to_matrix_np(step[..., :3].reshape(-1, 3)).reshape(-1, J, 3, 3) @ R[active]
            t[active] = t[active] + step[..., 3:]
            # converged (radians / metres): one more step would not move; non-finite steps stop too
            active = active[~(np.abs(step).reshape(len(active), -1).max(1) < tol) & np.isfinite(step).all((1, 2))]
            if not len(active):
                break
        out = np.zeros((B, J, 4, 4))
        out[:, :, :3, :3] = R
        out[:, :, :3, 3] = t
        out[:, :, 3, 3] = 1.0
        if return_residual:
            res = lbs_residual(posed, self.rest, self.weights, out)
            return (out[0], FitResidual(res.rms[0], res.max[0])) if single else (out, res)
        return out[0] if single else out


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
    """Rigid rest-to-posed joint transforms from posed vertices (one call; for repeated calls on one body
    build a :class:`JointRecovery` once and call its ``recover``).

    Args:
        posed: ``(B,V,3)`` or ``(V,3)`` posed vertices (same topology as ``rest``).
        rest: ``(V,3)`` rest vertices (after shape; for SMPL-X the shaped template).
        weights: ``(V,J)`` skinning weights.
        parents: ``(J,)`` joint tree (a joint with no vertex of its own inherits its parent's transform).
        iterations: at most this many Gauss-Newton steps. A pose stops once a step changes none of its
            joints by more than ``tol`` (radians / metres); Gauss-Newton converges quadratically near the
            solution, so a handful of steps usually suffice. A residual floor
            cannot be the test: from float32 vertices the residual stays at their rounding (~1e-7 m), and
            rotations of joints with few vertices barely move it.
        return_residual: also return the :class:`FitResidual` of the recovered transforms against ``posed``
            (:func:`lbs_residual`): the fit succeeds on any mesh, and only the residual says whether the mesh
            was an LBS posing of this body.
    Returns:
        ``(B,J,4,4)`` (or ``(J,4,4)`` for unbatched input) float64 rigid transforms, and with
        ``return_residual`` the residual per pose.
    """
    return JointRecovery(rest, weights, parents).recover(posed, iterations=iterations, damping=damping, tol=tol,
                                                         return_residual=return_residual)
