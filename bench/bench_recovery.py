"""Joint-transform recovery from posed vertices: the vectorised ``JointRecovery`` against the per-pose loop
it replaced (kept below as ``reference_recover``), side by side in one run, on LBS-posed meshes of a bundle's
body (random walking poses, float32 vertices as a request sends them, one BLAS thread as the service runs).

Prints per pose: milliseconds for each (single pose and a batch), their ratio, and the largest difference of
the vertices the two sets of transforms skin (metres), and of the transforms themselves.

    python bench/bench_recovery.py --bundle export/default/skirt --poses 8
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from scipy import sparse
from threadpoolctl import threadpool_limits

from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose, preset_poses
from closet.model.ops.frames import FitResidual, JointRecovery, _skew, lbs_residual
from closet.model.ops.rotation import axis_angle_to_matrix_np


def kabsch(src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted rigid fit ``dst ≈ R src + t``. ``src, dst (N,3)``, ``w (N,)`` -> ``R (3,3)``, ``t (3,)``."""
    w = w / w.sum()
    cs, cd = w @ src, w @ dst
    H = ((src - cs) * w[:, None]).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, cd - R @ cs


def reference_recover(
    posed: np.ndarray,
    rest: np.ndarray,
    weights: np.ndarray,
    parents: list[int] | np.ndarray,
    iterations: int = 8,
    damping: float = 1e-6,
    tol: float = 1e-7,
    return_residual: bool = False,
) -> np.ndarray | tuple[np.ndarray, FitResidual]:
    """The per-pose loop as it was before the vectorisation (per-vertex sparse Jacobian, per-joint Kabsch)."""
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
            R = axis_angle_to_matrix_np(step[:, :3]) @ R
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


def _skin(b, A: np.ndarray) -> np.ndarray:
    T = (b.weights @ A[:, :, :3, :].reshape(A.shape[0], -1, 12)).reshape(A.shape[0], -1, 3, 4)
    return np.einsum("bvij,vj->bvi", T[..., :3], b.rest_vertices) + T[..., 3]


def _best(f, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default="export/default/skirt")
    ap.add_argument("--poses", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    threadpool_limits(1, "blas")
    b = load_bundle(args.bundle)
    rng = np.random.default_rng(0)
    walk = preset_poses()["walk"]
    pose = SMPLXPose.zeros(args.poses, b.body.body_joints)
    pose.global_orient[:] = rng.normal(size=(args.poses, 3)) * 0.3
    pose.body_pose[:] = walk.body_pose[0] + rng.normal(size=pose.body_pose.shape) * 0.15
    pose.transl[:] = rng.normal(size=(args.poses, 3)) * 0.1
    verts, _ = b.pose_to_body(pose)
    t0 = time.perf_counter()
    rec = JointRecovery(b.rest_vertices, b.weights, b.parents)
    setup = time.perf_counter() - t0
    ref = lambda v: reference_recover(v, b.rest_vertices, b.weights, b.parents, return_residual=True)
    new = lambda v: rec.recover(v, return_residual=True)
    A_ref, res_ref = ref(verts)
    A_new, res_new = new(verts)
    one_ref = _best(lambda: ref(verts[:1]), args.repeat)
    one_new = _best(lambda: new(verts[:1]), args.repeat)
    all_ref = _best(lambda: ref(verts), args.repeat) / args.poses
    all_new = _best(lambda: new(verts), args.repeat) / args.poses
    dv = float(np.abs(_skin(b, A_new) - _skin(b, A_ref)).max())
    dA = float(np.abs(A_new - A_ref).max())
    print(f"{platform.processor() or platform.machine()}, bundle {args.bundle} ({b.body.num_vertices} vertices, "
          f"{b.body.num_joints} joints), {args.poses} poses, best of {args.repeat}; JointRecovery set-up "
          f"{setup * 1e3:.0f} ms (once per body)")
    print()
    print("| | per-pose loop (before) | vectorised (after) | ratio |")
    print("|---|---|---|---|")
    print(f"| 1 pose (ms) | {one_ref * 1e3:.1f} | {one_new * 1e3:.1f} | {one_ref / one_new:.1f}x |")
    print(f"| {args.poses} poses, per pose (ms) | {all_ref * 1e3:.1f} | {all_new * 1e3:.1f} | {all_ref / all_new:.1f}x |")
    print(f"| fit residual RMS (m) | {res_ref.rms.max():.2e} | {res_new.rms.max():.2e} | |")
    print()
    print(f"largest difference, skinned vertices: {dv:.1e} m; transforms: {dA:.1e}")


if __name__ == "__main__":
    main()
