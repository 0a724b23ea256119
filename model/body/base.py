"""What every body model provides, and the output it returns.

A body model is a ``torch.nn.Module`` holding a rest mesh ``(V,3)``, faces ``(F,3)``, dense skinning
weights ``(V,J)``, a joint tree and rest joints. Its :meth:`BodyModel.forward` poses it from
parent-relative joint rotations in its own joint order; :meth:`BodyModel.forward_smplx` takes SMPL-X
parameters (the wire format) and maps them onto its joints. Both go through the one LBS core in
:mod:`closet.model.ops.lbs`, trace into TorchScript/ONNX, and return a :class:`BodyOutput`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..ops.lbs import forward_kinematics, rigid_matrix, skin, vertex_rotations
from ..ops.rotation import axis_angle_to_matrix
from .frozen_format import topology_sha256
from .pose import BODY_FIELDS, FACE_FIELDS, check_pose_fields


@dataclass
class BodyOutput:
    """Posed body. ``vertices (B,V,3)``, ``joints (B,J,3)``, ``joint_transforms (B,J,4,4)`` rest-to-posed
    (transl included), ``rest_vertices (B,V,3)`` (after shape, before pose)."""

    vertices: torch.Tensor
    joints: torch.Tensor
    joint_transforms: torch.Tensor
    rest_vertices: torch.Tensor


class BodyModel(torch.nn.Module):
    """Base class. Subclasses register buffers ``rest_vertices (V,3)``, ``faces (F,3) long``,
    ``weights (V,J)``, ``rest_joints (J,3)`` and set ``parents``, ``joint_names``, ``name``, ``info``.
    A body with a UV layout also registers ``uv (T,2)`` and ``uv_faces (F,3) long`` (see
    :mod:`closet.model.ops.uv`); by default both are None (registered here as empty non-persistent buffers,
    so a subclass can ``register_buffer`` them, e.g. an SMPL-X user's own UVs)."""

    name: str = "body"
    parents: list[int]
    joint_names: list[str]
    info: dict
    uv: torch.Tensor | None
    uv_faces: torch.Tensor | None

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("uv", None, persistent=False)
        self.register_buffer("uv_faces", None, persistent=False)

    # ---- sizes ---------------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return int(self.rest_vertices.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        return 0

    @property
    def num_expression(self) -> int:
        return 0

    @property
    def face_joints(self) -> bool:
        """Whether the body has SMPL-X's jaw and eye joints (so ``jaw_pose``/``leye_pose``/``reye_pose`` act)."""
        return False

    def pose_fields(self) -> tuple[str, ...]:
        """The SMPL-X rotation/translation fields that drive this body (see :mod:`closet.model.body.pose`)."""
        return BODY_FIELDS + (FACE_FIELDS if self.face_joints else ())

    def topology_hash(self) -> str:
        """sha256 over the vertex count, the faces and the joint tree: two models with the same hash can
        share a trained network's template indices."""
        return topology_sha256(self.num_vertices, self.faces.cpu().numpy(), self.parents)

    # ---- posing --------------------------------------------------------------------------------
    def shaped(self, betas: torch.Tensor | None = None, expression: torch.Tensor | None = None):
        """Rest vertices ``(B,V,3)`` and rest joints ``(B,J,3)`` for the given shape (B = 1 without one)."""
        return self.rest_vertices[None], self.rest_joints[None]

    def pose_correctives(self, rotations: torch.Tensor) -> torch.Tensor | None:
        """``(B,J,3,3)`` -> ``(B,V,3)`` rest-space offsets, or None for models without them."""
        return None

    def forward(
        self,
        pose: torch.Tensor,
        transl: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
        expression: torch.Tensor | None = None,
    ) -> BodyOutput:
        """Pose the body.

        Args:
            pose: ``(B,J,3)`` axis-angle or ``(B,J,3,3)`` rotations, parent-relative, in this model's
                joint order (``joint_names``).
            transl: ``(B,3)`` translation added to everything.
            betas, expression: ``(B,S)``, ``(B,E)`` where the model has them.
        """
        rot = axis_angle_to_matrix(pose) if pose.shape[-1] == 3 and pose.dim() == 3 else pose
        B = rot.shape[0]
        v_shaped, j_rest = self.shaped(betas, expression)
        v_shaped = v_shaped.expand(B, -1, -1)
        j_rest = j_rest.expand(B, -1, -1)
        corr = self.pose_correctives(rot)
        v_rest = v_shaped if corr is None else v_shaped + corr
        joints, A = forward_kinematics(rot, j_rest, self.parents)
        if transl is not None:
            joints = joints + transl[:, None]
            A = rigid_matrix(A[..., :3, :3], A[..., :3, 3] + transl[:, None])
        verts = skin(v_rest, self.weights, A)
        return BodyOutput(vertices=verts, joints=joints, joint_transforms=A, rest_vertices=v_shaped)

    def smplx_to_pose(
        self,
        global_orient: torch.Tensor,
        body_pose: torch.Tensor,
        left_hand_pose: torch.Tensor,
        right_hand_pose: torch.Tensor,
        jaw_pose: torch.Tensor,
        leye_pose: torch.Tensor,
        reye_pose: torch.Tensor,
    ) -> torch.Tensor:
        """SMPL-X axis-angle fields (``(B,3)``, ``(B,21,3)``, ``(B,15,3)`` x2, ``(B,3)`` x3) ->
        ``(B,J,3,3)`` rotations in this model's joint order."""
        raise NotImplementedError

    def root_rotation(self, global_orient: torch.Tensor) -> torch.Tensor:
        """The root joint's world rotation ``(B, 3, 3)`` for SMPL-X ``global_orient (B, 3)``: the rotation of
        the root's rest-to-posed transform (the canonical frame's, :func:`closet.model.ops.canonical.root_frame`),
        which depends on no other joint."""
        B = global_orient.shape[0]
        z3, z15 = global_orient.new_zeros(B, 3), global_orient.new_zeros(B, 15, 3)
        return self.smplx_to_pose(global_orient, global_orient.new_zeros(B, 21, 3), z15, z15, z3, z3, z3)[:, 0]

    def forward_smplx(
        self,
        global_orient: torch.Tensor,
        body_pose: torch.Tensor,
        left_hand_pose: torch.Tensor | None = None,
        right_hand_pose: torch.Tensor | None = None,
        transl: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
        expression: torch.Tensor | None = None,
        jaw_pose: torch.Tensor | None = None,
        leye_pose: torch.Tensor | None = None,
        reye_pose: torch.Tensor | None = None,
    ) -> BodyOutput:
        """Pose from SMPL-X parameters (the wire format; see :mod:`closet.model.body.pose`)."""
        B = global_orient.shape[0]
        z3 = global_orient.new_zeros(B, 3)
        z15 = global_orient.new_zeros(B, 15, 3)
        rot = self.smplx_to_pose(
            global_orient,
            body_pose,
            z15 if left_hand_pose is None else left_hand_pose,
            z15 if right_hand_pose is None else right_hand_pose,
            z3 if jaw_pose is None else jaw_pose,
            z3 if leye_pose is None else leye_pose,
            z3 if reye_pose is None else reye_pose,
        )
        return self.forward(rot, transl=transl, betas=betas, expression=expression)

    def forward_pose(self, pose) -> BodyOutput:
        """Convenience: an :class:`~closet.model.body.pose.SMPLXPose` (numpy) -> :class:`BodyOutput`."""
        check_pose_fields(pose, self.pose_fields(), self.name, self.num_betas, self.num_expression)
        t = {k: torch.as_tensor(v, dtype=self.rest_vertices.dtype) for k, v in pose.as_dict().items()}
        return self.forward_smplx(
            t["global_orient"], t["body_pose"], t["left_hand_pose"], t["right_hand_pose"], t["transl"],
            t["betas"] if t["betas"].shape[1] else None, t["expression"] if t["expression"].shape[1] else None,
            t["jaw_pose"], t["leye_pose"], t["reye_pose"],
        )

    def vertex_frames(self, joint_transforms: torch.Tensor) -> torch.Tensor:
        """POP's per-vertex local frames ``(B,V,3,3)`` from ``(B,J,4,4)`` (see ``ops.lbs.vertex_rotations``)."""
        return vertex_rotations(self.weights, joint_transforms)

    def describe(self) -> dict:
        return {
            "name": self.name,
            "vertices": self.num_vertices,
            "faces": int(self.faces.shape[0]),
            "joints": self.num_joints,
            "betas": self.num_betas,
            "expression": self.num_expression,
            "topology_sha256": self.topology_hash(),
            **self.info,
        }
