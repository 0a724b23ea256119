"""The graphs a bundle holds, as torch modules: the body (SMPL-X parameters to posed vertices), and the network's
two per-pose halves with the garment branch baked as constants (:class:`EncodeGraph` once per pose,
:class:`DecodeGraph` per chunk of points), with the whole-frame twins :class:`ClotheGraph` and
:class:`UnbakedGraph` they are checked and benchmarked against. World-space in and out, the canonical frame
inside (:mod:`closet.model.ops.canonical`). :mod:`closet.export.build` traces and writes them."""

from __future__ import annotations

import torch
from torch import nn

from ..model.ops.canonical import canonical_body, gravity_direction, points_to_world
from ..model.ops.lbs import vertex_rotations
from ..model.ops.sampling import blend, interpolate


class GraphSoftplus(nn.Module):
    """``softplus(x) = relu(x) + log1p(exp(-|x|))``: the same function as ``nn.Softplus()`` (to ~1e-9 above its
    threshold of 20), written with elementwise ops that onnxruntime vectorises, because its own Softplus
    kernel is scalar and dominates a 50K-point frame (``bench/bench_activation.py`` compares the activations)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x) + torch.log1p(torch.exp(-x.abs()))


def graph_activations_(module: nn.Module) -> nn.Module:
    """Swap every default ``nn.Softplus`` for :class:`GraphSoftplus` (in place; for export copies only)."""
    for name, child in module.named_children():
        if isinstance(child, nn.Softplus) and child.beta == 1.0:
            setattr(module, name, GraphSoftplus())
        else:
            graph_activations_(child)
    return module


def _gravity(model, rotation: torch.Tensor) -> torch.Tensor | None:
    """The down direction in the canonical frame ``(B, 3)`` for a ``gravity_input`` network, else None: read
    off the root rotation inside the graph, so the graphs' inputs are the same either way."""
    return gravity_direction(rotation) if model.config.gravity_input else None


def skinning_weights(model, weights: torch.Tensor) -> torch.Tensor:
    """The skinning weights ``(V, J)`` a graph of ``model`` holds: the learned query-skinning table, frozen, for a
    ``query_skinning="learned"`` network, else ``weights`` (the body's)."""
    if getattr(model, "learned_skinning", False):
        with torch.no_grad():
            return model.vertex_skin_weights().detach()
    return weights


def _placement(model, weights, v, A):
    """Per-vertex frames and origins (:meth:`ClosetModel.vertex_placement`) of a canonical body ``v``, ``A``
    with the graph's ``weights`` (:func:`skinning_weights`)."""
    if getattr(model, "learned_skinning", False):
        return model.vertex_placement(v, None, A, weights)
    return vertex_rotations(weights, A), v


def _clothe_world(model, weights, rest_root, body_vertices, joint_transforms, phi_g, r_g, n_g, face_idx, bary,
                  placement):
    """The network on a posed world-space body: canonicalise (:mod:`closet.model.ops.canonical`), run the
    pose branch at the points' constant ``placement`` (:meth:`ClosetModel.placement`), and move the canonical
    points and normals back to the body's world frame."""
    v, A, R, o = canonical_body(body_vertices, joint_transforms, rest_root)
    learned = getattr(model, "learned_skinning", False)
    out = model.pose_branch(v, None if learned else vertex_rotations(weights, A), phi_g, r_g, n_g, face_idx, bary,
                            _gravity(model, R), A, weights if learned else None, placement)
    return points_to_world(out["points"], out["normals"], R, o)


def _whole_frame_constants(graph: nn.Module, model, weights, rest_root, face_idx, bary) -> None:
    """The constants of a whole-frame graph (:class:`ClotheGraph`, :class:`UnbakedGraph`): the network, the
    skinning weights it holds (:func:`skinning_weights`), the rest root and the query points."""
    graph.model = model
    graph.register_buffer("weights", skinning_weights(model, weights).float().clone())
    graph.register_buffer("rest_root", rest_root.float().clone())
    graph.register_buffer("face_idx", face_idx.long().clone())
    graph.register_buffer("bary", bary.float().clone())


class ClotheGraph(nn.Module):
    """The per-pose graph with the garment branch baked as constants; world-space in and out, the
    canonical frame inside."""

    def __init__(self, model, weights: torch.Tensor, rest_root: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor,
                 baked: dict):
        super().__init__()
        _whole_frame_constants(self, model, weights, rest_root, face_idx, bary)
        self.register_buffer("phi_g", baked["phi_g"].float().clone())
        self.register_buffer("r_g", baked["r_g"].float().clone())
        self.register_buffer("n_g", baked["n_g"].float().clone())
        _register_placement(self, model, self.face_idx, self.bary, self.r_g)

    def forward(self, body_vertices: torch.Tensor, joint_transforms: torch.Tensor, point_index: torch.Tensor):
        return _clothe_world(
            self.model, self.weights, self.rest_root, body_vertices, joint_transforms,
            self.phi_g.index_select(1, point_index), self.r_g.index_select(1, point_index),
            self.n_g.index_select(1, point_index), self.face_idx.index_select(0, point_index),
            self.bary.index_select(0, point_index), _placement_at(self, point_index),
        )


def _register_placement(graph: nn.Module, model, face_idx: torch.Tensor, bary: torch.Tensor, r_g: torch.Tensor) -> None:
    """With template placement, store the points' :meth:`ClosetModel.placement` (the rest vertices nearest their
    baked template points) as the graph's constants ``place_corners (M, 3)``, ``place_weights (M, 3)``. A body
    placement is the points' face corners, which the graph gathers from its faces and query points instead."""
    if model.config.query_placement != "template":
        return
    corners, weights = model.placement(face_idx, bary, r_g.reshape(-1, 3) if r_g.dim() == 3 else r_g)
    graph.register_buffer("place_corners", corners.long().clone())
    graph.register_buffer("place_weights", weights.float().clone())


def _placement_at(graph: nn.Module, point_index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The placement of the points ``point_index``: stored (template placement), or their face corners and
    barycentric coordinates."""
    if hasattr(graph, "place_corners"):
        return graph.place_corners.index_select(0, point_index), graph.place_weights.index_select(0, point_index)
    return graph.model.faces[graph.face_idx.index_select(0, point_index)], graph.bary.index_select(0, point_index)


class EncodeGraph(nn.Module):
    """The per-pose half of the network, on the template vertices: world-space body in, the canonical
    frame's vertex features and root out. Run once per pose; :class:`DecodeGraph` then takes any number of
    point chunks without recomputing it.

    ``body_vertices (B,V,3)``, ``joint_transforms (B,J,4,4)`` -> ``vertex_features (B,V,F)`` and
    ``root (B,3,4) = [R | o]`` (``x_world = R x_can + o``). The feature channels are
    :func:`vertex_feature_layout`: the pose features ``phi_p``, the vertex frames ``T`` (9), the canonical
    posed vertices (3; with learned query skinning, the origins of :meth:`ClosetModel.vertex_placement`) and,
    with the posed normal prior, the posed vertex normals (3); every one of them is blended at the points'
    placement (:meth:`ClosetModel.placement`: their face corners, or the vertices nearest their template points),
    so one gather serves them all."""

    def __init__(self, model, weights: torch.Tensor, rest_root: torch.Tensor):
        super().__init__()
        self.model = model
        self.register_buffer("weights", skinning_weights(model, weights).float().clone())
        self.register_buffer("rest_root", rest_root.float().clone())

    def forward(self, body_vertices: torch.Tensor, joint_transforms: torch.Tensor):
        v, A, R, o = canonical_body(body_vertices, joint_transforms, self.rest_root)
        frames, origins = _placement(self.model, self.weights, v, A)
        parts = [self.model.encode_pose(v, _gravity(self.model, R)), frames.flatten(-2), origins]
        prior = self.model.posed_prior_vertices(v)
        if prior is not None:
            parts.append(prior)
        return torch.cat(parts, -1), torch.cat([R, o[..., None]], -1)


def vertex_feature_layout(model) -> dict[str, slice]:
    """The channels of :class:`EncodeGraph`'s ``vertex_features``: ``phi_p``, ``frames``, ``vertices`` and
    (posed normal prior only) ``normals``."""
    sizes = {"phi_p": model.config.pose_dim, "frames": 9, "vertices": 3}
    if model.posed_prior:
        sizes["normals"] = 3
    out, start = {}, 0
    for k, n in sizes.items():
        out[k] = slice(start, start + n)
        start += n
    return out


class DecodeGraph(nn.Module):
    """The per-point half: :class:`EncodeGraph`'s outputs and ``point_index (n,) int64`` -> ``points (B,n,3)``,
    ``normals (B,n,3)`` in the world frame, for the outfit ``outfit_idx``.

    Constant per outfit and point (:meth:`garment_constants`): the garment branch's ``r_g, n_g`` at the
    query points, and the pose decoder's input-layer terms of its constant inputs (``phi_g`` and ``p^t``:
    :meth:`PopDecoder.input_terms`), so the first and the skip layer multiply only the pose features, in
    one GEMM. ``r_g, n_g`` are stored. ``fold_at_load=True`` (the ONNX export) computes the input terms
    in the graph from the outfit's garment code, the garment encoder and the rest template, which are all
    constants: onnxruntime folds them once when it opens the session, and the file stores a
    ``(V, code_dim)`` code instead of ``(M, C_g)`` features and two ``(M, H)`` tables. (Folding the garment
    decoder too would save ``r_g, n_g`` but materialise its activations over all M points at load.)
    Otherwise (eager, TorchScript) the terms are computed once here."""

    def __init__(self, model, face_idx: torch.Tensor, bary: torch.Tensor, outfit_idx: int = 0, fold_at_load: bool = False):
        super().__init__()
        self.model = model
        self.layout = vertex_feature_layout(model)
        self.fold_at_load = bool(fold_at_load)
        self.register_buffer("face_idx", face_idx.long().clone())
        self.register_buffer("bary", bary.float().clone())
        self.register_buffer("garment_code", model.garment_codes[int(outfit_idx)].detach().float().clone())
        with torch.no_grad():  # the garment decoder's outputs are stored: folding it over M points is costly
            g = model.garment_branch(None, self.face_idx, self.bary, code=self.garment_code[None])
        self.register_buffer("r_g", g["r_g"][0].float().clone())
        self.register_buffer("n_g", g["n_g"][0].float().clone())
        _register_placement(self, model, self.face_idx, self.bary, self.r_g)
        if not self.fold_at_load:
            with torch.no_grad():
                consts = self.garment_constants()
            for name, t in zip(("a1_const", "a_skip_const"), consts[2:]):
                self.register_buffer(name, t)

    def garment_constants(self) -> tuple[torch.Tensor, ...]:
        """At every baked point: ``r_g, n_g (M, 3)`` (stored) and the input-layer terms of the constant
        inputs, biases included, ``a1, a_skip (M, H)``, from the garment features ``phi_g`` of the code."""
        m = self.model
        cols = m.pose_input_columns()
        dec = m.pose_decoder
        a1, a_skip = dec.input_terms(m.rest_points(self.face_idx, self.bary), cols["p_t"], bias=True)
        if "phi_g" in cols:
            phi_g = interpolate(m.encode_garment(code=self.garment_code[None]), m.faces, self.face_idx, self.bary)
            g1, gs = dec.input_terms(phi_g[0], cols["phi_g"])
            a1, a_skip = a1 + g1, a_skip + gs
        return self.r_g, self.n_g, a1, a_skip

    def forward(self, vertex_features: torch.Tensor, root: torch.Tensor, point_index: torch.Tensor):
        m, lay = self.model, self.layout
        fi, b = self.face_idx.index_select(0, point_index), self.bary.index_select(0, point_index)
        f = blend(vertex_features, *_placement_at(self, point_index))  # (B, n, F): the one gather
        B, n = f.shape[0], f.shape[1]
        if self.fold_at_load:
            r_g, n_g, c1, cs = self.garment_constants()
        else:
            r_g, n_g, c1, cs = self.r_g, self.n_g, self.a1_const, self.a_skip_const
        p1, ps = m.pose_decoder.input_terms(f[..., lay["phi_p"]].reshape(B * n, -1), m.pose_input_columns()["phi_p"])
        a1 = p1.reshape(B, n, -1) + c1.index_select(0, point_index)
        a_skip = ps.reshape(B, n, -1) + cs.index_select(0, point_index)
        r_p, n_p = m.pose_decoder.forward_pre(a1.reshape(B * n, -1), a_skip.reshape(B * n, -1))
        r = r_g.index_select(0, point_index) + r_p.reshape(B, n, 3)
        n_local = n_g.index_select(0, point_index) + n_p.reshape(B, n, 3)
        prior = f[..., lay["normals"]] if "normals" in lay else None
        frames, origins = f[..., lay["frames"]].unflatten(-1, (3, 3)), f[..., lay["vertices"]]
        anchor = m.anchor(frames, origins, m.rest_points(fi, b)) if m.learned_skinning else origins
        x, nrm = m.place(frames, anchor, r, n_local, prior)
        return points_to_world(x, nrm, root[..., :3], root[..., 3])


class UnbakedGraph(nn.Module):
    """The same computation with the garment branch recomputed every call (for the baked-vs-unbaked bench)."""

    def __init__(self, model, weights, rest_root, face_idx, bary, outfit_idx: int):
        super().__init__()
        _whole_frame_constants(self, model, weights, rest_root, face_idx, bary)
        self.outfit = int(outfit_idx)
        with torch.no_grad():  # the placement is constant for a fixed outfit, like the face corners it replaces
            _register_placement(self, model, self.face_idx, self.bary,
                                model.garment_branch(torch.tensor([self.outfit]), self.face_idx, self.bary)["r_g"][0])

    def forward(self, body_vertices, joint_transforms, point_index):
        fi, b = self.face_idx.index_select(0, point_index), self.bary.index_select(0, point_index)
        g = self.model.garment_branch(torch.tensor([self.outfit]), fi, b)
        return _clothe_world(self.model, self.weights, self.rest_root, body_vertices, joint_transforms,
                             g["phi_g"], g["r_g"], g["n_g"], fi, b, _placement_at(self, point_index))


def body_inputs(body) -> list[str]:
    """The body graph's input names for ``body``: the SMPL-X fields it is driven by (jaw and eyes only
    where the body has those joints, betas only where it has shape parameters)."""
    return list(body.pose_fields()) + (["betas"] if body.num_betas else [])


class BodyGraph(nn.Module):
    """SMPL-X parameters -> posed vertices and joint transforms, for any body model; the inputs are
    :func:`body_inputs`, in that order."""

    def __init__(self, body):
        super().__init__()
        self.body = body
        self.input_names = body_inputs(body)

    def forward(self, *inputs: torch.Tensor):
        x = dict(zip(self.input_names, inputs))
        out = self.body.forward_smplx(x["global_orient"], x["body_pose"], x["left_hand_pose"], x["right_hand_pose"],
                                      x["transl"], x.get("betas"), None, x.get("jaw_pose"), x.get("leye_pose"),
                                      x.get("reye_pose"))
        return out.vertices, out.joint_transforms
