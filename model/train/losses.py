"""CloSET's training loss (paper Sec. 3.3 and Supp. "Training"), on CPU-friendly nearest neighbours.

``L = lambda_p L_p + lambda_n L_n + lambda_rgl L_rgl`` with

* ``L_p`` - the Chamfer distance of Eq. 4: squared L2 from each predicted point to its nearest scan point,
  averaged, plus the same from each scan point to its nearest predicted point (point-to-point both ways;
  note POP's *metric* uses point-to-plane for the prediction-to-scan side, see :mod:`.metrics`);
* ``L_n`` - L1 between each predicted unit normal and the normal of its nearest scan point (Eq. 5),
  averaged over points *and components* (POP's ``F.l1_loss`` convention, identical to the metric's
  ``normal_l1``); the paper switches it on from epoch 250 of 400, the trainer at the fraction
  ``TrainConfig.normal_start`` of its epochs (the one schedule; ``closet_loss`` takes ``use_normal``);
* ``L_rgl = mean(r^2) + lambda_pd mean((r^p)^2) + lambda_gc mean(phi_gc^2)``, each ``mean`` taken over *every
  element*: ``r`` and ``r^p (B, M, 3)`` over batch, points and the three components, the garment codes
  ``phi_gc (B, V, C)`` over batch, vertices and channels. These are POP's definitions (``torch.mean(r**2)``
  and ``torch.mean(code**2)``), for which the reused weights are calibrated: POP's ``w_rgl = 2e3`` is our
  ``lambda_rgl`` and its ``w_latent_rgl = 1`` is our ``lambda_rgl x lambda_gc``; the per-point squared norm
  ``mean_i ||r_i||^2`` would be 3x stronger, the per-vertex ``mean_v ||phi_gc(v)||^2`` C x (``code_dim``,
  64). ``r`` is the total and ``r^p`` the pose-dependent displacement *in metres* (world axes, ``T s r``;
  POP's ``rgl_len`` is on the transformed residual too). No data term on the garment template (the paper
  found it makes templates noisy).

Weights are the paper's: ``lambda_p = 2e4, lambda_n = 0.1, lambda_rgl = 2e3, lambda_pd = 1, lambda_gc = 5e-4``.

Nearest neighbours: exact ``scipy.spatial.cKDTree`` queries on detached float64 copies give the indices
(no gradient needed for an argmin); the distances are then recomputed in torch with a gather, so
gradients flow to both point sets.

Point subsampling for speed: the trainer need not use all points every step. Typical: ``M`` predicted
points drawn fresh each step with :func:`closet.model.ops.sampling.sample_random` (e.g. 10K-20K instead
of the 50K used for evaluation) and ``K`` scan points drawn at random from the 40K of the frame with
:func:`subsample_scan` (e.g. 10K-20K). Both Chamfer directions are means, so their scale does not depend
on ``M`` and ``K``; only the variance does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

__all__ = [
    "LossWeights",
    "nn_indices",
    "point_tree",
    "chamfer_loss",
    "normal_loss",
    "regularization",
    "closet_loss",
    "subsample_scan",
    "template_loss",
    "smoothness_loss",
]


@dataclass
class LossWeights:
    """The paper's loss weights (Supp. "Training") and the normal-loss schedule.

    ``lambda_rgl`` and ``lambda_gc`` weigh the element-wise means of :func:`regularization` (POP's scale)."""

    lambda_p: float = 2e4
    lambda_n: float = 0.1
    lambda_rgl: float = 2e3
    lambda_pd: float = 1.0
    lambda_gc: float = 5e-4
    #: weight of :func:`smoothness_loss` (ours; 0 in the paper): neighbouring query points move alike
    lambda_smooth: float = 0.0
    #: weight of the learned query skinning's pull towards the body's weights
    #: (:meth:`closet.model.network.closet.ClosetModel.skin_regulariser`; learned-skinning networks only)
    lambda_skin: float = 1.0


def _np64(x: torch.Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


def point_tree(points: torch.Tensor) -> cKDTree:
    """The KD-tree of one point set ``(K, 3)`` that :func:`nn_indices` searches (float64 coordinates)."""
    return cKDTree(_np64(points))


@torch.no_grad()
def nn_indices(a: torch.Tensor, b: torch.Tensor, trees: Sequence[cKDTree] | None = None) -> torch.Tensor:
    """For every point of ``a (B, N, 3)`` the index of its nearest point in ``b (B, K, 3)``: ``(B, N)`` long
    (exact KD-tree search, no gradient).

    ``trees``: optional :func:`point_tree` of each ``b[i]``, built beforehand. A frame's whole scan is
    constant over training, so the trainer builds its tree once instead of every step; the answer is
    the same."""
    if a.dim() != 3 or b.dim() != 3 or a.shape[0] != b.shape[0]:
        raise ValueError(f"expected (B,N,3) and (B,K,3), got {tuple(a.shape)} and {tuple(b.shape)}")
    if trees is not None and (len(trees) != b.shape[0] or any(t.n != b.shape[1] for t in trees)):
        raise ValueError(f"need one tree of {b.shape[1]} points per batch item ({b.shape[0]})")
    A = _np64(a)
    if trees is None:
        trees = [point_tree(x) for x in b]
    out = np.empty(a.shape[:2], dtype=np.int64)
    for i in range(a.shape[0]):
        _, out[i] = trees[i].query(A[i], k=1, workers=-1)
    return torch.from_numpy(out).to(a.device)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x (B, K, C)``, ``idx (B, N)`` -> ``(B, N, C)``."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


def chamfer_loss(pred: torch.Tensor, gt: torch.Tensor, gt_trees: Sequence[cKDTree] | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``L_p`` (Eq. 4): mean squared distance pred -> nearest gt plus gt -> nearest pred, averaged over
    the batch.

    Args:
        pred: ``(B, M, 3)`` predicted points (differentiable); gt: ``(B, K, 3)`` scan points.
        gt_trees: optional prebuilt :func:`point_tree` of each ``gt[i]``.
    Returns:
        ``(loss, idx_p2g (B, M), idx_g2p (B, K))``; ``idx_p2g`` is what :func:`normal_loss` needs.
    """
    idx_p2g = nn_indices(pred, gt, gt_trees)
    idx_g2p = nn_indices(gt, pred)
    d_p2g = ((pred - _gather(gt, idx_p2g)) ** 2).sum(-1).mean(-1)
    d_g2p = ((gt - _gather(pred, idx_g2p)) ** 2).sum(-1).mean(-1)
    return (d_p2g + d_g2p).mean(), idx_p2g, idx_g2p


def normal_loss(pred_n: torch.Tensor, gt_n: torch.Tensor, nn_idx: torch.Tensor) -> torch.Tensor:
    """``L_n`` (Eq. 5): mean over points and components of ``|n_i - n_gt[nn(i)]|``.

    ``pred_n (B, M, 3)`` unit normals, ``gt_n (B, K, 3)``, ``nn_idx (B, M)`` (pred -> nearest gt)."""
    return (pred_n - _gather(gt_n, nn_idx)).abs().mean()


def regularization(
    r: torch.Tensor, r_p: torch.Tensor | None, garment_code: torch.Tensor | None, lambda_pd: float = 1.0, lambda_gc: float = 5e-4
) -> torch.Tensor:
    """``L_rgl = mean(r^2) + lambda_pd mean(r_p^2) + lambda_gc mean(garment_code^2)``, every ``mean`` over all
    elements of its tensor (POP's ``torch.mean(x**2)``, the scale the paper's weights are calibrated for).

    ``r, r_p (B, M, 3)`` (metres; pass ``r_p=None`` to drop the pose term, e.g. without ETD);
    ``garment_code (B, V, C)`` the batch's codes (or None)."""
    out = (r**2).mean()
    if r_p is not None and lambda_pd:
        out = out + lambda_pd * (r_p**2).mean()
    if garment_code is not None and lambda_gc:
        out = out + lambda_gc * (garment_code**2).mean()
    return out


def closet_loss(
    out: dict[str, torch.Tensor],
    gt_points: torch.Tensor,
    gt_normals: torch.Tensor | None,
    garment_code: torch.Tensor | None,
    weights: LossWeights | None = None,
    use_normal: bool = False,
    pose_reg: bool = True,
    normal_ref: tuple[torch.Tensor, torch.Tensor] | None = None,
    normal_ref_trees: Sequence[cKDTree] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The full loss on one batch.

    Args:
        out: the model's output dict (``points``, ``normals``, ``offset``, ``offset_p``; see
            :meth:`closet.model.network.closet.ClosetModel.pose_branch`).
        gt_points, gt_normals: ``(B, K, 3)`` scan points and unit normals (normals only needed with
            ``use_normal``).
        garment_code: ``(B, V, C)`` the batch's garment codes (``model.garment_code(outfit_idx)``).
        weights: :class:`LossWeights` (paper defaults).
        use_normal: include ``lambda_n L_n`` (the trainer switches it on at ``TrainConfig.normal_start``).
        pose_reg: include the ``lambda_pd`` term (pass ``model.config.etd``: without ETD ``r^p = r``).
        normal_ref: optional ``(points (B, K', 3), normals (B, K', 3))`` in which L_n looks up each predicted
            point's nearest scan normal, e.g. the whole scan when ``gt_points`` is a subset for speed (the
            paper uses whole scans; a 4K subset puts the nearest point ~2 cm away, often on another part
            of the surface). Default: ``gt_points`` / ``gt_normals``.
        normal_ref_trees: optional prebuilt :func:`point_tree` of each ``normal_ref`` point set.
    Returns:
        ``(total, terms)`` with ``total = lambda_p L_p + lambda_n L_n + lambda_rgl L_rgl`` and detached
        ``terms``: ``chamfer`` (L_p, m^2), ``normal`` (L_n, 0 when off), ``rgl`` (the unweighted L_rgl of
        :func:`regularization`, means over every element, with ``weights.lambda_pd`` and
        ``weights.lambda_gc`` inside), ``total``.
    """
    w = weights or LossWeights()
    lp, idx_p2g, _ = chamfer_loss(out["points"], gt_points)
    total = w.lambda_p * lp
    if use_normal:
        if gt_normals is None:
            raise ValueError("use_normal needs gt_normals")
        if normal_ref is not None:
            ref_pts, ref_n = normal_ref
            ln = normal_loss(out["normals"], ref_n, nn_indices(out["points"], ref_pts, normal_ref_trees))
        else:
            ln = normal_loss(out["normals"], gt_normals, idx_p2g)
        total = total + w.lambda_n * ln
    else:
        ln = lp.new_zeros(())
    rgl = regularization(out["offset"], out["offset_p"] if pose_reg else None, garment_code, w.lambda_pd, w.lambda_gc)
    total = total + w.lambda_rgl * rgl
    terms = {"chamfer": lp.detach(), "normal": ln.detach(), "rgl": rgl.detach(), "total": total.detach()}
    return total, terms


def subsample_scan(
    points: torch.Tensor, normals: torch.Tensor | None, k: int, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A random subset of ``k`` scan points (the same subset for every batch item): ``(B, N, 3)`` ->
    ``(B, k, 3)`` (returned unchanged when ``k >= N``)."""
    n = points.shape[-2]
    if k >= n:
        return points, normals
    sel = torch.randperm(n, generator=generator)[:k].to(points.device)
    return points.index_select(-2, sel), (None if normals is None else normals.index_select(-2, sel))


def template_loss(template_pts: torch.Tensor, template_n: torch.Tensor, ref_pts: torch.Tensor, ref_n: torch.Tensor,
                  ref_trees: Sequence[cKDTree] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The garment template's data term on a rest reference (the rest garment scanned with the exposed rest body,
    :func:`closet.model.data.scan.rest_scan`): ``(L_p, L_n)`` of the template points ``(B, M, 3)`` and their unit
    normals against reference points and normals ``(B, K, 3)``, the same Chamfer (Eq. 4) and normal L1 (Eq. 5)
    as a frame's, in rest space. ``ref_trees``: prebuilt :func:`point_tree` of each ``ref_pts[i]``."""
    lp, idx_p2g, _ = chamfer_loss(template_pts, ref_pts, ref_trees)
    return lp, normal_loss(template_n, ref_n, idx_p2g)


def smoothness_loss(offset: torch.Tensor, rest_points: torch.Tensor) -> torch.Tensor:
    """Neighbouring query points move alike: the mean over queries of ``||o_i - o_nn(i)||^2`` (m^2), ``o = x - p^u``
    the predicted offset ``(B, M, 3)`` (metres, world axes) and ``nn(i)`` the query nearest to ``i`` on the rest
    body ``rest_points (M, 3)`` (other than itself). A cloud of flakes, where neighbours land centimetres apart,
    pays for it; a garment surface, whose offset varies slowly over the body, hardly does."""
    with torch.no_grad():
        _, idx = point_tree(rest_points).query(_np64(rest_points), k=2, workers=-1)
    nn = torch.from_numpy(idx[:, 1]).to(offset.device)
    return ((offset - offset.index_select(1, nn)) ** 2).sum(-1).mean()
