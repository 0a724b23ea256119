"""Rotation conversions, batched, written once for the whole project: torch for the differentiable model,
numpy for the serving and animation paths.

Conventions, shared by both halves:

* axis-angle ``(..., 3)``: the rotation axis scaled by the angle in radians (SMPL-X's pose parameters);
* rotation matrices ``(..., 3, 3)`` act on column vectors (``x' = R x``);
* quaternions ``(..., 4)`` are ``(w, x, y, z)``, unit length; the product ``p * q`` applies ``q`` first.

Every concept has one section below. The torch function (the name alone) takes and returns tensors with
arbitrary leading batch dimensions ``(...)``, has no data-dependent control flow, so it traces into
TorchScript and ONNX, and is differentiable everywhere (no NaN at zero angle). Its numpy counterpart (the
same name with ``_np``) computes in float64 with scipy.spatial.transform.Rotation's formulas, so that the
serving path needs neither torch nor scipy (``tests/test_docker_files.py`` runs it with both blocked). torch
is imported inside the torch functions for the same reason: importing this module imports numpy only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


# ---- axis-angle -> matrix --------------------------------------------------------------------------------
def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: axis-angle ``(..., 3)`` -> rotation matrices ``(..., 3, 3)``.

    Exact at zero angle: the series of ``sin(t)/t`` and ``(1-cos(t))/t^2`` is blended in below ``t^2 = 1e-12``,
    so neither the value nor the gradient is NaN there.
    """
    import torch

    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)  # (..., 1)
    small = theta2 < 1e-12
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def axis_angle_to_matrix_np(rotvec: np.ndarray) -> np.ndarray:
    """:func:`axis_angle_to_matrix` in numpy: ``(..., 3)`` -> ``(..., 3, 3)`` float64; below an angle of
    1e-12 the coefficients are their limits (1 and 1/2)."""
    w = np.asarray(rotvec, np.float64)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-12
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0, np.sin(ths) / ths)
    b = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * (K @ K)


# ---- matrix -> axis-angle --------------------------------------------------------------------------------
def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`axis_angle_to_matrix`: rotation matrices ``(..., 3, 3)`` -> axis-angle ``(..., 3)``,
    angle in ``[0, pi]``. Goes through the quaternion, which is stable near 0 and near pi."""
    import torch

    q = matrix_to_quaternion(matrix)  # (..., 4) wxyz, w >= 0
    w, xyz = q[..., :1], q[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(s, w)
    scale = torch.where(s < 1e-8, 2.0 / w.clamp_min(1e-8), angle / s.clamp_min(1e-12))
    return xyz * scale


# ---- matrix -> quaternion --------------------------------------------------------------------------------
def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` -> unit quaternions ``(..., 4)`` (w, x, y, z) with ``w >= 0``.

    Of the four standard extraction formulas, each rotation uses the one that divides by its largest
    component (Shepperd's method), so no division is ill-conditioned.
    """
    import torch

    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cand = torch.stack([1.0 + m00 + m11 + m22, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22,
                        1.0 - m00 - m11 + m22], -1)
    best = cand.argmax(-1)
    r = 0.5 * torch.sqrt(cand.clamp_min(1e-12))  # (..., 4)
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


def matrix_to_quaternion_np(matrix: np.ndarray) -> np.ndarray:
    """:func:`matrix_to_quaternion` in numpy for orthogonal matrices: ``(..., 3, 3)`` -> ``(..., 4)`` float64
    (w, x, y, z), scipy's ``Rotation.from_matrix`` branch choice and arithmetic; the sign of ``w`` is not
    normalised (a quaternion and its negation are the same rotation)."""
    m = np.asarray(matrix, np.float64)
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = (np.moveaxis(row, -1, 0) for row in np.moveaxis(m, -2, 0))
    tr = m00 + m11 + m22
    choice = np.argmax(np.stack([m00, m11, m22, tr], -1), -1)[..., None, None]
    cand = np.stack([  # (..., 4 candidates, 4) in (x, y, z, w): the largest component is 1 - tr + 2 m_ii or 1 + tr
        np.stack([1 - tr + 2 * m00, m10 + m01, m20 + m02, m21 - m12], -1),
        np.stack([m01 + m10, 1 - tr + 2 * m11, m21 + m12, m02 - m20], -1),
        np.stack([m02 + m20, m12 + m21, 1 - tr + 2 * m22, m10 - m01], -1),
        np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + tr], -1),
    ], -2)
    q = np.take_along_axis(cand, np.broadcast_to(choice, choice.shape[:-2] + (1, 4)), -2)[..., 0, :]
    q = q / np.sqrt((q * q).sum(-1, keepdims=True))
    return q[..., [3, 0, 1, 2]]


# ---- quaternion -> matrix --------------------------------------------------------------------------------
def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(..., 4)`` (w, x, y, z), normalised here -> rotation matrices ``(..., 3, 3)``."""
    import torch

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


# ---- axis-angle <-> quaternion (numpy) -----------------------------------------------------------------
def axis_angle_to_quaternion_np(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle ``(..., 3)`` -> unit quaternions ``(..., 4)`` float64 (w, x, y, z), ``w >= 0`` for angles up
    to pi; ``sin(t/2)/t`` by its series below an angle of 1e-3 (scipy's ``Rotation.from_rotvec``)."""
    v = np.asarray(rotvec, np.float64)
    angle = np.sqrt((v * v).sum(-1, keepdims=True))
    a2 = angle * angle
    small = angle <= 1e-3
    scale = np.where(small, 0.5 - a2 / 48 + a2 * a2 / 3840, np.sin(angle / 2) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(angle / 2), v * scale], -1)


def quaternion_to_axis_angle_np(quat: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` (w, x, y, z), normalised here -> axis-angle ``(..., 3)`` float64 with the angle
    in ``[0, pi]`` (scipy's ``Rotation.as_rotvec``): the quaternion is first made canonical (``w > 0``, or
    for ``w == 0`` the first nonzero of x, y, z positive), so the two quaternions of a rotation give the
    same vector; ``t/sin(t/2)`` by its series below an angle of 1e-3."""
    q = np.asarray(quat, np.float64)
    q = q / np.sqrt((q * q).sum(-1, keepdims=True))
    w, x, y, z = np.moveaxis(q, -1, 0)
    flip = (w < 0) | ((w == 0) & ((x < 0) | ((x == 0) & ((y < 0) | ((y == 0) & (z < 0))))))
    q = np.where(flip[..., None], -q, q)
    angle = 2 * np.arctan2(np.sqrt((q[..., 1:] ** 2).sum(-1, keepdims=True)), q[..., :1])
    a2 = angle * angle
    small = angle <= 1e-3
    scale = np.where(small, 2 + a2 / 12 + 7 * a2 * a2 / 2880, angle / np.where(small, 1.0, np.sin(angle / 2)))
    return scale * q[..., 1:]


# ---- quaternion product and interpolation (numpy) --------------------------------------------------------
def quaternion_multiply_np(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The composition ``p * q`` (``q`` applied first) of quaternions ``(..., 4)`` (w, x, y, z), broadcast;
    float64, not renormalised."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    c = np.cross(p[..., 1:], q[..., 1:])
    xyz = p[..., :1] * q[..., 1:] + q[..., :1] * p[..., 1:] + c
    w = p[..., 0] * q[..., 0] - p[..., 1] * q[..., 1] - p[..., 2] * q[..., 2] - p[..., 3] * q[..., 3]
    return np.concatenate([w[..., None], xyz], -1)


def quaternion_slerp_np(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc: unit quaternions ``q0, q1 (..., 4)`` and weights
    ``t (..., 1)`` of ``q1`` (0 gives ``q0``) -> unit quaternions ``(..., 4)``. Nearly equal quaternions
    (``sin`` of their angle below 1e-6) are interpolated linearly, then normalised."""
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    near = s < 1e-6
    s_safe = np.where(near, 1.0, s)
    a = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / s_safe)
    b = np.where(near, t, np.sin(t * theta) / s_safe)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# ---- the rotation between two directions -----------------------------------------------------------------
def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotation taking direction ``a`` to direction ``b``: ``(..., 3)`` each -> ``(..., 3, 3)``.

    Antiparallel inputs are not supported (the axis is undefined); callers use it for small corrections.
    """
    import torch

    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b)
    s = axis.norm(dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    angle = torch.atan2(s, c)
    return axis_angle_to_matrix(axis / s.clamp_min(1e-12) * angle)
