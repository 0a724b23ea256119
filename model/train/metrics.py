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
applies those scales (and shows the garment measures' distances in mm). "Max" is the largest per-frame value over the test frames.

Garment measures (extras, where the data knows its garment meshes; docs/results/skirt_template.md uses them):

* :func:`template_coverage` - a learned garment template (rest space) against the rest garment scanned with
  the exposed rest body (:func:`closet.model.data.scan.rest_scan`): the point-to-point Chamfer both ways and
  the share of the rest garment's points farther than 1 cm and 2 cm from every template point (how much of
  the garment the template does not hold, so that the pose decoder must rebuild it in every pose);
* :func:`garment_thickness` - for the predicted points whose nearest scan point is garment, the p50 and p90
  of their distance to the true garment **surface** (point to triangle, trimesh): how thick the predicted
  garment layer is, which a nearest-sample distance understates by the scan's spacing;
* :func:`mesh_distance` - the p90 distance from a mesh's surface (seeded area-uniform samples) to a point
  set: a Poisson mesh of the prediction against the truth scan, beside the truth scan's own Poisson mesh.

Nearest neighbours come from ``scipy.spatial.cKDTree`` with ``workers=-1``: exact, and fast on CPU, where a
chunked ``torch.cdist`` is far slower and its fp32 matmul trick returns wrong neighbours.
Inputs are numpy arrays; everything is accumulated in float64.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from ..ops.labels import surface_distance  # the one closest-point-on-a-mesh distance (trimesh)

__all__ = ["CHAMFER_SCALE", "NORMAL_SCALE", "OUTLIER_DISTANCE", "nearest", "chamfer_pop", "summarize", "evaluate_frames",
           "template_coverage", "surface_distance", "garment_thickness", "mesh_distance", "COVERAGE_DISTANCES"]

#: paper display scales: Chamfer in 1e-4 m^2, normal discrepancy in 1e-1
CHAMFER_SCALE = 1e4
NORMAL_SCALE = 10.0
#: metres from the nearest scan point beyond which a predicted point counts as an outlier
OUTLIER_DISTANCE = 0.03
#: metres from the template beyond which a rest-garment point counts as not held by it (:func:`template_coverage`)
COVERAGE_DISTANCES = (0.01, 0.02)

_SCALES = {
    "chamfer": CHAMFER_SCALE,
    "s2m": CHAMFER_SCALE,
    "m2s": CHAMFER_SCALE,
    "m2s_p2p": CHAMFER_SCALE,
    "normal_l1": NORMAL_SCALE,
    "thickness_p50": 1e3,
    "thickness_p90": 1e3,
    "poisson_p90": 1e3,
}
#: the display unit of each scale, and of the same value unscaled
_UNITS = {CHAMFER_SCALE: ("1e-4 m^2", "m^2"), NORMAL_SCALE: ("1e-1", "1"), 1e3: ("mm", "m")}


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
        if (k.startswith("outliers_") or k.startswith("thickness_")) and not np.isnan(v).all():
            # frames without that label (or without predicted garment points) do not count
            v = v[~np.isnan(v)]
        mean[k] = float(v.mean() * s)
        mx[k] = float(v.max() * s)
        if k in _SCALES:
            units[k] = _UNITS[_SCALES[k]][0 if scaled else 1]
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


def template_coverage(template_pts: np.ndarray, ref_pts: np.ndarray, ref_labels: np.ndarray) -> dict[str, float]:
    """A garment template ``(M,3)`` against a labelled rest reference ``(K,3)``, ``(K,)`` (0 skin, > 0 garment):
    ``chamfer`` (mean squared point-to-point distance both ways, m^2), ``far_1cm`` / ``far_2cm`` (the share of the
    reference's garment points farther than 1 / 2 cm from every template point) and ``far_2cm_skin`` (the same
    for its exposed skin, for context)."""
    T = _as_points(template_pts, "template_pts")
    R = _as_points(ref_pts, "ref_pts")
    lab = np.asarray(ref_labels).reshape(-1)
    if lab.shape[0] != R.shape[0]:
        raise ValueError(f"ref_labels must have one label per reference point ({R.shape[0]}), got {lab.shape[0]}")
    d_r2t, _ = nearest(R, T)
    d_t2r, _ = nearest(T, R)
    garment = lab > 0
    if not garment.any():
        raise ValueError("the reference has no garment points")
    out = {"chamfer": float((d_r2t**2).mean() + (d_t2r**2).mean())}
    for dist in COVERAGE_DISTANCES:
        out[f"far_{round(dist * 100)}cm"] = float((d_r2t[garment] > dist).mean())
    out["far_2cm_skin"] = float((d_r2t[~garment] > 0.02).mean()) if (~garment).any() else float("nan")
    return out


def garment_thickness(pred_pts: np.ndarray, gt_pts: np.ndarray, gt_labels: np.ndarray, garment_vertices: np.ndarray,
                      garment_faces: np.ndarray) -> dict[str, float]:
    """``thickness_p50`` / ``thickness_p90`` (m): over the predicted points whose nearest scan point is garment, the
    median and 90th percentile of their distance to the true garment mesh; NaN when no predicted point is
    nearest to garment."""
    P = _as_points(pred_pts, "pred_pts")
    _, idx = nearest(P, _as_points(gt_pts, "gt_pts"))
    on_garment = np.asarray(gt_labels).reshape(-1)[idx] > 0
    if not on_garment.any():
        return {"thickness_p50": float("nan"), "thickness_p90": float("nan")}
    d = surface_distance(P[on_garment], garment_vertices, garment_faces)
    p50, p90 = np.percentile(d, [50, 90])
    return {"thickness_p50": float(p50), "thickness_p90": float(p90)}


def mesh_distance(vertices: np.ndarray, faces: np.ndarray, ref_pts: np.ndarray, samples: int = 50_000, seed: int = 0,
                  quantile: float = 90.0) -> float:
    """The ``quantile``-th percentile (m) of the distance from ``samples`` seeded area-uniform points of a mesh's
    surface to their nearest point of ``ref_pts (K,3)``; NaN for an empty mesh."""
    if len(faces) == 0:
        return float("nan")
    from ..ops.sampling import sample_surface_np

    pts, _ = sample_surface_np(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), samples, seed)
    d, _ = nearest(np.asarray(pts, np.float64), _as_points(ref_pts, "ref_pts"))
    return float(np.percentile(d, quantile))
