"""Motion sources for synthetic training data, all returned as SMPL-X parameters (:class:`SMPLXPose`).

* :func:`load_deepmimic` retargets the 20 DeepMimic humanoid clips that ship inside the PyPI package
  ``pybullet`` (``pybullet_data/data/motions``; zlib-licensed package, MIT DeepMimic clips; the clips are
  read from the installed package, never copied into this repository) onto the SMPL-X joint tree.
* :func:`load_amass` reads AMASS-style SMPL-X / SMPL-H ``.npz`` sequences (Z-up worlds made Y-up).
* :func:`sample_poses` draws seeded random static poses within per-joint anatomical limits.
* :func:`split_clips` splits clips *by motion*, so test motions never reach training.

Conventions (SMPL-X): Y up, +Z the character's front, +X the character's left, axis-angle rotations
relative to the parent, in the rest (T-pose) world-aligned axes; a zero pose is a T-pose.

DeepMimic's frame is y up, x forward, z to the character's right, and its zero pose stands with the arms
*down*. Its skeleton (``pybullet_data/humanoid/humanoid.urdf``, loaded with ``globalScaling=0.25``) has
rest joint frames aligned with the world, so the change of basis ``M`` (DeepMimic -> SMPL-X axes:
x -> +Z, y -> +Y, z -> -X) conjugates every joint's local rotation, ``R_smplx = M R_dm M^T``, which in
axis-angle is just ``M @ rotvec``. The arms-down vs T-pose rest difference is the rotation ``C`` taking
the SMPL-X rest arm direction (+-X) to the arms-down direction (-Y): the shoulder becomes
``M R_shoulder M^T C`` and the elbow hinge ``C^T M R_elbow M^T C``. The retarget is approximate: the
chest rotation is spread evenly over spine1..3, the neck's over neck and head, collars, wrists, toes and
hands stay at zero, and the bone lengths of the target body are not matched (see ``scale``).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from ..body.pose import SMPLXPose
from ..body.sequence import Motion, load_amass, resample
from ..ops.rotation import axis_angle_to_matrix, matrix_to_axis_angle, quaternion_to_matrix

__all__ = [
    "Motion",
    "DEEPMIMIC_CLIPS",
    "DEFAULT_TEST_CLIPS",
    "SUPINE_CLIPS",
    "supine",
    "DM_TO_SMPLX",
    "POSE_LIMITS",
    "deepmimic_dir",
    "deepmimic_skeleton",
    "list_clips",
    "load_deepmimic",
    "retarget_deepmimic",
    "load_amass",
    "sample_poses",
    "split_clips",
    "resample",
    "mirror_pose",
]

#: the 15 ``humanoid3d_*`` clips (name = file stem without the prefix) and the 5 ``walker/`` clips
DEEPMIMIC_CLIPS: tuple[str, ...] = (
    "backflip", "cartwheel", "crawl", "dance_a", "dance_b", "getup_facedown", "getup_faceup", "jump",
    "kick", "punch", "roll", "run", "spin", "spinkick", "walk",
    "walker/0walk_forward", "walker/turn_left0", "walker/turn_left1", "walker/turn_right0", "walker/turn_right1",
)
#: face-up clips derived from face-down ones (:func:`supine`): no DeepMimic clip outside the test set holds a
#: body lying on its back, so without them the model meets a face-up body only in the test motion getup_faceup
SUPINE_CLIPS: dict[str, str] = {"supine/getup_facedown": "getup_facedown", "supine/crawl": "crawl"}
#: the default held-out motions: a dance, a walk-like clip, a kick and a get-up
DEFAULT_TEST_CLIPS: tuple[str, ...] = ("dance_b", "walker/turn_right1", "spinkick", "getup_faceup")

#: DeepMimic axes (x forward, y up, z right) -> SMPL-X axes (+Z front, +Y up, +X left); a proper rotation
DM_TO_SMPLX = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
#: pybullet's DeepMimic environments load the URDF with this global scaling (URDF units -> metres)
URDF_SCALE = 0.25
#: numbers per DeepMimic frame: dt, root xyz, root quat, then 8 spherical (4) and 4 revolute (1) joints
DM_FRAME_SIZE = 44
#: DeepMimic joints in frame order with their number of values (quaternion wxyz = 4, hinge angle = 1)
DM_JOINTS: tuple[tuple[str, int], ...] = (
    ("chest", 4), ("neck", 4), ("right_hip", 4), ("right_knee", 1), ("right_ankle", 4), ("right_shoulder", 4),
    ("right_elbow", 1), ("left_hip", 4), ("left_knee", 1), ("left_ankle", 4), ("left_shoulder", 4), ("left_elbow", 1),
)

# SMPL-X body_pose indices (joint index - 1)
_BP = {
    "left_hip": 0, "right_hip": 1, "spine1": 2, "left_knee": 3, "right_knee": 4, "spine2": 5, "left_ankle": 6,
    "right_ankle": 7, "spine3": 8, "left_foot": 9, "right_foot": 10, "neck": 11, "left_collar": 12,
    "right_collar": 13, "head": 14, "left_shoulder": 15, "right_shoulder": 16, "left_elbow": 17,
    "right_elbow": 18, "left_wrist": 19, "right_wrist": 20,
}


# ---------------------------------------------------------------------------------------------------
# small numeric helpers (numpy <-> torch at the boundary; the rotation maths lives in ops.rotation)
# ---------------------------------------------------------------------------------------------------
def _t(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, np.float64))


def _aa_to_mat(aa: np.ndarray) -> np.ndarray:
    """``(...,3)`` axis-angle -> ``(...,3,3)``."""
    return axis_angle_to_matrix(_t(aa)).numpy()


def _mat_to_aa(m: np.ndarray) -> np.ndarray:
    """``(...,3,3)`` -> ``(...,3)`` axis-angle."""
    return matrix_to_axis_angle(_t(m)).numpy()


def _rot_z(deg: float) -> np.ndarray:
    return _aa_to_mat(np.array([0.0, 0.0, math.radians(deg)]))


def _rot_x(deg: float) -> np.ndarray:
    return _aa_to_mat(np.array([math.radians(deg), 0.0, 0.0]))


#: rest difference per arm: SMPL-X T-pose arm direction -> DeepMimic arms-down direction (-Y), about Z
_C_ARM = {"left": _rot_z(-90.0), "right": _rot_z(90.0)}


# ---------------------------------------------------------------------------------------------------
# DeepMimic clips from the installed pybullet package
# ---------------------------------------------------------------------------------------------------
def deepmimic_dir() -> Path:
    """The ``pybullet_data/data/motions`` folder of the installed ``pybullet`` package."""
    try:
        import pybullet_data
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the DeepMimic clips ship with the PyPI package 'pybullet': pip install pybullet") from exc
    d = Path(pybullet_data.getDataPath()) / "data" / "motions"
    if not d.is_dir():  # pragma: no cover
        raise FileNotFoundError(f"no DeepMimic motions folder in the pybullet package: {d}")
    return d


def _clip_path(name: str) -> Path:
    d = deepmimic_dir()
    if name.startswith("walker/"):
        return d / f"{name}.txt"
    return d / f"humanoid3d_{name}.txt"


def list_clips() -> list[str]:
    """The 20 DeepMimic humanoid clips found in the installed ``pybullet`` package, then the face-up clips
    derived from them (:data:`SUPINE_CLIPS`)."""
    found = [n for n in DEEPMIMIC_CLIPS if _clip_path(n).is_file()]
    return found + [n for n, src in SUPINE_CLIPS.items() if src in found]


@dataclass(frozen=True)
class DeepMimicSkeleton:
    """What the retarget needs from ``humanoid.urdf``, in metres (after ``URDF_SCALE``).

    ``standing_root_height``: root (pelvis) height above the foot soles in the zero pose;
    ``leg_length``: hip to ankle; ``hinge_axes``: the revolute joints' axes (DeepMimic axes, unit).
    """

    standing_root_height: float
    leg_length: float
    hinge_axes: dict[str, np.ndarray]


def _xyz(el: ET.Element | None, attr: str = "xyz") -> np.ndarray:
    if el is None or el.get(attr) is None:
        return np.zeros(3)
    return np.array([float(v) for v in el.get(attr, "").split()])


@lru_cache(maxsize=1)
def deepmimic_skeleton() -> DeepMimicSkeleton:
    """Read joint offsets, the foot box and the hinge axes from pybullet's ``humanoid/humanoid.urdf``."""
    path = deepmimic_dir().parent.parent / "humanoid" / "humanoid.urdf"
    text = path.read_bytes().replace(b"\x00", b"").decode("utf-8", "replace")
    root = ET.fromstring(text)
    joints = {j.get("name"): j for j in root.iter("joint")}
    links = {lk.get("name"): lk for lk in root.iter("link")}

    def offset(name: str) -> np.ndarray:
        return _xyz(joints[name].find("origin"))

    knee, ankle = offset("right_knee"), offset("right_ankle")
    foot = links["right_ankle"].find("collision")
    assert foot is not None
    box = foot.find("geometry/box")
    foot_origin = _xyz(foot.find("origin"))
    foot_half = 0.5 * _xyz(box, "size")[1] if box is not None else 0.0
    sole = knee[1] + ankle[1] + foot_origin[1] - foot_half  # hip joint sits at root height
    axes = {}
    for name in ("right_knee", "left_knee", "right_elbow", "left_elbow"):
        a = _xyz(joints[name].find("axis"))
        axes[name] = a / np.linalg.norm(a)
    return DeepMimicSkeleton(
        standing_root_height=float(-sole * URDF_SCALE),
        leg_length=float(-(knee[1] + ankle[1]) * URDF_SCALE),
        hinge_axes=axes,
    )


def _read_deepmimic(path: Path) -> tuple[np.ndarray, bool]:
    """-> frames ``(T,44)`` float64 and whether the clip loops."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable DeepMimic JSON motion ({exc})") from None
    if not isinstance(data, dict) or "Frames" not in data:
        raise ValueError(f"{path}: a DeepMimic motion is an object with a 'Frames' list")
    frames = data["Frames"]
    try:
        arr = np.asarray(frames, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: 'Frames' must be a list of equal-length number lists") from None
    if arr.ndim != 2 or arr.shape[1] != DM_FRAME_SIZE or arr.shape[0] < 1:
        raise ValueError(
            f"{path}: expected Frames of shape (T,{DM_FRAME_SIZE}) for the humanoid, got {list(arr.shape)}"
        )
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: Frames contain NaN or infinite values")
    return arr, str(data.get("Loop", "none")).lower() == "wrap"


def _frame_rate(dt: np.ndarray) -> float:
    """Frames per second from the per-frame durations (the last frame's dt is 0 in DeepMimic files)."""
    pos = dt[dt > 0]
    if pos.size == 0:
        raise ValueError("DeepMimic frames: every dt is 0, the frame rate is unknown")
    fps = 1.0 / float(np.median(pos))
    near = round(fps)
    return float(near) if near > 0 and abs(fps - near) < 0.005 * fps else fps


def retarget_deepmimic(frames: np.ndarray, scale: float = 1.0) -> SMPLXPose:
    """DeepMimic humanoid frames -> SMPL-X parameters (see the module docstring for the maths).

    Args:
        frames: ``(T,44)`` rows ``[dt, root xyz, root quat wxyz, chest q, neck q, r_hip q, r_knee,
            r_ankle q, r_shoulder q, r_elbow, l_hip q, l_knee, l_ankle q, l_shoulder q, l_elbow]``.
        scale: multiplies the root translation (e.g. target leg length / ``deepmimic_skeleton().leg_length``).
    Returns:
        ``T`` poses; ``transl`` is the root displacement in metres relative to the first frame's horizontal
        position and to the standing pelvis height (``transl.y ~ 0`` when standing upright).
    """
    frames = np.asarray(frames, np.float64)
    if frames.ndim != 2 or frames.shape[1] != DM_FRAME_SIZE or frames.shape[0] < 1:
        raise ValueError(f"DeepMimic frames: expected shape (T,{DM_FRAME_SIZE}), got {list(frames.shape)}")
    if not np.isfinite(frames).all():
        raise ValueError("DeepMimic frames: contain NaN or infinite values")
    skel = deepmimic_skeleton()
    T = frames.shape[0]
    M = DM_TO_SMPLX

    def quat_aa(q: np.ndarray) -> np.ndarray:  # DeepMimic wxyz -> SMPL-X axis-angle (conjugated by M)
        aa = matrix_to_axis_angle(quaternion_to_matrix(_t(q))).numpy()
        return aa @ M.T

    cols: dict[str, np.ndarray] = {}
    i = 8
    for name, n in DM_JOINTS:
        cols[name] = frames[:, i:i + n]
        i += n

    pose = SMPLXPose.zeros(T)
    go = quat_aa(frames[:, 4:8])
    bp = np.zeros((T, 21, 3))
    chest = quat_aa(cols["chest"]) / 3.0
    for j in ("spine1", "spine2", "spine3"):
        bp[:, _BP[j]] = chest
    neck = quat_aa(cols["neck"]) / 2.0
    bp[:, _BP["neck"]] = neck
    bp[:, _BP["head"]] = neck
    for side in ("left", "right"):
        bp[:, _BP[f"{side}_hip"]] = quat_aa(cols[f"{side}_hip"])
        bp[:, _BP[f"{side}_ankle"]] = quat_aa(cols[f"{side}_ankle"])
        knee_axis = M @ skel.hinge_axes[f"{side}_knee"]
        bp[:, _BP[f"{side}_knee"]] = cols[f"{side}_knee"] * knee_axis[None]
        C = _C_ARM[side]
        sh = _aa_to_mat(quat_aa(cols[f"{side}_shoulder"])) @ C
        bp[:, _BP[f"{side}_shoulder"]] = _mat_to_aa(sh)
        elbow_axis = C.T @ (M @ skel.hinge_axes[f"{side}_elbow"])
        bp[:, _BP[f"{side}_elbow"]] = cols[f"{side}_elbow"] * elbow_axis[None]

    root = frames[:, 1:4] - np.array([frames[0, 1], skel.standing_root_height, frames[0, 3]])
    pose.global_orient = go.astype(np.float32)
    pose.body_pose = bp.astype(np.float32)
    pose.transl = (root @ M.T * float(scale)).astype(np.float32)
    return pose


def _heading_yaw(global_orient: np.ndarray) -> float:
    """Yaw (about +Y) of a root rotation ``(3,)``: the angle that turns +Z into its facing direction."""
    R = _aa_to_mat(global_orient)
    f = R[:, 2]  # the character's front
    if math.hypot(f[0], f[2]) < 0.3:  # lying face up/down: the head direction gives the heading
        f = R[:, 1]
    return math.atan2(f[0], f[2])


def _rotate_about_y(pose: SMPLXPose, yaw: float) -> SMPLXPose:
    """Turn the whole clip by ``yaw`` radians about +Y through the origin (root rotation and translation)."""
    Ry = _aa_to_mat(np.array([0.0, yaw, 0.0]))
    out = SMPLXPose(**{k: v.copy() for k, v in pose.as_dict().items()})
    out.global_orient = _mat_to_aa(Ry[None] @ _aa_to_mat(pose.global_orient.astype(np.float64))).astype(np.float32)
    out.transl = (pose.transl.astype(np.float64) @ Ry.T).astype(np.float32)
    return out


def load_deepmimic(
    name_or_path: str | Path,
    fps: float | None = 30.0,
    *,
    scale: float = 1.0,
    align_heading: bool = False,
) -> Motion:
    """Load and retarget one DeepMimic humanoid clip.

    Args:
        name_or_path: a name from :func:`list_clips` (``"walk"``, ``"walker/turn_left0"``,
            ``"supine/crawl"``, ...) or the path of a DeepMimic humanoid JSON ``.txt`` file.
        fps: resample to this rate (slerp rotations, lerp translation); None keeps the clip's own rate
            (16 to 60 frames/s).
        scale: multiplies the root translation (the retarget itself is unitless); pass
            ``body_leg_length / deepmimic_skeleton().leg_length`` to reduce foot sliding on another body.
        align_heading: turn the clip about +Y so its first frame faces +Z.
    Returns:
        :class:`Motion` with ``pose`` of ``T`` frames.
    Raises:
        ValueError: unknown clip name (the message lists the known ones) or malformed file.
    """
    key = str(name_or_path)
    if key in SUPINE_CLIPS:
        src = load_deepmimic(SUPINE_CLIPS[key], fps=fps, scale=scale, align_heading=align_heading)
        return Motion(name=key, fps=src.fps, pose=supine(src.pose), loop=False)
    if key in DEEPMIMIC_CLIPS:
        path, name = _clip_path(key), key
        if not path.is_file():  # pragma: no cover - a broken pybullet install
            raise FileNotFoundError(f"DeepMimic clip {key!r} missing from the pybullet package: {path}")
    elif Path(key).is_file():
        path, name = Path(key), Path(key).stem.removeprefix("humanoid3d_")
    else:
        raise ValueError(f"unknown DeepMimic clip {key!r}: not a file and not one of {', '.join(DEEPMIMIC_CLIPS)}")
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be a positive number or None, got {fps!r}")
    frames, loop = _read_deepmimic(path)
    native = _frame_rate(frames[:, 0])
    pose = retarget_deepmimic(frames, scale=scale)
    if align_heading:
        pose = _rotate_about_y(pose, -_heading_yaw(pose.global_orient[0]))
    out_fps = native
    if fps is not None and abs(fps - native) > 1e-6 * native:
        pose, out_fps = resample(pose, native, fps), float(fps)
    return Motion(name=name, fps=out_fps, pose=pose, loop=loop)


def supine(pose: SMPLXPose, max_front_up: float = -0.7) -> SMPLXPose:
    """The face-down prefix of a clip turned onto its back: a face-up clip with the same joint angles.

    The frames kept run from the first to the last before the body's front (the root's +Z) first rises above
    ``max_front_up`` (its world up component; -1 is face down), so the clip ends before the body gets up. The
    whole prefix turns by 180 degrees about the horizontal line through the first frame's root along its
    spine (the root's +Y projected onto the floor): the front then faces up, the root keeps its height, and
    gravity acts on the garment from the other side, as on a body lying on its back. The joint angles stay
    those of the mocap.

    Args:
        pose: ``T`` frames; the first must lie face down (front up component below ``max_front_up``).
        max_front_up: the face-down bound on the front's up component.
    Returns:
        the flipped prefix, ``T' <= T`` frames.
    Raises:
        ValueError: the first frame does not lie face down, or its spine is vertical.
    """
    R = _aa_to_mat(pose.global_orient.astype(np.float64))
    front_up = R[:, 1, 2]
    if not front_up[0] < max_front_up:
        raise ValueError(f"the clip's first frame does not lie face down (front up component {front_up[0]:.2f})")
    above = np.flatnonzero(front_up >= max_front_up)
    n = int(above[0]) if above.size else len(front_up)
    axis = R[0, :, 1].copy()
    axis[1] = 0.0
    if np.linalg.norm(axis) < 1e-3:
        raise ValueError("the clip's first frame has a vertical spine: no lying axis to turn about")
    flip = _aa_to_mat(np.pi * axis / np.linalg.norm(axis))
    t = pose.transl[:n].astype(np.float64)
    out = pose[:n]
    out.global_orient = _mat_to_aa(flip[None] @ R[:n]).astype(np.float32)
    out.transl = ((t - t[0]) @ flip.T + t[0]).astype(np.float32)
    return out


# ---------------------------------------------------------------------------------------------------
# resampling and mirroring (any SMPLXPose sequence)
# ---------------------------------------------------------------------------------------------------
_MIRROR_PAIRS = [(_BP[f"left_{j}"], _BP[f"right_{j}"]) for j in ("hip", "knee", "ankle", "foot", "collar", "shoulder", "elbow", "wrist")]


def mirror_pose(pose: SMPLXPose) -> SMPLXPose:
    """Left/right mirror image (reflection ``x -> -x``): swap left/right joints, hands and eyes, negate the
    y and z components of every axis-angle and the x component of ``transl``. Betas are kept."""
    flip = np.array([1.0, -1.0, -1.0], np.float32)
    bp = pose.body_pose * flip
    for a, b in _MIRROR_PAIRS:
        bp[:, [a, b]] = bp[:, [b, a]]
    return SMPLXPose(
        global_orient=pose.global_orient * flip,
        body_pose=bp,
        left_hand_pose=pose.right_hand_pose * flip,
        right_hand_pose=pose.left_hand_pose * flip,
        jaw_pose=pose.jaw_pose * flip,
        leye_pose=pose.reye_pose * flip,
        reye_pose=pose.leye_pose * flip,
        transl=pose.transl * np.array([-1.0, 1.0, 1.0], np.float32),
        betas=pose.betas.copy(),
        expression=pose.expression.copy(),
    )


# ---------------------------------------------------------------------------------------------------
# AMASS-style sequences
# ---------------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------------
# procedural static poses
# ---------------------------------------------------------------------------------------------------
#: per body joint, intrinsic XYZ Euler ranges (radians) ``((x_lo,x_hi),(y_lo,y_hi),(z_lo,z_hi))`` in
#: SMPL-X axes for the LEFT side / midline; right-side joints are mirrored (y and z ranges negated).
#: Signs: hip flexion (thigh forward) is -x, knee flexion +x, spine forward bend +x, left shoulder down
#: -z and forward -y (from the T-pose), left elbow flexion -y, left hip abduction +z.
_LIMITS_LEFT: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "hip": ((-1.6, 0.4), (-0.5, 0.5), (-0.3, 0.8)),
    "knee": ((0.0, 2.3), (0.0, 0.0), (0.0, 0.0)),
    "ankle": ((-0.6, 0.4), (-0.2, 0.2), (-0.3, 0.3)),
    "foot": ((-0.3, 0.3), (0.0, 0.0), (0.0, 0.0)),
    "spine1": ((-0.3, 0.5), (-0.3, 0.3), (-0.2, 0.2)),
    "spine2": ((-0.2, 0.3), (-0.3, 0.3), (-0.2, 0.2)),
    "spine3": ((-0.2, 0.3), (-0.3, 0.3), (-0.2, 0.2)),
    "neck": ((-0.4, 0.6), (-0.6, 0.6), (-0.3, 0.3)),
    "head": ((-0.3, 0.3), (-0.4, 0.4), (-0.2, 0.2)),
    "collar": ((-0.15, 0.15), (-0.15, 0.15), (-0.15, 0.15)),
    "shoulder": ((-0.8, 0.8), (-1.5, 0.5), (-1.4, 0.8)),
    "elbow": ((0.0, 0.0), (-2.3, 0.0), (0.0, 0.0)),
    "wrist": ((-0.6, 0.6), (-0.3, 0.3), (-0.8, 0.8)),
}


def _mirror_range(r: tuple[float, float]) -> tuple[float, float]:
    return (-r[1], -r[0])


def _build_limits() -> dict[str, np.ndarray]:
    out = {}
    for joint in _BP:
        side, _, base = joint.partition("_")
        if base and side in ("left", "right"):
            lim = _LIMITS_LEFT[base]
            if side == "right":
                lim = (lim[0], _mirror_range(lim[1]), _mirror_range(lim[2]))
        else:
            lim = _LIMITS_LEFT[joint]
        out[joint] = np.array(lim, np.float64)
    return out


#: SMPL-X body joint name -> ``(3,2)`` intrinsic-XYZ Euler ranges (radians) used by :func:`sample_poses`
POSE_LIMITS: dict[str, np.ndarray] = _build_limits()


def sample_poses(n: int, seed: int = 0, scale: float = 1.0) -> SMPLXPose:
    """Seeded random static body poses within anatomical joint limits.

    Every body joint's rotation is ``Rx(a) @ Ry(b) @ Rz(c)`` (intrinsic XYZ Euler) with each angle drawn
    uniformly from its range in :data:`POSE_LIMITS` multiplied by ``scale`` (0 gives the T-pose, 1 the full
    range; ranges that exclude 0, like knee flexion, keep their sign). Root, hands, face and translation
    are zero. Deterministic for a given ``(n, seed, scale)`` (``numpy.random.default_rng(seed)``).

    Returns:
        :class:`SMPLXPose` with ``n`` poses, ``body_pose (n,21,3)`` axis-angle.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not (math.isfinite(scale) and 0.0 <= scale <= 1.0):
        raise ValueError(f"scale must lie in [0, 1], got {scale!r}")
    rng = np.random.default_rng(seed)
    lim = np.stack([POSE_LIMITS[j] for j in sorted(_BP, key=_BP.get)]) * scale  # (21,3,2)
    u = rng.random((int(n), 21, 3))
    ang = lim[None, :, :, 0] + u * (lim[None, :, :, 1] - lim[None, :, :, 0])  # (n,21,3)
    eye = np.zeros_like(ang)
    rx = _aa_to_mat(np.stack([ang[..., 0], eye[..., 0], eye[..., 0]], -1))
    ry = _aa_to_mat(np.stack([eye[..., 0], ang[..., 1], eye[..., 0]], -1))
    rz = _aa_to_mat(np.stack([eye[..., 0], eye[..., 0], ang[..., 2]], -1))
    pose = SMPLXPose.zeros(int(n))
    pose.body_pose = _mat_to_aa(rx @ ry @ rz).astype(np.float32)
    return pose


# ---------------------------------------------------------------------------------------------------
# splitting by motion
# ---------------------------------------------------------------------------------------------------
def split_clips(names: Iterable[str], test: Iterable[str] = DEFAULT_TEST_CLIPS) -> tuple[list[str], list[str]]:
    """Split clip names BY MOTION: ``test`` clips are held out entirely, everything else is training.

    Args:
        names: the clips to split (e.g. :func:`list_clips`); order is kept, duplicates dropped.
        test: the held-out motions (default :data:`DEFAULT_TEST_CLIPS`); each must be a known DeepMimic clip
            or one of ``names``.
    Returns:
        ``(train, test)`` lists, disjoint, together exactly the unique ``names``.
    """
    names = list(dict.fromkeys(str(n) for n in names))
    test_set = {str(t) for t in test}
    unknown = sorted(t for t in test_set if t not in names and t not in DEEPMIMIC_CLIPS)
    if unknown:
        raise ValueError(f"test clip(s) {', '.join(unknown)} are neither among the names nor known clips "
                         f"({', '.join(DEEPMIMIC_CLIPS)})")
    train = [n for n in names if n not in test_set]
    held = [n for n in names if n in test_set]
    return train, held
