"""Upgrading a ``closet-bundle/1`` folder to the current format without its checkpoint.

Bundles of format 1 fed the caller's world-space body straight to the network, so the clothing changed
shape when the body turned or travelled, although the network was trained in the canonical frame. The
upgrade wraps the bundle's own ``clothe.onnx`` between two small graphs exported from
:mod:`closet.model.ops.canonical` (the same functions the regular export bakes in):

* before: ``body_vertices, joint_transforms`` -> the canonical body and the root frame ``(R, o)``;
* after: the network's canonical points and normals -> world points and normals.

The network's weights are carried over byte for byte (ONNX graph composition, no retraining). The
torch twins of a format-1 bundle are dropped (they compute the old function); re-export from the
checkpoint to get them again.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..model.body.frozen_format import read_frozen
from ..model.ops.canonical import canonical_body, points_to_world
from .build import BATCH, OPSET, POINTS, canonical_manifest, export_program, onnx_model
from .bundle import FORMAT_GRAPHS, FRAME_NOTE, BundleError, load_bundle, sha256_file

#: what an upgrade writes: the format-1 graph wrapped in the canonical frame is a single ``clothe`` graph
UPGRADED_FORMAT = "closet-bundle/2"

UPGRADABLE = ("closet-bundle/1",)


class _ToCanonical(nn.Module):
    def __init__(self, rest_root: torch.Tensor):
        super().__init__()
        self.register_buffer("rest_root", rest_root.float().clone())

    def forward(self, body_vertices: torch.Tensor, joint_transforms: torch.Tensor):
        return canonical_body(body_vertices, joint_transforms, self.rest_root)


class _ToWorld(nn.Module):
    def forward(self, points, normals, rotation, origin):
        return points_to_world(points, normals, rotation, origin)


def _onnx_model(module: nn.Module, args: tuple, inputs: list[str], outputs: list[str], dynamic: tuple):
    return onnx_model(export_program(module, args, dynamic), inputs, outputs)


def _rename(graph, old: str, new: str) -> None:
    """Rename one value everywhere in ``graph`` (node inputs/outputs, graph inputs/outputs)."""
    for node in graph.node:
        node.input[:] = [new if x == old else x for x in node.input]
        node.output[:] = [new if x == old else x for x in node.output]
    for v in list(graph.input) + list(graph.output):
        if v.name == old:
            v.name = new


def canonical_clothe_onnx(world_model, rest_root: np.ndarray):
    """Compose ``to canonical -> world_model -> to world`` (all ONNX ``ModelProto``).

    ``world_model`` takes ``body_vertices (B,V,3)``, ``joint_transforms (B,J,4,4)``, ``point_index (n,)`` and
    returns ``points, normals (B,n,3)`` in the frame it is fed; the result has the same signature with the
    canonical frame inside."""
    import onnx
    import onnx.version_converter
    from onnx import compose

    ins = {i.name: i for i in world_model.graph.input}
    if set(ins) != {"body_vertices", "joint_transforms", "point_index"} or \
            [o.name for o in world_model.graph.output] != ["points", "normals"]:
        raise BundleError("clothe.onnx does not have the closet-bundle/1 signature (body_vertices, joint_transforms, "
                          "point_index -> points, normals)")
    dims = [d.dim_value for d in ins["body_vertices"].type.tensor_type.shape.dim]
    J = ins["joint_transforms"].type.tensor_type.shape.dim[1].dim_value
    V = dims[1]
    ex_v, ex_a = torch.zeros(2, V, 3), torch.eye(4).repeat(2, J, 1, 1)
    pre = _onnx_model(_ToCanonical(torch.as_tensor(rest_root)), (ex_v, ex_a), ["body_vertices", "joint_transforms"],
                      ["can_vertices", "can_transforms", "rotation", "origin"], ({0: BATCH}, {0: BATCH}))
    # distinct example tensors: torch.export traces one tensor passed twice as one input
    post = _onnx_model(_ToWorld(), (torch.zeros(2, 5, 3), torch.ones(2, 5, 3), torch.eye(3).repeat(2, 1, 1), torch.zeros(2, 3)),
                       ["can_points", "can_normals", "rotation", "origin"], ["points", "normals"],
                       ({0: BATCH, 1: POINTS}, {0: BATCH, 1: POINTS}, {0: BATCH}, {0: BATCH}))
    # one opset and IR version for composition: the format-1 graph (opset 17) is converted up to the wrappers'
    world_model = onnx.version_converter.convert_version(world_model, OPSET)
    world_model.ir_version = pre.ir_version = post.ir_version = max(pre.ir_version, post.ir_version)
    net = compose.add_prefix(world_model, "net/")
    pre = compose.add_prefix(pre, "pre/")
    post = compose.add_prefix(post, "post/")
    a = compose.merge_models(pre, net, io_map=[("pre/can_vertices", "net/body_vertices"),
                                               ("pre/can_transforms", "net/joint_transforms")])
    out = compose.merge_models(a, post, io_map=[("net/points", "post/can_points"), ("net/normals", "post/can_normals"),
                                                ("pre/rotation", "post/rotation"), ("pre/origin", "post/origin")])
    for old, new in (("pre/body_vertices", "body_vertices"), ("pre/joint_transforms", "joint_transforms"),
                     ("net/point_index", "point_index"), ("post/points", "points"), ("post/normals", "normals")):
        _rename(out.graph, old, new)
    onnx.checker.check_model(out)
    return out


def upgrade_bundle(src: str | Path, out: str | Path) -> Path:
    """Write the current-format version of the format-1 bundle ``src`` to ``out`` (which may be ``src``): the new
    bundle is written and verified beside ``out`` and then swapped in by renames.

    Raises :class:`BundleError` for a bundle that is not format 1, fails its checksums, or whose graph does
    not have the expected signature."""
    import onnx
    import onnxruntime

    src, out = Path(src), Path(out)
    mpath = src / "manifest.json"
    if not mpath.is_file():
        raise BundleError(f"{src}: no manifest.json (not a closet bundle)")
    manifest = json.loads(mpath.read_text())
    fmt = manifest.get("format")
    if fmt in FORMAT_GRAPHS:
        raise BundleError(f"{src}: already {fmt}, which this version serves; nothing to upgrade")
    if fmt not in UPGRADABLE:
        raise BundleError(f"{src}: format {fmt!r} cannot be upgraded (known: {', '.join(UPGRADABLE)})")
    for name, digest in manifest.get("files", {}).items():
        if not (src / name).is_file() or sha256_file(src / name) != digest:
            raise BundleError(f"{src / name}: missing or sha256 mismatch; refusing to upgrade a modified bundle")
    body = read_frozen(src / "body.npz")
    rest_root = np.asarray(body["rest_joints"][0], np.float64)
    composed = canonical_clothe_onnx(onnx.load(str(src / "clothe.onnx")), rest_root)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    for name in ("body.onnx", "body.npz", "template.ply"):
        shutil.copy2(src / name, tmp / name)
    onnx.save(composed, str(tmp / "clothe.onnx"))
    m = dict(manifest)
    m["format"] = UPGRADED_FORMAT
    m["frame"] = FRAME_NOTE
    m["canonical"] = canonical_manifest(rest_root, m["body"]["joint_names"][0])
    m["graphs"] = {k: dict(v, program=None, torchscript=None) for k, v in m["graphs"].items()}
    m["upgraded"] = {"from": fmt, "clothe_sha256": manifest["files"]["clothe.onnx"],
                     "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                     "how": "clothe.onnx wrapped between the canonical-frame graphs; network weights unchanged"}
    m["versions"] = dict(m.get("versions", {}), onnxruntime=onnxruntime.__version__)
    m["files"] = {p.name: sha256_file(p) for p in sorted(tmp.iterdir()) if p.is_file() and p.name != "manifest.json"}
    (tmp / "manifest.json").write_text(json.dumps(m, indent=2))
    try:
        load_bundle(tmp)  # verify before anything at ``out`` is touched
    except Exception:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():  # swap by renames: ``out`` holds a complete bundle at every moment but one rename
        old = out.with_name(f".{out.name}.old.{os.getpid()}")
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out
