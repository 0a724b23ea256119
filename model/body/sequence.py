"""Motion sequences as SMPL-X parameters: the :class:`Motion` holder, resampling, and AMASS-style files.

numpy only (no torch, no scipy), so the animation service reads and resamples uploads without the training
stack. Rotations are SMPL-X axis-angle; resampling slerps them (shortest path) and lerps everything else, with
the numpy rotations of :mod:`closet.model.ops.rotation`.
"""

from __future__ import annotations

import math
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..ops.axes import up_rotation
from ..ops.rotation import (
    axis_angle_to_quaternion_np,
    matrix_to_quaternion_np,
    quaternion_multiply_np,
    quaternion_slerp_np,
    quaternion_to_axis_angle_np,
)
from .pose import FACE_FIELDS, ROTATION_FIELDS, PoseError, SMPLXPose, parse_pose

__all__ = ["Motion", "ROTATION_FIELDS", "AMASS_KEYS", "resample", "load_amass", "save_amass", "loop_motion"]

#: keys of an AMASS-style ``.npz`` that carry the pose (others, e.g. ``gender``, ``dmpls``, are ignored)
AMASS_KEYS: tuple[str, ...] = ("poses", "trans", "transl", "global_orient", "body_pose", "left_hand_pose",
                               "right_hand_pose") + FACE_FIELDS


@dataclass
class Motion:
    """A motion clip: ``pose`` holds ``T`` frames of SMPL-X parameters sampled at ``fps`` frames/s."""

    name: str
    fps: float
    pose: SMPLXPose
    loop: bool = False

    @property
    def num_frames(self) -> int:
        return self.pose.batch_size

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.num_frames - 1) / self.fps


class MotionError(ValueError):
    """A motion file that cannot be used. ``field`` is what is at fault (``body``: the file's contents, ``fps``: its
    frame rate) and ``code`` the kind (``unreadable_motion``: not a readable file; ``invalid_motion``: readable,
    but not a motion this takes); callers read them, never the wording."""

    def __init__(self, message: str, field: str = "body", code: str = "invalid_motion"):
        super().__init__(message)
        self.field, self.code = field, code


def resampled_count(num_frames: int, src_fps: float, dst_fps: float) -> int:
    """How many frames ``dst_fps`` puts over the time span of ``num_frames`` frames at ``src_fps``: the first
    at time 0, the last at or before the source's last frame."""
    if not (src_fps > 0 and dst_fps > 0 and math.isfinite(src_fps) and math.isfinite(dst_fps)):
        raise MotionError(f"frame rates must be positive, got {src_fps} -> {dst_fps}", field="fps")
    return int(math.floor((num_frames - 1) * dst_fps / src_fps + 1e-6)) + 1


def resample_times(num_frames: int, src_fps: float, dst_fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where ``floor((T-1) dst/src) + 1`` frames at ``dst_fps`` fall on a ``T``-frame sequence at ``src_fps``:
    ``i0, i1 (n,)`` the neighbouring source frames and ``w (n,)`` the weight of ``i1``."""
    n = resampled_count(num_frames, src_fps, dst_fps)
    t = np.arange(n) * (src_fps / dst_fps)
    i0 = np.minimum(np.floor(t).astype(int), num_frames - 1)
    i1 = np.minimum(i0 + 1, num_frames - 1)
    return i0, i1, t - i0


def lerp_frames(x: np.ndarray, i0: np.ndarray, i1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Linear interpolation of a ``(T, ...)`` sequence at :func:`resample_times`, in float64."""
    x = np.asarray(x, np.float64)
    ww = w.reshape((-1,) + (1,) * (x.ndim - 1))
    return (1.0 - ww) * x[i0] + ww * x[i1]


def resample(pose: SMPLXPose, src_fps: float, dst_fps: float) -> SMPLXPose:
    """Resample a ``T``-frame sequence from ``src_fps`` to ``dst_fps`` over the same time span.

    Rotations (every axis-angle field) are slerped, ``transl`` and shape/expression are lerped.
    Returns ``floor((T-1) * dst/src) + 1`` frames, the first at time 0.
    """
    T = pose.batch_size
    i0, i1, w = resample_times(T, src_fps, dst_fps)
    n = len(i0)
    out: dict[str, np.ndarray] = {}
    for k, v in pose.as_dict().items():
        if k in ROTATION_FIELDS and not v.any():  # all-zero rotations (hands, face) stay zero
            out[k] = np.zeros((n,) + v.shape[1:], np.float32)
        elif k in ROTATION_FIELDS:
            shp = v.shape
            q = axis_angle_to_quaternion_np(v.astype(np.float64).reshape(-1, 3)).reshape(T, -1, 4)
            qi = quaternion_slerp_np(q[i0], q[i1], w[:, None, None])
            out[k] = quaternion_to_axis_angle_np(qi.reshape(-1, 4)).reshape((n,) + shp[1:]).astype(np.float32)
        else:
            out[k] = lerp_frames(v, i0, i1, w).astype(np.float32)
    return SMPLXPose(**out)


def _rotate_root(pose: SMPLXPose, R: np.ndarray, pelvis: np.ndarray | None) -> SMPLXPose:
    """Turn the whole sequence by ``R (3,3)`` about the world origin (or exactly about ``pelvis (3,)``): the root
    orientation becomes ``R`` composed with it, the translation follows. Changes ``pose`` in place and returns it."""
    go = quaternion_multiply_np(matrix_to_quaternion_np(R), axis_angle_to_quaternion_np(pose.global_orient))
    pose.global_orient = quaternion_to_axis_angle_np(go).astype(np.float32)
    t = pose.transl.astype(np.float64)
    if pelvis is not None:
        p = np.asarray(pelvis, np.float64).reshape(3)
        pose.transl = ((t + p) @ R.T - p).astype(np.float32)
    else:
        pose.transl = (t @ R.T).astype(np.float32)
    return pose


def load_amass(
    path: str | Path,
    fps: float | None = None,
    *,
    z_up: bool = True,
    with_betas: bool = False,
    pelvis: Sequence[float] | None = None,
) -> Motion:
    """Read an AMASS-style SMPL-X (``poses (T,165)``) or SMPL-H (``(T,156)``) ``.npz`` sequence.

    Args:
        path: ``.npz`` with ``poses`` + ``trans`` (+ ``mocap_frame_rate`` or ``mocap_framerate``), or named
            SMPL-X fields (``global_orient (T,3)``, ``body_pose (T,63|T,21,3)``, ..., ``transl``/``trans``).
            Other keys (``gender``, ``dmpls``, ...) are ignored.
        fps: resample to this rate; None keeps the file's rate. A file without a rate needs ``fps`` (it is
            then taken as the file's own rate, no resampling).
        z_up: the file's world is Z-up (AMASS): turn the root orientation and translation into the body's
            Y-up world (``ops.axes.up_rotation("z", "y")``); the posed body is then the file's, turned.
        with_betas: keep the file's ``betas`` (broadcast to every frame); off by default because the
            default body has no shape space.
        pelvis: the body's rest pelvis joint ``(3,)`` (file frame); makes the Z-up rotation exact about the
            pelvis (``transl' = R (transl + pelvis) - pelvis``); without it ``transl' = R transl``.
    Returns:
        :class:`Motion` named after the file stem.
    Raises:
        FileNotFoundError, or ValueError naming the problem (unreadable file, no pose keys, bad shapes, no rate).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"AMASS sequence not found: {path}")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise MotionError(f"{path.name}: not a readable .npz ({exc})", code="unreadable_motion") from None
    if not hasattr(z, "files"):
        raise MotionError(f"{path.name}: a bare .npy array, not an .npz with named pose fields")
    try:
        with z:
            data = {k: z[k] for k in z.files if k in AMASS_KEYS}
            rate = None
            for k in ("mocap_frame_rate", "mocap_framerate", "fps"):
                if k in z.files:
                    rate = float(np.asarray(z[k], np.float64).reshape(-1)[0])
                    break
            betas = np.asarray(z["betas"]) if with_betas and "betas" in z.files else None
    except (ValueError, OSError, TypeError, IndexError) as exc:  # object arrays (pickles), corrupt members
        raise MotionError(f"{path.name}: unreadable field ({exc})", code="unreadable_motion") from None
    if not data:
        raise MotionError(f"{path.name}: no pose fields; expected 'poses' (T,165|156) + 'trans', or named SMPL-X fields")
    for k in ("poses", "body_pose"):
        if k in data and np.ndim(data[k]) not in (2, 3):
            raise MotionError(f"{path.name}: '{k}' must be a (T,...) sequence, got shape {list(np.shape(data[k]))}")
    if betas is not None:
        data["betas"] = betas.reshape(1, -1) if betas.ndim == 1 else betas
    try:
        pose = parse_pose(data)
    except PoseError as exc:
        raise MotionError(f"{path.name}: {exc}") from None
    if rate is None:
        if fps is None:
            raise MotionError(f"{path.name}: no mocap_frame_rate/mocap_framerate in the file; pass fps", field="fps")
        rate = float(fps)
    if not (rate > 0 and math.isfinite(rate)):
        raise MotionError(f"{path.name}: frame rate must be positive, got {rate}", field="fps")
    if z_up:
        pose = _rotate_root(pose, up_rotation("z", "y"), pelvis)
    out_fps = rate
    if fps is not None and abs(fps - rate) > 1e-6 * rate:
        pose, out_fps = resample(pose, rate, fps), float(fps)
    return Motion(name=path.stem, fps=out_fps, pose=pose)


def loop_motion(motion: Motion, seconds: float) -> Motion:
    """Repeat a looping clip (last frame = first pose, moved) for ``seconds``, carrying the root forward:
    cycle ``k`` is translated by ``k`` times the clip's horizontal root displacement, so a walk keeps
    travelling. Frames ``0 .. T-2`` make one period."""
    T = motion.num_frames
    if T < 2:
        raise ValueError(f"{motion.name}: a clip of {T} frame(s) cannot loop")
    n = int(round(seconds * motion.fps)) + 1
    period = T - 1
    idx = np.arange(n) % period
    k = (np.arange(n) // period).astype(np.float64)
    pose = SMPLXPose(**{name: np.ascontiguousarray(v[idx]) for name, v in motion.pose.as_dict().items()})
    d = motion.pose.transl[T - 1].astype(np.float64) - motion.pose.transl[0]
    d[1] = 0.0  # travel over the ground (Y up), not up or down
    pose.transl = (pose.transl + k[:, None] * d).astype(np.float32)
    return Motion(name=f"{motion.name}_{seconds:g}s", fps=motion.fps, pose=pose, loop=False)


def save_amass(motion: Motion, path: str | Path, *, z_up: bool = True, pelvis: Sequence[float] | None = None) -> Path:
    """Write an AMASS-style SMPL-X ``.npz``: ``poses (T,165)``, ``trans (T,3)``, ``mocap_framerate``,
    ``gender``; with ``z_up`` in AMASS's Z-up world, turned about ``pelvis`` (the body's rest pelvis) or the
    origin: :func:`load_amass` with the same ``pelvis`` turns it back exactly."""
    p = motion.pose
    if z_up:
        p = _rotate_root(SMPLXPose(**{k: v.copy() for k, v in p.as_dict().items()}),
                         up_rotation("y", "z"), pelvis)
    T = p.batch_size
    poses = np.concatenate([p.global_orient, p.body_pose.reshape(T, -1), p.jaw_pose, p.leye_pose, p.reye_pose,
                            p.left_hand_pose.reshape(T, -1), p.right_hand_pose.reshape(T, -1)], 1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, poses=poses.astype(np.float32), trans=p.transl.astype(np.float32),
             mocap_framerate=np.float64(motion.fps), gender=np.array("neutral"))
    return path
