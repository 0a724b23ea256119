"""Exporting a trained outfit to a bundle (ONNX, with torch twins; garment branch baked in).

What is baked: for one outfit, the query points (a fixed stratified set on the body surface in a seeded
random order, so every prefix is an even subset), the garment branch's outputs ``r_g, n_g`` at those
points and the pose decoder's input-layer terms of the garment features ``phi_g`` and rest positions
(:class:`DecodeGraph`), the PointNet++ FPS / ball-query / 3-NN indices (buffers of the network) and the
body's skinning weights. What runs per request: the pose encoder and the pose decoder
(:meth:`ClosetModel.pose_branch`, split in two halves so that points can be computed in chunks).

Graphs (batch and point count dynamic):

* ``encode``: ``body_vertices (B,V,3)``, ``joint_transforms (B,J,4,4)`` -> ``vertex_features (B,V,F)``,
  ``root (B,3,4)`` (:class:`EncodeGraph`; once per pose);
* ``decode``: ``vertex_features``, ``root``, ``point_index (n,) int64`` -> ``points (B,n,3)``,
  ``normals (B,n,3)`` (:class:`DecodeGraph`; per chunk of points);
* ``body``: ``global_orient (B,3)``, ``body_pose (B,Jb,3)``, ``left_hand_pose``/``right_hand_pose (B,15,3)``,
  ``transl (B,3)`` [, ``betas (B,S)``] -> ``vertices (B,V,3)``, ``joint_transforms (B,J,4,4)``.

Each graph is traced once by ``torch.export`` (:func:`export_program`); the ONNX file is written from that
program by the dynamo exporter (:func:`write_onnx`), and the torch twin is the program itself
(``*.pt2``, ``torch.export.load``). TorchScript twins (``*.pt``, ``torch.jit.load``) are written only on
request (``torchscript=True``) for libtorch users: ``torch.jit`` is deprecated upstream.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import json
import logging
import platform
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..model.body.frozen_format import save_frozen
from ..model.data.ply import write_ply_points
from ..model.ops.canonical import WORLD_UP, canonical_body, gravity_direction, points_to_world
from ..model.ops.lbs import vertex_rotations
from ..model.ops.sampling import blend, interpolate, sample_fixed
from .bundle import BUNDLE_FORMAT, FRAME_NOTE, load_bundle, package_version, sha256_file

#: the dynamo exporter's lowest opset (onnxruntime has run it since 1.14)
OPSET = 18
BATCH = torch.export.Dim("batch")
POINTS = torch.export.Dim("points")
ENCODE_INPUTS = ["body_vertices", "joint_transforms"]
ENCODE_OUTPUTS = ["vertex_features", "root"]
DECODE_INPUTS = ["vertex_features", "root", "point_index"]
DECODE_OUTPUTS = ["points", "normals"]


def decode_dims() -> tuple[dict, ...]:
    """The decode graph's dynamic shapes (``vertex_features``, ``root``, ``point_index``)."""
    return {0: BATCH}, {0: BATCH}, {0: POINTS}


def canonical_manifest(rest_root, root_name: str, gravity: bool = False) -> dict:
    """The manifest's record of the canonical frame baked into ``clothe`` (see ``closet.model.ops.canonical``);
    ``gravity``: whether the network also sees the world's down direction in that frame."""
    out = {"root_joint": root_name, "rest_root": [float(x) for x in rest_root],
           "description": "clothe removes the root joint's rotation and position (x_can = R^T (x - o), R the "
                          "root's world rotation, o its posed position) before the network and puts them back on "
                          "the points and normals; clothing moves rigidly with the body, gravity is not seen"}
    if gravity:
        out["gravity_up"] = list(WORLD_UP)
        out["description"] = ("clothe removes the root joint's rotation and position (x_can = R^T (x - o)) before the "
                              "network and puts them back on the points and normals; the network also sees the world's "
                              "down direction R^T (-up), up = gravity_up: clothing moves rigidly with the body under "
                              "turns about the up axis and translations, and drapes anew when the body tilts")
    return out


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


class ClotheGraph(nn.Module):
    """The per-pose graph with the garment branch baked as constants; world-space in and out, the
    canonical frame inside."""

    def __init__(self, model, weights: torch.Tensor, rest_root: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor,
                 baked: dict):
        super().__init__()
        self.model = model
        self.register_buffer("weights", skinning_weights(model, weights).float().clone())
        self.register_buffer("rest_root", rest_root.float().clone())
        self.register_buffer("face_idx", face_idx.long().clone())
        self.register_buffer("bary", bary.float().clone())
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
        self.model = model
        self.register_buffer("weights", skinning_weights(model, weights).float().clone())
        self.register_buffer("rest_root", rest_root.float().clone())
        self.register_buffer("face_idx", face_idx.long().clone())
        self.register_buffer("bary", bary.float().clone())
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


def query_points(template: torch.Tensor, faces: torch.Tensor, num_points: int, seed: int = 0):
    """The baked query set: ``sample_fixed`` in a seeded random order. Returns face_idx ``(M,)``, bary ``(M,3)``."""
    fi, b = sample_fixed(template, faces, num_points)
    perm = torch.randperm(num_points, generator=torch.Generator().manual_seed(seed))
    return fi[perm], b[perm]


def body_example(body, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Seeded example inputs for the body graph, in :func:`body_inputs` order."""
    g = torch.Generator().manual_seed(seed)
    jb = 23 if getattr(body, "kind", "") == "smpl" else 21
    sizes = {"global_orient": (3,), "body_pose": (jb, 3), "left_hand_pose": (15, 3), "right_hand_pose": (15, 3),
             "transl": (3,), "jaw_pose": (3,), "leye_pose": (3,), "reye_pose": (3,), "betas": (body.num_betas,)}
    scale = {"global_orient": 0.3, "body_pose": 0.3, "transl": 0.1, "betas": 1.0}
    return tuple(torch.randn(batch, *sizes[k], generator=g) * scale.get(k, 0.2) for k in body_inputs(body))


@contextlib.contextmanager
def _quiet_exporter():
    """The exporter's per-run log notices (every optional torchvision operator it does not find) off; its
    warnings and errors are kept."""
    log = logging.getLogger("torch.onnx")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def export_program(module: nn.Module, args: tuple, dynamic_shapes) -> torch.export.ExportedProgram:
    """``torch.export`` of one graph, with ``dynamic_shapes`` (``{dim: BATCH | POINTS}`` per input): the one
    trace that its ONNX file and its ``.pt2`` twin are written from. The example ``args`` must be distinct
    tensors: one tensor passed for two inputs is traced as one input, and the graph would use it for both."""
    if len({id(a) for a in args}) != len(args):
        raise ValueError("export_program: the same example tensor is passed for two inputs; pass distinct tensors")
    with _quiet_exporter(), torch.no_grad():
        return torch.export.export(module, args, dynamic_shapes=dynamic_shapes)


def onnx_model(program: torch.export.ExportedProgram, input_names: list[str], output_names: list[str],
               fold_constants: bool = True):
    """The program as an ONNX ``ModelProto`` (opset :data:`OPSET`) by the dynamo exporter, without the
    exporter's per-node build-machine metadata (Python stacks, module paths), so that the file holds the graph
    alone and does not change with where it was built.

    ``fold_constants=False`` keeps subgraphs of constants as they are, for onnxruntime to fold when it opens
    the session (see :class:`DecodeGraph`); otherwise the exporter's optimiser folds them into the file."""
    with _quiet_exporter():
        onnx_program = torch.onnx.export(program, input_names=input_names, output_names=output_names,
                                         opset_version=OPSET, dynamo=True, optimize=fold_constants, verbose=False)
    proto = onnx_program.model_proto
    for value in [*proto.graph.node, *proto.graph.value_info, *proto.graph.initializer, *proto.graph.input,
                  *proto.graph.output]:
        del value.metadata_props[:]
    del proto.metadata_props[:]
    return proto


def write_onnx(program: torch.export.ExportedProgram, path, input_names: list[str], output_names: list[str],
               fold_constants: bool = True) -> None:
    """:func:`onnx_model` written to ``path`` (weights inside the file)."""
    import onnx

    onnx.save(onnx_model(program, input_names, output_names, fold_constants), str(path))


def trace_torchscript(module: nn.Module, args: tuple):
    """A TorchScript trace for libtorch users (``torch.jit`` is deprecated upstream; the ``.pt2`` twins are
    the supported torch format). The graphs have no data-dependent control flow, so a trace is exact; the
    tracer's own check reruns it on ``args``."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        return torch.jit.trace(module, args)


def write_torchscript(module: nn.Module, args: tuple, path) -> None:
    """:func:`trace_torchscript` saved to ``path`` (``*.pt``)."""
    trace_torchscript(module, args).save(str(path))


#: body graphs exported in this process, by body digest: every outfit of a body shares one graph,
#: and its export (the LBS chain is the largest graph) is done once
_BODY_GRAPHS: dict[str, Path] = {}


def _body_digest(body) -> str:
    h = hashlib.sha256(type(body).__name__.encode())
    for name, t in sorted(body.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def export_body_graph(body, out_dir: Path, program: bool = True, torchscript: bool = False):
    """Write ``body.onnx`` (and ``body.pt2``; ``body.pt`` with ``torchscript``) for ``body`` into ``out_dir``.

    Returns the graph's input names (:func:`body_inputs`) and its outputs on the example inputs,
    ``vertices (2,V,3)`` and ``joint_transforms (2,J,4,4)``."""
    graph = BodyGraph(body.float().eval()).eval()
    ex = body_example(body)
    names = graph.input_names
    with torch.no_grad():
        outputs = graph(*ex)
    files = ["body.onnx"] + ["body.pt2"] * program + ["body.pt"] * torchscript
    digest = _body_digest(graph)
    cached = _BODY_GRAPHS.get(digest)
    if cached is None or not (cached / "body.onnx").is_file():
        cached = Path(tempfile.mkdtemp(prefix="closet-body-"))
        atexit.register(shutil.rmtree, cached, True)
        ep = export_program(graph, ex, (({0: BATCH},) * len(ex),))
        write_onnx(ep, cached / "body.onnx", names, ["vertices", "joint_transforms"])
        torch.export.save(ep, str(cached / "body.pt2"))
        _BODY_GRAPHS[digest] = cached
    if torchscript and not (cached / "body.pt").is_file():
        with torch.no_grad():
            write_torchscript(graph, ex, cached / "body.pt")
    for f in files:
        shutil.copyfile(cached / f, Path(out_dir) / f)
    return names, outputs


def _body_frozen(body, path):
    w = body.weights.detach().double().cpu().numpy()
    K = int(min(w.shape[1], max(1, (w > 0).sum(1).max())))
    idx = np.argsort(-w, 1)[:, :K]
    frames = getattr(body, "rest_joint_frames", None)
    J = body.num_joints
    save_frozen(
        path, rest_vertices=body.rest_vertices.detach().cpu().numpy(), faces=body.faces.cpu().numpy(),
        skin_indices=idx, skin_weights=np.take_along_axis(w, idx, 1), parents=body.parents,
        joint_names=body.joint_names, rest_joints=body.rest_joints.detach().cpu().numpy(),
        rest_joint_frames=(frames.cpu().numpy() if frames is not None else np.repeat(np.eye(3)[None], J, 0)),
        meta={"name": body.name, **{k: v for k, v in body.info.items() if isinstance(v, (str, int, float, dict))}},
    )


def export_copy(model):
    """The network as :func:`export_bundle` exports it: eval mode, every BatchNorm folded into its linear
    layer and the default Softplus in its graph form (:func:`graph_activations_`), on a copy (``model`` is only
    put in eval mode)."""
    model = model.eval()
    if hasattr(model, "fuse_batchnorm_"):
        import copy

        model = graph_activations_(copy.deepcopy(model).fuse_batchnorm_())
    return model


def write_decode_onnx(decode: DecodeGraph, example: tuple, path) -> None:
    """``decode.onnx`` from a :class:`DecodeGraph` (``fold_at_load=True``) traced on ``example``
    (``vertex_features, root, point_index``; batch and point count dynamic). The garment constants stay a
    subgraph of constants, which onnxruntime folds when it opens the session (see :class:`DecodeGraph`)."""
    write_onnx(export_program(decode, example, decode_dims()), path, DECODE_INPUTS, DECODE_OUTPUTS,
               fold_constants=False)


def template_record(template_pts: np.ndarray, rest_reference) -> dict:
    """The manifest's ``template``: the baked template's coverage of the rest garment, or why there is none."""
    if rest_reference is None:
        return {"reference": None, "note": "no rest garment given at export (real scans have none)"}
    from closet.model.train.metrics import template_coverage

    pts, labels = rest_reference
    return {"reference": f"rest garment scanned with the exposed rest body, {len(pts)} points",
            **template_coverage(template_pts, pts, labels)}


def export_bundle(model, body, out_dir: str | Path, outfit: str, outfit_idx: int = 0, num_points: int = 50_000,
                  seed: int = 0, metrics: dict | None = None, training: dict | None = None,
                  program: bool = True, torchscript: bool = False, rest_reference=None,
                  queries: tuple[torch.Tensor, torch.Tensor, dict] | None = None) -> Path:
    """Write a bundle folder for one outfit of a trained :class:`ClosetModel` on ``body``.

    Args:
        model: the trained network (its template must be ``body``'s rest mesh).
        body: the body model it was trained with.
        out_dir: the bundle folder (replaced atomically).
        outfit: outfit name; ``outfit_idx`` its garment-code index.
        num_points: the baked maximum query count M.
        program: also write the ``torch.export`` twins ``*.pt2``.
        torchscript: also write TorchScript twins ``*.pt`` (for libtorch).
        rest_reference: optional ``(points (K,3), labels (K,))``, the outfit's rest garment scanned with the
            exposed rest body (:func:`closet.model.data.scan.rest_scan`): the manifest's ``template`` then records
            the baked template's :func:`closet.model.train.metrics.template_coverage` against it.
        queries: optional ``(face_idx (M,), bary (M,3), record)``, a chosen subset of the seeded query set
            (:func:`closet.model.train.queries.reliable_queries`); ``M`` replaces ``num_points`` and the record goes
            to the manifest's ``query.selection``. None bakes ``query_points(..., num_points, seed)`` as it is.
    """
    if model.num_vertices != body.num_vertices:
        raise ValueError(f"model template has {model.num_vertices} vertices, body {body.name} has {body.num_vertices}")
    if getattr(model, "uv_features", False):
        raise ValueError("the POP baseline (encoder='uv') is for the ablation and is not exported: bundles carry "
                         "per-vertex features (vertex_features), and a UV model has feature maps")
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    model = export_copy(model)
    body = body.float().eval()
    if queries is None:
        fi, b = query_points(model.template, model.faces, num_points, seed)
        selection = {"method": "all"}
    else:
        fi, b, selection = queries
        num_points = len(fi)
    decode = DecodeGraph(model, fi, b, outfit_idx, fold_at_load=True).eval()  # computes the garment branch once
    with torch.no_grad():
        template_pts = model.rest_points(fi, b) + model.config.frame_scale * decode.r_g
        tn = model.garment_template_normals(decode.n_g[None], fi, b)[0]
    encode = EncodeGraph(model, body.weights, body.rest_joints[0]).eval()
    body_in, (verts, transforms) = export_body_graph(body, tmp, program, torchscript)
    with torch.no_grad():
        ex_decode = (*encode(verts, transforms), torch.arange(min(num_points, 257)))
    ep = export_program(encode, (verts, transforms), ({0: BATCH}, {0: BATCH}))
    write_onnx(ep, tmp / "encode.onnx", ENCODE_INPUTS, ENCODE_OUTPUTS)
    if program:
        torch.export.save(ep, str(tmp / "encode.pt2"))
    write_decode_onnx(decode, ex_decode, tmp / "decode.onnx")
    if program or torchscript:
        stored = DecodeGraph(model, fi, b, outfit_idx).eval()  # torch twins keep the terms as computed buffers
        if program:
            torch.export.save(export_program(stored, ex_decode, decode_dims()), str(tmp / "decode.pt2"))
        if torchscript:
            with torch.no_grad():
                write_torchscript(encode, (verts, transforms), tmp / "encode.pt")
                write_torchscript(stored, ex_decode, tmp / "decode.pt")
    _body_frozen(body, tmp / "body.npz")
    write_ply_points(tmp / "template.ply", template_pts.numpy(), tn.numpy())

    import onnxruntime

    def twins(name: str) -> dict:
        return {"program": f"{name}.pt2" if program else None, "torchscript": f"{name}.pt" if torchscript else None}

    manifest = {
        "format": BUNDLE_FORMAT,
        "outfit": outfit,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "body": {"name": body.name, "topology_sha256": body.topology_hash(), "num_vertices": body.num_vertices,
                 "num_joints": body.num_joints, "body_joints": 23 if getattr(body, "kind", "") == "smpl" else 21,
                 "num_betas": int(body.num_betas), "joint_names": body.joint_names},
        "query": {"max_points": int(num_points), "seed": seed,
                  "order": "fixed stratified surface samples in a seeded random order: any prefix is an even subset",
                  "selection": selection},
        "units": "metres",
        "frame": FRAME_NOTE,
        "canonical": canonical_manifest(body.rest_joints[0], body.joint_names[0], model.config.gravity_input),
        "network": {"config": model.config.to_dict() if hasattr(model.config, "to_dict") else {},
                    "parameters": model.parameter_summary() if hasattr(model, "parameter_summary") else {}},
        "graphs": {
            "body": {"onnx": "body.onnx", **twins("body"), "inputs": body_in,
                     "outputs": ["vertices", "joint_transforms"], "opset": OPSET},
            "encode": {"onnx": "encode.onnx", **twins("encode"),
                       "inputs": ENCODE_INPUTS, "outputs": ENCODE_OUTPUTS, "opset": OPSET,
                       "vertex_features": {k: [v.start, v.stop] for k, v in vertex_feature_layout(model).items()}},
            "decode": {"onnx": "decode.onnx", **twins("decode"),
                       "inputs": DECODE_INPUTS, "outputs": DECODE_OUTPUTS, "opset": OPSET},
        },
        "training": training or {},
        "metrics": metrics or {},
        "template": template_record(template_pts.numpy(), rest_reference),
        "versions": {"closet": package_version(), "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
                     "numpy": np.__version__, "python": platform.python_version()},
    }
    manifest["files"] = {p.name: sha256_file(p) for p in sorted(tmp.iterdir()) if p.is_file()}
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    tmp.rename(out_dir)
    load_bundle(out_dir)  # verify what was written
    return out_dir
