"""Clothing a moving person: a motion (:mod:`closet.animation.motion`) in, a clothed sequence out
(onnxruntime + numpy; no torch unless a DeepMimic clip is named).

A run (:func:`animate`) writes one file per frame into ``<out>/frames/`` (atomically: a temporary file,
then a rename), so a run that is killed continues where it stopped and never loses or duplicates a frame.
Each frame is computed on its own (batch 1, fixed point set), so the result does not depend on how frames
were spread over workers or interrupted: the same input and options give the same bytes. ``state.json``
records the run's fingerprint (input digest, options, bundle), and a different run into the same folder
is refused. The frame files hold the clothed points and normals in the body's Y-up world; when every frame
is there the sequence outputs are assembled from them, one frame at a time, in the output world
(:mod:`closet.animation.assemble`).

Local workers are processes that each load the bundle once; the Ray executor runs the same worker as a
Ray actor per worker, which writes its frames to the output folder and returns their paths.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from ..export.bundle import Bundle, BundleError, load_bundle
from ..model.extras import install_hint
from ..model.ops.axes import UP_AXES
from ..service.codecs import encode_npz
from .assemble import assemble, sequence_stats
from .files import RunState, atomic_write, frame_path, frames_done, read_frame, read_state, write_state
from .formats import FORMATS
from .motion import AnimationError, MotionInput, _body_range_error, motion_digest
from .options import AnimateOptions
from .placement import Placement, body_vertices, placement


def clothe_frame(bundle: Bundle, motion: MotionInput, t: int, num_points: int, max_abs: float = 10.0,
                 max_fit_residual: float = 3e-3) -> dict[str, np.ndarray]:
    """Frame ``t``: ``points``/``normals (M,3)`` float32, and for vertex inputs the joint-transform fit
    residual ``fit_rms (1,)`` (metres): what the frame file holds (not the body, which the statistics
    recompute from the motion: :func:`~closet.animation.placement.body_vertices`). Raises
    :class:`AnimationError` for a frame whose body or output is not finite, out of range, or (vertex inputs)
    not a posing of the bundle's body."""
    if motion.pose is not None:
        v, A = bundle.pose_to_body(motion.frame(t))
        if not (np.isfinite(v).all() and np.isfinite(A).all()):
            raise AnimationError(f"{motion.name}: frame {t}: the posed body is not finite (check global_orient, "
                                 "body_pose and transl of that frame)")
        err = _body_range_error(v, max_abs, first=t)
        if err:
            raise AnimationError(f"{motion.name}: {err} (check global_orient, body_pose and transl of that frame)")
        extra = {}
    else:
        v = motion.frame(t)
        A, fit = bundle.transforms_from_vertices(v)
        if not float(fit.rms[0]) <= max_fit_residual:
            raise AnimationError(f"{motion.name}: frame {t}: the joint transforms recovered from the vertices reproduce "
                                 f"them only to {float(fit.rms[0]):.3g} m RMS (tolerance {max_fit_residual:g} m): not a "
                                 f"posing of body {bundle.body.name!r} (another shape, vertex order, or not LBS)")
        extra = {"fit_rms": np.asarray(fit.rms, np.float32).reshape(1)}
    pts, nrm = bundle.clothe(v, A, num_points)
    if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
        raise AnimationError(f"{motion.name}: frame {t}: the model produced non-finite points")
    return {"points": pts[0], "normals": nrm[0], **extra}


def run_labels(bundle: Bundle, opts: AnimateOptions) -> np.ndarray | None:
    """The run's per-point labels ``(num_points,)`` uint8 (``Bundle.point_labels``), or None without
    ``opts.labels``."""
    if not opts.labels:
        return None
    try:
        return bundle.point_labels(opts.num_points)
    except BundleError as exc:
        raise AnimationError(f"labels: {exc}", field="labels", code="invalid_option") from None


def run_fingerprint(bundle: Bundle, motion: MotionInput, opts: AnimateOptions) -> str:
    blob = json.dumps({"motion": motion_digest(motion), "clothe": bundle.network_digest,
                       "body": bundle.manifest["files"]["body.onnx"], "options": opts.fingerprint_fields(),
                       "up": opts.up or motion.up},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def compute_frames(bundle: Bundle, motion: MotionInput, frames: Iterable[int], out: Path, opts: AnimateOptions,
                   on_frame: Callable[[int], None] | None = None, cancelled: Callable[[], bool] | None = None) -> list[str]:
    """Compute and write the given frames (skipping those already written); returns their paths."""
    paths = []
    place = placement(bundle, motion, opts) if opts.mesh else None  # meshes are written in the output world
    for t in frames:
        if cancelled is not None and cancelled():
            break
        p = frame_path(out, t)
        if not p.is_file():
            f = clothe_frame(bundle, motion, t, opts.num_points, opts.max_abs_coordinate, opts.max_fit_residual_m)
            if opts.mesh:
                _write_mesh(out, t, f, opts.mesh_depth, place)
            atomic_write(p, encode_npz(f))
        elif opts.mesh and not (Path(out) / "mesh" / f"{t:06d}.ply").is_file():
            _write_mesh(out, t, read_frame(out, t, ("points", "normals")), opts.mesh_depth, place)
        paths.append(str(p))
        if on_frame is not None:
            on_frame(t)
    return paths


def _write_mesh(out: Path, t: int, f: dict, depth: int, place: Placement) -> None:
    from ..service import meshing
    from ..service.codecs import encode_mesh

    v, faces, n = meshing.reconstruct(f["points"], f["normals"], depth=depth)
    n = None if n is None else place.directions(n)
    atomic_write(Path(out) / "mesh" / f"{t:06d}.ply", encode_mesh("ply", place.points(v), faces, n))


# ---- workers ----------------------------------------------------------------------------------------
def _worker_main(args) -> list[str]:
    """A local worker process: load the bundle once, compute its frames."""
    bundle_path, motion, frames, out, opts, threads = args
    bundle = load_bundle(bundle_path, threads=threads)
    return compute_frames(bundle, motion, frames, Path(out), opts)


class _RayFrameWorker:
    """The Ray actor: one bundle per worker, frames written to the shared output folder, paths returned."""

    def __init__(self, bundle_path: str, threads: int):
        self.bundle = load_bundle(bundle_path, threads=threads)

    def run(self, motion: MotionInput, frames: list[int], out: str, opts: AnimateOptions) -> list[str]:
        return compute_frames(self.bundle, motion, frames, Path(out), opts)


def _chunks(todo: list[int], workers: int) -> list[list[int]]:
    """Consecutive frames in chunks small enough that every worker gets several (load balance) and large
    enough that a chunk's overhead does not matter (at most 32 frames)."""
    size = max(1, min(32, len(todo) // (4 * workers)))
    return [todo[i : i + size] for i in range(0, len(todo), size)]


def _run_parallel(bundle: Bundle, motion: MotionInput, todo: list[int], out: Path, opts: AnimateOptions,
                  progress: Callable[[int], None]) -> None:
    cores = os.cpu_count() or 1
    threads = opts.threads or max(1, cores // max(1, opts.workers))
    chunks = _chunks(todo, opts.workers)
    if opts.executor == "ray":
        try:
            import ray
        except ImportError as exc:
            raise AnimationError(f"--executor ray needs the ray extra ({install_hint('ray')}): {exc}") from None
        started = False
        if not ray.is_initialized():
            ray.init(address=opts.address, num_cpus=None if opts.address else cores, include_dashboard=False,
                     log_to_driver=False)
            started = True
        try:
            actor = ray.remote(num_cpus=threads)(_RayFrameWorker)
            workers = [actor.remote(str(bundle.path), threads) for _ in range(opts.workers)]
            motion_ref = ray.put(motion)
            pending = {}
            queue = list(chunks)
            for w in workers:
                if queue:
                    c = queue.pop(0)
                    pending[w.run.remote(motion_ref, c, str(out), opts)] = (w, c)
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                w, c = pending.pop(ready[0])
                ray.get(ready[0])
                progress(len(c))
                if queue:
                    c = queue.pop(0)
                    pending[w.run.remote(motion_ref, c, str(out), opts)] = (w, c)
        finally:
            if started:
                ray.shutdown()
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    with ProcessPoolExecutor(opts.workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(_worker_main, (str(bundle.path), motion, c, str(out), opts, threads)): c for c in chunks}
        while futs:
            finished, _ = wait(list(futs), return_when=FIRST_COMPLETED)
            for f in finished:
                c = futs.pop(f)
                f.result()
                progress(len(c))


def animate(bundle: Bundle, motion: MotionInput, out: str | Path, opts: AnimateOptions,
            progress: Callable[[int, int], None] | None = None, cancelled: Callable[[], bool] | None = None) -> RunState:
    """Clothe every frame of ``motion`` into ``out`` and assemble the sequence outputs (resumable).

    ``progress(done, total)`` is called as frames complete; ``cancelled()`` is polled between frames (local,
    single worker). Raises :class:`AnimationError` when ``out`` holds another run."""
    out = Path(out)
    for f in opts.formats:
        if f not in FORMATS:
            raise AnimationError(f"unknown format {f!r}; choose from {', '.join(FORMATS)}", field="format",
                                 code="invalid_option")
    if not 1 <= opts.num_points <= bundle.max_points:
        raise AnimationError(f"num_points must be in [1, {bundle.max_points}] for outfit {bundle.name!r}, got {opts.num_points}",
                             field="num_points", code="invalid_option")
    if opts.workers < 1:
        raise AnimationError(f"workers must be at least 1, got {opts.workers}", field="workers", code="invalid_option")
    if opts.up is not None and opts.up not in UP_AXES:
        raise AnimationError(f"up must be one of {', '.join(UP_AXES)}, got {opts.up!r}", field="up", code="invalid_option")
    if "usd" in opts.formats:
        try:
            import pxr  # noqa: F401
        except ImportError as exc:
            raise AnimationError(f"the usd format needs usd-core ({install_hint('usd')}): {exc}", field="format",
                                 code="missing_extra") from None
    if opts.mesh:
        from ..service import meshing

        if not meshing.available():
            raise AnimationError("--mesh needs Poisson reconstruction (open3d), which is not available here")
    labels = run_labels(bundle, opts)  # before any frame: a bundle that cannot give them fails at once
    fp = run_fingerprint(bundle, motion, opts)
    T = motion.num_frames
    st = read_state(out)
    if st is not None and st.fingerprint != fp:
        raise AnimationError(f"{out} holds another run (other input, options or outfit); use another --out or delete it")
    if st is None:
        if out.exists() and any(out.iterdir()):
            raise AnimationError(f"{out} exists and is not an animation folder; use another --out")
        st = RunState(fp, T, motion.fps, motion.name, motion.kind, opts.num_points, sorted(opts.formats), opts.mesh)
        out.mkdir(parents=True, exist_ok=True)
        write_state(out, st)
    for d in (out, out / "frames"):  # temporaries and assembly scratch files left by a killed run
        for stale in d.glob(".*.tmp") if d.is_dir() else ():
            stale.unlink(missing_ok=True)
    have = set(frames_done(out, T))
    todo = [t for t in range(T) if t not in have]
    done = T - len(todo)
    if progress:
        progress(done, T)
    t0 = time.perf_counter()

    def step(n: int = 1) -> None:
        nonlocal done
        done += n
        if progress:
            progress(done, T)

    if opts.mesh and not todo:
        todo_mesh = [t for t in range(T) if not (out / "mesh" / f"{t:06d}.ply").is_file()]
        compute_frames(bundle, motion, todo_mesh, out, opts)
    if todo and (opts.workers > 1 or opts.executor == "ray"):
        _run_parallel(bundle, motion, todo, out, opts, step)
    elif todo:
        compute_frames(bundle, motion, todo, out, opts, on_frame=lambda _t: step(), cancelled=cancelled)
    if len(frames_done(out, T)) < T:  # cancelled
        return st
    seconds = time.perf_counter() - t0
    place = placement(bundle, motion, opts)
    st.placement = place.describe()
    st.outputs = assemble(out, motion, opts, place, labels)
    st.stats = {**sequence_stats(out, T, motion.fps, lambda t: body_vertices(bundle, motion, t)), "compute_seconds_this_run": round(seconds, 3),
                "frames_this_run": len(todo)}
    st.done = True
    write_state(out, st)
    return st

