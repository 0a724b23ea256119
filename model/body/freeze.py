"""Freeze an Anny phenotype into the project's own small file (the only module that imports ``anny``).

Needs ``pip install --no-deps anny==0.6.2 roma`` (plus ``warp-lang`` only for decimated topologies, whose
retopology uses it). The first construction on a machine takes minutes and writes ~800 MB to
``ANNY_CACHE_DIR``; the frozen file is ~0.5-2 MB and loads in milliseconds without ``anny``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .frozen import save_frozen

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
#: SMPL-X (Y-up) from Anny (Z-up): smplx = C^T anny
C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
LICENCE = ("Derived from Anny (NAVER LABS, https://github.com/naver/anny): code Apache-2.0, "
           "body assets CC0 1.0 (MakeHuman / MPFB2). Redistributable with this notice.")


def build_anny(topology: str = "anny"):
    """An ``anny.Anny`` with the mixamo rig and pure-torch LBS (float64)."""
    try:
        import anny
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise RuntimeError("freezing needs the 'anny' package: pip install --no-deps anny==0.6.2 roma") from exc
    return anny.Anny(rig="mixamo", topology=topology, skinning_method="lbs")


def anny_rest(model, phenotype: dict[str, float]):
    """Rest mesh and bone frames of a phenotype, in Anny's own (Z-up) frame, float64 numpy."""
    import torch

    J = len(model.bone_labels)
    dtype = model.template_vertices.dtype
    phen = {k: torch.tensor([float(v)], dtype=dtype) for k, v in phenotype.items()}
    with torch.no_grad():
        out = model(pose_parameters=torch.eye(4, dtype=dtype).repeat(1, J, 1, 1), phenotype_kwargs=phen)
    return {k: out[k][0].double().numpy() for k in ("rest_vertices", "rest_bone_heads", "rest_bone_poses")}


def freeze_anny(out: str | Path, topology: str = "anny", phenotype: dict[str, float] | None = None,
                name: str | None = None, model=None) -> Path:
    """Write a frozen-format body for one Anny phenotype (defaults 0.5 for every slider)."""
    import anny

    phen = {k: 0.5 for k in PHENOTYPES}
    for k, v in (phenotype or {}).items():
        if k not in PHENOTYPES:
            raise ValueError(f"unknown phenotype {k!r}; known: {', '.join(PHENOTYPES)}")
        if not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"phenotype {k} must lie in [0, 1], got {v}")
        phen[k] = float(v)
    model = model or build_anny(topology)
    rest = anny_rest(model, phen)
    Ct = C.T
    verts = rest["rest_vertices"] @ Ct.T
    heads = rest["rest_bone_heads"] @ Ct.T
    frames = Ct @ rest["rest_bone_poses"][:, :3, :3]
    parents = list(model.bone_parents)
    parents[0] = -1
    if name is None:
        name = "anny-mixamo" + ("" if topology == "anny" else f"-{topology}")
    meta = {
        "name": name,
        "source": f"anny {getattr(anny, '__version__', '0.6.2')}, rig=mixamo, topology={topology}",
        "phenotype": phen,
        "frame": "SMPL-X axes: Y up, +Z front, +X body-left; metres; rest pose = Anny A-pose",
        "licence": LICENCE,
    }
    return save_frozen(
        out,
        rest_vertices=verts,
        faces=model.faces.numpy(),
        skin_indices=model.vertex_bone_indices.numpy(),
        skin_weights=model.vertex_bone_weights.double().numpy(),
        parents=parents,
        joint_names=list(model.bone_labels),
        rest_joints=heads,
        rest_joint_frames=frames,
        meta=meta,
    )
