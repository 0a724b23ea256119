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
from ..model.ops.canonical import WORLD_UP
from ..model.ops.sampling import sample_fixed
from .bundle import BUNDLE_FORMAT, FRAME_NOTE, load_bundle, package_version, sha256_file
from .graphs import BodyGraph, DecodeGraph, EncodeGraph, body_inputs, graph_activations_, vertex_feature_layout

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
