"""Where a CloSET query point sits on a posed body: its skinning (the body's frames, or a learned weight
table) and its placement (blended at its body face, or at the rest vertices nearest its template point).

:class:`QueryPlacement` holds these methods for :class:`closet.model.network.closet.ClosetModel`; the table
(``body_weights``, ``skin_logits``) and the rest template are the model's own attributes, so checkpoints
name them as before. docs/method.md, "Learned query skinning" and "Template placement"."""

from __future__ import annotations

import torch

from ..ops.lbs import blend_transforms, relaxed_weights
from ..ops.sampling import blend, three_nn

__all__ = ["QueryPlacement"]


def apply_frames(frames: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``T v`` for a frame per point: ``frames (..., 3, 3)``, ``v (..., 3)`` -> ``(..., 3)``. Written as a
    product and a sum over the last axis, which every runtime runs as two vectorised passes (a batched
    3x3 matmul or einsum is a slow loop in onnxruntime)."""
    return (frames * v.unsqueeze(-2)).sum(-1)


class QueryPlacement:
    """The query points' skinning and placement, mixed into :class:`~closet.model.network.closet.ClosetModel`
    (which provides ``config``, ``template``, ``faces``, ``rest_points`` and, with learned skinning,
    ``body_weights`` and ``skin_logits``)."""

    @property
    def learned_skinning(self) -> bool:
        """Whether the query points are skinned by a learned weight table (``query_skinning="learned"``)."""
        return self.config.query_skinning == "learned"

    def vertex_skin_weights(self) -> torch.Tensor:
        """The learned per-vertex skinning weights ``(V, J)``: the body's, moved by ``skin_logits``
        (:func:`closet.model.ops.lbs.relaxed_weights`)."""
        return relaxed_weights(self.body_weights, self.skin_logits)

    def skin_regulariser(self) -> torch.Tensor:
        """How far the learned weights are from the body's: the mean over vertices of ``sum_j (w'_vj - w_vj)^2``
        (0 without learned skinning)."""
        if not self.learned_skinning:
            return self.template.new_zeros(())
        return ((self.vertex_skin_weights() - self.body_weights) ** 2).sum(-1).mean()

    def vertex_placement(self, posed_verts: torch.Tensor, vtransf: torch.Tensor | None,
                         joint_transforms: torch.Tensor | None, vertex_weights: torch.Tensor | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-vertex frames ``(B, V, 3, 3)`` and origins ``(B, V, 3)``, both blended barycentrically at the
        query points (by :meth:`query_frames`, or by an exported graph's one gather) and turned into anchors
        by :meth:`anchor`.

        ``query_skinning="body"`` (the paper): the body's frames ``vtransf`` and the posed vertices.
        ``"learned"``: the blended transforms ``G_v = sum_j w'_vj A_j`` of the learned weights ``w'``
        (``vertex_weights``, else :meth:`vertex_skin_weights`), split into rotation part and translation part;
        ``G`` is linear in the weights, so its blend at a point is the transform of the point's blended weights."""
        if not self.learned_skinning:
            if vtransf is None:
                raise ValueError("this network's query points are placed by the body's frames: pass vtransf")
            return vtransf, posed_verts
        if joint_transforms is None:
            raise ValueError("this network skins its query points with learned weights: pass joint_transforms")
        G = blend_transforms(self.vertex_skin_weights() if vertex_weights is None else vertex_weights, joint_transforms)
        return G[..., :3], G[..., 3]

    def anchor(self, frames: torch.Tensor, origins: torch.Tensor, p_t: torch.Tensor) -> torch.Tensor:
        """The query points' anchors ``p^u (B, M, 3)`` from their blended frames and origins and their rest
        positions ``p_t (M, 3)`` or ``(B, M, 3)``: the posed body point (``"body"``), or the rest point skinned
        with the learned weights, ``G [p^t; 1]`` (``"learned"``; with the table at its start, the body's
        weights, this is the posed body point to within the barycentric blend's second-order term)."""
        if not self.learned_skinning:
            return origins
        return apply_frames(frames, p_t.expand(frames.shape[0], -1, -1)) + origins

    def query_frames(self, posed_verts: torch.Tensor, vtransf: torch.Tensor | None, joint_transforms: torch.Tensor | None,
                     p_t: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor,
                     vertex_weights: torch.Tensor | None = None,
                     placement: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The query points' frames ``T (B, M, 3, 3)`` (not re-orthonormalised) and anchors ``p^u (B, M, 3)``
        (step 5): :meth:`vertex_placement` blended at the points' :meth:`placement` (their faces, or with
        template placement the vertices nearest their template points; pass it, else the body faces are
        used), then :meth:`anchor`. A garment point with learned weights may follow other joints than its body
        point (a skirt between the thighs follows neither thigh alone)."""
        corners, weights = (self.faces[face_idx], bary) if placement is None else placement
        Fv, Ov = self.vertex_placement(posed_verts, vtransf, joint_transforms, vertex_weights)
        T = blend(Fv.flatten(-2), corners, weights).unflatten(-1, (3, 3))
        return T, self.anchor(T, blend(Ov, corners, weights), p_t)

    @torch.no_grad()
    def placement(self, face_idx: torch.Tensor, bary: torch.Tensor, r_g: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """Where the query points' pose features, frames and anchors are blended: ``(corners, weights)``, the
        vertex indices and weights of :func:`closet.model.ops.sampling.blend`.

        ``query_placement="body"``: the points' face corners and barycentric coordinates, ``(M, 3)`` each.
        ``"template"``: the three rest vertices nearest each template point ``p^t + s r_g`` and their
        inverse-distance weights (:func:`closet.model.ops.sampling.three_nn`), ``(M, 3)`` for ``r_g (M, 3)`` or
        ``(1, M, 3)``, ``(B, M, 3)`` for ``r_g (B, M, 3)``; no gradient flows into the choice."""
        if self.config.query_placement != "template":
            return self.faces[face_idx], bary
        if r_g is None:
            raise ValueError("template placement needs the garment branch's r_g at the points")
        pts = (self.rest_points(face_idx, bary) + self.config.frame_scale * r_g).detach().double().cpu().numpy()
        tv = self.template.detach().double().cpu().numpy()
        flat = pts.reshape(-1, 3)
        idx, w = three_nn(tv, flat)
        corners = torch.as_tensor(idx, device=self.faces.device).reshape(pts.shape)
        weights = torch.as_tensor(w, dtype=torch.float32, device=self.template.device).reshape(pts.shape)
        if corners.dim() == 3 and corners.shape[0] == 1:
            corners, weights = corners[0], weights[0]
        return corners, weights
