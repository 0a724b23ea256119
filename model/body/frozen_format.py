"""The frozen-body file format, in plain numpy (the serving path reads it without torch).

One ``.npz`` (no pickles): ``format``, ``rest_vertices (V,3) f32``, ``faces (F,3) i32``, ``skin_indices (V,K) i16``,
``skin_weights (V,K) f32``, ``parents (J,) i32`` (``parents[0] == -1``), ``joint_names (J,) str``,
``rest_joints (J,3) f32``, ``rest_joint_frames (J,3,3) f32`` and ``meta`` (a JSON string: name, source,
licence, phenotype, frame).

Optional (same format version; files without them load with the keys absent):

* ``uv (T,2) f32``: texture coordinates, u and v in [0, 1] (OBJ convention: v up; see
  :mod:`closet.model.ops.uv` for the pixel convention);
* ``uv_faces (F,3) i32``: per triangle, in the order of ``faces``, the ``uv`` index of each corner (a
  vertex on a UV seam has several).

They always come together and are not part of :func:`topology_sha256` (a UV layout does not change which
networks a body can share).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

FORMAT = "closet-frozen-body/1"


def topology_sha256(num_vertices: int, faces: np.ndarray, parents) -> str:
    """sha256 over the vertex count, the faces and the joint tree: bodies with the same hash can share a
    trained network (its cached template indices) and an exported bundle."""
    h = hashlib.sha256()
    h.update(np.int64(num_vertices).tobytes())
    h.update(np.asarray(faces).astype(np.int64).tobytes())
    h.update(np.asarray(parents, np.int64).tobytes())
    return h.hexdigest()


def read_frozen(path: str | Path) -> dict:
    """Read a frozen body: the stored arrays plus ``weights (V,J) float64`` (dense, rows sum to 1) and
    ``meta`` parsed into a dict. Raises ``ValueError`` for other files."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        if "format" not in z.files or str(z["format"]) != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} file")
        d = {k: z[k] for k in z.files}
    V, J = d["rest_vertices"].shape[0], d["parents"].shape[0]
    w = np.zeros((V, J), np.float64)
    K = d["skin_indices"].shape[1]
    np.add.at(w, (np.repeat(np.arange(V), K), d["skin_indices"].reshape(-1).astype(np.int64)), d["skin_weights"].reshape(-1))
    w /= w.sum(1, keepdims=True)
    d["weights"] = w
    d["meta"] = json.loads(str(d["meta"]))
    if ("uv" in d) != ("uv_faces" in d):
        raise ValueError(f"{path}: 'uv' and 'uv_faces' must come together")
    if "uv_faces" in d and d["uv_faces"].shape != d["faces"].shape:
        raise ValueError(f"{path}: uv_faces {d['uv_faces'].shape} does not match faces {d['faces'].shape}")
    return d


def save_frozen(path: str | Path, *, rest_vertices, faces, skin_indices, skin_weights, parents, joint_names,
                rest_joints, rest_joint_frames, meta: dict, uv=None, uv_faces=None) -> Path:
    """Write the frozen format (all arrays; ``meta`` as a JSON string; ``uv``/``uv_faces`` when given)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {}
    if (uv is None) != (uv_faces is None):
        raise ValueError("uv and uv_faces must be given together")
    if uv is not None:
        extra = {"uv": np.asarray(uv, np.float32), "uv_faces": np.asarray(uv_faces, np.int32)}
        if extra["uv_faces"].shape != np.shape(faces):
            raise ValueError(f"uv_faces {extra['uv_faces'].shape} does not match faces {np.shape(faces)}")
    np.savez_compressed(
        path,
        format=np.array(FORMAT),
        rest_vertices=np.asarray(rest_vertices, np.float32),
        faces=np.asarray(faces, np.int32),
        skin_indices=np.asarray(skin_indices, np.int16),
        skin_weights=np.asarray(skin_weights, np.float32),
        parents=np.asarray(parents, np.int32),
        joint_names=np.asarray(joint_names, dtype=str),
        rest_joints=np.asarray(rest_joints, np.float32),
        rest_joint_frames=np.asarray(rest_joint_frames, np.float32),
        meta=np.array(json.dumps(meta, sort_keys=True)),
        **extra,
    )
    return path
