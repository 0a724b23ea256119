"""Rotation conversions, batched, written once for the whole project.

All functions take and return torch tensors with arbitrary leading batch dimensions ``(...)``.
They avoid data-dependent control flow so they trace cleanly into TorchScript and ONNX.
"""

from __future__ import annotations

import torch


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula.

    Args:
        rotvec: ``(..., 3)`` axis-angle vectors (angle in radians = vector norm).
    Returns:
        ``(..., 3, 3)`` rotation matrices. Exact at zero angle (the Taylor branch is blended in, no NaN
        in value or gradient).
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)  # (..., 1)
    small = theta2 < 1e-12
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # sin(t)/t and (1-cos(t))/t^2 with their series near 0
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`axis_angle_to_matrix` for rotation matrices ``(..., 3, 3)`` -> ``(..., 3)``.

    Uses the quaternion route (stable near 0 and near pi).
    """
    q = matrix_to_quaternion(matrix)  # (..., 4) wxyz, w >= 0
    w, xyz = q[..., :1], q[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, w)
    scale = torch.where(s < 1e-8, 2.0 / w.clamp_min(1e-8), angle / s.clamp_min(1e-12))
    return xyz * scale


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations -> ``(..., 4)`` unit quaternions (w, x, y, z) with w >= 0."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cand = torch.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        -1,
    )
    best = cand.argmax(-1)
    r = 0.5 * torch.sqrt(cand.clamp_min(1e-12))  # (..., 4)
    # The four standard extraction formulas, each dividing by 4 * its own large component.
    qw = torch.stack([r[..., 0], (m[..., 2, 1] - m[..., 1, 2]) / (4 * r[..., 0]),
                      (m[..., 0, 2] - m[..., 2, 0]) / (4 * r[..., 0]), (m[..., 1, 0] - m[..., 0, 1]) / (4 * r[..., 0])], -1)
    qx = torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / (4 * r[..., 1]), r[..., 1],
                      (m[..., 0, 1] + m[..., 1, 0]) / (4 * r[..., 1]), (m[..., 0, 2] + m[..., 2, 0]) / (4 * r[..., 1])], -1)
    qy = torch.stack([(m[..., 0, 2] - m[..., 2, 0]) / (4 * r[..., 2]), (m[..., 0, 1] + m[..., 1, 0]) / (4 * r[..., 2]),
                      r[..., 2], (m[..., 1, 2] + m[..., 2, 1]) / (4 * r[..., 2])], -1)
    qz = torch.stack([(m[..., 1, 0] - m[..., 0, 1]) / (4 * r[..., 3]), (m[..., 0, 2] + m[..., 2, 0]) / (4 * r[..., 3]),
                      (m[..., 1, 2] + m[..., 2, 1]) / (4 * r[..., 3]), r[..., 3]], -1)
    allq = torch.stack([qw, qx, qy, qz], -2)  # (..., 4 candidates, 4)
    q = torch.gather(allq, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` quaternions (w, x, y, z), normalised here -> ``(..., 3, 3)`` rotations."""
    q = quat / quat.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(q.shape[:-1] + (3, 3))


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Smallest rotation taking direction ``a`` to direction ``b``; ``(..., 3)`` each -> ``(..., 3, 3)``.

    Antiparallel inputs are not supported (the axis is undefined); callers use it for small corrections.
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b)
    s = axis.norm(dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(s, c)
    return axis_angle_to_matrix(axis / s.clamp_min(1e-12) * angle)
