"""SMPL-family bodies (SMPL-X, SMPL-H, SMPL) from the user's own licensed ``.npz`` file.

Our own implementation of the published model (no dependency on the non-commercial ``smplx`` package):

    v_shaped = v_template + shapedirs[..., :S] @ betas + exprdirs @ expression
    J_rest   = J_regressor @ v_shaped
    v_posed  = v_shaped + posedirs^T (vec(R_1..R_{J-1}) - vec(I))        (pose correctives)
    v        = LBS(v_posed, weights, FK(R, J_rest)) + transl

Keys: ``v_template (V,3)``, ``f (F,3)``, ``shapedirs (V,3,S[+E])``, ``posedirs (V,3,9(J-1))``,
``J_regressor (J,V)``, ``weights (V,J)``, ``kintree_table (2,J)``, and for SMPL-X/H
``hands_meanl/r (45,)`` (added to the hand poses unless ``flat_hand_mean``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..ops.rotation import axis_angle_to_matrix
from .base import BodyModel
from .pose import SMPLX_JOINTS

REQUIRED = ("v_template", "f", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table")
SMPL_JOINTS = SMPLX_JOINTS[:22] + ["left_hand", "right_hand"]
SMPLH_JOINTS = SMPLX_JOINTS[:22] + SMPLX_JOINTS[25:]


def resolve_smplx_path(path: str | os.PathLike | None, gender: str = "neutral") -> Path:
    """A file, ``DIR/SMPLX_{GENDER}.npz`` or ``DIR/smplx/SMPLX_{GENDER}.npz``; None reads ``CLOSET_SMPLX_MODEL``."""
    if path is None:
        path = os.environ.get("CLOSET_SMPLX_MODEL")
        if not path:
            raise FileNotFoundError("no SMPL-X model given: pass a path or set CLOSET_SMPLX_MODEL to your SMPLX_*.npz")
    p = Path(path)
    if p.is_dir():
        for cand in (p / f"SMPLX_{gender.upper()}.npz", p / "smplx" / f"SMPLX_{gender.upper()}.npz"):
            if cand.is_file():
                return cand
        raise FileNotFoundError(f"no SMPLX_{gender.upper()}.npz in {p} or {p / 'smplx'}")
    if not p.is_file():
        raise FileNotFoundError(f"SMPL-X model file not found: {p}")
    return p


class SMPLFamilyBody(BodyModel):
    """SMPL-X (J=55), SMPL-H (J=52) or SMPL (J=24) from an ``.npz`` with the standard keys."""

    def __init__(self, path, num_betas: int = 10, num_expression: int = 10, flat_hand_mean: bool = False,
                 gender: str = "neutral", dtype: torch.dtype = torch.float32):
        super().__init__()
        path = resolve_smplx_path(path, gender)
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in REQUIRED if k not in z.files]
            if missing:
                raise ValueError(f"{path}: not an SMPL-family model file, missing keys: {', '.join(missing)}")
            d = {k: z[k] for k in z.files}
        V = d["v_template"].shape[0]
        J = d["weights"].shape[1]
        kind = {55: "smplx", 52: "smplh", 24: "smpl"}.get(J)
        if kind is None:
            raise ValueError(f"{path}: {J} joints; expected 55 (SMPL-X), 52 (SMPL-H) or 24 (SMPL)")
        if d["posedirs"].shape != (V, 3, 9 * (J - 1)):
            raise ValueError(f"{path}: posedirs has shape {d['posedirs'].shape}, expected {(V, 3, 9 * (J - 1))}")
        sd = d["shapedirs"]
        n_sd = sd.shape[-1]
        split = 300 if n_sd > 300 else (10 if kind == "smplx" and n_sd >= 20 else n_sd)
        self.kind = kind
        self._num_betas = min(num_betas, split)
        self._num_expression = min(num_expression, max(n_sd - split, 0)) if kind == "smplx" else 0
        jreg = d["J_regressor"]
        parents = d["kintree_table"][0].astype(np.int64)
        parents[0] = -1
        if any(parents[j] >= j for j in range(1, J)):
            raise ValueError(f"{path}: kintree_table is not in topological order")

        def t(x):
            return torch.as_tensor(np.asarray(x, np.float64), dtype=dtype)

        self.register_buffer("v_template", t(d["v_template"]))
        self.register_buffer("shapedirs", t(sd[..., : self._num_betas]))
        self.register_buffer("exprdirs", t(sd[..., split: split + self._num_expression]))
        self.register_buffer("posedirs", t(d["posedirs"].reshape(V * 3, -1).T))  # (9(J-1), 3V)
        self.register_buffer("J_regressor", t(jreg))
        self.register_buffer("weights", t(d["weights"]))
        self.register_buffer("faces", torch.as_tensor(d["f"].astype(np.int64)))
        self.register_buffer("rest_vertices", t(d["v_template"]))
        self.register_buffer("rest_joints", t(jreg @ d["v_template"]))
        if kind in ("smplx", "smplh") and "hands_meanl" in d and not flat_hand_mean:
            hm = np.concatenate([d["hands_meanl"], d["hands_meanr"]]).reshape(30, 3)
        else:
            hm = np.zeros((30, 3))
        self.register_buffer("hand_mean", t(hm), persistent=False)
        self.parents = parents.tolist()
        self.joint_names = {"smplx": SMPLX_JOINTS, "smplh": SMPLH_JOINTS, "smpl": SMPL_JOINTS}[kind]
        self.name = kind
        self.path = str(path)
        self.info = {"source": str(path), "licence": "the user's own SMPL-family licence (not redistributed)"}

    @property
    def num_betas(self) -> int:
        return self._num_betas

    @property
    def num_expression(self) -> int:
        return self._num_expression

    @property
    def face_joints(self) -> bool:
        return self.kind == "smplx"

    def shaped(self, betas=None, expression=None):
        v = self.v_template[None]
        if betas is not None:
            b = betas[:, : self._num_betas]
            if betas.shape[1] > self._num_betas:
                raise ValueError(f"{self.kind} model has {self._num_betas} betas, got {betas.shape[1]}")
            v = v + torch.einsum("bl,vkl->bvk", b, self.shapedirs[..., : b.shape[1]])
        if expression is not None:
            if expression.shape[1] > self._num_expression:
                raise ValueError(f"{self.kind} model has {self._num_expression} expression components, got {expression.shape[1]}")
            e = expression
            v = v + torch.einsum("bl,vkl->bvk", e, self.exprdirs[..., : e.shape[1]])
        return v, torch.einsum("jv,bvk->bjk", self.J_regressor, v)

    def pose_correctives(self, rotations):
        B = rotations.shape[0]
        eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
        feat = (rotations[:, 1:] - eye).reshape(B, -1)  # (B, 9(J-1))
        return (feat @ self.posedirs).reshape(B, -1, 3)

    def smplx_to_pose(self, global_orient, body_pose, left_hand_pose, right_hand_pose, jaw_pose, leye_pose, reye_pose):
        hands = torch.cat([left_hand_pose, right_hand_pose], 1) + self.hand_mean  # (B, 30, 3)
        if self.kind == "smplx":
            full = torch.cat([global_orient[:, None], body_pose, jaw_pose[:, None], leye_pose[:, None],
                              reye_pose[:, None], hands], 1)
        elif self.kind == "smplh":
            full = torch.cat([global_orient[:, None], body_pose, hands], 1)
        else:  # SMPL: body_pose carries 23 joints (21 body + 2 hands), or 21 with zero hands
            if body_pose.shape[1] == 21:
                body_pose = torch.cat([body_pose, body_pose.new_zeros(body_pose.shape[0], 2, 3)], 1)
            full = torch.cat([global_orient[:, None], body_pose], 1)
        if full.shape[1] != self.num_joints:
            raise ValueError(f"{self.kind}: pose has {full.shape[1]} joints, model has {self.num_joints}")
        return axis_angle_to_matrix(full)
