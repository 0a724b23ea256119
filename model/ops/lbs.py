"""The linear-blend-skinning core shared by every body model, the data generator, the network and export.

Conventions (those of SMPL/SMPL-X, which Anny's ``local-ref`` parameterisation also follows):

* a pose is one rotation per joint, ``(B, J, 3, 3)``, each *relative to its parent* and expressed in the
  world-aligned axes of the rest pose; joint 0's rotation is the global orientation;
* ``parents[j] < j`` for every ``j > 0`` and ``parents[0] == -1`` (topological order);
* ``joint_transforms`` are the rigid rest-to-posed transforms ``A_j`` ``(B, J, 4, 4)``: a rest-space point
  rigidly attached to joint ``j`` moves to ``A_j @ [p; 1]``;
* skinning: ``v = sum_j w_vj A_j [v_rest; 1]``.

Everything is dense tensor algebra (no data-dependent control flow), so it traces into TorchScript and
ONNX; the only Python loop is over the (constant) joint tree.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def forward_kinematics(
    rotations: torch.Tensor, rest_joints: torch.Tensor, parents: Sequence[int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Compose parent-relative rotations along the kinematic tree.

    Args:
        rotations: ``(B, J, 3, 3)`` parent-relative rotations (joint 0 = global orientation).
        rest_joints: ``(B, J, 3)`` or ``(J, 3)`` joint centres in the rest pose.
        parents: ``J`` parent indices, ``parents[0] == -1``, ``parents[j] < j``.
    Returns:
        posed_joints: ``(B, J, 3)`` joint centres after posing (root joint stays where it was at rest).
        joint_transforms: ``(B, J, 4, 4)`` rest-to-posed rigid transforms ``A_j``.
    """
    B, J = rotations.shape[:2]
    if rest_joints.dim() == 2:
        rest_joints = rest_joints.expand(B, J, 3)
    world_rot = [rotations[:, 0]]
    world_pos = [rest_joints[:, 0]]
    for j in range(1, J):
        p = int(parents[j])
        offset = (rest_joints[:, j] - rest_joints[:, p])[..., None]  # (B, 3, 1)
        world_pos.append(world_pos[p] + (world_rot[p] @ offset)[..., 0])
        world_rot.append(world_rot[p] @ rotations[:, j])
    rot = torch.stack(world_rot, 1)  # (B, J, 3, 3)
    pos = torch.stack(world_pos, 1)  # (B, J, 3)
    trans = pos - (rot @ rest_joints[..., None])[..., 0]
    return pos, rigid_matrix(rot, trans)


def rigid_matrix(rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` and ``(..., 3)`` -> homogeneous ``(..., 4, 4)``."""
    top = torch.cat([rotation, translation[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def blend_transforms(weights: torch.Tensor, joint_transforms: torch.Tensor) -> torch.Tensor:
    """Per-vertex blended transforms ``sum_j w_vj A_j``.

    Args:
        weights: ``(V, J)`` or ``(B, V, J)`` skinning weights (rows sum to 1).
        joint_transforms: ``(B, J, 4, 4)``.
    Returns:
        ``(B, V, 3, 4)`` blended affine transforms (top 3 rows; not re-orthonormalised).
    """
    A = joint_transforms[..., :3, :].flatten(-2)  # (B, J, 12)
    if weights.dim() == 2:
        T = torch.matmul(weights, A)  # (B, V, 12)
    else:
        T = torch.bmm(weights, A)
    return T.unflatten(-1, (3, 4))


def skin(rest_vertices: torch.Tensor, weights: torch.Tensor, joint_transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning.

    Args:
        rest_vertices: ``(B, V, 3)`` or ``(V, 3)`` rest-pose positions (after any shape/pose correctives).
        weights: ``(V, J)`` or ``(B, V, J)``.
        joint_transforms: ``(B, J, 4, 4)`` rest-to-posed transforms.
    Returns:
        ``(B, V, 3)`` posed positions.
    """
    T = blend_transforms(weights, joint_transforms)
    if rest_vertices.dim() == 2:
        rest_vertices = rest_vertices.expand(T.shape[0], -1, -1)
    return (T[..., :3] @ rest_vertices[..., None])[..., 0] + T[..., 3]


def vertex_rotations(weights: torch.Tensor, joint_transforms: torch.Tensor) -> torch.Tensor:
    """POP's ``vtransf``: the rotation part of each vertex's blended transform, ``sum_j w_vj R_j``.

    Args:
        weights: ``(V, J)`` or ``(B, V, J)``.
        joint_transforms: ``(B, J, 4, 4)``.
    Returns:
        ``(B, V, 3, 3)`` (not re-orthonormalised, as in POP).
    """
    R = joint_transforms[..., :3, :3].flatten(-2)  # (B, J, 9)
    if weights.dim() == 2:
        T = torch.matmul(weights, R)
    else:
        T = torch.bmm(weights, R)
    return T.unflatten(-1, (3, 3))


def relaxed_weights(weights: torch.Tensor, logits: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Skinning weights that start at ``weights`` and move by learned ``logits``: ``softmax(log(w + eps) + l)``
    over the joints.

    With ``logits = 0`` the result is ``(w + eps) / (1 + J eps)``, the given weights to within ``J eps`` (so a
    zero-initialised table starts at the body's skinning); every row sums to 1 and stays positive, and a
    joint with no weight at the start can gain one (SkiRT's learned weights for loose garments).

    Args:
        weights: ``(..., V, J)`` non-negative weights (rows sum to 1).
        logits: ``(..., V, J)`` learned offsets in log space.
    Returns:
        ``(..., V, J)`` weights.
    """
    return torch.softmax(torch.log(weights + eps) + logits, -1)
