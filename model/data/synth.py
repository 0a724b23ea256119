"""Synthetic training data: motion clips -> posed bodies -> quasi-static cloth -> scans -> packed files.

For one outfit (a garment from :mod:`closet.model.data.garments`) and a set of motion clips (by default
every DeepMimic clip from :mod:`closet.model.data.motions`, split into train/test *by motion*):

1. the garment is built once on the body's rest mesh and saved as ``<out>/<outfit>/garment.npz``;
2. each clip is posed and solved frame by frame with :class:`~closet.model.data.cloth.ClothSolver`
   (warm start from the previous frame; a short rest -> first-frame transition is solved first and not
   written, so the garment, built in the rest pose, can follow into the clip's first pose);
3. each frame is sampled into a labelled scan (:func:`~closet.model.data.scan.make_scan`), moved into
   POP's canonical frame (pelvis at the origin, global orientation removed) and written atomically as
   ``<out>/<outfit>/<train|test>/<clip>_<frame>.npz`` (:mod:`closet.model.data.packed`).

Resumable: frames that exist are skipped, and a clip that was cut short continues from its last written
frame (its stored garment is the warm start). Deterministic for a given config: the solver has no RNG
and each frame's scan seed is derived from ``(seed, clip, frame)``. Clips can be spread over worker
processes (each runs torch on one thread). ``meta.json`` records the config, the garment, the split
and the pose-dependence statistics (distance of the solved garment to the simply-skinned rest garment,
stretch, fraction of garment vertices inside the body) per clip and overall.
"""

from __future__ import annotations

import functools
import json
import os
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..body.pose import BODY_FIELDS
from ..ops.canonical import canonical_body, root_frame, to_canonical, to_world
from .cloth import ClothConfig, ClothSolver, frame_stats
from .garments import FRICTION_RELEASE, GARMENT_NAMES, Garment, build_garment
from .packed import frame_path, read_frame, safe_name, write_frame
from .scan import ScanPart, make_scan, ray_backend


def offset_frames(body, n_frames: int = 4, seed: int = 0, offset: float = 0.03, points: int = 3000) -> dict:
    """Trainer-ready frames without a cloth solve: random poses of ``body`` and 'scans' that are its surface
    pushed out by ``offset`` metres along the normals (a loose, pose-following garment: a learnable target
    with a known answer). The dict of ``trainer.load_frames``: ``verts (N,V,3)``, ``vtransf (N,V,3,3)``,
    ``joint_transforms (N,J,4,4)``, ``scan``, ``scan_n (N,points,3)``, ``outfit (N,)``, ``names``. For tests and the training-step bench."""
    from ..ops.sampling import sample_random, surface_points

    g = torch.Generator().manual_seed(seed)
    pose = torch.zeros(n_frames, body.num_joints, 3)
    pose[:, 1:] = torch.randn(n_frames, body.num_joints - 1, 3, generator=g) * 0.15
    with torch.no_grad():
        out = body(pose)
        fi, b = sample_random(body.rest_vertices, body.faces, points, g)
        p, n = surface_points(out.vertices, body.faces, fi, b)
    return {"verts": out.vertices, "vtransf": body.vertex_frames(out.joint_transforms),
            "joint_transforms": out.joint_transforms, "scan": p + offset * n,
            "scan_n": n, "outfit": torch.zeros(n_frames, dtype=torch.long), "names": [f"f{i}" for i in range(n_frames)]}


@dataclass
class SynthConfig:
    """Everything that determines a generated dataset (defaults: the full default dataset)."""

    outfit: str = "skirt"
    out: str = "data/synth"
    body: str = "anny"
    clips: str = "all"  # "all" or comma-separated clip names (DeepMimic names or AMASS .npz paths)
    test_clips: str | None = None  # comma-separated held-out motions; None: motions.DEFAULT_TEST_CLIPS
    fps: float = 30.0
    max_frames_per_clip: int | None = None
    points: int = 40000
    garment_verts: int = 6000
    seed: int = 0
    workers: int = 1
    transition_frames: int = 8
    inside_every: int = 4  # exact inside-body test on every n-th frame (0: never)
    compress: bool = False
    cloth: ClothConfig | None = None  #: None: the outfit's own (:func:`garment_cloth`)

    def __post_init__(self):
        if self.cloth is None:
            self.cloth = garment_cloth(self.outfit)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SynthConfig:
        d = dict(d)
        cloth = d.pop("cloth", None)
        return cls(cloth=None if cloth is None else ClothConfig(**cloth), **d)


def garment_cloth(outfit: str, **overrides) -> ClothConfig:
    """The cloth settings an outfit is solved with: :class:`ClothConfig`'s, with the garment's friction
    release (:data:`~closet.model.data.garments.FRICTION_RELEASE`), then ``overrides``."""
    return ClothConfig(**{"friction_release": FRICTION_RELEASE.get(outfit, 0.0), **overrides})


@dataclass
class ClipJob:
    """One clip to generate: its name, split and SMPL-X poses (``closet.model.body.pose.SMPLXPose``)."""

    name: str
    split: str
    pose: object


def frame_name(clip: str, t: int) -> str:
    return f"{safe_name(clip)}_{t:04d}"


def frame_seed(seed: int, clip: str, t: int) -> int:
    return int((int(seed) * 1_000_003 + zlib.crc32(clip.encode()) + 7919 * int(t)) % (2**31 - 1))


# =====================================================================================================
# clips
# =====================================================================================================
def motion_jobs(cfg: SynthConfig) -> list[ClipJob]:
    """The clips of ``cfg`` from :mod:`closet.model.data.motions`, split by motion."""
    from . import motions  # lazily: optional data sources

    names = motions.list_clips() if cfg.clips in ("all", "", None) else [c.strip() for c in str(cfg.clips).split(",") if c.strip()]
    test = motions.DEFAULT_TEST_CLIPS if cfg.test_clips is None else tuple(c.strip() for c in cfg.test_clips.split(",") if c.strip())
    test_in = [t for t in test if t in names]
    train, held = motions.split_clips(names, test=test_in) if test_in else (list(names), [])
    jobs = []
    for split, group in (("train", train), ("test", held)):
        for name in group:
            if str(name).endswith(".npz") and Path(name).is_file():
                mo = motions.load_amass(name, fps=cfg.fps)
                pose, label = mo.pose, Path(name).stem
            else:
                mo = motions.load_deepmimic(name, fps=cfg.fps)
                pose, label = mo.pose, name
            if cfg.max_frames_per_clip:
                pose = pose[: int(cfg.max_frames_per_clip)]
            jobs.append(ClipJob(label, split, pose))
    return jobs


# =====================================================================================================
# one clip
# =====================================================================================================
def _transition(body, first_rot: torch.Tensor, first_transl: torch.Tensor, n: int):
    """Rest pose -> first pose in ``n`` steps (per-joint rotation scaled along its axis), excluding
    the first pose itself. Returns (vertices (n,V,3), joint_transforms (n,J,4,4))."""
    from ..ops.rotation import axis_angle_to_matrix, matrix_to_axis_angle

    aa = matrix_to_axis_angle(first_rot)  # (J,3)
    w = torch.arange(n, dtype=aa.dtype)[:, None, None] / n  # 0 .. (n-1)/n
    rot = axis_angle_to_matrix((w * aa[None]).reshape(-1, 3)).reshape(n, -1, 3, 3)
    out = body.forward(rot, transl=w[:, 0] * first_transl[None])
    return out.vertices, out.joint_transforms


def run_clip(job: ClipJob, body, garment: Garment, cfg: SynthConfig, outfit_dir: Path, progress=None) -> dict:
    """Generate (or finish) one clip; returns its statistics. ``progress(n)`` is called per frame."""
    torch.set_num_threads(1)
    root = outfit_dir.parent
    outfit = outfit_dir.name
    T = job.pose.batch_size
    names = [frame_name(job.name, t) for t in range(T)]
    paths = [frame_path(root, outfit, job.split, n) for n in names]
    done = [p.is_file() for p in paths]
    todo = [t for t in range(T) if not done[t]]
    stats_path = outfit_dir / "stats" / f"{safe_name(job.name)}.json"
    if not todo:
        if progress:
            progress(T)
        if stats_path.is_file():
            return {**json.loads(stats_path.read_text()), "written": 0}
        return {"clip": job.name, "split": job.split, "frames": T, "written": 0}
    start = todo[0]
    if progress and start:
        progress(start)
    solver = ClothSolver(garment, body.faces, cfg.cloth)
    t_clip = time.perf_counter()
    with torch.no_grad():
        out = body.forward_pose(job.pose)
        V, A = out.vertices, out.joint_transforms
        rest_root = body.rest_joints[0]
        @functools.lru_cache(maxsize=1)  # frame t's file and its carry both need it
        def canonical(t: int):
            """POP's canonical frame of frame ``t`` (closet.model.ops.canonical), in float64 so that storing adds
            no error: ``(body vertices, joint transforms, R, pelvis)``."""
            return canonical_body(V[t : t + 1].double(), A[t : t + 1].double(), rest_root.double())

        last_stored: dict[int, np.ndarray] = {}  # the latest frame's stored garment: written, then carried

        def stored_garment(t: int, x: torch.Tensor) -> np.ndarray:
            """Frame ``t``'s garment ``x (N, 3)`` (world) as the frame file stores it: canonical, float32."""
            if t not in last_stored:
                _, _, R, pel = canonical(t)
                last_stored.clear()
                last_stored[t] = to_canonical(x.double()[None], R, pel)[0].numpy().astype(np.float32)
            return last_stored[t]

        def restart_state(t: int, stored: np.ndarray) -> torch.Tensor:
            """The state the solve of frame ``t + 1`` starts from: frame ``t``'s stored garment, back in the
            world. A resumed clip reads it from the file; an uninterrupted one passes through the same values
            (``carry``), so both solve every later frame from identical state and write identical files."""
            R, pel = root_frame(A[t : t + 1], rest_root)
            return to_world(torch.as_tensor(stored, dtype=torch.float32)[None], R, pel)[0]

        init = None
        if start > 0:  # resume from the last written frame's garment
            prev = read_frame(paths[start - 1], ("garment_verts",))["garment_verts"]
            init = (restart_state(start - 1, prev), A[start - 1])
        elif cfg.transition_frames > 0:
            rot0 = body.smplx_to_pose(*[torch.as_tensor(getattr(job.pose, k)[:1], dtype=torch.float32) for k in (
                "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose")])[0]
            tv, tA = _transition(body, rot0, torch.as_tensor(job.pose.transl[0], dtype=torch.float32), cfg.transition_frames)
            xs, _ = solver.solve_sequence(tv, tA)
            init = (xs[-1], tA[-1])
        per_frame = []
        skinned = solver.skinned(A)
        faces_np = body.faces.numpy()

        def emit(i: int, x: torch.Tensor) -> None:
            t = start + i
            if done[t]:
                if progress:
                    progress(1)
                return
            inside = cfg.inside_every > 0 and (t % cfg.inside_every == 0)
            st = frame_stats(x, skinned[t], garment, V[t], body.faces, inside=inside)
            st["frame"] = t
            t0 = time.perf_counter()
            scan = make_scan(V[t].numpy(), faces_np, [ScanPart(x.numpy(), garment.faces, garment.label, garment.cover_distance)],
                             num_points=cfg.points, seed=frame_seed(cfg.seed, job.name, t))
            st["scan_seconds"] = time.perf_counter() - t0
            st["covered_fraction"] = scan.info["covered_fraction"]
            cv, cA, R, pel = canonical(t)
            vt = body.vertex_frames(cA.float())[0].numpy().astype(np.float64)

            def canon(x: np.ndarray, origin: torch.Tensor | None = pel) -> np.ndarray:
                return to_canonical(torch.as_tensor(x, dtype=torch.float64)[None], R, origin)[0].numpy()

            pose = {k: getattr(job.pose, k)[t] for k in BODY_FIELDS}
            write_frame(
                paths[t],
                body_verts=cv[0].numpy(),
                vtransf=vt,
                scan_pc=canon(scan.points),
                scan_n=canon(scan.normals, None),
                scan_name=names[t],
                scan_labels=scan.labels,
                garment_verts=stored_garment(t, x),
                body_model=cfg.body,
                pose=pose,
                pelvis=pel[0].numpy(),
                compress=cfg.compress,
            )
            per_frame.append(st)
            if progress:
                progress(1)

        _, info = solver.solve_sequence(V[start:], A[start:], init=init, callback=emit,
                                        carry=lambda i, x: restart_state(start + i, stored_garment(start + i, x)))
    solve_s = [r["seconds"] for r in info]
    stats = {
        "clip": job.name,
        "split": job.split,
        "frames": T,
        "written": len(per_frame),
        "solve_seconds_per_frame": float(np.mean(solve_s)) if solve_s else 0.0,
        "seconds": time.perf_counter() - t_clip,
        "resumed_at": start,
        "per_frame": per_frame,
    }
    stats.update(_aggregate(per_frame))
    stats_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = stats_path.with_name(f".{stats_path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(stats, indent=1))
    os.replace(tmp, stats_path)
    return stats


def _aggregate(per_frame: list[dict]) -> dict:
    if not per_frame:
        return {}
    keys = ("dist_mean", "dist_p95", "dist_max", "stretch_mean", "stretch_p99", "stretch_max", "covered_fraction", "scan_seconds")
    out = {k: float(np.mean([f[k] for f in per_frame if k in f])) for k in keys if any(k in f for f in per_frame)}
    ins = [f["inside"] for f in per_frame if "inside" in f]
    if ins:
        out["inside"] = float(np.mean(ins))
        out["inside_max"] = float(np.max(ins))
    return out


# =====================================================================================================
# workers
# =====================================================================================================
def _worker(args) -> dict:
    job, cfg_dict, garment_path, outfit_dir, queue = args
    from ..body import load_body_model

    torch.set_num_threads(1)
    cfg = SynthConfig.from_dict(cfg_dict)
    body = load_body_model(cfg.body)
    garment = Garment.load(garment_path)
    return run_clip(job, body, garment, cfg, Path(outfit_dir), progress=(lambda n: queue.put(n)) if queue is not None else None)


def prepare_garment(cfg: SynthConfig, body, outfit_dir: Path) -> Garment:
    """Load ``garment.npz`` if it was built with the same settings, build and save it otherwise."""
    path = outfit_dir / "garment.npz"
    if path.is_file():
        g = Garment.load(path)
        same = g.name == cfg.outfit and g.body_vertices == body.num_vertices and g.params.get("target_vertices") == cfg.garment_verts
        if not same:
            raise ValueError(
                f"{path} was built for {g.name} / {g.body_vertices} body vertices / {g.params.get('target_vertices')} target vertices, "
                f"not {cfg.outfit} / {body.num_vertices} / {cfg.garment_verts}: use another --out or delete it"
            )
        return g
    g = build_garment(cfg.outfit, body, cfg.garment_verts)
    g.save(path)
    return g


def check_same_cloth(cfg: SynthConfig, outfit_dir: Path) -> None:
    """Refuse to add frames to a dataset solved with other cloth settings (its ``meta.json``): a clip resumed
    from a frame of another solve would mix two solvers in one clip. Settings the older file does not record
    are not compared."""
    meta_path = outfit_dir / "meta.json"
    if not meta_path.is_file():
        return
    old = json.loads(meta_path.read_text()).get("config", {}).get("cloth", {})
    new = cfg.cloth.to_dict()
    diff = {k: (old[k], new[k]) for k in old if k in new and old[k] != new[k] and k != "threads"}
    if diff:
        pairs = ", ".join(f"{k} {a} (on disk) vs {b}" for k, (a, b) in diff.items())
        raise ValueError(f"{outfit_dir} was solved with other cloth settings: {pairs}; write to a new --out, or "
                         "pass the same settings (closet data synth --friction, --friction-release)")


def run_synth(cfg: SynthConfig, jobs: list[ClipJob] | None = None, progress: bool = True) -> dict:
    """Generate (or complete) one outfit's dataset; returns the summary written to ``meta.json``.

    Args:
        cfg: the settings.
        jobs: explicit clips (name, split, poses); None takes them from :mod:`motions` per ``cfg.clips``.
        progress: show a tqdm bar over frames.
    """
    from ..body import load_body_model

    if cfg.outfit not in GARMENT_NAMES:
        raise ValueError(f"unknown outfit {cfg.outfit!r}; known: {', '.join(GARMENT_NAMES)}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        t_start = time.perf_counter()
        body = load_body_model(cfg.body)
        outfit_dir = Path(cfg.out) / cfg.outfit
        check_same_cloth(cfg, outfit_dir)
        outfit_dir.mkdir(parents=True, exist_ok=True)
        garment = prepare_garment(cfg, body, outfit_dir)
        jobs = motion_jobs(cfg) if jobs is None else list(jobs)
        names = [j.name for j in jobs]
        if len(set(names)) != len(names):
            raise ValueError(f"clip names must be unique: {names}")
        total = sum(j.pose.batch_size for j in jobs)
        existing = sum(frame_path(cfg.out, cfg.outfit, j.split, frame_name(j.name, t)).is_file()
                       for j in jobs for t in range(j.pose.batch_size))
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc=f"synth {cfg.outfit}", unit="frame", disable=not progress, dynamic_ncols=True)
        results: list[dict] = []
        order = sorted(jobs, key=lambda j: -j.pose.batch_size)
        if cfg.workers <= 1 or len(jobs) <= 1:
            for job in order:
                results.append(run_clip(job, body, garment, cfg, outfit_dir, progress=bar.update))
        else:
            import multiprocessing as mp
            import queue as _queue
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("spawn")
            with ctx.Manager() as manager:
                q = manager.Queue()
                with ProcessPoolExecutor(max_workers=int(cfg.workers), mp_context=ctx) as ex:
                    futs = [ex.submit(_worker, (job, cfg.to_dict(), str(outfit_dir / "garment.npz"), str(outfit_dir), q)) for job in order]
                    pending = set(futs)
                    while pending:
                        try:
                            bar.update(q.get(timeout=0.2))
                        except _queue.Empty:
                            pass
                        for f in [f for f in pending if f.done()]:
                            pending.discard(f)
                            results.append(f.result())
                    while True:
                        try:
                            bar.update(q.get_nowait())
                        except _queue.Empty:
                            break
        bar.close()
        written = sum(r.get("written", 0) for r in results)
        summary = _write_meta(cfg, body, garment, jobs, outfit_dir, written, existing, time.perf_counter() - t_start)
        return summary
    finally:
        torch.set_num_threads(threads)


def _write_meta(cfg: SynthConfig, body, garment: Garment, jobs: list[ClipJob], outfit_dir: Path, written: int,
                existing: int, seconds: float) -> dict:
    clip_stats = []
    for job in jobs:
        p = outfit_dir / "stats" / f"{safe_name(job.name)}.json"
        if p.is_file():
            s = json.loads(p.read_text())
            s.pop("per_frame", None)
            clip_stats.append(s)
    overall = {}
    if clip_stats:
        w = np.array([max(s.get("written", 0), 1) for s in clip_stats], np.float64)
        for k in ("dist_mean", "dist_p95", "dist_max", "stretch_mean", "stretch_p99", "inside", "covered_fraction",
                  "solve_seconds_per_frame", "scan_seconds"):
            vals = [(s[k], wi) for s, wi in zip(clip_stats, w) if k in s]
            if vals:
                overall[k] = float(sum(v * wi for v, wi in vals) / sum(wi for _, wi in vals))
    meta_path = outfit_dir / "meta.json"
    prev = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    meta = {
        "format": "closet-packed/1",
        "outfit": cfg.outfit,
        "config": cfg.to_dict(),
        "body": body.describe() if hasattr(body, "describe") else {"name": getattr(body, "name", "")},
        "garment": garment.info(),
        "splits": {s: [j.name for j in jobs if j.split == s] for s in ("train", "test")},
        "frames": {s: int(sum(j.pose.batch_size for j in jobs if j.split == s)) for s in ("train", "test")},
        "ray_backend": ray_backend(),
        "pose_dependence": overall,
        "clips": clip_stats,
        "last_run": {"written": int(written), "already_present": int(existing), "seconds": float(seconds)},
        "runs": int(prev.get("runs", 0)) + 1,
    }
    tmp = meta_path.with_name(f".meta.json.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(meta, indent=1, default=float))
    os.replace(tmp, meta_path)
    return meta
