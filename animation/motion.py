"""Motion inputs: a motion file or clip read into a :class:`MotionInput` for one bundle's body.

* AMASS-style SMPL-X ``.npz``: ``poses (T,165)`` or ``(T,156)`` + ``trans`` (+ ``betas``,
  ``mocap_framerate``), or named SMPL-X fields; a Z-up file (``z_up``, AMASS's world) is read into the
  body's Y-up world and its outputs are turned back (the caller's world, :class:`~closet.animation.placement.Placement`);
* posed-vertex sequences ``(T,V,3)`` in the bundle's body topology: a ``.npy``, or an ``.npz`` with a
  ``vertices`` array (and optionally ``fps``);
* a DeepMimic clip by name (``walk``, ``walker/turn_left0``, ...; needs the ``synth`` extra).

Everything is resampled to the requested frame rate (rotations slerped, translations and vertices
lerped; :mod:`closet.model.body.sequence`). Errors are :class:`AnimationError` with a code and a field.
"""

from __future__ import annotations

import hashlib
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..export.bundle import Bundle, InputError
from ..model.body.pose import PoseError, SMPLXPose
from ..model.body.sequence import lerp_frames, load_amass, resample_times


class AnimationError(ValueError):
    """A motion or a run that cannot be done; the message says what and where (file, field, frame), and
    ``field`` names the option or input at fault and ``code`` the kind of error (the jobs API's error
    ``field`` and ``code``)."""

    def __init__(self, message: str, field: str = "body", code: str = "invalid_motion"):
        super().__init__(message)
        self.field, self.code = field, code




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
    if v.dtype.kind not in "fiu":
        raise AnimationError(f"{name}: a vertex sequence must be numbers, got {v.dtype.str}")
    try:
        bundle.body.check_vertex_shape(v.shape, name, lead="T")
    except InputError as exc:
        raise AnimationError(str(exc)) from None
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
        try:
            bundle.body.check_pose(m.pose)
        except PoseError as exc:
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

