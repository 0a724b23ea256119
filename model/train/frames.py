"""The training frames: packed datasets loaded into tensors (:func:`load_frames`), the per-frame quantities the
network needs beside them (joint transforms recovered from the vertices, the gravity direction), and the rest
garment references of the template stage (:func:`rest_references`). Deterministic for a fixed seed: the
load-time subsets that cut scans of uneven size to a common one are drawn from per-frame streams."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import torch

from ..ops.canonical import gravity_direction


def _frame_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of one frame's load-time subset, from the seed and the frame id (``outfit/scan_name``;
    CRC-32, stable across processes), so a frame's subset does not depend on the order of loading."""
    return np.random.default_rng([int(seed) % 2**64, zlib.crc32(name.encode())])


def common_scan_subset(points: list, normals: list, labels: list, names: list[str], seed: int) -> int:
    """Cut scans of uneven size to the smallest, ``K``, in place: every larger scan keeps a random subset of
    ``K`` points (without replacement, in stored order) drawn from a generator seeded by ``seed`` and the
    scan's name, so the same arguments keep the same points. ``labels`` entries may be None. Returns ``K``."""
    K = min(len(p) for p in points)
    for j, name in enumerate(names):
        if len(points[j]) > K:
            sel = np.sort(_frame_rng(seed, name).choice(len(points[j]), size=K, replace=False))
            points[j], normals[j] = points[j][sel], normals[j][sel]
            if labels[j] is not None:
                labels[j] = labels[j][sel]
    return K


def load_frames(root, outfits, split, body, max_frames=None, stride: int = 1, seed: int = 0):
    """All frames of the given outfits as stacked tensors: ``verts (N,V,3)``, ``vtransf (N,V,3,3)``,
    ``joint_transforms (N,J,4,4)`` (:func:`frame_joint_transforms`),
    ``scan (N,K,3)``, ``scan_n (N,K,3)``, ``outfit (N,)``, ``names``, and, where every frame has what they
    need, ``scan_labels (N,K)``, ``root_rotation (N,3,3)`` (the root's world rotation, from the frames'
    ``global_orient``) and ``gravity (N,3)`` (the down direction in the canonical frame, from the same).
    ``stride`` keeps every k-th frame; ``max_frames`` caps the frames kept per outfit.

    Scans of uneven size are cut to the smallest (:func:`common_scan_subset`, seeded by ``seed`` and the
    frame's id: the same arguments load the same subsets). Not a prefix: scans are stored ordered by label (skin
    points first, then garment points), so a prefix would drop the garment points of the larger scans."""
    from ..data.packed import PackedDataset

    verts, frames, pts, nrm, labels, oid, names, orient = [], [], [], [], [], [], [], []
    for i, outfit in enumerate(outfits):
        ds = PackedDataset(root, outfit, split, body_model=body)
        n = len(ds) if max_frames is None else min(len(ds), max_frames * stride)
        for k in range(0, n, stride):
            item = ds[k]
            verts.append(np.asarray(item["body_verts"], np.float32))
            frames.append(np.asarray(item["vtransf"], np.float32))
            pts.append(np.asarray(item["scan_pc"], np.float32))
            nrm.append(np.asarray(item["scan_n"], np.float32))
            labels.append(None if item.get("scan_labels") is None else np.asarray(item["scan_labels"], np.int16))
            oid.append(i)
            names.append(f"{outfit}/{item['scan_name']}")
            orient.append(None if item.get("global_orient") is None else np.asarray(item["global_orient"], np.float32))
    if not verts:
        raise ValueError(f"no {split} frames for outfits {outfits} under {root}")
    common_scan_subset(pts, nrm, labels, names, seed)
    out = {
        "verts": torch.as_tensor(np.stack(verts)),
        "vtransf": torch.as_tensor(np.stack(frames)),
        "scan": torch.as_tensor(np.stack(pts)),
        "scan_n": torch.as_tensor(np.stack(nrm)),
        "outfit": torch.as_tensor(oid, dtype=torch.long),
        "names": names,
    }
    if all(lab is not None for lab in labels):  # the scan's labels (0 skin, k garment), for evaluation
        out["scan_labels"] = torch.as_tensor(np.stack(labels))
    if all(o is not None for o in orient):  # the root's world rotation and the world's down direction in each frame
        out["root_rotation"] = body.root_rotation(torch.as_tensor(np.stack(orient)).float()).float()
        out["gravity"] = gravity_direction(out["root_rotation"]).float()
    out["joint_transforms"] = frame_joint_transforms(body, out["verts"])
    return out


def frame_joint_transforms(body, verts: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """The canonical rest-to-posed joint transforms ``(N, J, 4, 4)`` float32 of posed bodies ``verts (N, V, 3)``,
    recovered from the vertices (:class:`closet.model.ops.frames.JointRecovery`, exact for LBS posings): the
    packed format stores per-vertex frames, and learned query skinning needs the joints'. In chunks of
    ``chunk`` frames (the recovery's moments grow with the batch)."""
    from ..ops.frames import JointRecovery

    rec = JointRecovery(body.rest_vertices.numpy(), body.weights.numpy(), body.parents)
    v = verts.numpy()
    return torch.as_tensor(np.concatenate([rec.recover(v[i:i + chunk]) for i in range(0, len(v), chunk)])
                           .astype(np.float32).reshape(len(v), body.num_joints, 4, 4))


def rest_references(root, outfits: list[str], body, num_points: int = 50_000, seed: int = 0) -> dict:
    """Each outfit's rest reference for the template term: ``{"points": (O, K, 3), "normals": (O, K, 3)}``, the
    rest garment of ``<root>/<outfit>/garment.npz`` scanned with the exposed rest body
    (:func:`closet.model.data.scan.rest_scan`, seeded). A clear error where an outfit has no rest garment."""
    from ..data.packed import load_garment
    from ..data.scan import rest_scan

    pts, nrm = [], []
    for outfit in outfits:
        g = load_garment(root, outfit)
        if g is None:
            raise ValueError(f"the template stage needs the rest garment {Path(root) / outfit / 'garment.npz'}, which "
                             "this dataset lacks (set template_steps and template_weight to 0)")
        sc = rest_scan(body, g, num_points, seed)
        pts.append(sc.points)
        nrm.append(sc.normals)
    return {"points": torch.as_tensor(np.stack(pts)), "normals": torch.as_tensor(np.stack(nrm))}


def frame_gravity(body, global_orient: torch.Tensor) -> torch.Tensor:
    """The down direction ``(N, 3)`` in the canonical frame of frames posed with ``global_orient (N, 3)``."""
    return gravity_direction(body.root_rotation(global_orient.float())).float()


def transforms_of(frames: dict, idx) -> torch.Tensor | None:
    """The ``joint_transforms (B, J, 4, 4)`` of ``frames[idx]`` where the frames carry them (:func:`load_frames`
    does), else None (a network that needs them says so)."""
    A = frames.get("joint_transforms")
    return None if A is None else A[idx]


def gravity_of(model, frames: dict, idx) -> torch.Tensor | None:
    """The ``gravity (B, 3)`` argument for ``model`` on ``frames[idx]``: None for a network without the input;
    a clear error where the frames do not record their orientation (packed data without ``global_orient``,
    such as POP's own ReSynth/CAPE folders)."""
    if not model.config.gravity_input:
        return None
    if "gravity" not in frames:
        raise ValueError("this network takes the gravity direction, but these frames have no global_orient "
                         "(their canonical frame discards it); train it with network_overrides gravity_input=false")
    return frames["gravity"][idx]
