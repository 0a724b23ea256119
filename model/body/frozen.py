"""The default body: Anny (NAVER LABS; Apache-2.0 code, CC0 MakeHuman assets), frozen into our own file.

At run time nothing imports ``anny``: :func:`closet.model.body.freeze.freeze_anny` exported, once, the
rest mesh, faces, sparse skinning weights, bone tree and rest bone frames of one phenotype with the
``mixamo`` rig into a small ``.npz`` (no pickles), converted from Anny's Z-up frame into SMPL-X's Y-up
frame (``smplx = C^T anny``, ``C = [[1,0,0],[0,0,-1],[0,1,0]]``), so outputs share SMPL-X's axes.

SMPL-X poses drive it because the 52 mixamo bones map one-to-one, with the same parent tree, onto SMPL-X
joints 0-21 and 25-54 (jaw and eyes are dropped). Anny's rest pose is an A-pose, SMPL-X's a T-pose: the
shoulder joint gets the rest-to-T rotation ``Q`` (arm direction to the horizontal), and every joint
below it is conjugated, ``L = Q^T L' Q``, so a zero SMPL-X pose gives a T-pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..ops.rotation import axis_angle_to_matrix, rotation_between
from .base import BodyModel
from .frozen_format import FORMAT, read_frozen, save_frozen  # noqa: F401  (re-exported)
from .pose import SMPLX_JOINTS

ASSETS = Path(__file__).resolve().parent / "assets"

_MIXAMO_BODY = {
    "Hips": "pelvis", "LeftUpLeg": "left_hip", "RightUpLeg": "right_hip", "Spine": "spine1",
    "LeftLeg": "left_knee", "RightLeg": "right_knee", "Spine1": "spine2", "LeftFoot": "left_ankle",
    "RightFoot": "right_ankle", "Spine2": "spine3", "LeftToeBase": "left_foot", "RightToeBase": "right_foot",
    "Neck": "neck", "LeftShoulder": "left_collar", "RightShoulder": "right_collar", "Head": "head",
    "LeftArm": "left_shoulder", "RightArm": "right_shoulder", "LeftForeArm": "left_elbow",
    "RightForeArm": "right_elbow", "LeftHand": "left_wrist", "RightHand": "right_wrist",
}


def mixamo_to_smplx_name(bone: str) -> str:
    """``mixamorig:LeftHandIndex2`` -> ``left_index2``; body bones through the table above."""
    b = bone.split(":")[-1]
    if b in _MIXAMO_BODY:
        return _MIXAMO_BODY[b]
    for side in ("Left", "Right"):
        pre = f"{side}Hand"
        if b.startswith(pre):
            return f"{side.lower()}_{b[len(pre):-1].lower()}{b[-1]}"
    raise KeyError(f"no SMPL-X joint for bone {bone!r}")


def default_asset(decimated: bool = False) -> Path:
    return ASSETS / ("anny_mixamo_10pc.npz" if decimated else "anny_mixamo.npz")


class FrozenBody(BodyModel):
    """A frozen Anny phenotype (or any body in the frozen format). No shape parameters at run time."""

    def __init__(self, path: str | Path | None = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        path = Path(path) if path is not None else default_asset()
        if not path.is_file():
            raise FileNotFoundError(f"frozen body file not found: {path}")
        d = read_frozen(path)
        self.path = str(path)
        self.info = d["meta"]
        self.name = self.info.get("name", path.stem)
        w = d["weights"]
        self.register_buffer("rest_vertices", torch.as_tensor(d["rest_vertices"], dtype=dtype))
        self.register_buffer("faces", torch.as_tensor(d["faces"].astype(np.int64)))
        self.register_buffer("weights", torch.as_tensor(w, dtype=dtype))
        self.register_buffer("rest_joints", torch.as_tensor(d["rest_joints"], dtype=dtype))
        self.register_buffer("rest_joint_frames", torch.as_tensor(d["rest_joint_frames"], dtype=dtype))
        if "uv" in d:  # optional UV layout (see frozen_format); non-persistent: not in state dicts
            self.register_buffer("uv", torch.as_tensor(d["uv"], dtype=dtype), persistent=False)
            self.register_buffer("uv_faces", torch.as_tensor(d["uv_faces"].astype(np.int64)), persistent=False)
        self.parents = [int(p) for p in d["parents"]]
        self.joint_names = [str(n) for n in d["joint_names"]]
        self._setup_smplx_map()

    def _setup_smplx_map(self) -> None:
        """Index of each of our joints in SMPL-X's 55, and the A-to-T arm correction ``pre @ L' @ post``."""
        J = self.num_joints
        idx = [SMPLX_JOINTS.index(mixamo_to_smplx_name(n)) for n in self.joint_names]
        self.register_buffer("smplx_index", torch.as_tensor(idx, dtype=torch.long), persistent=False)
        pre = torch.eye(3, dtype=torch.float64).repeat(J, 1, 1)
        post = pre.clone()
        rj = self.rest_joints.double()
        for side, target in (("left", 1.0), ("right", -1.0)):
            names = [mixamo_to_smplx_name(n) for n in self.joint_names]
            sh, wr = names.index(f"{side}_shoulder"), names.index(f"{side}_wrist")
            q = rotation_between(rj[wr] - rj[sh], torch.tensor([target, 0.0, 0.0], dtype=torch.float64))
            post[sh] = q
            for j in range(J):  # every descendant of the shoulder
                a = j
                while a > sh:
                    a = self.parents[a]
                if a == sh and j != sh:
                    pre[j], post[j] = q.T, q
        dtype = self.rest_vertices.dtype
        self.register_buffer("smplx_pre", pre.to(dtype), persistent=False)
        self.register_buffer("smplx_post", post.to(dtype), persistent=False)

    def smplx_to_pose(self, global_orient, body_pose, left_hand_pose, right_hand_pose, jaw_pose, leye_pose, reye_pose):
        full = torch.cat(
            [global_orient[:, None], body_pose, jaw_pose[:, None], leye_pose[:, None], reye_pose[:, None],
             left_hand_pose, right_hand_pose], 1,
        )  # (B, 55, 3) SMPL-X order
        rot = axis_angle_to_matrix(full.index_select(1, self.smplx_index))  # (B, J, 3, 3)
        return self.smplx_pre @ rot @ self.smplx_post
