"""The one canonical frame the network sees: the body's root rotation and position removed.

POP's packed data and CloSET's network work in a body-centred frame: the pelvis (root joint) at the
origin and the global orientation removed. A clothed body that moves rigidly (turns, walks, falls over)
then looks the same to the network, and so does its clothing: the output moves rigidly with the body.
The gravity direction is discarded with the root rotation, as in POP; a network that needs it (a skirt
drapes differently on a body lying down) gets it back as an explicit input, :func:`gravity_direction`: the
world's down direction in the canonical frame. That input is invariant to turning about the vertical axis
and to translation, so clothing still moves rigidly with the body under those, and changes, as cloth does,
when the body tilts against gravity.

The root frame is read off the root joint's rest-to-posed transform ``A_0`` (rotation ``R = A_0[:3,:3]``)
and the body's rest root joint ``j_0``: the root's posed position is ``o = A_0 [j_0; 1]``. The frame maps
canonical to world coordinates, ``x_world = R x_can + o``. Everything is dense tensor algebra on
``(B, ...)`` batches, so it traces into TorchScript and ONNX; the exported ``clothe`` graphs apply it
around the network, and the synthetic data generator writes its frames through it.

Canonical quantities (``G = [R | o]``, ``G^-1 = [R^T | -R^T o]``):

* points ``p_can = R^T (p - o)``; directions (normals) ``n_can = R^T n``;
* joint transforms ``A_can = G^-1 A`` (so per-vertex frames become ``R^T sum_j w_vj R_j``);
* the root joint's canonical transform is ``[I | -j_0]``: the pelvis sits at the origin.

For bodies with shape parameters the rest root ``j_0`` passed here is the template's (zero shape); the
canonical origin is then the posed position of the template's root, a constant shape-dependent offset
from the shaped pelvis. The frame stays exactly rigid-equivariant either way: moving the body by a rigid
``M`` maps ``A_0`` to ``M A_0`` and hence ``G`` to ``M G``, leaving every canonical quantity unchanged.
"""

from __future__ import annotations

import torch

__all__ = ["root_frame", "to_canonical", "to_world", "canonical_body", "points_to_world", "gravity_direction", "WORLD_UP"]

#: the world's up axis of the body models (SMPL-X and Anny: +Y)
WORLD_UP = (0.0, 1.0, 0.0)


def root_frame(joint_transforms: torch.Tensor, rest_root: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The canonical-to-world frame of each posed body.

    Args:
        joint_transforms: ``(B, J, 4, 4)`` rest-to-posed joint transforms (joint 0 the root).
        rest_root: ``(3,)`` the root joint's rest position.
    Returns:
        rotation ``(B, 3, 3)`` (the root's world rotation) and origin ``(B, 3)`` (the root's posed position).
    """
    A0 = joint_transforms[:, 0]
    R = A0[:, :3, :3]
    origin = (R @ rest_root.to(A0.dtype)[:, None])[..., 0] + A0[:, :3, 3]
    return R, origin


def to_canonical(x: torch.Tensor, rotation: torch.Tensor, origin: torch.Tensor | None = None) -> torch.Tensor:
    """World -> canonical: ``R^T (x - o)`` for points, ``R^T x`` for directions (``origin=None``).

    ``x (B, N, 3)``, ``rotation (B, 3, 3)``, ``origin (B, 3)``. Right-multiplying row vectors by ``R`` is
    ``R^T`` applied to each point."""
    if origin is not None:
        x = x - origin[:, None]
    return x @ rotation


def to_world(x: torch.Tensor, rotation: torch.Tensor, origin: torch.Tensor | None = None) -> torch.Tensor:
    """Canonical -> world: ``R x + o`` for points, ``R x`` for directions (``origin=None``).

    ``x (B, N, 3)``, ``rotation (B, 3, 3)``, ``origin (B, 3)``."""
    y = x @ rotation.transpose(-1, -2)
    return y if origin is None else y + origin[:, None]


def canonical_body(
    vertices: torch.Tensor, joint_transforms: torch.Tensor, rest_root: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A posed body in the canonical frame.

    Args:
        vertices: ``(B, V, 3)`` posed vertices (world).
        joint_transforms: ``(B, J, 4, 4)`` rest-to-posed transforms (world).
        rest_root: ``(3,)`` the root joint's rest position.
    Returns:
        ``vertices (B, V, 3)`` and ``joint_transforms (B, J, 4, 4)`` in the canonical frame, and the frame:
        ``rotation (B, 3, 3)``, ``origin (B, 3)`` (``x_world = rotation @ x_can + origin``).
    """
    R, o = root_frame(joint_transforms, rest_root)
    Rt = R.transpose(-1, -2)
    rot = Rt[:, None] @ joint_transforms[..., :3, :3]  # (B, J, 3, 3)
    trans = (joint_transforms[..., :3, 3] - o[:, None]) @ R  # (B, J, 3): R^T (t_j - o)
    top = torch.cat([rot, trans[..., None]], -1)
    A = torch.cat([top, joint_transforms[..., 3:, :]], -2)
    return to_canonical(vertices, R, o), A, R, o


def points_to_world(
    points: torch.Tensor, normals: torch.Tensor, rotation: torch.Tensor, origin: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's canonical outputs back in the world: points ``(B, N, 3)`` moved, normals rotated."""
    return to_world(points, rotation, origin), to_world(normals, rotation)


def gravity_direction(rotation: torch.Tensor, up: tuple[float, float, float] = WORLD_UP) -> torch.Tensor:
    """The world's down direction in each body's canonical frame: ``R^T (-up)``, a unit vector ``(B, 3)``.

    ``rotation (B, 3, 3)`` is the canonical-to-world rotation (:func:`root_frame`); ``up`` the world's up
    axis (unit). Standing upright gives about ``(0, -1, 0)``, lying on the back about ``(0, 0, -1)``."""
    down = -torch.as_tensor(up, dtype=rotation.dtype, device=rotation.device)
    return down @ rotation  # row vector times R is R^T applied to it
