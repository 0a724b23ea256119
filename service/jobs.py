"""Animation jobs: motion uploads clothed by child processes, with their state on disk.

A job is a folder ``<jobs_dir>/<id>/`` (``id``: 32 random hex digits, uuid4):

* ``job.json``: the job document (state, times, outfit, options, frames, error), written atomically on every
  state change; the server's in-memory index is rebuilt from these files at start-up;
* ``motion.npz`` or ``motion.npy``: the upload, validated before the job exists;
* ``out/``: the ``closet animate`` run (one file per frame, then the sequence outputs and its ``state.json``);
* ``stderr.log`` / ``stdout.log``: the child's output (the tail of stderr is a failed job's error).

An upload is written into ``<jobs_dir>/.incoming/<id>/`` and validated there (in a worker thread:
:func:`inspect_upload` reads only the headers of the arrays, then
:func:`closet.service.animation.load_motion` reads the motion as the child will); only a valid job is moved
into place (one directory rename), so a refused upload leaves nothing behind and a crash during an upload
leaves only ``.incoming/``, which start-up clears.

Each job runs as ``python -m closet.cli.animate`` in its own process group, at most ``jobs_workers`` at a
time in arrival order: torch and the model's memory stay out of the server, and cancelling is a kill.
Progress is the number of frame files the run has written (polled every ``jobs_poll_s``). States:
``queued -> running -> done | failed``, and ``cancelled`` from either of the first two. At start-up every
job found ``queued`` or ``running`` is queued again; the animate run is resumable and deterministic, so a
resumed job continues from its last written frame and ends with the same bytes as an uninterrupted one.
At shutdown running children get SIGTERM (SIGKILL ``jobs_kill_after_s`` later) and stay ``running`` on
disk. An exclusive ``flock`` on ``<jobs_dir>/.lock`` keeps a second server process off the same folder.
"""

from __future__ import annotations

import asyncio
import fcntl
import hashlib
import io
import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
import zipfile
from collections.abc import AsyncIterator
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from starlette.requests import ClientDisconnect

from .errors import ApiError
from .settings import Settings

log = logging.getLogger("closet.service.jobs")

JOB_ID = re.compile(r"^[0-9a-f]{32}$")
STATES = ("queued", "running", "done", "failed", "cancelled")
FINAL_STATES = ("done", "failed", "cancelled")
JOB_FILE = "job.json"
INCOMING = ".incoming"
TRASH = ".trash"
LOCK_FILE = ".lock"
#: upload media types: the canonical one first
NPZ_TYPES = ("application/x-npz", "application/npz", "application/zip")
NPY_TYPES = ("application/x-npy", "application/npy")
SNIFF_TYPES = ("application/octet-stream",)
#: result media types per output (``ply`` and ``mesh`` are folders, downloaded as a zip)
RESULT_TYPES = {"npz": "application/x-npz", "pc2": "application/octet-stream", "pc2_base": "application/x-ply",
                "glb": "model/gltf-binary", "usd": "application/octet-stream", "ply": "application/zip",
                "mesh": "application/zip", "manifest": "application/json"}
RESULT_FILES = {"npz": "sequence.npz", "pc2": "sequence.pc2", "pc2_base": "sequence_base.ply", "glb": "sequence.glb",
                "usd": "sequence.usd", "ply": "ply", "mesh": "mesh", "manifest": "sequence.json"}


def result_formats(options: dict) -> list[str]:
    """The results a done job offers: its formats in the requested order (``pc2`` with its base mesh
    ``pc2_base``), ``mesh`` when asked for, and always ``manifest`` (``sequence.json``: axes, units, timing)."""
    out: list[str] = []
    for f in options.get("formats", []):
        out += [f, "pc2_base"] if f == "pc2" else [f]
    return out + (["mesh"] if options.get("mesh") else []) + ["manifest"]
#: the most characters of a failed child's stderr kept as the job's error
ERROR_TAIL_CHARS = 2000
#: keys of an upload's arrays that carry the frames: vertex sequences first, then pose files
VERTEX_KEYS = ("vertices", "verts", "body_vertices")
POSE_KEYS = ("poses", "trans", "transl", "global_orient", "body_pose")
RATE_KEYS = {"vertices": ("fps",), "pose": ("mocap_frame_rate", "mocap_framerate", "fps")}
_WRITE_CHUNK = 1 << 20


def new_job_id() -> str:
    return uuid.uuid4().hex


def valid_job_id(job_id: str) -> bool:
    """A job id is exactly 32 lower-case hex digits: never a path component other than a job folder."""
    return isinstance(job_id, str) and JOB_ID.fullmatch(job_id) is not None


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _atomic_write_json(path: Path, obj: dict) -> None:
    from .animation import atomic_write

    atomic_write(path, json.dumps(obj, indent=1, sort_keys=True).encode())


# =====================================================================================================
# the job record
# =====================================================================================================
@dataclass
class Job:
    """One job as stored in ``job.json``. ``options``: ``fps`` (None: the file's own rate), ``num_points``,
    ``formats`` (in the requested order), ``mesh``, ``z_up``, ``up`` (None: the input's own), ``floor``, ``labels``; ``input``: ``kind`` (pose | vertices),
    ``media_type``, ``file``, ``bytes``, ``sha256``, ``frames`` (as uploaded) and ``fps`` (the file's rate, or
    None)."""

    id: str
    outfit: str
    options: dict
    input: dict
    fps: float
    frames_total: int
    state: str = "queued"
    created: str = field(default_factory=_now)
    started: str | None = None
    finished: str | None = None
    runs: int = 0
    frames_done: int = 0
    error: str | None = None
    exit_code: int | None = None
    outputs: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    pid: int | None = None

    @classmethod
    def from_json(cls, obj: dict) -> Job:
        known = {k: obj[k] for k in cls.__dataclass_fields__ if k in obj}
        job = cls(**known)
        if not valid_job_id(job.id) or job.state not in STATES:
            raise ValueError(f"not a job document (id {job.id!r}, state {job.state!r})")
        return job


@dataclass
class _Running:
    """A job's live child: the process, when it started and the progress seen since (for the ETA)."""

    proc: subprocess.Popen
    done: asyncio.Event
    started: float
    rate_t0: float | None = None
    rate_d0: int = 0
    rate: float | None = None  # frames per second since the first new frame of this run


# =====================================================================================================
# uploads
# =====================================================================================================
@dataclass
class UploadInfo:
    """What an upload's headers say: ``kind`` (``npz`` | ``npy``), the frame count of its sequence arrays,
    the motion kind they suggest (``vertices`` | ``pose``) and the frame rate stored in the file (or None)."""

    container: str
    frames: int | None
    kind: str | None
    fps: float | None


def _bad(status: int, message: str, field: str = "body", code: str | None = None) -> ApiError:
    return ApiError(status, message, field=field, code=code)


def _npy_header(fp, where: str) -> tuple[tuple[int, ...], np.dtype]:
    """``(shape, dtype)`` from a ``.npy`` header at ``fp`` (the data is not read); 400 for a bad header, 422
    for arrays of Python objects (pickles are never loaded)."""
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, _fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
    except (ValueError, OSError, EOFError, SyntaxError, TypeError) as exc:
        raise _bad(400, f"{where}: not a readable .npy array ({str(exc)[:200]})", field=where,
                   code="unreadable_motion") from None
    if dtype.hasobject:
        raise _bad(422, f"{where}: holds Python objects (dtype {dtype.str}); pickled data is never loaded: store "
                        "numbers only (np.savez without object arrays)", field=where, code="pickle_refused")
    return tuple(int(s) for s in shape), dtype


def inspect_upload(path: Path, container: str, max_bytes: int) -> UploadInfo:
    """Check an uploaded motion's container without loading its data: a ``.npy`` header, or every array
    header of a ``.npz`` (no object arrays; the members' uncompressed sizes together within ``max_bytes``),
    and read the frame count and stored frame rate. Raises :class:`ApiError` (400 unreadable, 413 too large
    uncompressed, 422 pickles)."""
    if container == "npy":
        with open(path, "rb") as fh:
            shape, dtype = _npy_header(fh, "body")
            data_at = fh.tell()
        need = data_at + math.prod(shape) * dtype.itemsize  # Python ints: no int64 wrap-around
        if path.stat().st_size < need:
            raise _bad(400, f"body: the .npy file is truncated ({path.stat().st_size} bytes, its header "
                            f"announces {need})", code="unreadable_motion")
        return UploadInfo("npy", shape[0] if shape else None, "vertices", None)
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise _bad(400, f"body: not a readable .npz (zip) archive ({str(exc)[:200]})", code="unreadable_motion") from None
    with zf:
        infos = zf.infolist()
        total = sum(i.file_size for i in infos)
        if total > max_bytes:
            raise _bad(413, f"body: the .npz unpacks to {total} bytes; uploads are limited to {max_bytes} bytes "
                            "uncompressed", code="body_too_large")
        shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        small: dict[str, np.ndarray] = {}
        for info in infos:
            if not info.filename.endswith(".npy"):
                continue
            key = info.filename[:-4]
            try:
                with zf.open(info) as fh:
                    shapes[key] = _npy_header(fh, f"body.{key[:60]}")
                    shp, dt = shapes[key]
                    need = fh.tell() + math.prod(shp) * dt.itemsize  # numpy allocates this before reading
                    if need != info.file_size:
                        raise _bad(400, f"body.{key[:60]}: the member's header announces {need} bytes, the member "
                                        f"holds {info.file_size}", field=f"body.{key[:60]}", code="unreadable_motion")
                    if key in ("fps", "mocap_frame_rate", "mocap_framerate") and info.file_size <= 4096:
                        fh.seek(0)
                        small[key] = np.lib.format.read_array(fh, allow_pickle=False)
            except ApiError:
                raise
            except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError, RuntimeError) as exc:
                raise _bad(400, f"body.{key[:60]}: unreadable member of the .npz ({str(exc)[:200]})",
                           field=f"body.{key[:60]}", code="unreadable_motion") from None
        if not shapes:
            raise _bad(422, "body: the .npz holds no arrays; send an AMASS-style pose file (poses, trans, "
                            "mocap_frame_rate) or a vertex sequence under 'vertices'", code="invalid_motion")
    vkey = next((k for k in VERTEX_KEYS if k in shapes), None)
    pkey = next((k for k in POSE_KEYS if k in shapes), None)
    kind = "vertices" if vkey else ("pose" if pkey else None)
    key = vkey or pkey
    frames = shapes[key][0][0] if key and shapes[key][0] else None
    fps = None
    for k in RATE_KEYS.get(kind or "", ()):
        if k in small and small[k].size and small[k].dtype.kind in "fiu":
            fps = float(np.asarray(small[k], np.float64).reshape(-1)[0])
            break
    return UploadInfo("npz", frames, kind, fps)


def expected_frames(frames: int, file_fps: float | None, fps: float | None) -> int:
    """Frames after resampling ``frames`` at ``file_fps`` to ``fps`` (unchanged without both rates)."""
    from ..model.body.sequence import resampled_count

    if fps is None or file_fps is None or not (file_fps > 0 and math.isfinite(file_fps)) or frames < 1:
        return frames
    return resampled_count(frames, file_fps, fps)


def _motion_error(exc: Exception, file_name: str) -> ApiError:
    """An :class:`~closet.service.animation.AnimationError` from ``load_motion`` as the API's 4xx, with the
    error's own ``field`` and ``code`` (400 for an unreadable upload, else 422) and its message without the
    server's file name."""
    msg = str(exc)
    for prefix in (f"{file_name}: ", f"{Path(file_name).stem}: "):
        if msg.startswith(prefix):
            msg = msg[len(prefix):]
    msg = msg.replace(file_name, "the upload")
    field, code = getattr(exc, "field", "body"), getattr(exc, "code", "invalid_motion")
    return ApiError(400 if code == "unreadable_motion" else 422, f"{field}: {msg}", field=field, code=code)


# =====================================================================================================
# the runner
# =====================================================================================================
class JobRunner:
    """The job store (one folder per job under ``jobs_dir``) and its runner (child processes, FIFO, at most
    ``jobs_workers`` at once). Lives on the server's event loop: :meth:`start` in the lifespan start-up,
    :meth:`stop` in its shutdown. ``outfits`` maps outfit names to objects with a ``bundle``
    (:class:`closet.export.bundle.Bundle`, whose ``path`` the child loads)."""

    def __init__(self, settings: Settings, outfits: dict):
        self.settings = settings
        self.outfits = outfits
        self.root = Path(settings.jobs_dir).expanduser().resolve()
        self.jobs: dict[str, Job] = {}
        self.running: dict[str, _Running] = {}
        self.unavailable: str | None = None
        self._queue: asyncio.Queue[str] | None = None
        self._workers: list[asyncio.Task] = []
        self._uploading = 0
        self._cancelling: set[str] = set()
        self._lock_fh = None
        self._changed: asyncio.Event | None = None
        self.closing = False

    # ---- paths ---------------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        if not valid_job_id(job_id):  # every path below the root goes through here
            raise ValueError("invalid job id")
        return self.root / job_id

    def out_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "out"

    # ---- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        """Take the folder lock, rebuild the index from ``job.json`` files and queue every job found queued
        or running (oldest first); then start the workers."""
        self._queue = asyncio.Queue()
        self._changed = asyncio.Event()
        self.closing = False
        if self.root.is_dir():
            self._take_lock()
            if self.unavailable is None:
                found = await asyncio.to_thread(self._scan)
                for job in found:
                    self.jobs[job.id] = job
                    if job.state == "queued":
                        self._queue.put_nowait(job.id)
                if found:
                    log.info("jobs: %d found in %s, %d queued again", len(found), self.root,
                             sum(j.state == "queued" for j in found))
        self._workers = [asyncio.create_task(self._worker(), name=f"closet-jobs-{i}")
                         for i in range(self.settings.jobs_workers)]

    def _take_lock(self) -> None:
        if self._lock_fh is not None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        fh = open(self.root / LOCK_FILE, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            self.unavailable = (f"the jobs folder {self.root} is in use by another server process; give each "
                                "server its own jobs_dir")
            log.error("jobs: %s", self.unavailable)
            return
        self._lock_fh = fh

    def _scan(self) -> list[Job]:
        """Every job under the root (oldest first), with queued/running ones reset to queued and their
        progress counted; leftovers of interrupted uploads, deletions and cancellations removed."""
        from .animation import frames_done

        for leftover in (self.root / INCOMING, self.root / TRASH):
            shutil.rmtree(leftover, ignore_errors=True)
        found = []
        for d in self.root.iterdir():
            if not (d.is_dir() and valid_job_id(d.name)):
                continue
            try:
                job = Job.from_json(json.loads((d / JOB_FILE).read_text()))
                if job.id != d.name:
                    raise ValueError(f"job.json names job {job.id}")
            except (OSError, ValueError, TypeError) as exc:
                log.warning("jobs: skipping %s (%s)", d, exc)
                continue
            if job.state in ("queued", "running"):
                if job.state == "running" and job.pid:
                    _kill_orphan(job.pid, job.id)
                job.state, job.pid = "queued", None
                job.frames_done = len(frames_done(d / "out", job.frames_total))
                _atomic_write_json(d / JOB_FILE, asdict(job))
            elif job.state == "cancelled":
                self._remove_files(job.id)
            found.append(job)
        found.sort(key=lambda j: (j.created, j.id))
        return found

    async def stop(self) -> None:
        """SIGTERM every running child (continuing stopped ones so that they see it), SIGKILL after
        ``jobs_kill_after_s``; their jobs stay ``running`` on disk and resume at the next start."""
        self.closing = True
        procs = [r.proc for r in self.running.values()]
        for p in procs:
            _signal(p, signal.SIGTERM)
            _signal(p, signal.SIGCONT)
        deadline = time.monotonic() + self.settings.jobs_kill_after_s
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        for p in procs:
            if p.poll() is None:
                log.warning("jobs: child %d did not stop on SIGTERM; killing it", p.pid)
                _signal(p, signal.SIGKILL)
                await asyncio.to_thread(p.wait)
        for t in self._workers:
            t.cancel()
        await asyncio.gather(*self._workers, return_exceptions=True)
        self._workers = []
        for job_id in list(self.running):
            job = self.jobs.get(job_id)
            if job is not None:
                self._save(job)  # still "running": resumed at the next start
        self.running.clear()
        if self._lock_fh is not None:
            self._lock_fh.close()
            self._lock_fh = None
        self._notify()

    # ---- change notification (event streams) ---------------------------------------------------
    def _notify(self) -> None:
        if self._changed is not None:
            ev, self._changed = self._changed, asyncio.Event()
            ev.set()

    def changed(self) -> asyncio.Event:
        """An event set at the next change of any job's state or progress."""
        if self._changed is None:
            self._changed = asyncio.Event()
        return self._changed

    # ---- queries -------------------------------------------------------------------------------
    def get(self, job_id: str) -> Job | None:
        return self.jobs.get(job_id) if valid_job_id(job_id) else None

    def queued_count(self) -> int:
        return sum(j.state == "queued" for j in self.jobs.values())

    def eta_s(self, job: Job) -> float | None:
        """Seconds until a running job's frames are all written, from the frame rate observed since the
        first new frame of this run (None until then, and for jobs not running); 0 once they are."""
        r = self.running.get(job.id)
        if job.state != "running" or r is None:
            return None
        left = job.frames_total - job.frames_done
        if left <= 0:
            return 0.0
        return round(left / r.rate, 2) if r.rate else None

    def document(self, job: Job) -> dict:
        """The job as the API shows it (see ``routes_jobs.JobDocument``)."""
        r = self.running.get(job.id)
        url = f"/v1/jobs/{job.id}"
        doc = {"id": job.id, "url": url, "events": f"{url}/events", "state": job.state, "outfit": job.outfit,
               "options": dict(job.options), "input": {k: v for k, v in job.input.items() if k != "file"},
               "fps": job.fps, "frames_total": job.frames_total, "frames_done": job.frames_done,
               "eta_s": self.eta_s(job), "frames_per_s": round(r.rate, 3) if r and r.rate else None,
               "created": job.created, "started": job.started, "finished": job.finished, "runs": job.runs,
               "error": job.error, "exit_code": job.exit_code, "result": None, "results": {}, "stats": None}
        if job.state == "done":
            doc["results"] = {f: f"{url}/result?format={f}" for f in result_formats(job.options)}
            doc["result"] = f"{url}/result"
            doc["stats"] = job.stats
        return doc

    def retry_after(self) -> int:
        """Seconds a client refused for a full queue should wait: the soonest running job's ETA, 1-3600."""
        etas = [e for j in self.jobs.values() if (e := self.eta_s(j)) is not None]
        return int(min(3600, max(1, math.ceil(min(etas))))) if etas else 30

    def _check_available(self) -> None:
        if self.unavailable:
            raise ApiError(503, f"jobs are unavailable: {self.unavailable}", headers={"Retry-After": "60"})
        if self.closing or self._queue is None:
            raise ApiError(503, "shutting down: not accepting jobs", headers={"Retry-After": "1"})

    # ---- submission ----------------------------------------------------------------------------
    def reserve_slot(self) -> None:
        """Count an upload in progress against ``jobs_max_queued`` (429 with Retry-After when full); pair
        with :meth:`release_slot`."""
        self._check_available()
        limit = self.settings.jobs_max_queued
        if self.queued_count() + self._uploading >= limit:
            wait = self.retry_after()
            raise ApiError(429, f"job queue full: {self.queued_count()} jobs queued (at most {limit}); retry after "
                                f"{wait} s", headers={"Retry-After": str(wait)}, code="queue_full")
        self._uploading += 1

    def release_slot(self) -> None:
        self._uploading = max(0, self._uploading - 1)

    async def submit(self, chunks: AsyncIterator[bytes], container: str, media_type: str, outfit_name: str,
                     options: dict, limit: int) -> Job:
        """Write an upload (``chunks``, at most ``limit`` bytes) into a fresh job folder, validate it, and
        queue the job. ``container``: ``npz``, ``npy`` or ``sniff`` (decided from the first bytes). Raises
        :class:`ApiError` for a refused upload, leaving nothing on disk."""
        self._check_available()
        if self._lock_fh is None:
            await asyncio.to_thread(self._take_lock)
            self._check_available()
        job_id = new_job_id()
        tmp = self.root / INCOMING / job_id
        try:
            await asyncio.to_thread(tmp.mkdir, parents=True)
            raw = tmp / "upload"
            size, digest, head = await _receive(chunks, raw, limit)
            container = _container(container, head, media_type)
            name = f"motion.{container}"
            await asyncio.to_thread(os.replace, raw, tmp / name)
            outfit = self.outfits[outfit_name]
            motion, info = await asyncio.to_thread(self._validate, tmp / name, container, outfit.bundle, options)
            job = Job(id=job_id, outfit=outfit_name, options=options,
                      input={"kind": motion.kind, "media_type": media_type, "file": name, "bytes": size,
                             "sha256": digest, "frames": info.frames, "fps": info.fps},
                      fps=float(motion.fps), frames_total=int(motion.num_frames))
            self._check_available()
            await asyncio.to_thread(_atomic_write_json, tmp / JOB_FILE, asdict(job))
            await asyncio.to_thread(os.replace, tmp, self.job_dir(job_id))
        except BaseException:
            await asyncio.to_thread(shutil.rmtree, tmp, True)
            raise
        self.jobs[job_id] = job
        self._queue.put_nowait(job_id)
        self._notify()
        log.info("job %s queued: outfit %s, %d frames at %g fps, %d points", job_id, outfit_name, job.frames_total,
                 job.fps, options["num_points"])
        return job

    def _validate(self, path: Path, container: str, bundle, options: dict):
        """(worker thread) The upload's headers, then the motion read exactly as the child will read it."""
        from .animation import AnimationError, load_motion

        s = self.settings
        info = inspect_upload(path, container, s.body_limit("jobs"))
        fps = options["fps"]
        src = info.fps or fps  # a file without a rate is taken at the requested one (no resampling)
        if info.frames is not None and src:
            n = expected_frames(info.frames, src, fps)
            if n > s.jobs_max_frames:
                raise ApiError(422, f"body: the motion has {n} frames at {fps or src:g} fps; at most "
                                    f"{s.jobs_max_frames} are allowed (jobs_max_frames)", field="body",
                               code="too_many_frames")
        try:
            motion = load_motion(path, bundle, fps=fps, z_up=options["z_up"], max_frames=s.jobs_max_frames)
        except AnimationError as exc:
            raise _motion_error(exc, path.name) from None
        except MemoryError:  # a header the checks above let through that still announces more than fits
            raise ApiError(413, "body: the motion's arrays do not fit in this server's memory", field="body",
                           code="body_too_large") from None
        if motion.kind == "vertices":  # refuse a foreign mesh now rather than at its first frame in the child
            _A, fit = bundle.transforms_from_vertices(motion.vertices[:1])
            rms = float(fit.rms[0])
            if not rms <= s.max_fit_residual_m:
                raise ApiError(422, f"body: frame 0: the joint transforms recovered from the vertices reproduce them "
                                    f"only to {rms:.3g} m RMS (tolerance {s.max_fit_residual_m:g} m): not a posing of "
                                    f"body {bundle.body.name!r} (another shape, vertex order, or not LBS)",
                               field="body", code="fit_residual_too_large")
        return motion, info

    # ---- cancel / delete -----------------------------------------------------------------------
    async def cancel_or_delete(self, job: Job) -> Job | None:
        """Cancel a queued or running job (its child killed, its files removed, ``job.json`` kept with state
        ``cancelled``; returns it) or delete a finished one (returns None)."""
        if job.state in FINAL_STATES and job.id not in self._cancelling:
            self.jobs.pop(job.id, None)
            trash = self.root / TRASH / job.id
            await asyncio.to_thread(trash.parent.mkdir, parents=True, exist_ok=True)
            await asyncio.to_thread(os.replace, self.job_dir(job.id), trash)
            await asyncio.to_thread(shutil.rmtree, trash, True)
            self._notify()
            log.info("job %s deleted", job.id)
            return None
        r = self.running.get(job.id)
        if r is not None:
            self._cancelling.add(job.id)
            _signal(r.proc, signal.SIGKILL)
            await r.done.wait()  # the worker marks it cancelled
        elif job.state == "queued":
            await self._mark_cancelled(job)
        return job

    async def _mark_cancelled(self, job: Job) -> None:
        job.state, job.finished, job.pid, job.frames_done = "cancelled", _now(), None, 0
        self._save(job)
        await asyncio.to_thread(self._remove_files, job.id)
        self._cancelling.discard(job.id)
        self._notify()
        log.info("job %s cancelled", job.id)

    def _remove_files(self, job_id: str) -> None:
        d = self.job_dir(job_id)
        if not d.is_dir():
            return
        for p in d.iterdir():
            if p.name == JOB_FILE:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)

    # ---- results -------------------------------------------------------------------------------
    async def result_file(self, job: Job, fmt: str) -> Path:
        """The file of output ``fmt`` of a done job; folders (``ply``, ``mesh``) are zipped once (stored,
        fixed timestamps, so the same frames give the same bytes) next to them."""
        out = self.out_dir(job.id)
        target = out / RESULT_FILES[fmt]
        if fmt in ("ply", "mesh"):
            z = out / f"{RESULT_FILES[fmt]}.zip"
            if not z.is_file():
                await asyncio.to_thread(_zip_folder, target, z)
            return z
        return target

    # ---- running -------------------------------------------------------------------------------
    def _save(self, job: Job) -> None:
        d = self.job_dir(job.id)
        if d.is_dir():
            _atomic_write_json(d / JOB_FILE, asdict(job))

    def command(self, job: Job) -> list[str]:
        """The child's command line: ``closet animate`` on the job's upload into ``<job>/out``."""
        o = job.options
        d = self.job_dir(job.id)
        cmd = [sys.executable, "-m", "closet.cli.animate", str(d / job.input["file"]), "--out", str(d / "out"),
               "--bundle", str(self.outfits[job.outfit].bundle.path), "--fps", repr(float(o["fps"] or 0.0)),
               "--num-points", str(int(o["num_points"])), "--max-frames", str(self.settings.jobs_max_frames),
               "--max-fit-residual-m", repr(float(self.settings.max_fit_residual_m)),
               "--threads", str(int(self.settings.onnx_threads)), "--no-progress"]
        for f in o["formats"]:
            cmd += ["--format", f]
        if o.get("mesh"):
            cmd.append("--mesh")
        if not o.get("z_up", True):
            cmd.append("--y-up")
        if o.get("up"):
            cmd += ["--up", str(o["up"])]
        if o.get("floor"):
            cmd.append("--floor")
        if o.get("labels"):
            cmd.append("--labels")
        return cmd

    async def _worker(self) -> None:
        while True:
            job_id = await self._queue.get()
            job = self.jobs.get(job_id)
            if job is None or job.state != "queued" or self.closing:
                continue
            try:
                await self._run(job)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # pragma: no cover - a bug here must not stop the other jobs
                log.exception("job %s: runner error", job.id)
                self._fail(job, f"runner error: {exc}", None)

    def _fail(self, job: Job, message: str, code: int | None) -> None:
        job.state, job.finished, job.pid = "failed", _now(), None
        job.error, job.exit_code = message[-ERROR_TAIL_CHARS:], code
        self._save(job)
        self._notify()
        log.warning("job %s failed: %s", job.id, message.strip().splitlines()[-1] if message.strip() else code)

    async def _run(self, job: Job) -> None:
        from .animation import frames_done, read_state

        if job.outfit not in self.outfits:
            self._fail(job, f"outfit {job.outfit!r} is not served by this server (served: {sorted(self.outfits)})",
                       None)
            return
        d = self.job_dir(job.id)
        out = d / "out"
        try:
            cmd = self.command(job)
            with open(d / "stdout.log", "ab") as fo, open(d / "stderr.log", "ab") as fe:  # every run's log kept
                proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fo, stderr=fe, cwd=d,
                                        start_new_session=True)
        except OSError as exc:
            self._fail(job, f"could not start the animate process: {exc}", None)
            return
        run = _Running(proc, asyncio.Event(), time.monotonic(), rate_d0=job.frames_done)
        self.running[job.id] = run
        job.state, job.pid, job.runs = "running", proc.pid, job.runs + 1
        job.started = _now()
        self._save(job)
        self._notify()
        log.info("job %s running (child %d, run %d, %d of %d frames already done)", job.id, proc.pid, job.runs,
                 job.frames_done, job.frames_total)
        try:
            while proc.poll() is None:
                await asyncio.sleep(self.settings.jobs_poll_s)
                n = len(await asyncio.to_thread(frames_done, out, job.frames_total))
                if n != job.frames_done:
                    now = time.monotonic()
                    if run.rate_t0 is None:
                        run.rate_t0, run.rate_d0 = now, n
                    elif now > run.rate_t0 and n > run.rate_d0:
                        run.rate = (n - run.rate_d0) / (now - run.rate_t0)
                    job.frames_done = n
                    self._notify()
            if job.id in self._cancelling:
                self.running.pop(job.id, None)
                await self._mark_cancelled(job)
                return
            if self.closing:
                return  # stays "running" on disk: resumed at the next start
            # the job stays in self.running until its final state is written, so that a DELETE arriving
            # meanwhile is seen (it sets _cancelling) rather than answered with a job about to finish
            rc = proc.returncode
            st = await asyncio.to_thread(read_state, out) if rc == 0 else None
            tail = await asyncio.to_thread(_tail, d / "stderr.log", ERROR_TAIL_CHARS) if rc != 0 or st is None else ""
            if job.id in self._cancelling:
                await self._mark_cancelled(job)
                return
            if rc == 0 and st is not None and st.done:
                job.state, job.finished, job.pid = "done", _now(), None
                job.frames_done, job.outputs, job.stats = job.frames_total, dict(st.outputs), dict(st.stats)
                job.error = job.exit_code = None
                self._save(job)
                self._notify()
                log.info("job %s done (%d frames)", job.id, job.frames_total)
                return
            why = (f"the animate process was killed by signal {-rc}" if rc < 0 else
                   f"the animate process exited with status {rc}" if rc else "the animate process did not finish the run")
            job.frames_done = len(frames_done(out, job.frames_total))
            self._fail(job, f"{why}\n{tail}".strip(), rc)
        finally:
            if not self.closing:
                self.running.pop(job.id, None)
            run.done.set()


async def _receive(chunks: AsyncIterator[bytes], path: Path, limit: int) -> tuple[int, str, bytes]:
    """Stream a request body into ``path``: ``(bytes, sha256 hex, first 8 bytes)``; 413 past ``limit``
    (counted as it arrives, whatever Content-Length said), 400 for an empty body. Writes and hashing run in
    a worker thread, a megabyte at a time."""
    h = hashlib.sha256()
    total = 0
    head = b""
    buf: list[bytes] = []
    pending = 0

    def flush(fh, data: bytes) -> None:
        h.update(data)
        fh.write(data)

    fh = await asyncio.to_thread(open, path, "wb")
    try:
        async for chunk in _until_disconnect(chunks):
            if not chunk:
                continue
            total += len(chunk)
            if total > limit:
                raise ApiError(413, f"request body exceeds this route's limit of {limit} bytes", field="body")
            if len(head) < 8:
                head = (head + chunk)[:8]
            buf.append(chunk)
            pending += len(chunk)
            if pending >= _WRITE_CHUNK:
                await asyncio.to_thread(flush, fh, b"".join(buf))
                buf, pending = [], 0
        if buf:
            await asyncio.to_thread(flush, fh, b"".join(buf))
    finally:
        await asyncio.to_thread(fh.close)
    if total == 0:
        raise ApiError(400, "empty body: send the motion file (.npz or .npy) as the request body", field="body")
    return total, h.hexdigest(), head


async def _until_disconnect(chunks: AsyncIterator[bytes]) -> AsyncIterator[bytes]:
    try:
        async for chunk in chunks:
            yield chunk
    except ClientDisconnect:
        raise ApiError(400, "the client disconnected before the upload was complete", field="body") from None


def _container(declared: str, head: bytes, media_type: str) -> str:
    """``npz`` or ``npy`` from the first bytes, checked against the declared Content-Type."""
    sniffed = "npy" if head.startswith(b"\x93NUMPY") else ("npz" if head.startswith((b"PK\x03\x04", b"PK\x05\x06"))
                                                          else None)
    if sniffed is None:
        raise ApiError(400, "body: neither a .npz (zip) archive nor a .npy array (the first bytes are not a zip "
                            "or .npy signature)", field="body", code="unreadable_motion")
    if declared != "sniff" and sniffed != declared:
        raise ApiError(400, f"body: Content-Type {media_type} announces a .{declared} file but the body is a "
                            f".{sniffed}", field="content-type", code="unreadable_motion")
    return sniffed


def _zip_folder(src: Path, dst: Path) -> None:
    """Zip the files of ``src`` (sorted, stored, fixed 1980-01-01 timestamps) atomically into ``dst``."""
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex}.tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
        for p in sorted(src.iterdir()) if src.is_dir() else []:
            if p.is_file() and not p.name.startswith("."):
                info = zipfile.ZipInfo(f"{src.name}/{p.name}", date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                with zf.open(info, "w") as w, open(p, "rb") as r:
                    shutil.copyfileobj(r, w, 1 << 20)
    os.replace(tmp, dst)


def _tail(path: Path, chars: int) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, io.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 4 * chars))
            text = fh.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return text[-chars:]


def _signal(proc: subprocess.Popen, sig: int) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)  # the child leads its own process group (start_new_session)
        except (ProcessLookupError, PermissionError):
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                pass


def _kill_orphan(pid: int, job_id: str) -> None:
    """A child left running by a server that died without its shutdown (recognised by the job id on its
    command line) is killed before its job is queued again."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return
    if job_id.encode() not in cmdline or b"closet.cli.animate" not in cmdline:
        return
    log.warning("jobs: killing child %d left over from a previous server (job %s)", pid, job_id)
    try:
        os.killpg(pid, signal.SIGKILL)
    except OSError:
        return
    for _ in range(200):
        if not Path(f"/proc/{pid}").exists():
            return
        time.sleep(0.01)
