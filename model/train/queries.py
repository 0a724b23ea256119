"""Choosing a bundle's query points by how reliably they land on the training scans.

A bundle bakes a fixed set of query points on the body surface (``closet.export.build.query_points``: stratified
samples in a seeded random order). Under a loose garment some body points have no garment surface of their own:
under a skirt the inner thighs' points must reach a front or a back panel that moves with neither thigh, and
they land off the surface in many poses, as the scatter below the hips that the renders show. Which points do
so is a property of the body region and the outfit, the same on unseen motions as on the training ones.

:func:`reliable_queries` takes ``oversample x n`` candidate points (in the bundle's seeded order), scores each by
:func:`outlier_rates` over training frames (the share of frames in which it lands farther than ``radius`` from the
frame's scan) and keeps the ``n`` that do so least, in the candidates' order. It chooses among the network's own
points and changes no prediction. The paper bakes every point (``closet export`` without
``--reliable-queries``). Measured in docs/results/skirt_template.md.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from .evaluate import predict
from .frames import gravity_of, transforms_of

#: a point farther than this from the frame's scan is an outlier (the evaluation's outlier radius)
OUTLIER_RADIUS = 0.03


@torch.no_grad()
def outlier_rates(model, frames: dict, face_idx: torch.Tensor, bary: torch.Tensor, radius: float = OUTLIER_RADIUS,
                  progress: bool = False) -> np.ndarray:
    """Per query point, the share of ``frames`` (the dict of :func:`closet.model.train.trainer.load_frames`) in
    which the network's point lies farther than ``radius`` metres from the frame's scan: ``(M,)`` float64."""
    n = len(frames["names"])
    if n == 0:
        raise ValueError("outlier_rates needs at least one frame")
    counts = np.zeros(len(face_idx))
    steps = range(n)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="query reliability", unit="frame")
    for i in steps:
        sl = slice(i, i + 1)
        p, _ = predict(model, frames["verts"][sl], frames["vtransf"][sl], int(frames["outfit"][i]), face_idx, bary,
                       gravity=gravity_of(model, frames, sl), joint_transforms=transforms_of(frames, sl))
        d, _ = cKDTree(frames["scan"][i].numpy()).query(p[0])
        counts += d > radius
    return counts / n


def reliable_queries(model, frames: dict, candidates: tuple[torch.Tensor, torch.Tensor], n: int,
                     radius: float = OUTLIER_RADIUS, progress: bool = False) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """The ``n`` of the ``candidates`` ``(face_idx (C,), bary (C,3))`` whose points land off the training scans
    least (:func:`outlier_rates`; ties keep the earlier candidate), in the candidates' order.

    Returns ``face_idx (n,)``, ``bary (n,3)`` and the record a manifest keeps: candidates, kept, frames, radius
    and the mean outlier rate of the kept and of the dropped points."""
    fi, b = candidates
    C = len(fi)
    if not 0 < n <= C:
        raise ValueError(f"cannot keep {n} of {C} candidate query points")
    rate = outlier_rates(model, frames, fi, b, radius, progress)
    keep = np.sort(np.argsort(rate, kind="stable")[:n])
    dropped = np.setdiff1d(np.arange(C), keep)
    record = {"method": "reliable", "candidates": int(C), "kept": int(n), "frames": len(frames["names"]),
              "radius": float(radius), "rate_kept": float(rate[keep].mean()),
              "rate_dropped": float(rate[dropped].mean()) if len(dropped) else None}
    idx = torch.as_tensor(keep)
    return fi[idx], b[idx], record
