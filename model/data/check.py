"""Ground-truth sanity of packed frames: does a limb pass through the garment?

Cloth cannot leave a limb through its own fabric, so in a valid frame the middle of every long limb bone
(thigh, shin, upper arm, forearm) lies inside the body and no garment triangle crosses it. A crossing means
the cloth solve pushed fabric through the limb (``model/data/cloth.py`` collides each vertex with its
nearest body sample and keeps no memory of the side it came from). The bone ends are left out (20% at each
end): joints near the surface, where tight fabric lies within millimetres, would count cloth that only
touches. ``docs/results/skirt_study.md`` section 6 has the measurements on the default data.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from ..ops.frames import JointRecovery
from ..ops.mesh import segment_crossings
from .packed import frame_path, load_garment, read_frame, scan_names

#: the long limb bones, (joint, child joint) names, for each skeleton naming the project knows
LIMB_BONES = {
    "mixamo": [(f"mixamorig:{s}{a}", f"mixamorig:{s}{b}") for s in ("Left", "Right")
               for a, b in (("UpLeg", "Leg"), ("Leg", "Foot"), ("Arm", "ForeArm"), ("ForeArm", "Hand"))],
    "smplx": [(f"{s}_{a}", f"{s}_{b}") for s in ("left", "right")
              for a, b in (("hip", "knee"), ("knee", "ankle"), ("shoulder", "elbow"), ("elbow", "wrist"))],
}
TRIM = 0.2  #: fraction of each bone left out at either end


def limb_bones(joint_names: list[str]) -> np.ndarray:
    """``(L, 2)`` joint indices of the long limb bones of a skeleton; ValueError for an unknown naming."""
    for pairs in LIMB_BONES.values():
        if all(a in joint_names and b in joint_names for a, b in pairs):
            return np.array([(joint_names.index(a), joint_names.index(b)) for a, b in pairs])
    raise ValueError("no limb bones for this skeleton: expected mixamo (mixamorig:LeftUpLeg, ...) or SMPL-X "
                     f"(left_hip, ...) joint names, got {joint_names[:4]}...")


def posed_joints(joint_transforms: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """Joint positions ``(J, 3)`` from rest-to-posed transforms ``(J, 4, 4)`` and rest joints ``(J, 3)``."""
    return np.einsum("jab,jb->ja", joint_transforms[:, :3, :3], rest_joints) + joint_transforms[:, :3, 3]


def limbs_through_garment(garment_vertices: np.ndarray, garment_faces: np.ndarray, joints: np.ndarray,
                          bones: np.ndarray) -> np.ndarray:
    """Which limb bones the garment crosses: ``(L,)`` bool for garment ``(N, 3)``/``(F, 3)``, joints ``(J, 3)``
    and ``bones (L, 2)`` (:func:`limb_bones`), all in one frame of reference."""
    j = torch.as_tensor(joints, dtype=torch.float64)
    a, b = j[bones[:, 0]], j[bones[:, 1]]
    p0, p1 = a + TRIM * (b - a), a + (1 - TRIM) * (b - a)
    n = segment_crossings(p0, p1, torch.as_tensor(garment_vertices, dtype=torch.float64),
                          torch.as_tensor(np.asarray(garment_faces), dtype=torch.long))
    return (n > 0).numpy()


def clip_of(name: str) -> tuple[str, int]:
    """``("outfit/clip", frame)`` of a frame name ``outfit/clip_0012`` (or ``split/clip_0012``): the packed
    scan names are the clip's name and the zero-padded frame index (``model/data/synth.py``)."""
    clip, _, idx = name.rpartition("_")
    if not clip or not idx.isdigit():
        raise ValueError(f"frame name {name!r} is not <clip>_<frame index>")
    return clip, int(idx)


def after_first_failure(names: list[str], flagged: list[bool]) -> list[bool]:
    """Per frame: flagged, or later in its clip than a flagged frame. The cloth solve keeps no memory of the
    side a vertex came from, so fabric pushed through a limb stays on the wrong side of it, also in frames
    where the limb's middle no longer crosses a triangle (the garment wrapped around it from inside)."""
    if len(flagged) != len(names):
        raise ValueError(f"flagged has {len(flagged)} entries for {len(names)} frames")
    at = [clip_of(n) for n in names]
    first: dict[str, int] = {}
    for (clip, i), f in zip(at, flagged):
        if f:
            first[clip] = min(first.get(clip, i), i)
    return [clip in first and i >= first[clip] for clip, i in at]


def check_outfit(root: str | Path, outfit: str, body, stride: int = 1, splits=("train", "test"),
                 progress: bool = False) -> dict:
    """Limbs through the garment over every ``stride``-th frame of a synthetic outfit (its ``garment.npz``
    gives the faces; each frame's ``garment_verts`` the cloth). The joints come from the frame's own
    ``body_verts`` (:class:`~closet.model.ops.frames.JointRecovery`), so the check needs no pose parameters.

    Returns ``{"frames": {split/scan: [bone names crossed]}, "clips": {split/clip: {"frames", "pierced",
    "after_first"}}, "pierced": count, "after_first": count, "checked": count}``, where ``after_first`` counts
    the frames from a clip's first crossing on (:func:`after_first_failure`); frames without
    ``garment_verts`` raise ValueError."""
    g = load_garment(root, outfit)
    if g is None:
        raise ValueError(f"{Path(root) / outfit} has no garment.npz: only synthetic outfits can be checked")
    faces = g[1]
    bones = limb_bones(list(body.joint_names))
    names = [f"{body.joint_names[a]}-{body.joint_names[b]}" for a, b in bones]
    rec = JointRecovery(body.rest_vertices.detach().double().numpy(), body.weights.detach().double().numpy(),
                        body.parents)
    rest_j = body.rest_joints.detach().double().numpy()
    todo = [(s, n) for s in splits for n in scan_names(root, outfit, s)[::stride]]
    if not todo:
        raise ValueError(f"no frames under {Path(root) / outfit} in splits {', '.join(splits)}")
    if progress:
        from tqdm import tqdm

        todo = tqdm(todo, desc=f"check {outfit}", unit="frame")
    frames, clips = {}, defaultdict(lambda: {"frames": 0, "pierced": 0, "after_first": 0})
    for split, scan in todo:
        path = frame_path(root, outfit, split, scan)
        hit = _frame_hits(path, faces, rec.recover(read_frame(path, ("body_verts",))["body_verts"]), rest_j, bones)
        if hit is None:
            raise ValueError(f"{path} has no garment_verts")
        clip = clips[f"{split}/{clip_of(scan)[0]}"]  # frames come in order: scan_names sorts the padded index
        clip["frames"] += 1
        clip["pierced"] += int(hit.any())
        clip["after_first"] += int(hit.any() or clip["after_first"] > 0)
        if hit.any():
            frames[f"{split}/{scan}"] = [n for n, h in zip(names, hit) if h]
    return {"outfit": outfit, "stride": stride, "checked": sum(c["frames"] for c in clips.values()),
            "pierced": len(frames), "after_first": sum(c["after_first"] for c in clips.values()),
            "clips": dict(clips), "frames": frames}


def flag_frames(root: str | Path, names: list[str], body, joint_transforms: np.ndarray | torch.Tensor,
                split: str = "test") -> list[bool] | None:
    """Which of the frames ``names`` (``outfit/scan_name``) have a limb through the garment, given their joint
    transforms ``(N, J, 4, 4)`` (as :func:`~closet.model.data.packed.load_joint_transforms` recovers them for
    the evaluation's baseline). None where an outfit has no ``garment.npz`` or a frame no ``garment_verts``
    (real ReSynth/CAPE folders: nothing to check), or the body's skeleton has no known limb bones."""
    try:
        bones = limb_bones(list(body.joint_names))
    except ValueError:
        return None
    rest_j = body.rest_joints.detach().double().numpy()
    A = np.asarray(joint_transforms, np.float64)
    faces, out = {}, []
    for i, name in enumerate(names):
        outfit, scan = name.split("/", 1)
        if outfit not in faces:
            g = load_garment(root, outfit)
            if g is None:
                return None
            faces[outfit] = g[1]
        hit = _frame_hits(frame_path(root, outfit, split, scan), faces[outfit], A[i], rest_j, bones)
        if hit is None:
            return None
        out.append(bool(hit.any()))
    return out


def _frame_hits(path: Path, faces: np.ndarray, joint_transforms: np.ndarray, rest_joints: np.ndarray,
                bones: np.ndarray) -> np.ndarray | None:
    """:func:`limbs_through_garment` for one packed frame posed by ``joint_transforms (J, 4, 4)``; None when
    the frame has no ``garment_verts``."""
    f = read_frame(path, ("garment_verts",))
    if "garment_verts" not in f:
        return None
    return limbs_through_garment(f["garment_verts"], faces, posed_joints(joint_transforms, rest_joints), bones)
