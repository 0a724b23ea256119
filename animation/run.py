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

Local workers are processes that each load the bundle once and write their frames into ``out``. The Ray
executor (:func:`ray_connect`, :func:`_run_ray`) runs one Ray task per frame on a cluster: the bundle's files
(unless the Ray is one this process started on its own machine) and the motion travel through Ray's object
store, each task returns its frame's file bytes (and mesh), and this process, the driver, writes them into
``out`` as they arrive. The cluster's nodes therefore need the
same ``closet-cloth`` installed but no shared storage, and only the driver ever writes the run's folder.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import tempfile
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from ..export.bundle import Bundle, BundleError, InputError, check_num_points, load_bundle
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


def _mesh_ply(f: dict, depth: int, place: Placement) -> bytes:
    """Frame ``f``'s Poisson mesh as a PLY file in the output world."""
    from ..service import meshing
    from ..service.codecs import encode_mesh

    v, faces, n = meshing.reconstruct(f["points"], f["normals"], depth=depth)
    n = None if n is None else place.directions(n)
    return encode_mesh("ply", place.points(v), faces, n)


def _write_mesh(out: Path, t: int, f: dict, depth: int, place: Placement) -> None:
    atomic_write(mesh_path(out, t), _mesh_ply(f, depth, place))


def mesh_path(out: Path, t: int) -> Path:
    return Path(out) / "mesh" / f"{t:06d}.ply"


# ---- workers ----------------------------------------------------------------------------------------
def _worker_main(args) -> list[str]:
    """A local worker process: load the bundle once, compute its frames."""
    bundle_path, motion, frames, out, opts, threads = args
    bundle = load_bundle(bundle_path, threads=threads)
    return compute_frames(bundle, motion, frames, Path(out), opts)


def _chunks(todo: list[int], workers: int) -> list[list[int]]:
    """Consecutive frames in chunks small enough that every worker gets several (load balance) and large
    enough that a chunk's overhead does not matter (at most 32 frames)."""
    size = max(1, min(32, len(todo) // (4 * workers)))
    return [todo[i : i + size] for i in range(0, len(todo), size)]


def _run_parallel(bundle: Bundle, motion: MotionInput, todo: list[int], out: Path, opts: AnimateOptions,
                  progress: Callable[[int], None], cancelled: Callable[[], bool] | None = None) -> None:
    if opts.executor == "ray":
        _run_ray(bundle, motion, todo, out, opts, progress, cancelled)
        return
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    cores = os.cpu_count() or 1
    threads = opts.threads or max(1, cores // max(1, opts.workers))
    chunks = _chunks(todo, opts.workers)
    with ProcessPoolExecutor(opts.workers, mp_context=mp.get_context("spawn")) as ex:
        futs = {ex.submit(_worker_main, (str(bundle.path), motion, c, str(out), opts, threads)): c for c in chunks}
        while futs:
            finished, _ = wait(list(futs), return_when=FIRST_COMPLETED)
            for f in finished:
                c = futs.pop(f)
                f.result()
                progress(len(c))


# ---- the Ray executor -------------------------------------------------------------------------------
#: frame tasks kept in flight per task slot of the cluster: one running and one waiting, so that no slot idles
#: while the driver writes a result
RAY_TASKS_PER_SLOT = 2
#: seconds the TCP probe of a cluster address waits before the cluster is called unreachable
RAY_PROBE_TIMEOUT_S = 5.0
#: where a Ray worker keeps the bundles it was sent, one folder per manifest digest (node-local)
RAY_BUNDLE_CACHE = "closet-ray-bundles"
_ray_bundles: dict[tuple, Bundle] = {}  # per Ray worker process: the bundles it has loaded


def _ray_module():
    try:
        import ray
    except ImportError as exc:
        raise AnimationError(f"the ray executor needs the ray extra ({install_hint('ray')}): {exc}", field="executor",
                             code="missing_extra") from None
    return ray


def _unreachable(address: str, why: str) -> AnimationError:
    return AnimationError(f"cannot reach the Ray cluster at {address!r}: {why}", field="address",
                          code="executor_unavailable")


def probe_address(address: str, timeout: float = RAY_PROBE_TIMEOUT_S) -> None:
    """Open (and close) a TCP connection to a ``host:port`` or ``ray://host:port`` cluster address, so that a
    cluster that is down or unreachable fails at once with :class:`AnimationError` ``executor_unavailable``
    (``ray.init`` itself retries for minutes and then ends the process). ``auto`` is not probed."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit() or not host:
        raise AnimationError(f"Ray address {address!r} is not host:port, ray://host:port or auto", field="address",
                             code="executor_unavailable")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise _unreachable(address, exc.strerror or str(exc) or type(exc).__name__) from None


def ray_connect(address: str | None) -> bool:
    """Make this process the driver of a Ray cluster: the one at ``address`` (``host:port`` of its head, as
    ``ray start --address`` takes it, ``ray://host:port`` for Ray Client, or ``auto``: the cluster this machine
    is a node of), or with None a Ray started here on this machine's cores. Returns whether it connected now
    (False: already connected). Raises :class:`AnimationError` ``missing_extra`` without ray and
    ``executor_unavailable`` (field ``address``) when the cluster cannot be reached or refuses the driver."""
    ray = _ray_module()
    if ray.is_initialized():
        return False
    if address:
        probe_address(address)
    try:
        ray.init(address=address or None, num_cpus=None if address else (os.cpu_count() or 1), include_dashboard=False,
                 log_to_driver=False, logging_level=logging.WARNING)
    except Exception as exc:  # ConnectionError, AuthenticationError, version mismatches...: all "cannot use it"
        raise _unreachable(address or "a local Ray", " ".join(str(exc).split())[:200] or type(exc).__name__) from None
    return True


def ray_bundle_files(bundle: Bundle) -> tuple[str, dict[str, bytes]]:
    """A bundle as it travels to Ray workers: the sha256 of its manifest (its identity) and its files
    (``manifest.json`` and those it lists), which the worker verifies against the manifest when it loads them."""
    root = Path(bundle.path)
    names = ["manifest.json", *sorted(bundle.manifest["files"])]
    files = {n: (root / n).read_bytes() for n in names}
    return hashlib.sha256(files["manifest.json"]).hexdigest(), files


def _ray_worker_bundle(digest: str, files_ref: list, threads: int, runtime: str, precision: str,
                       local: str | None = None) -> Bundle:
    """(Ray worker) The bundle ``digest``, loaded once per worker process: from ``local`` (its folder, when
    the driver started this Ray on its own machine), else from the node's cache folder, which is filled from
    ``files_ref`` (an object ref, in a list so that Ray passes the ref and not its 20 MB) the first time the
    node sees the bundle."""
    key = (digest, threads, runtime, precision, local)
    if key in _ray_bundles:
        return _ray_bundles[key]
    import ray

    root = Path(tempfile.gettempdir()) / RAY_BUNDLE_CACHE
    folder = Path(local) if local else root / digest
    if not (folder / "manifest.json").is_file():
        files = ray.get(files_ref[0])
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{digest[:12]}.", dir=root))
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        try:
            os.replace(tmp, folder)  # one step: a folder with a manifest is complete
        except OSError:  # another worker of this node was first
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    b = load_bundle(folder, threads=threads, runtime=runtime, precision=precision)
    _ray_bundles[key] = b
    return b


def _ray_frame(bundle_key: tuple, files_ref: list, motion: MotionInput, t: int, opts: AnimateOptions,
               place: Placement | None) -> tuple[int, bytes, bytes | None]:
    """(Ray task) Frame ``t``: its frame file's bytes and, with ``opts.mesh``, its mesh's, computed exactly as
    :func:`compute_frames` computes them (the same function on the same inputs, so the same bytes)."""
    digest, threads, runtime, precision, local = bundle_key
    bundle = _ray_worker_bundle(digest, files_ref, threads, runtime, precision, local)
    f = clothe_frame(bundle, motion, t, opts.num_points, opts.max_abs_coordinate, opts.max_fit_residual_m)
    mesh = _mesh_ply(f, opts.mesh_depth, place) if opts.mesh else None
    return t, encode_npz(f), mesh


def _ray_error(exc: BaseException, t: int) -> BaseException:
    """What a failed frame task raises here: the frame's own :class:`AnimationError` (its code and field kept,
    as the local executor raises it), else ``executor_failed`` naming the frame, with the worker's traceback
    printed to stderr for the operator (a node's paths and messages stay out of the job's error)."""
    import sys
    import traceback

    cause = getattr(exc, "cause", None)
    if isinstance(cause, AnimationError):
        return cause
    traceback.print_exception(exc, file=sys.stderr)
    what = type(cause if isinstance(cause, BaseException) else exc).__name__
    return AnimationError(f"frame {t} failed on the Ray cluster ({what}; the job's log has the details)",
                          field="address", code="executor_failed")


def _run_ray(bundle: Bundle, motion: MotionInput, todo: list[int], out: Path, opts: AnimateOptions,
             progress: Callable[[int], None], cancelled: Callable[[], bool] | None = None) -> None:
    """Run the frames ``todo`` as Ray tasks (``opts.threads`` CPUs each, default 1) and write each result
    into ``out`` as it arrives (the frame's mesh first, then the frame file, as :func:`compute_frames` does).
    ``opts.workers`` tasks run at once (0: as many as the cluster's CPUs hold); a failed frame stops the run
    with its own error, and every task still pending is cancelled when the run ends early (an error,
    ``cancelled()``, or an exception such as the one a SIGTERM handler raises)."""
    ray = _ray_module()
    started = ray_connect(opts.address)
    pending: dict = {}
    try:
        cpus = opts.threads or 1
        have = float(ray.cluster_resources().get("CPU", 0.0))
        if have < cpus:
            raise AnimationError(f"the Ray cluster has {have:g} CPUs; each frame task needs {cpus}", field="address",
                                 code="executor_unavailable")
        slots = opts.workers if opts.workers > 0 else max(1, int(have // cpus))
        digest, files = ray_bundle_files(bundle)
        # a Ray started here runs on this machine: its workers read the bundle's own folder
        local = str(Path(bundle.path).resolve()) if started and not opts.address else None
        files_ref = None if local else ray.put(files)
        del files
        motion_ref = ray.put(motion)
        place = placement(bundle, motion, opts) if opts.mesh else None
        task = ray.remote(_ray_frame).options(num_cpus=cpus, max_retries=3)
        key = (digest, cpus, bundle.runtime, bundle.precision, local)
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < RAY_TASKS_PER_SLOT * slots:
                t = queue.pop(0)
                pending[task.remote(key, [files_ref], motion_ref, t, opts, place)] = t
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)  # returns to Python: signals are seen
            if cancelled is not None and cancelled():
                break
            for ref in ready:
                t = pending.pop(ref)
                try:
                    t, frame, mesh = ray.get(ref)
                except Exception as exc:  # ray.exceptions.RayTaskError (the frame's own), or the cluster's
                    raise _ray_error(exc, t) from None
                if mesh is not None:
                    atomic_write(mesh_path(out, t), mesh)
                atomic_write(frame_path(out, t), frame)
                progress(1)
    finally:
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # already finished, or the cluster is gone
                pass
        if started:
            ray.shutdown()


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
    try:
        check_num_points(opts.num_points, bundle.max_points, bundle.name)
    except InputError as exc:
        raise AnimationError(str(exc), field=exc.field, code="invalid_option") from None
    if opts.workers < (0 if opts.executor == "ray" else 1):  # ray: 0 is as many as the cluster holds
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
        _run_parallel(bundle, motion, todo, out, opts, step, cancelled)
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

