"""Fitting an unseen outfit (POP's procedure for unseen garments): the trained network is frozen and only a
new garment code is optimised, against one or a few scans of the outfit on posed bodies, with the
training loss. The result is a one-outfit network that exports like a trained one.

Scans come as trainer frames (:func:`closet.model.train.trainer.load_frames`: ``verts``, ``vtransf``,
``scan``, ``scan_n`` in the canonical frame of docs/method.md) or from files (:func:`load_scans`): a packed
frame ``.npz`` (our data format, already canonical), or a point cloud with normals (PLY or an ``.npz`` with
``points``/``normals``) in the world frame of a body posed by SMPL-X parameters, which is canonicalised here.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import check_fields
from ..ops.canonical import canonical_body, gravity_direction, to_canonical
from .frames import common_scan_subset, frame_gravity, frame_joint_transforms, gravity_of, transforms_of
from .losses import LossWeights, closet_loss, subsample_scan
from .trainer import plot_curves

__all__ = ["FitConfig", "fit_garment_code", "load_scans", "with_garment_code"]


@dataclass
class FitConfig:
    """Settings of a garment-code fit; the sampling sizes are the default training recipe's."""

    steps: int = 400
    lr: float = 1e-3  #: Adam on the code alone
    query_points: int = 4000
    scan_points: int = 4000
    normal_start: float = 0.3  #: fraction of the steps after which L_n is on (the trainer's schedule)
    seed: int = 0
    threads: int = 2
    loss: LossWeights = field(default_factory=LossWeights)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FitConfig:
        d = dict(d)
        check_fields(cls, d, "fit settings")
        if isinstance(d.get("loss"), dict):
            d["loss"] = LossWeights(**d["loss"])
        return cls(**d)


def fit_garment_code(model, frames: dict, cfg: FitConfig | None = None, progress: bool = False
                     ) -> tuple[torch.Tensor, list[dict]]:
    """Optimise a garment code ``(V, code_dim)`` for the scans in ``frames`` with the network frozen.

    The network runs in eval mode (BatchNorm on its running statistics, as at inference) and its
    parameters are not changed; the code starts from the training initialisation ``N(0, code_init_std^2)``.
    Each step takes the next frame in turn, fresh query points and a fresh scan subset (seeded).
    Returns the code and the per-step loss terms (``step``, ``chamfer``, ``normal``, ``rgl``, ``total``)."""
    cfg = cfg or FitConfig()
    torch.set_num_threads(cfg.threads)
    was_training = model.training
    model.eval()
    frozen = [p for p in model.parameters() if p.requires_grad]
    for p in frozen:
        p.requires_grad_(False)
    g = torch.Generator().manual_seed(cfg.seed)
    c = model.config
    code = (torch.randn(1, model.num_vertices, c.code_dim, generator=g) * c.code_init_std).requires_grad_()
    opt = torch.optim.Adam([code], lr=cfg.lr)
    n_frames = len(frames["verts"])
    history: list[dict] = []
    steps = range(cfg.steps)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="fit", unit="step")
    try:
        for s in steps:
            i = s % n_frames
            sl = slice(i, i + 1)
            fi, b = model.sample_queries(cfg.query_points, g)
            full, full_n = frames["scan"][sl], frames["scan_n"][sl]
            scan, scan_n = subsample_scan(full, full_n, cfg.scan_points, g)
            gb = model.garment_branch(None, fi, b, code=code)
            out = model.pose_branch(frames["verts"][sl], frames["vtransf"][sl], gb["phi_g"], gb["r_g"], gb["n_g"], fi, b,
                                    gravity_of(model, frames, sl), transforms_of(frames, sl))
            use_normal = s >= int(cfg.normal_start * cfg.steps)
            loss, terms = closet_loss(out, scan, scan_n, code, cfg.loss, use_normal=use_normal, pose_reg=c.etd,
                                      normal_ref=(full, full_n) if use_normal else None)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            history.append({"step": s + 1, **{k: float(v) for k, v in terms.items()}})
            if progress:
                steps.set_postfix(chamfer=f"{history[-1]['chamfer']:.2e}")
    finally:
        for p in frozen:
            p.requires_grad_(True)
        model.train(was_training)
    return code.detach()[0], history


def with_garment_code(model, code: torch.Tensor):
    """A copy of ``model`` with one outfit whose garment code is ``code (V, code_dim)`` (for export)."""
    m = copy.deepcopy(model)
    m.config = copy.deepcopy(model.config)
    m.config.num_outfits = 1
    m.garment_codes = torch.nn.Parameter(code.detach().clone()[None])
    return m.eval()


def load_scans(paths: list[str | Path], body, pose: dict | None = None) -> dict:
    """Scan files -> trainer frames (one per file; ``K`` points each, cut to the smallest scan).

    A packed frame ``.npz`` (``body_verts``, ``vtransf``, ``scan_pc``, ``scan_n``) carries its body and is in
    the canonical frame already. Any other file (PLY with normals, or ``.npz`` with ``points`` and
    ``normals``) is a world-space scan of ``body`` posed by the SMPL-X parameters ``pose`` (a JSON-style
    dict, the same for every such file); body and scan are moved into the canonical frame together."""
    from ..body.pose import parse_pose
    from ..data.ply import read_ply_points

    verts, frames, pts, nrm, grav = [], [], [], [], []
    for p in map(Path, paths):
        if p.suffix == ".npz":
            with np.load(p) as z:
                keys = set(z.files)
                if {"body_verts", "vtransf", "scan_pc", "scan_n"} <= keys:
                    verts.append(torch.as_tensor(z["body_verts"], dtype=torch.float32))
                    frames.append(torch.as_tensor(z["vtransf"], dtype=torch.float32))
                    pts.append(torch.as_tensor(z["scan_pc"], dtype=torch.float32))
                    nrm.append(torch.as_tensor(z["scan_n"], dtype=torch.float32))
                    go = z["global_orient"] if "global_orient" in keys else None
                    grav.append(None if go is None else frame_gravity(body, torch.as_tensor(go, dtype=torch.float32)[None])[0])
                    continue
                if not {"points", "normals"} <= keys:
                    raise ValueError(f"{p}: an .npz scan needs points and normals (or a packed frame), has {sorted(keys)}")
                x, n = z["points"], z["normals"]
        elif p.suffix == ".ply":
            x, n = read_ply_points(p)
            if n is None:
                raise ValueError(f"{p}: the scan needs normals (nx ny nz)")
        else:
            raise ValueError(f"{p}: unknown scan format {p.suffix!r} (.npz or .ply)")
        if pose is None:
            raise ValueError(f"{p}: a world-space scan needs the body's pose (SMPL-X parameters)")
        x, n = np.asarray(x, np.float32).reshape(-1, 3), np.asarray(n, np.float32).reshape(-1, 3)
        if len(x) == 0 or len(x) != len(n) or not (np.isfinite(x).all() and np.isfinite(n).all()):
            raise ValueError(f"{p}: points and normals must be finite (N,3) arrays of one length")
        with torch.no_grad():
            out = body.forward_pose(parse_pose(pose))
            v, A, R, o = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
            verts.append(v[0])
            frames.append(body.vertex_frames(A)[0])
            pts.append(to_canonical(torch.as_tensor(x)[None], R, o)[0])
            nn = to_canonical(torch.as_tensor(n)[None], R)[0]
            nrm.append(nn / nn.norm(dim=-1, keepdim=True).clamp_min(1e-12))
            grav.append(gravity_direction(R)[0])
    if not pts:
        raise ValueError("no scans given")
    names = [str(p) for p in paths]
    common_scan_subset(pts, nrm, [None] * len(pts), names, seed=0)
    out = {"verts": torch.stack(verts), "vtransf": torch.stack(frames), "scan": torch.stack(pts),
           "scan_n": torch.stack(nrm), "outfit": torch.zeros(len(pts), dtype=torch.long),
           "names": [Path(p).stem for p in paths]}
    if all(g is not None for g in grav):  # the down direction, for a gravity_input network
        out["gravity"] = torch.stack(grav).float()
    out["joint_transforms"] = frame_joint_transforms(body, out["verts"])
    return out


def write_report(history: list[dict], cfg: FitConfig, out_dir: str | Path) -> Path:
    """``fit.json`` (settings and per-step losses) and ``fit.png`` (the loss curves) in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fit.json").write_text(json.dumps({"config": cfg.to_dict(), "history": history}, indent=1))
    plot_curves(history, out / "fit.png", x="step")
    return out / "fit.json"
