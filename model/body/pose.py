"""SMPL-X pose parameters as the wire sees them: parsing and validation in plain numpy (no torch).

The field names are those of SMPL-X / AMASS and are part of the public contract::

    global_orient (3), body_pose (63 or 21x3; SMPL's 69 or 23x3 is accepted for SMPL bodies),
    left_hand_pose (45 or 15x3), right_hand_pose (45 or 15x3), jaw_pose (3), leye_pose (3),
    reye_pose (3), transl (3), betas (S), expression (E)

Axis-angle in radians; omitted fields are zero. A batch is a leading dimension on every field, or a list
of single poses (see :func:`parse_pose_batch`). Used by the CLI, the data tools and the service alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

#: field -> number of 3-vectors (None: free length, i.e. betas/expression)
POSE_FIELDS: dict[str, int | None] = {
    "global_orient": 1,
    "body_pose": 21,
    "left_hand_pose": 15,
    "right_hand_pose": 15,
    "jaw_pose": 1,
    "leye_pose": 1,
    "reye_pose": 1,
    "transl": 1,
    "betas": None,
    "expression": None,
}
#: AMASS ``poses`` (B, 165) layout: global, body, jaw, eyes, hands (SMPL-X joint order)
AMASS_SLICES = {
    "global_orient": (0, 3),
    "body_pose": (3, 66),
    "jaw_pose": (66, 69),
    "leye_pose": (69, 72),
    "reye_pose": (72, 75),
    "left_hand_pose": (75, 120),
    "right_hand_pose": (120, 165),
}


#: SMPL-X joint names in SMPL-X order (55): 0 pelvis, 1-21 body, 22 jaw, 23-24 eyes, 25-39 left hand, 40-54 right
#: hand; the pose fields below name their parts
SMPLX_JOINTS = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle",
    "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw",
    "left_eye_smplhf", "right_eye_smplhf",
] + [f"{s}_{f}{k}" for s in ("left", "right") for f in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2, 3)]

#: the SMPL-X fields that drive every body model (rotations of the body and hands, and the translation)
BODY_FIELDS: tuple[str, ...] = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "transl")
#: the SMPL-X fields of the face joints; bodies without jaw and eye joints (SMPL-H, SMPL, Anny) have none
FACE_FIELDS: tuple[str, ...] = ("jaw_pose", "leye_pose", "reye_pose")
#: the SMPL-X fields that are axis-angle rotations (radians), in SMPL-X field order
ROTATION_FIELDS: tuple[str, ...] = ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose") + FACE_FIELDS


class PoseError(ValueError):
    """A pose that cannot be used. The message says what is wrong; ``field`` is the pose field it concerns (None
    where it concerns the whole pose) and ``index`` the item of a list of poses; ``code`` is ``invalid_pose``.
    Callers read the attributes, never the wording."""

    code = "invalid_pose"

    def __init__(self, message: str, field: str | None = None, index: int | None = None):
        super().__init__(message)
        self.field = field
        self.index = index


def check_pose_fields(pose: SMPLXPose, accepted: tuple[str, ...] | list[str] | set[str], body_name: str,
                      num_betas: int, num_expression: int = 0) -> None:
    """Refuse the fields of ``pose`` that a body cannot take, rather than dropping them.

    Args:
        pose: the parsed pose.
        accepted: the rotation fields the body is driven by (``FACE_FIELDS`` only where it has those joints).
        body_name: for the message; ``num_betas``/``num_expression``: how many the body takes.
    Raises:
        PoseError naming the first offending field. A face field of all zeros is accepted everywhere
        (it does nothing), so full SMPL-X parameter sets with a neutral face work on every body.
    """
    for name in FACE_FIELDS:
        if name not in accepted and np.any(getattr(pose, name) != 0):
            raise PoseError(f"{name}: body {body_name!r} has no jaw or eye joints, so a nonzero {name} cannot be "
                            "applied; omit it or send zeros (SMPL-X bodies take it)", field=name)
    if pose.betas.shape[1] > num_betas:
        what = "has no shape parameters" if num_betas == 0 else f"takes at most {num_betas}"
        raise PoseError(f"betas: {pose.betas.shape[1]} given; body {body_name!r} {what}", field="betas")
    if pose.expression.shape[1] > num_expression:
        what = "has no expression parameters" if num_expression == 0 else f"takes at most {num_expression}"
        raise PoseError(f"expression: {pose.expression.shape[1]} given; body {body_name!r} {what}", field="expression")


@dataclass
class SMPLXPose:
    """A batch of SMPL-X parameters, float32 numpy arrays with leading batch size ``B``.

    Shapes: ``global_orient (B,3)``, ``body_pose (B,J_body,3)`` with J_body 21 (or 23 for SMPL),
    ``left_hand_pose``/``right_hand_pose (B,15,3)``, ``jaw_pose``/``leye_pose``/``reye_pose (B,3)``,
    ``transl (B,3)``, ``betas (B,S)``, ``expression (B,E)`` (S, E may be 0).
    """

    global_orient: np.ndarray
    body_pose: np.ndarray
    left_hand_pose: np.ndarray
    right_hand_pose: np.ndarray
    jaw_pose: np.ndarray
    leye_pose: np.ndarray
    reye_pose: np.ndarray
    transl: np.ndarray
    betas: np.ndarray = field(default_factory=lambda: np.zeros((1, 0), np.float32))
    expression: np.ndarray = field(default_factory=lambda: np.zeros((1, 0), np.float32))

    @property
    def batch_size(self) -> int:
        return int(self.global_orient.shape[0])

    @classmethod
    def zeros(cls, batch_size: int = 1, body_joints: int = 21) -> SMPLXPose:
        return parse_pose({}, batch_size=batch_size, body_joints=body_joints)

    def as_dict(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __getitem__(self, idx) -> SMPLXPose:
        sl = idx if isinstance(idx, slice) else slice(idx, idx + 1)
        return SMPLXPose(**{k: v[sl] for k, v in self.as_dict().items()})


def _to_float32(name: str, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except OverflowError:  # a Python int beyond float64 (hundreds of digits)
        raise PoseError(f"{name}: contains NaN or infinite values (after conversion to float32)", field=name) from None
    except (TypeError, ValueError):  # numpy's message quotes the offending value: not echoed
        raise PoseError(f"{name}: not an array of numbers", field=name) from None
    if arr.dtype == object:
        raise PoseError(f"{name}: ragged or non-numeric array", field=name)
    with np.errstate(over="ignore"):
        out = arr.astype(np.float32)
    if not np.isfinite(out).all():  # checked after the cast: float64 beyond float32 range becomes inf
        raise PoseError(f"{name}: contains NaN or infinite values (after conversion to float32)", field=name)
    return out


def parse_pose(params: dict, batch_size: int | None = None, body_joints: int = 21) -> SMPLXPose:
    """Validate one pose dict (fields optionally batched) into an :class:`SMPLXPose`.

    Args:
        params: mapping of SMPL-X field names to arrays/lists; AMASS's ``poses (B,156|165)`` and ``trans``
            are accepted as well. Unknown keys are an error.
        batch_size: expected batch size; inferred from the fields when None (1 for unbatched fields).
        body_joints: 21 for SMPL-X/SMPL-H, 23 when the body model is SMPL.
    """
    if not isinstance(params, dict):
        raise PoseError("pose must be an object of named fields")
    params = dict(params)
    if "poses" in params:  # AMASS layout
        poses = _to_float32("poses", params.pop("poses"))
        if poses.ndim == 1:
            poses = poses[None]
        if poses.ndim != 2 or poses.shape[1] not in (156, 165):
            raise PoseError(f"poses: expected (B,165) SMPL-X or (B,156) SMPL-H layout, got {poses.shape}", field="poses")
        slices = dict(AMASS_SLICES)
        if poses.shape[1] == 156:  # SMPL-H: no jaw/eyes
            slices = {"global_orient": (0, 3), "body_pose": (3, 66), "left_hand_pose": (66, 111), "right_hand_pose": (111, 156)}
        for k, (a, b) in slices.items():
            if k in params:
                raise PoseError(f"{k}: given both directly and inside 'poses'", field=k)
            params[k] = poses[:, a:b]
    if "trans" in params:
        if "transl" in params:
            raise PoseError("give 'transl' or 'trans', not both", field="trans")
        params["transl"] = params.pop("trans")
    unknown = sorted(set(params) - set(POSE_FIELDS))
    if unknown:
        raise PoseError(f"unknown pose field(s): {', '.join(unknown)}; known: {', '.join(POSE_FIELDS)}")

    counts = dict(POSE_FIELDS, body_pose=body_joints)
    arrays: dict[str, np.ndarray] = {}
    for name, count in counts.items():
        if name not in params or params[name] is None:
            continue
        arr = _to_float32(name, params[name])
        if count is None:  # betas / expression: (S,) or (B,S)
            if arr.ndim == 1:
                arr = arr[None]
            if arr.ndim != 2:
                raise PoseError(f"{name}: expected (S,) or (B,S), got shape {arr.shape}", field=name)
        else:
            n = 3 * count
            if arr.ndim >= 1 and arr.shape[-1] == 3 and arr.ndim >= 2 and arr.shape[-2] == count and count > 1:
                arr = arr.reshape(arr.shape[:-2] + (n,))
            if arr.ndim == 1:
                arr = arr[None]
            if arr.ndim != 2 or arr.shape[1] != n:
                want = f"[{n}]" if count == 1 else f"[{n}] or [{count}][3]"
                raise PoseError(f"{name}: expected {want} (optionally batched), got shape {list(np.shape(params[name]))}", field=name)
            arr = arr.reshape(arr.shape[0], count, 3) if count > 1 else arr
        arrays[name] = arr

    sizes = {a.shape[0] for a in arrays.values()} - {1}
    if len(sizes) > 1:
        raise PoseError(f"fields disagree on the batch size: {sorted(sizes)}")
    B = sizes.pop() if sizes else 1
    if batch_size is not None:
        if B not in (1, batch_size):
            raise PoseError(f"expected batch size {batch_size}, got {B}")
        B = batch_size
    if B < 1:
        raise PoseError("empty batch")

    out = {}
    for name, count in counts.items():
        if name in arrays:
            arr = arrays[name]
            out[name] = np.broadcast_to(arr, (B,) + arr.shape[1:]).copy()
        elif count is None:
            out[name] = np.zeros((B, 0), np.float32)
        else:
            out[name] = np.zeros((B, count, 3) if count > 1 else (B, 3), np.float32)
    return SMPLXPose(**out)


def parse_pose_batch(items, body_joints: int = 21) -> SMPLXPose:
    """A list of pose dicts (each unbatched or batched) -> one concatenated :class:`SMPLXPose`."""
    if isinstance(items, dict):
        return parse_pose(items, body_joints=body_joints)
    if not isinstance(items, (list, tuple)) or not items:
        raise PoseError("poses must be a non-empty list of pose objects")
    parts = []
    for i, item in enumerate(items):
        try:
            parts.append(parse_pose(item, body_joints=body_joints))
        except PoseError as exc:
            raise PoseError(f"poses[{i}]: {exc}", field=exc.field, index=i) from None
    for name in ("betas", "expression"):
        widths = {getattr(p, name).shape[1] for p in parts} - {0}
        if len(widths) > 1:
            raise PoseError(f"poses disagree on the length of {name}: {sorted(widths)}", field=name)
    return concat_poses(parts)


def concat_poses(poses: list[SMPLXPose]) -> SMPLXPose:
    """Stack poses along the batch; ``betas``/``expression`` shorter than the widest are zero-padded (a
    missing coefficient is a zero coefficient)."""
    out = {}
    for k in POSE_FIELDS:
        parts = [getattr(p, k) for p in poses]
        if POSE_FIELDS[k] is None:
            w = max(a.shape[1] for a in parts)
            parts = [np.pad(a, ((0, 0), (0, w - a.shape[1]))) for a in parts]
        out[k] = np.concatenate(parts).astype(np.float32)
    return SMPLXPose(**out)


def load_pose_file(path: str, body_joints: int = 21) -> SMPLXPose:
    """Read SMPL-X parameters from ``.npz`` (named fields or AMASS ``poses``/``trans``) or ``.json``
    (one object, an object with ``"poses": [...]``, or a list)."""
    import json

    if str(path).endswith(".json"):
        with open(path) as fh:
            data = json.load(fh)
        if isinstance(data, dict) and isinstance(data.get("poses"), list):
            return parse_pose_batch(data["poses"], body_joints=body_joints)
        if isinstance(data, dict) and "pose" in data:
            data = data["pose"]
        return parse_pose_batch(data, body_joints=body_joints)
    with np.load(path, allow_pickle=False) as z:
        keep = set(POSE_FIELDS) | {"poses", "trans"}
        data = {k: z[k] for k in z.files if k in keep}
    return parse_pose(data, body_joints=body_joints)


def preset_poses() -> dict[str, SMPLXPose]:
    """A few named SMPL-X poses for looking at a body: ``zero`` (T-pose), ``arms_down``, ``walk``, ``squat``."""
    out = {}
    out["zero"] = SMPLXPose.zeros(1)
    p = SMPLXPose.zeros(1)
    p.body_pose[0, 15] = [0.0, 0.0, -1.3]  # left shoulder down
    p.body_pose[0, 16] = [0.0, 0.0, 1.3]  # right shoulder down
    out["arms_down"] = p
    w = SMPLXPose.zeros(1)
    w.body_pose[0, 15] = [0.4, 0.0, -1.3]  # arms down, swinging opposite to the legs
    w.body_pose[0, 16] = [-0.4, 0.0, 1.3]
    w.body_pose[0, 0] = [-0.5, 0.0, 0.0]  # left hip forward
    w.body_pose[0, 1] = [0.35, 0.0, 0.0]  # right hip back
    w.body_pose[0, 3] = [0.25, 0.0, 0.0]  # knees
    w.body_pose[0, 4] = [0.6, 0.0, 0.0]
    w.body_pose[0, 17] = [0.0, -0.3, 0.0]  # elbows
    w.body_pose[0, 18] = [0.0, 0.3, 0.0]
    out["walk"] = w
    s = SMPLXPose.zeros(1)
    s.body_pose[0, 0] = [-1.5, 0.0, 0.15]  # hips flexed, slightly apart
    s.body_pose[0, 1] = [-1.5, 0.0, -0.15]
    s.body_pose[0, 3] = [2.0, 0.0, 0.0]  # knees
    s.body_pose[0, 4] = [2.0, 0.0, 0.0]
    s.body_pose[0, 6] = [-0.4, 0.0, 0.0]  # ankles
    s.body_pose[0, 7] = [-0.4, 0.0, 0.0]
    s.body_pose[0, 15] = [0.0, -1.3, 0.0]  # arms forward
    s.body_pose[0, 16] = [0.0, 1.3, 0.0]
    s.global_orient[0] = [0.3, 0.0, 0.0]  # lean forward
    s.transl[0] = [0.0, -0.45, 0.0]
    out["squat"] = s
    return out
