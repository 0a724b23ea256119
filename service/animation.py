"""Clothing a moving person: a motion sequence in, a clothed sequence out (onnxruntime + numpy; no torch
unless a DeepMimic clip is named).

Inputs (:func:`load_motion`):

* AMASS-style SMPL-X ``.npz``: ``poses (T,165)`` or ``(T,156)`` + ``trans`` (+ ``betas``,
  ``mocap_framerate``), or named SMPL-X fields; a Z-up file (``z_up``, AMASS's world) is read into the
  body's Y-up world and its outputs are turned back (the caller's world, :class:`Placement`);
* posed-vertex sequences ``(T,V,3)`` in the bundle's body topology: a ``.npy``, or an ``.npz`` with a
  ``vertices`` array (and optionally ``fps``);
* a DeepMimic clip by name (``walk``, ``walker/turn_left0``, ...; needs the ``synth`` extra).

Everything is resampled to the requested frame rate (rotations slerped, translations and vertices
lerped; :mod:`closet.model.body.sequence`).

A run (:func:`animate`) writes one file per frame into ``<out>/frames/`` (atomically: a temporary file,
then a rename), so a run that is killed continues where it stopped and never loses or duplicates a frame.
Each frame is computed on its own (batch 1, fixed point set), so the result does not depend on how frames
were spread over workers or interrupted: the same input and options give the same bytes. ``state.json``
records the run's fingerprint (input digest, options, bundle), and a different run into the same folder
is refused. The frame files hold the body's Y-up world; when every frame is there the sequence outputs
are assembled from them in the output world (:class:`Placement`: the caller's up axis, ``--up`` to choose,
and with ``floor`` the first frame's lowest body vertex on the ground plane). Frame ``t`` is at ``t / fps``
seconds, scene frame ``t`` and USD time code ``t`` in every output (docs/animation.md):

* ``sequence.npz``: ``points``/``normals (T,M,3)``, ``fps``, ``times (T,)``, ``up``, ``offset``; point
  ``i`` is the same surface sample in every frame (the bundle's fixed query points);
* ``sequence.pc2``: a PC2 point cache, and ``sequence_base.ply``, frame 0 with the same point order (the
  mesh a point cache drives);
* ``sequence.glb``: an animated glTF 2.0 point cloud: one node whose mesh has a morph target per frame,
  stepped through by one sparse weights animation (size linear in frames), in glTF's Y-up axes;
* ``sequence.usd``: one time-sampled ``UsdGeomPoints`` (points, normals, widths, ids), with the stage's
  up axis, metres per unit and time codes per second (needs ``usd-core``, the ``usd`` extra);
* ``ply/`` per-frame PLY point clouds, and with ``mesh`` per-frame Poisson meshes in ``mesh/``;
* ``sequence.json``: what each output holds, its axes, units and frame timing;
* with ``labels``, per-point labels (0 body, 1 garment; :meth:`Bundle.point_labels`) in the npz, GLB, USD and
  per-frame PLY outputs, and their meaning in ``sequence.json``.

Local workers are processes that each load the bundle once; the Ray executor runs the same worker as a
Ray actor per worker, which writes its frames to the output folder and returns their paths.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import time
import zipfile
import zlib
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..export.bundle import Bundle, BundleError, load_bundle
from ..model.body.pose import SMPLXPose, check_pose_fields
from ..model.body.sequence import lerp_frames, load_amass, resample_times
from ..model.extras import install_hint
from ..model.ops.axes import UP_AXES, UP_INDEX, axes_description, check_up, convert_up
from ..model.ops.labels import GARMENT_THRESHOLD_M, LABEL_NAMES
from .codecs import encode_npz, encode_ply_points, glb_container

FORMATS = ("npz", "pc2", "glb", "usd", "ply")
STATE_FILE = "state.json"
MANIFEST_FILE = "sequence.json"
#: the files each sequence output writes (folders end in '/')
OUTPUT_FILES = {"npz": ("sequence.npz",), "pc2": ("sequence.pc2", "sequence_base.ply"), "glb": ("sequence.glb",),
                "usd": ("sequence.usd",), "ply": ("ply/",)}


class AnimationError(ValueError):
    """A motion or a run that cannot be done; the message says what and where (file, field, frame), and
    ``field`` names the option or input at fault and ``code`` the kind of error (the jobs API's error
    ``field`` and ``code``)."""

    def __init__(self, message: str, field: str = "body", code: str = "invalid_motion"):
        super().__init__(message)
        self.field, self.code = field, code


# =====================================================================================================
# inputs
# =====================================================================================================
@dataclass
class MotionInput:
    """A motion to clothe: ``pose`` (``T`` frames of SMPL-X parameters) or ``vertices (T,V,3)`` float32,
    sampled at ``fps``, in the body's Y-up world; ``up`` is the up axis of the world the caller's file was
    in (``"z"`` for an AMASS file read with ``z_up``), which the outputs return to by default."""

    name: str
    fps: float
    pose: SMPLXPose | None = None
    vertices: np.ndarray | None = None
    up: str = "y"

    @property
    def kind(self) -> str:
        return "pose" if self.pose is not None else "vertices"

    @property
    def num_frames(self) -> int:
        return self.pose.batch_size if self.pose is not None else int(self.vertices.shape[0])

    def frame(self, t: int) -> SMPLXPose | np.ndarray:
        return self.pose[t] if self.pose is not None else self.vertices[t : t + 1]


#: the frame rates a motion file may have and an output may ask for (frames per second)
MIN_FPS, MAX_FPS = 1.0, 1000.0
#: keys a pose file's frame rate is read from, in the loader's order (``load_amass``)
RATE_KEYS = ("mocap_frame_rate", "mocap_framerate", "fps")


def check_rate(value, field: str = "fps", what: str = "fps") -> float:
    """``value`` as a frame rate: a finite number in [:data:`MIN_FPS`, :data:`MAX_FPS`], else
    :class:`AnimationError` (``field``)."""
    v = float(value)
    if not (np.isfinite(v) and MIN_FPS <= v <= MAX_FPS):
        raise AnimationError(f"{what} must be a number of frames per second in [{MIN_FPS:g}, {MAX_FPS:g}], got {v:.6g}",
                             field=field)
    return v


#: how far a motion may travel from the origin (float32 keeps 0.1 mm resolution up to about 1 km)
MAX_TRAVEL_M = 1000.0


def _body_range_error(v: np.ndarray, max_extent: float, first: int = 0) -> str | None:
    """Why bodies ``(T,V,3)`` are implausible, or None: each must lie within ``max_extent`` m of its own
    centroid (catches unit errors: millimetres give bodies 1,000x too large) and within ``MAX_TRAVEL_M`` of
    the origin (a walk may travel, but float32 loses resolution far away)."""
    c = v.mean(1, keepdims=True)
    ext = np.abs(v - c).reshape(len(v), -1).max(1)
    far = np.abs(v).reshape(len(v), -1).max(1)
    for t in range(len(v)):
        if ext[t] > max_extent:
            return (f"frame {first + t}: the body spans {ext[t]:.3g} m from its centre; bodies must lie within "
                    f"{max_extent:g} m of it (units are metres)")
        if far[t] > MAX_TRAVEL_M:
            return f"frame {first + t}: the body reaches {far[t]:.3g} m from the origin (at most {MAX_TRAVEL_M:g} m)"
    return None


def _vertex_motion(name: str, v, fps_file: float | None, fps: float | None, bundle: Bundle, max_abs: float) -> MotionInput:
    v = np.asarray(v)
    V = bundle.body.num_vertices
    if v.dtype.kind not in "fiu" or v.ndim != 3 or v.shape[1:] != (V, 3):
        raise AnimationError(f"{name}: a vertex sequence must be numbers of shape (T,{V},3) for body "
                             f"{bundle.body.name!r}, got {v.dtype.str} {list(v.shape)}")
    if v.shape[0] < 1:
        raise AnimationError(f"{name}: no frames")
    with np.errstate(over="ignore", invalid="ignore"):
        v32 = v.astype(np.float32)
    bad = np.flatnonzero(~np.isfinite(v32).reshape(len(v32), -1).all(1))
    if len(bad):
        raise AnimationError(f"{name}: frame {int(bad[0])} has NaN or infinite coordinates (after float32 conversion)")
    err = _body_range_error(v32, max_abs)
    if err:
        raise AnimationError(f"{name}: {err}")
    src = fps_file or fps
    if src is None:
        raise AnimationError(f"{name}: a vertex sequence has no frame rate; pass fps (or store 'fps' in the .npz)",
                             field="fps")
    if not (float(src) > 0 and np.isfinite(float(src))):
        raise AnimationError(f"{name}: the frame rate must be a positive number, got {src}", field="fps")
    out_fps = float(src)
    if fps is not None and abs(fps - src) > 1e-6 * src:
        i0, i1, w = resample_times(len(v32), src, fps)
        v32, out_fps = lerp_frames(v32, i0, i1, w).astype(np.float32), float(fps)
    return MotionInput(name, out_fps, vertices=np.ascontiguousarray(v32))


def load_motion(source: str | Path, bundle: Bundle, fps: float | None = 30.0, *, z_up: bool = True,
                max_frames: int | None = None, max_abs_coordinate: float = 10.0) -> MotionInput:
    """Read a motion for ``bundle``'s body (see the module docstring for the accepted inputs).

    Args:
        source: a file path or a DeepMimic clip name.
        fps: output frame rate (None: the file's own).
        z_up: AMASS-style pose files live in a Z-up world (AMASS): read them into the body's Y-up world
            (``MotionInput.up`` records ``"z"``, so the outputs are turned back by default).
        max_frames: refuse longer motions (after resampling).
    Raises:
        AnimationError (a ValueError) naming the file and the problem; FileNotFoundError for a missing file.
    """
    if fps is not None:
        check_rate(fps, "fps")
    path = Path(source)
    name = path.name
    if path.suffix == ".npy" and path.is_file():
        try:
            v = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise AnimationError(f"{name}: not a readable .npy ({exc})", code="unreadable_motion") from None
        m = _vertex_motion(name, v, None, fps, bundle, max_abs_coordinate)
    elif path.suffix == ".npz" and path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                keys = set(z.files)
                vkey = next((k for k in ("vertices", "verts", "body_vertices") if k in keys), None)
                v = z[vkey] if vkey else None
                rate_key = next((k for k in (("fps",) if vkey else RATE_KEYS) if k in keys), None)
                fps_file = float(np.asarray(z[rate_key], np.float64).reshape(-1)[0]) if rate_key else None
        except (ValueError, OSError, EOFError, TypeError, IndexError, AttributeError, zipfile.BadZipFile,
                zlib.error) as exc:
            raise AnimationError(f"{name}: not a readable .npz ({exc})", code="unreadable_motion") from None
        if fps_file is not None:  # the rate the loader will use: one finite number in range, never overflowing
            check_rate(fps_file, "fps", f"{name}: the file's frame rate ({rate_key})")
        if v is not None:
            m = _vertex_motion(name, v, fps_file, fps, bundle, max_abs_coordinate)
        else:
            try:
                # the Z-up turn is exact about the body's rest pelvis (AMASS's convention for trans)
                rest_root = bundle.manifest.get("canonical", {}).get("rest_root")
                mo = load_amass(path, fps=fps, z_up=z_up, with_betas=bundle.body.num_betas > 0, pelvis=rest_root)
            except ValueError as exc:  # MotionError says what is at fault; other ValueErrors are the body's
                raise AnimationError(str(exc), field=getattr(exc, "field", "body"),
                                     code=getattr(exc, "code", "invalid_motion")) from None
            except (zipfile.BadZipFile, zlib.error, EOFError, OverflowError) as exc:  # a corrupt member
                raise AnimationError(f"{name}: not a readable .npz ({exc})", code="unreadable_motion") from None
            m = MotionInput(path.stem, mo.fps, pose=mo.pose, up="z" if z_up else "y")
    elif path.suffix in (".npy", ".npz"):
        raise FileNotFoundError(f"motion file not found: {path}")
    else:
        try:
            from ..model.data.motions import DEEPMIMIC_CLIPS, load_deepmimic
        except ImportError as exc:  # pragma: no cover - the synth extra is missing
            raise AnimationError(f"{source!r} is not a .npz/.npy file; DeepMimic clips by name need the synth extra "
                                 f"({exc})") from None
        if str(source) not in DEEPMIMIC_CLIPS:
            raise AnimationError(f"{source!r}: not a .npz/.npy motion file and not a DeepMimic clip "
                                 f"({', '.join(DEEPMIMIC_CLIPS)})")
        mo = load_deepmimic(str(source), fps=fps or 30.0)
        m = MotionInput(str(source).replace("/", "-"), mo.fps, pose=mo.pose)
    if m.pose is not None:
        if m.pose.body_pose.shape[1] != bundle.body.body_joints:
            raise AnimationError(f"{name}: body_pose has {m.pose.body_pose.shape[1]} joints, body {bundle.body.name!r} "
                                 f"takes {bundle.body.body_joints}")
        try:
            check_pose_fields(m.pose, bundle.body.pose_inputs, bundle.body.name, bundle.body.num_betas)
        except ValueError as exc:
            raise AnimationError(f"{name}: {exc}") from None
    if max_frames is not None and m.num_frames > max_frames:
        raise AnimationError(f"{name}: {m.num_frames} frames at {m.fps:g} fps; at most {max_frames} are allowed",
                             code="too_many_frames")
    return m


def motion_digest(m: MotionInput) -> str:
    """sha256 of the resampled motion's arrays (what the frames are computed from)."""
    h = hashlib.sha256()
    arrays = m.pose.as_dict() if m.pose is not None else {"vertices": m.vertices}
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + str(a.shape).encode() + a.dtype.str.encode() + a.tobytes())
    h.update(repr(float(m.fps)).encode())
    return h.hexdigest()


# =====================================================================================================
# one frame
# =====================================================================================================
def clothe_frame(bundle: Bundle, motion: MotionInput, t: int, num_points: int, max_abs: float = 10.0,
                 max_fit_residual: float = 3e-3) -> dict[str, np.ndarray]:
    """Frame ``t``: ``points``/``normals (M,3)`` and ``body_vertices (V,3)`` float32, and for vertex inputs
    the joint-transform fit residual ``fit_rms (1,)`` (metres). Raises :class:`AnimationError` for a frame
    whose body or output is not finite, out of range, or (vertex inputs) not a posing of the bundle's body."""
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
    return {"points": pts[0], "normals": nrm[0], "body_vertices": np.asarray(v[0], np.float32), **extra}


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsync and a rename: readers see all or nothing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def frame_path(out: Path, t: int) -> Path:
    return Path(out) / "frames" / f"{t:06d}.npz"


def _read_frame(out: Path, t: int) -> dict[str, np.ndarray]:
    with np.load(frame_path(out, t), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


# =====================================================================================================
# runs
# =====================================================================================================
@dataclass
class AnimateOptions:
    """What a run computes (all of it enters the fingerprint except the executor settings)."""

    num_points: int = 10_000
    formats: tuple[str, ...] = ("npz",)
    mesh: bool = False
    mesh_depth: int = 8
    max_abs_coordinate: float = 10.0
    max_fit_residual_m: float = 3e-3
    workers: int = 1
    executor: str = "local"  #: "local" | "ray"
    address: str | None = None  #: Ray cluster address (None: start a local Ray)
    threads: int = 0  #: onnxruntime threads per worker (0: the cores shared evenly between the workers)
    up: str | None = None  #: the outputs' up axis, "y" or "z" (None: the input's own, ``MotionInput.up``)
    floor: bool = False  #: move the outputs so the first frame's lowest body vertex is on the ground plane
    labels: bool = False  #: per-point labels (0 body, 1 garment; ``Bundle.point_labels``) in the outputs

    def fingerprint_fields(self) -> dict:
        d = asdict(self)
        for k in ("workers", "executor", "address", "threads"):
            d.pop(k)
        if not d["labels"]:  # a run without labels keeps the fingerprint it had before labels existed
            d.pop("labels")
        d["formats"] = sorted(d["formats"])
        return d


@dataclass
class RunState:
    fingerprint: str
    frames: int
    fps: float
    name: str
    kind: str
    num_points: int
    formats: list[str]
    mesh: bool
    done: bool = False
    outputs: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    placement: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Placement:
    """Where the outputs put the run's frames (computed in the body's Y-up world): turned into a world
    whose up axis is ``up`` (``ops.axes.convert_up``, exact), then moved by ``offset`` (metres, output axes;
    nonzero only along ``up``, with ``floor``)."""

    up: str = "y"
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    floor: bool = False

    def points(self, p: np.ndarray) -> np.ndarray:
        q = convert_up(np.asarray(p, np.float32), "y", self.up)
        return q + np.asarray(self.offset, np.float32) if any(self.offset) else q

    def directions(self, n: np.ndarray) -> np.ndarray:
        return convert_up(np.asarray(n, np.float32), "y", self.up)

    def describe(self) -> dict:
        return {"up": self.up, "axes": axes_description(self.up), "units": "metres", "meters_per_unit": 1.0,
                "floor": self.floor, "offset_m": [float(x) for x in self.offset]}


def first_body(bundle: Bundle, motion: MotionInput) -> np.ndarray:
    """The first frame's posed body vertices ``(V,3)`` float32 (body world)."""
    if motion.pose is not None:
        return np.asarray(bundle.pose_to_body(motion.frame(0))[0][0], np.float32)
    return np.asarray(motion.vertices[0], np.float32)


def placement(bundle: Bundle, motion: MotionInput, opts: AnimateOptions) -> Placement:
    """The run's :class:`Placement`: ``opts.up`` (default the input's own up axis) and, with ``opts.floor``,
    the offset along it that puts the lowest vertex of the first frame's body at height 0."""
    try:
        up = check_up(opts.up or motion.up)
    except ValueError as exc:
        raise AnimationError(str(exc), field="up", code="invalid_option") from None
    off = [0.0, 0.0, 0.0]
    if opts.floor:
        v0 = convert_up(first_body(bundle, motion), "y", up)
        off[UP_INDEX[up]] = 0.0 - float(v0[:, UP_INDEX[up]].min())  # 0.0 - x: no -0.0 when already on the floor
    return Placement(up, tuple(np.float32(off).tolist()), bool(opts.floor))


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


def read_state(out: str | Path) -> RunState | None:
    p = Path(out) / STATE_FILE
    if not p.is_file():
        return None
    return RunState(**json.loads(p.read_text()))


def _write_state(out: Path, st: RunState) -> None:
    atomic_write(out / STATE_FILE, json.dumps(asdict(st), indent=1, sort_keys=True).encode())


def frames_done(out: str | Path, total: int) -> list[int]:
    d = Path(out) / "frames"
    if not d.is_dir():
        return []
    have = {int(p.stem) for p in d.glob("[0-9]*.npz") if p.stem.isdigit()}
    return sorted(t for t in have if t < total)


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
            _write_mesh(out, t, _read_frame(out, t), opts.mesh_depth, place)
        paths.append(str(p))
        if on_frame is not None:
            on_frame(t)
    return paths


def _write_mesh(out: Path, t: int, f: dict, depth: int, place: Placement) -> None:
    from . import meshing
    from .codecs import encode_mesh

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
        from . import meshing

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
        _write_state(out, st)
    for stale in (out / "frames").glob(".*.tmp") if (out / "frames").is_dir() else ():  # left by a killed run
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
    frames = load_frames(out, T)  # every frame file read once for the outputs and the statistics
    place = placement(bundle, motion, opts)
    st.placement = place.describe()
    st.outputs = assemble(out, motion, opts, frames, place, labels)
    st.stats = {**sequence_stats(out, T, motion.fps, frames), "compute_seconds_this_run": round(seconds, 3),
                "frames_this_run": len(todo)}
    st.done = True
    _write_state(out, st)
    return st


# =====================================================================================================
# sequence outputs
# =====================================================================================================
def load_frames(out: Path, T: int, keys: tuple[str, ...] = ("points", "normals", "body_vertices")) -> dict[str, np.ndarray]:
    """The run's frame files read once: ``{key: (T, ...)}`` float32 arrays."""
    frames = [_read_frame(out, t) for t in range(T)]
    return {k: np.stack([f[k] for f in frames]) for k in keys}


def encode_pc2(points: np.ndarray, fps: float, start_frame: float = 0.0) -> bytes:
    """PC2 point cache: ``POINTCACHE2\\0``, version 1, point count, start frame, sample rate (frames per
    sample), sample count, then ``(T,M,3)`` little-endian float32."""
    p = np.ascontiguousarray(points, "<f4")
    T, M = p.shape[:2]
    return struct.pack("<12siiffi", b"POINTCACHE2\0", 1, M, float(start_frame), 1.0, T) + p.tobytes()


def decode_pc2(blob: bytes) -> np.ndarray:
    """The ``(T,M,3)`` float32 points of a PC2 file (the inverse of :func:`encode_pc2`)."""
    sig, ver, M, _start, _rate, T = struct.unpack_from("<12siiffi", blob)
    if sig != b"POINTCACHE2\0" or ver != 1:
        raise ValueError("not a PC2 file")
    return np.frombuffer(blob, "<f4", count=T * M * 3, offset=32).reshape(T, M, 3)


def encode_animated_glb(points: np.ndarray, normals: np.ndarray, fps: float, extras: dict | None = None,
                        name: str = "clothed", labels: np.ndarray | None = None) -> bytes:
    """An animated glTF 2.0 point cloud, one object whose size is linear in frames.

    ``points``/``normals (T,M,3)`` in glTF's axes (+Y up, metres). One node holds one ``POINTS`` mesh: frame
    0 as its attributes and frame ``t`` as morph target ``t-1`` (``POSITION`` and ``NORMAL`` differences from
    frame 0, named in ``mesh.extras.targetNames``). One animation steps through them: key ``t`` at ``t / fps``
    seconds (``STEP``) sets weight 1 on target ``t-1`` and 0 on the others. The ``T x (T-1)`` weights are a
    sparse accessor (zeros plus ``T-1`` ones), so nothing in the file grows faster than the frames. The frame
    rate, frame count and axes are in ``scenes[0].extras`` (``closet_fps``, ``closet_frames``, ...), which
    Blender's importer keeps as scene properties. ``labels (M,)`` (0 body, 1 garment) become the base
    geometry's custom attribute ``_LABEL``: unsigned bytes, one per point, each in its own 4 bytes (glTF
    aligns every vertex attribute element to 4 bytes), not morphed."""
    p = np.ascontiguousarray(points, "<f4")
    n = np.ascontiguousarray(normals, "<f4")
    T = len(p)
    blob = bytearray()
    views: list[dict] = []
    accessors: list[dict] = []

    def view(data: np.ndarray, target: int | None = None) -> int:
        blob.extend(b"\x00" * (-len(blob) % 4))
        v = {"buffer": 0, "byteOffset": len(blob), "byteLength": int(data.nbytes)}
        if target is not None:
            v["target"] = target
        views.append(v)
        blob.extend(np.ascontiguousarray(data).tobytes())
        return len(views) - 1

    def vec3(data: np.ndarray, bounds: bool) -> int:
        acc = {"bufferView": view(data, 34962), "componentType": 5126, "count": int(len(data)), "type": "VEC3"}
        if bounds:
            acc["min"], acc["max"] = data.min(0).tolist(), data.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    prim = {"attributes": {"POSITION": vec3(p[0], True), "NORMAL": vec3(n[0], False)}, "mode": 0}
    if labels is not None:
        lab = np.zeros((len(p[0]), 4), np.uint8)
        lab[:, 0] = np.asarray(labels, np.uint8)
        v = view(lab, 34962)
        views[v]["byteStride"] = 4
        accessors.append({"bufferView": v, "componentType": 5121, "count": int(len(lab)), "type": "SCALAR"})
        prim["attributes"]["_LABEL"] = len(accessors) - 1
    mesh: dict = {"name": name, "primitives": [prim]}
    gltf: dict = {"asset": {"version": "2.0", "generator": "closet"}, "scene": 0,
                  "scenes": [{"nodes": [0], "extras": {"closet_fps": float(fps), "closet_frames": T, **(extras or {})}}],
                  "nodes": [{"name": name, "mesh": 0}], "meshes": [mesh]}
    if T > 1:
        prim["targets"] = [{"POSITION": vec3(p[t] - p[0], True), "NORMAL": vec3(n[t] - n[0], False)} for t in range(1, T)]
        mesh["weights"] = [0.0] * (T - 1)
        mesh["extras"] = {"targetNames": [f"frame{t:06d}" for t in range(1, T)]}
        times = (np.arange(T, dtype=np.float64) / fps).astype("<f4")
        accessors.append({"bufferView": view(times), "componentType": 5126, "count": T, "type": "SCALAR",
                          "min": [float(times[0])], "max": [float(times[-1])]})
        keys = np.arange(1, T, dtype=np.int64)
        idx = (keys * (T - 1) + keys - 1).astype("<u4")  # key t: target t-1
        accessors.append({"componentType": 5126, "count": T * (T - 1), "type": "SCALAR",
                          "sparse": {"count": T - 1, "indices": {"bufferView": view(idx), "componentType": 5125},
                                     "values": {"bufferView": view(np.ones(T - 1, "<f4"))}}})
        gltf["animations"] = [{"name": name, "samplers": [{"input": len(accessors) - 2, "output": len(accessors) - 1,
                                                           "interpolation": "STEP"}],
                               "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}]
    gltf.update({"accessors": accessors, "bufferViews": views})
    return glb_container(gltf, bytes(blob))


def point_width(points: np.ndarray) -> float:
    """A point diameter (metres) that closes the gaps of a point cloud ``(M,3)``: twice the median distance
    to the nearest other point, rounded to 0.1 mm (1 cm for fewer than 2 points)."""
    if len(points) < 2:
        return 0.01
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(points, np.float64)).query(points, k=2)
    return max(1e-4, round(2.0 * float(np.median(d[:, 1])), 4))


def write_usd(path: Path, points: np.ndarray, normals: np.ndarray, fps: float, up: str, width: float,
              labels: np.ndarray | None = None, name: str = "clothed") -> None:
    """``(T,M,3)`` points and normals (output world, metres) as a USD stage: one ``UsdGeomPoints`` at
    ``/<name>`` with ``points`` and ``normals`` sampled at time codes ``0 .. T-1``, constant ``widths``
    (``width`` each) and ``ids`` (point ``i`` is the same surface sample in every frame), optionally
    ``primvars:label`` (``labels``: an int per point, vertex interpolation, not time-sampled); the stage's
    ``upAxis``, ``metersPerUnit`` (1), ``timeCodesPerSecond`` and ``framesPerSecond`` (``fps``), and its start
    and end time codes. Written to a temporary file and renamed (readers see all or nothing). ``.usd``, binary
    crate."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    T, M = points.shape[:2]
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    stage = Usd.Stage.CreateNew(str(tmp))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "z" else UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(float(fps))
    stage.SetFramesPerSecond(float(fps))
    stage.SetStartTimeCode(0.0)
    stage.SetEndTimeCode(float(T - 1))
    geom = UsdGeom.Points.Define(stage, Sdf.Path(f"/{name}"))
    stage.SetDefaultPrim(geom.GetPrim())
    pa, na = geom.CreatePointsAttr(), geom.CreateNormalsAttr()
    geom.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    ext = geom.CreateExtentAttr()
    for t in range(T):
        pa.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points[t], np.float32)), float(t))
        na.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals[t], np.float32)), float(t))
        lo, hi = points[t].min(0) - width / 2, points[t].max(0) + width / 2
        ext.Set(Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))]), float(t))
    geom.CreateWidthsAttr(Vt.FloatArray.FromNumpy(np.full(M, width, np.float32)))
    geom.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    geom.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.arange(M, dtype=np.int64)))
    if labels is not None:
        pv = UsdGeom.PrimvarsAPI(geom).CreatePrimvar("label", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.vertex)
        pv.Set(Vt.IntArray.FromNumpy(np.asarray(labels, np.int32)))
    stage.GetRootLayer().Save()
    del stage
    os.replace(tmp, path)


def assemble(out: Path, motion: MotionInput, opts: AnimateOptions, frames: dict | None = None,
             place: Placement | None = None, labels: np.ndarray | None = None) -> dict[str, str]:
    """Write the sequence outputs of a finished run from its frame files (or ``frames`` from
    :func:`load_frames`) in the output world ``place`` (default: the input's own axes, no floor), and
    ``sequence.json`` describing them; returns ``{format: relative path}``. ``labels (M,)`` uint8 (0 body,
    1 garment; ``Bundle.point_labels``) go into every point output: ``labels`` in the npz, ``_LABEL`` in the
    GLB, ``primvars:label`` in the USD, a ``label`` property in the per-frame PLY files."""
    T = motion.num_frames
    frames = frames if frames is not None else load_frames(out, T, ("points", "normals"))
    place = place or Placement(check_up(opts.up or motion.up))
    pts, nrm = place.points(frames["points"]), place.directions(frames["normals"])
    fps = float(motion.fps)
    outputs: dict[str, str] = {}
    world = place.describe()
    timing = {"fps": fps, "frames": T, "first_frame": 0,
              "frame_time": "frame t is at t / fps seconds, scene frame t, USD time code t"}
    manifest: dict = {"name": motion.name, "points": int(pts.shape[1]), **world, **timing,
                      "input": {"kind": motion.kind, "up": motion.up}, "outputs": {}}
    if labels is not None:
        labels = np.asarray(labels, np.uint8)
        if labels.shape != (pts.shape[1],):
            raise AnimationError(f"labels must be ({pts.shape[1]},), got {labels.shape}", field="labels",
                                 code="invalid_option")
        manifest["labels"] = {"values": {str(k): v for k, v in LABEL_NAMES.items()},
                              "counts": {v: int((labels == k).sum()) for k, v in LABEL_NAMES.items()},
                              "threshold_m": GARMENT_THRESHOLD_M,
                              "rule": "garment where the point's rest-space template point lies farther than "
                                      "threshold_m from the rest body's surface, else body"}
    times = (np.arange(T) / fps).astype(np.float32)
    if "npz" in opts.formats:
        arrays = {"points": pts, "normals": nrm, "fps": np.float32(fps), "times": times, "up": np.array(place.up),
                  "offset": np.asarray(place.offset, np.float32)}
        if labels is not None:
            arrays["labels"] = labels
        atomic_write(out / "sequence.npz", encode_npz(arrays))
        outputs["npz"] = "sequence.npz"
        manifest["outputs"]["npz"] = {"file": "sequence.npz", "axes": world["axes"],
                                      "arrays": "points, normals (T,M,3); fps; times (T,) s; up; offset (3,) m"
                                                + ("; labels (M,) uint8" if labels is not None else "")}
    if "pc2" in opts.formats:
        atomic_write(out / "sequence.pc2", encode_pc2(pts, fps, start_frame=0.0))
        atomic_write(out / "sequence_base.ply", encode_ply_points(pts[0], nrm[0]))
        outputs["pc2"] = "sequence.pc2"
        manifest["outputs"]["pc2"] = {"file": "sequence.pc2", "base": "sequence_base.ply", "axes": world["axes"],
                                      "start_frame": 0, "sample_rate": 1,
                                      "note": "sample t is frame t; the base PLY is frame 0 in the same point order"}
    if "glb" in opts.formats:
        glb_extras = {"closet_up": "y", "closet_source_up": place.up, "closet_units": "metres"}
        atomic_write(out / "sequence.glb", encode_animated_glb(convert_up(pts, place.up, "y"),
                                                               convert_up(nrm, place.up, "y"), fps, glb_extras,
                                                               labels=labels))
        outputs["glb"] = "sequence.glb"
        manifest["outputs"]["glb"] = {"file": "sequence.glb", "axes": axes_description("y") + " (glTF's axes; a "
                                      "Z-up importer such as Blender's turns them into the output world)",
                                      "fps": fps, "layout": "one node, one morph target per frame, stepped weights"}
        if labels is not None:
            manifest["outputs"]["glb"]["labels"] = "_LABEL: unsigned byte per point (byte stride 4), base geometry"
    if "usd" in opts.formats:
        width = point_width(pts[0])
        write_usd(out / "sequence.usd", pts, nrm, fps, place.up, width, labels=labels)
        outputs["usd"] = "sequence.usd"
        manifest["outputs"]["usd"] = {"file": "sequence.usd", "prim": "/clothed", "axes": world["axes"],
                                      "time_codes_per_second": fps, "start_time_code": 0, "end_time_code": T - 1,
                                      "width_m": width}
        if labels is not None:
            manifest["outputs"]["usd"]["labels"] = "primvars:label: int[], vertex interpolation, not time-sampled"
    if "ply" in opts.formats:
        for t in range(T):
            atomic_write(out / "ply" / f"{t:06d}.ply", encode_ply_points(pts[t], nrm[t], labels))
        outputs["ply"] = "ply/"
        manifest["outputs"]["ply"] = {"file": "ply/", "axes": world["axes"]}
        if labels is not None:
            manifest["outputs"]["ply"]["labels"] = "vertex property label (uchar)"
    if opts.mesh:
        outputs["mesh"] = "mesh/"
        manifest["outputs"]["mesh"] = {"file": "mesh/", "axes": world["axes"]}
    atomic_write(out / MANIFEST_FILE, json.dumps(manifest, indent=1, sort_keys=True).encode())
    return outputs


def sequence_stats(out: Path, T: int, fps: float, frames: dict | None = None) -> dict:
    """Temporal jitter: mean per-point acceleration magnitude (m/s^2, central second differences at the
    run's frame rate) of the clothed points and of the body's own vertices, and their ratio."""
    if T < 3:
        return {}
    frames = frames if frames is not None else load_frames(out, T, ("points", "body_vertices"))
    pts = frames["points"].astype(np.float64)
    body = frames["body_vertices"].astype(np.float64)

    def acc(x):
        return np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1) * fps**2

    a_c, a_b = acc(pts), acc(body)
    return {"accel_clothed_mean": float(a_c.mean()), "accel_clothed_p95": float(np.percentile(a_c, 95)),
            "accel_body_mean": float(a_b.mean()), "accel_body_p95": float(np.percentile(a_b, 95)),
            "accel_ratio": float(a_c.mean() / max(a_b.mean(), 1e-12))}


# =====================================================================================================
# preview
# =====================================================================================================
def render_preview(out: str | Path, path: str | Path, size: tuple[int, int] = (360, 480), view: str = "front",
                   max_points: int = 20_000) -> Path:
    """Render the finished run in ``out`` to ``.mp4`` (imageio-ffmpeg's bundled ffmpeg) or ``.gif``
    (Pillow). The camera follows the body (each frame centred on its points) at one zoom for the whole
    sequence, so a walk that travels metres stays in the picture at a constant scale."""
    from ..model.viz.render import frame_bounds, render_points

    out, path = Path(out), Path(path)
    st = read_state(out)
    if st is None or len(frames_done(out, st.frames)) < st.frames:
        raise AnimationError(f"{out}: the run is not finished; nothing to preview")
    if path.suffix.lower() not in (".mp4", ".gif"):
        raise AnimationError(f"preview must be .mp4 or .gif, got {path.name}")
    T = st.frames
    f = load_frames(out, T, ("points", "normals"))
    pts, nrm = f["points"], f["normals"]
    step = max(1, pts.shape[1] // max_points)
    per = [frame_bounds(pts[t, ::step], view=view) for t in range(T)]
    half = max(h for _, h in per)
    frames = [render_points(pts[t, ::step], "garment", nrm[t, ::step], view=view, size=size, bounds=(per[t][0], half))
              for t in range(T)]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        ims = [Image.fromarray(f) for f in frames]
        ims[0].save(tmp, save_all=True, append_images=ims[1:], duration=int(round(1000 / st.fps)), loop=0)
    else:
        try:
            import imageio.v2 as imageio
        except ImportError as exc:
            raise AnimationError(f".mp4 previews need the animate extra ({install_hint('animate')}): {exc}") from None
        w = imageio.get_writer(str(tmp), fps=st.fps, codec="libx264", quality=7, macro_block_size=8,
                               ffmpeg_log_level="error")
        try:
            for f in frames:
                w.append_data(f)
        finally:
            w.close()
    os.replace(tmp, path)
    return path
