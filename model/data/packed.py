"""The POP / ReSynth "packed" data format: one ``.npz`` per frame under ``<root>/<outfit>/<split>/``.

Keys POP's loaders read (and all that real ReSynth/CAPE packed files are guaranteed to have here):

* ``body_verts (V,3)`` float32: the posed minimal body, metres, in the canonical frame the network
  sees (pelvis at the origin, global orientation removed; :mod:`closet.model.ops.canonical`);
* ``vtransf (V,3,3)`` float32: per-vertex LBS rotations (``sum_j w_vj R_j``) in that same frame;
* ``scan_pc (M,3)``, ``scan_n (M,3)`` float32: ground-truth points and unit normals in that frame;
* ``scan_name``: the frame id (a string).

Our generator adds: ``scan_labels (M,)`` (0 = skin, ``k`` = garment), the SMPL-X pose fields
(``global_orient``, ``body_pose``, ``left_hand_pose``, ``right_hand_pose``, ``transl``: what was removed
to canonicalise is ``global_orient`` and ``pelvis``, the pelvis' world position, so
``world = R(global_orient) @ x + pelvis``), ``garment_verts (N,3)`` in the canonical frame and
``body_model`` (its name). Extra keys of real files (``posmap256`` ...) are ignored by the reader.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ..body.pose import BODY_FIELDS

POP_KEYS: tuple[str, ...] = ("body_verts", "vtransf", "scan_pc", "scan_n", "scan_name")
POSE_KEYS: tuple[str, ...] = BODY_FIELDS
EXTRA_KEYS: tuple[str, ...] = ("scan_labels", "garment_verts", "body_model", "pelvis") + POSE_KEYS
SPLITS: tuple[str, ...] = ("train", "test", "val")


def safe_name(name: str) -> str:
    """A file-system-safe frame id: ``walker/turn_left0`` -> ``walker-turn_left0``."""
    out = "".join(c if (c.isalnum() or c in "-_.") else "-" for c in str(name))
    return out.strip(".") or "frame"


def frame_path(root: str | Path, outfit: str, split: str, scan_name: str) -> Path:
    return Path(root) / outfit / split / f"{safe_name(scan_name)}.npz"


def write_frame(path: str | Path, *, body_verts, vtransf, scan_pc, scan_n, scan_name: str, scan_labels=None,
                garment_verts=None, body_model: str | None = None, pose: dict | None = None, pelvis=None,
                compress: bool = False) -> Path:
    """Write one packed frame atomically (a temporary file in the same folder, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "body_verts": np.asarray(body_verts, np.float32),
        "vtransf": np.asarray(vtransf, np.float32),
        "scan_pc": np.asarray(scan_pc, np.float32),
        "scan_n": np.asarray(scan_n, np.float32),
        "scan_name": np.array(str(scan_name)),
    }
    V = arrays["body_verts"].shape[0]
    if arrays["body_verts"].shape != (V, 3) or arrays["vtransf"].shape != (V, 3, 3):
        raise ValueError(f"body_verts {arrays['body_verts'].shape} / vtransf {arrays['vtransf'].shape} do not match (V,3)/(V,3,3)")
    if arrays["scan_pc"].shape != arrays["scan_n"].shape or arrays["scan_pc"].ndim != 2:
        raise ValueError(f"scan_pc {arrays['scan_pc'].shape} and scan_n {arrays['scan_n'].shape} must both be (M,3)")
    if scan_labels is not None:
        arrays["scan_labels"] = np.asarray(scan_labels, np.int16)
    if garment_verts is not None:
        arrays["garment_verts"] = np.asarray(garment_verts, np.float32)
    if body_model is not None:
        arrays["body_model"] = np.array(str(body_model))
    if pelvis is not None:
        arrays["pelvis"] = np.asarray(pelvis, np.float32)
    for k, v in (pose or {}).items():
        if k in POSE_KEYS:
            arrays[k] = np.asarray(v, np.float32)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _as_str(a) -> str:
    a = np.asarray(a)
    if a.dtype.kind == "S":
        return a.reshape(-1)[0].decode() if a.size else ""
    if a.dtype.kind == "U":
        return str(a.reshape(-1)[0]) if a.size else ""
    return str(a)


def read_frame(path: str | Path, keys: tuple[str, ...] | None = None) -> dict:
    """Read one packed frame into numpy arrays (strings as ``str``). Missing optional keys are absent;
    missing POP keys raise ``KeyError`` naming the file."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        missing = [k for k in POP_KEYS if k not in files and k != "scan_name"]
        if missing:
            raise KeyError(f"{path}: not a packed frame, missing {', '.join(missing)}")
        want = keys or (POP_KEYS + EXTRA_KEYS)
        out = {}
        for k in want:
            if k not in files:
                continue
            out[k] = _as_str(z[k]) if k in ("scan_name", "body_model") else z[k]
    out.setdefault("scan_name", path.stem)
    return out


def list_outfits(root: str | Path) -> list[str]:
    """Outfit folders under ``root`` (those holding a ``train``, ``test`` or ``val`` folder)."""
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and any((p / s).is_dir() for s in SPLITS))


def scan_names(root: str | Path, outfit: str, split: str) -> list[str]:
    """Sorted frame ids (file stems) of one outfit/split."""
    d = Path(root) / outfit / split
    return sorted(p.stem for p in d.glob("*.npz")) if d.is_dir() else []


def dataset_info(root: str | Path) -> dict:
    """``{outfit: {split: frame count}}`` plus the body vertex and scan point counts of a first frame."""
    info: dict = {}
    for outfit in list_outfits(root):
        row: dict = {}
        for split in SPLITS:
            names = scan_names(root, outfit, split)
            if names:
                row[split] = len(names)
                if "body_vertices" not in row:
                    with np.load(frame_path(root, outfit, split, names[0]), allow_pickle=False) as z:
                        row["body_vertices"] = int(z["body_verts"].shape[0])
                        row["scan_points"] = int(z["scan_pc"].shape[0])
        info[outfit] = row
    return info


class PackedDataset(torch.utils.data.Dataset):
    """Frames of one outfit and split, as dicts of tensors (strings stay ``str``).

    Items hold ``body_verts (V,3)``, ``vtransf (V,3,3)``, ``scan_pc (M,3)``, ``scan_n (M,3)`` float32
    tensors, ``scan_name`` and ``index``, plus whatever optional keys the files have (``scan_labels``,
    ``garment_verts``, pose fields, ``body_model``). Reads our files and real ReSynth (SMPL-X, 10,475
    vertices) / CAPE (SMPL, 6,890) packed folders alike.

    Args:
        root, outfit, split: the folder ``<root>/<outfit>/<split>``.
        body_model: a body model (or a spec for :func:`closet.model.body.load_body_model`) whose vertex
            count every frame must match; checked on the first file at construction and on every item.
        num_scan_points: resample each scan to this many points (without replacement when possible);
            None keeps all.
        seed: None draws a fresh subset every call; an int makes the subset of item ``i`` fixed.
        keys: restrict the optional keys loaded (POP keys are always loaded).
    """

    def __init__(self, root: str | Path, outfit: str, split: str = "train", body_model=None,
                 num_scan_points: int | None = None, seed: int | None = None, keys: tuple[str, ...] | None = None):
        self.root, self.outfit, self.split = Path(root), str(outfit), str(split)
        d = self.root / self.outfit / self.split
        if not d.is_dir():
            have = list_outfits(self.root)
            raise FileNotFoundError(f"no packed folder {d} (outfits under {self.root}: {', '.join(have) or 'none'})")
        self.files = sorted(d.glob("*.npz"))
        if not self.files:
            raise FileNotFoundError(f"no .npz frames in {d}")
        if body_model is not None and isinstance(body_model, (str, os.PathLike)):
            from ..body import load_body_model

            body_model = load_body_model(body_model)
        self.expected_vertices = int(body_model.num_vertices) if body_model is not None else None
        self.body_name = getattr(body_model, "name", None)
        self.num_scan_points = num_scan_points
        self.seed = seed
        self.keys = POP_KEYS + (EXTRA_KEYS if keys is None else tuple(keys))
        if self.expected_vertices is not None:
            self._check(self.files[0], self._peek_vertices(self.files[0]))

    @staticmethod
    def _peek_vertices(path: Path) -> int:
        with np.load(path, allow_pickle=False) as z:
            if "body_verts" not in z.files:
                raise KeyError(f"{path}: not a packed frame, missing body_verts")
            return int(z["body_verts"].shape[0])

    def _check(self, path: Path, n: int) -> None:
        if self.expected_vertices is not None and n != self.expected_vertices:
            raise ValueError(
                f"{path}: body_verts has {n} vertices but the body model {self.body_name!r} has {self.expected_vertices}; "
                "these frames were made for another body model (ReSynth uses SMPL-X with 10,475 vertices, CAPE uses SMPL "
                "with 6,890)"
            )

    def __len__(self) -> int:
        return len(self.files)

    def scan_names(self) -> list[str]:
        return [p.stem for p in self.files]

    def __getitem__(self, index: int) -> dict:
        path = self.files[index]
        fr = read_frame(path, self.keys)
        self._check(path, fr["body_verts"].shape[0])
        M = fr["scan_pc"].shape[0]
        if self.num_scan_points is not None and self.num_scan_points != M:
            rng = np.random.default_rng(None if self.seed is None else (self.seed, index))
            n = int(self.num_scan_points)
            sel = rng.choice(M, size=n, replace=n > M)
            for k in ("scan_pc", "scan_n", "scan_labels"):
                if k in fr:
                    fr[k] = fr[k][sel]
        item: dict = {"index": index}
        for k, v in fr.items():
            if isinstance(v, str):
                item[k] = v
            elif k == "scan_labels":
                item[k] = torch.from_numpy(np.ascontiguousarray(v.astype(np.int64)))
            else:
                item[k] = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
        return item


def load_garment(root: str | Path, outfit: str):
    """The rest garment of a synthetic outfit, ``(vertices (N,3), faces (F,3), weights (N,J), cover_distance)``
    from ``<root>/<outfit>/garment.npz``; None for datasets without one (real ReSynth/CAPE folders)."""
    path = Path(root) / outfit / "garment.npz"
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return z["vertices"], z["faces"], z["weights"], float(z["cover_distance"])


def load_joint_transforms(root: str | Path, names: list[str], body, split: str = "test") -> torch.Tensor:
    """Joint transforms ``(N,J,4,4)`` of packed frames (``names`` as ``outfit/scan_name`` in ``split``),
    recovered from their (canonicalised) ``body_verts`` with :func:`closet.model.ops.frames.recover_joint_transforms`."""
    from ..ops.frames import recover_joint_transforms

    out = []
    rest, w = body.rest_vertices.detach().double().numpy(), body.weights.detach().double().numpy()
    for name in names:
        outfit, scan = name.split("/", 1)
        verts = read_frame(frame_path(root, outfit, split, scan), ("body_verts",))["body_verts"]
        out.append(recover_joint_transforms(verts, rest, w, body.parents))
    return torch.as_tensor(np.stack(out), dtype=torch.float32)
