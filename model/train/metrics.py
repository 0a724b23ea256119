"""Evaluation metrics as POP computes them: the one module used by training, evaluation and benchmarks.

Definitions (POP's ``test_seen_clo``; paper Sec. 4 "evaluation"; docs/method.md):

* ``s2m`` - mean over the **scan** points of the squared distance to the nearest predicted point (m^2);
* ``m2s`` - mean over the **predicted** points of the squared **point-to-plane** distance to the nearest
  scan point, ``((g_nn(x) - x) . n_gt_nn(x))^2`` (m^2), using that scan point's normal;
* ``chamfer = s2m + m2s`` (m^2; the sum of the two directions, not their average);
* ``normal_l1`` - for every predicted point, the L1 difference between its unit normal and the normal of
  its nearest scan point, **averaged over the three components** (POP uses ``F.l1_loss``, a mean over
  ``N x 3`` elements, i.e. ``sum_k |dn_k| / 3`` per point), then over the points;
* ``m2s_p2p`` - (extra) the point-to-point version of ``m2s``, mean squared distance from each predicted
  point to its nearest scan point;
* ``outliers`` - (extra) the fraction of predicted points farther than ``OUTLIER_DISTANCE`` (3 cm) from
  their nearest scan point: stray points that a mean hides. Given the scan's labels (0 skin, > 0 garment),
  ``outliers_garment`` and ``outliers_skin`` are the same fraction among the predicted points whose nearest
  scan point is garment, or skin (NaN where a frame has none).

The paper reports Chamfer in units of 1e-4 m^2 and the normal metric in units of 1e-1; :func:`summarize`
applies those scales. "Max" is the largest per-frame value over the test frames.

Nearest neighbours come from ``scipy.spatial.cKDTree`` with ``workers=-1``: exact, and fast on CPU, where a
chunked ``torch.cdist`` is far slower and its fp32 matmul trick returns wrong neighbours.
Inputs are numpy arrays; everything is accumulated in float64.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["CHAMFER_SCALE", "NORMAL_SCALE", "OUTLIER_DISTANCE", "nearest", "chamfer_pop", "summarize", "evaluate_frames"]

#: paper display scales: Chamfer in 1e-4 m^2, normal discrepancy in 1e-1
CHAMFER_SCALE = 1e4
NORMAL_SCALE = 10.0
#: metres from the nearest scan point beyond which a predicted point counts as an outlier
OUTLIER_DISTANCE = 0.03

_SCALES = {
    "chamfer": CHAMFER_SCALE,
    "s2m": CHAMFER_SCALE,
    "m2s": CHAMFER_SCALE,
    "m2s_p2p": CHAMFER_SCALE,
    "normal_l1": NORMAL_SCALE,
}


def _as_points(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name} must be a non-empty (N,3) array, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return a


def nearest(queries: np.ndarray, points: np.ndarray, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Exact nearest neighbour of every query among ``points``: ``(dist (Q,), idx (Q,) int64)``.

    Pass a prebuilt ``tree`` over ``points`` to reuse it (e.g. a ground-truth scan queried every epoch)."""
    t = cKDTree(points) if tree is None else tree
    d, i = t.query(queries, k=1, workers=-1)
    return d, i.astype(np.int64)


def chamfer_pop(
    pred_pts: np.ndarray,
    pred_n: np.ndarray | None,
    gt_pts: np.ndarray,
    gt_n: np.ndarray,
    gt_labels: np.ndarray | None = None,
) -> dict[str, float]:
    """POP's per-frame metrics (see the module docstring), in SI units (m^2 and plain normal L1).

    Args:
        pred_pts: ``(M, 3)`` predicted points; pred_n: ``(M, 3)`` their unit normals, or None (then
            ``normal_l1`` is NaN).
        gt_pts: ``(K, 3)`` scan points; gt_n: ``(K, 3)`` their unit normals (needed for ``m2s``).
        gt_labels: optional ``(K,)`` scan labels (0 skin, > 0 garment) for the split outlier fractions.
    Returns:
        ``dict(s2m, m2s, chamfer, normal_l1, m2s_p2p, outliers)`` as Python floats, plus
        ``outliers_garment`` and ``outliers_skin`` with ``gt_labels``.
    """
    P = _as_points(pred_pts, "pred_pts")
    G = _as_points(gt_pts, "gt_pts")
    GN = _as_points(gt_n, "gt_n")
    if GN.shape != G.shape:
        raise ValueError("gt_n must have the shape of gt_pts")
    # scan -> prediction (point to point)
    _, i_g2p = nearest(G, P)
    d = G - P[i_g2p]
    s2m = float(np.einsum("ij,ij->i", d, d).mean())
    # prediction -> scan: point to plane with the nearest scan point's normal
    d_p2g, i_p2g = nearest(P, G)
    e = G[i_p2g] - P
    m2s = float((np.einsum("ij,ij->i", e, GN[i_p2g]) ** 2).mean())
    m2s_p2p = float(np.einsum("ij,ij->i", e, e).mean())
    if pred_n is None:
        nl1 = float("nan")
    else:
        PN = _as_points(pred_n, "pred_n")
        if PN.shape != P.shape:
            raise ValueError("pred_n must have the shape of pred_pts")
        nl1 = float(np.abs(PN - GN[i_p2g]).mean())
    far = d_p2g > OUTLIER_DISTANCE
    out = {"s2m": s2m, "m2s": m2s, "chamfer": s2m + m2s, "normal_l1": nl1, "m2s_p2p": m2s_p2p,
           "outliers": float(far.mean())}
    if gt_labels is not None:
        lab = np.asarray(gt_labels).reshape(-1)
        if lab.shape[0] != G.shape[0]:
            raise ValueError(f"gt_labels must have one label per scan point ({G.shape[0]}), got {lab.shape[0]}")
        garment = lab[i_p2g] > 0
        for name, sel in (("outliers_garment", garment), ("outliers_skin", ~garment)):
            out[name] = float(far[sel].mean()) if sel.any() else float("nan")
    return out


def summarize(per_frame: Iterable[dict[str, float]], scaled: bool = True) -> dict:
    """Mean and max over frames of every metric in the per-frame dicts.

    With ``scaled=True`` (default) values are in the paper's reporting units: Chamfer terms x1e4
    (i.e. in 1e-4 m^2), normal L1 x10 (in 1e-1). Every frame counts once (POP weights outfits by their
    frame count, which is the same thing for a flat list of frames). NaN entries (no normals) stay NaN.

    Returns ``{"mean": {...}, "max": {...}, "n_frames": N, "units": {...}}``.
    """
    frames: Sequence[dict[str, float]] = list(per_frame)
    if not frames:
        raise ValueError("summarize needs at least one frame")
    keys = [k for k in frames[0] if all(k in f for f in frames)]
    mean, mx, units = {}, {}, {}
    for k in keys:
        v = np.array([float(f[k]) for f in frames], dtype=np.float64)
        s = _SCALES.get(k, 1.0) if scaled else 1.0
        if k.startswith("outliers_") and not np.isnan(v).all():  # frames without that label do not count
            v = v[~np.isnan(v)]
        mean[k] = float(v.mean() * s)
        mx[k] = float(v.max() * s)
        if k in _SCALES:
            units[k] = (
                ("1e-4 m^2" if _SCALES[k] == CHAMFER_SCALE else "1e-1")
                if scaled
                else ("m^2" if _SCALES[k] == CHAMFER_SCALE else "1")
            )
        elif k.startswith("outliers"):
            units[k] = "fraction of predicted points"
    return {"mean": mean, "max": mx, "n_frames": len(frames), "units": units}


def evaluate_frames(pred_pts, pred_n, gt_pts, gt_n) -> list[dict[str, float]]:
    """:func:`chamfer_pop` over a batch/sequence: arrays ``(T, M, 3)`` / ``(T, K, 3)`` or lists of
    per-frame arrays (point counts may differ between frames). ``pred_n`` may be None."""
    T = len(pred_pts)
    if len(gt_pts) != T or len(gt_n) != T or (pred_n is not None and len(pred_n) != T):
        raise ValueError("every input needs the same number of frames")
    return [chamfer_pop(pred_pts[t], None if pred_n is None else pred_n[t], gt_pts[t], gt_n[t]) for t in range(T)]
