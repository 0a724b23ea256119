"""The job store: one folder per job under ``jobs_dir``, the job record and its one state machine.

A job is a folder ``<jobs_dir>/<id>/`` (``id``: 32 random hex digits, uuid4):

* ``job.json``: the job record (:class:`JobRecord`), written atomically at every change of state;
* ``motion.npz`` or ``motion.npy``: the upload, validated before the job exists;
* ``run.json``: what the child is told to do (:mod:`closet.service.jobs_child`);
* ``out/``: the run (one file per frame, the sequence outputs, ``state.json``), plus the child's own reports
  ``progress.json`` and ``error.json``;
* ``stderr.log`` / ``stdout.log``: the child's output, kept for the operator (never shown to clients).

States change only through :func:`transition`: ``queued -> running -> done | failed``, ``cancelled`` from
either of the first two, ``running -> queued`` when a run is interrupted (shutdown, restart) and ``done ->
queued`` when a result is found damaged and is recomputed. The in-memory index is rebuilt from the
``job.json`` files at start-up; a folder whose record cannot be read is indexed as a damaged, failed job (seen
by admins, deletable) instead of vanishing. Each job has an ``owner`` (derived from the API key that made
it; None on a server without keys), and the store answers what an owner holds (queued jobs, bytes on disk)
for the quotas, which jobs have expired, and pages of the index for listing.
"""

from __future__ import annotations

import base64
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import uuid
import zipfile
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

log = logging.getLogger("closet.service.jobs")

JOB_ID = re.compile(r"^[0-9a-f]{32}$")


class State:
    """A job's states (the strings stored in ``job.json`` and shown by the API)."""

    QUEUED, RUNNING, DONE, FAILED, CANCELLED = "queued", "running", "done", "failed", "cancelled"


STATES = (State.QUEUED, State.RUNNING, State.DONE, State.FAILED, State.CANCELLED)
FINAL_STATES = (State.DONE, State.FAILED, State.CANCELLED)
#: the transitions :func:`transition` allows
TRANSITIONS = {
    State.QUEUED: {State.RUNNING, State.CANCELLED, State.FAILED},
    State.RUNNING: {State.DONE, State.FAILED, State.CANCELLED, State.QUEUED},
    State.DONE: {State.QUEUED},
    State.FAILED: set(),
    State.CANCELLED: set(),
}
JOB_FILE = "job.json"
INCOMING = ".incoming"
TRASH = ".trash"
LOCK_FILE = ".lock"
#: result media types per output (``ply`` and ``mesh`` are folders, downloaded as a zip)
RESULT_TYPES = {"npz": "application/x-npz", "pc2": "application/octet-stream", "pc2_base": "application/x-ply",
                "glb": "model/gltf-binary", "usd": "application/octet-stream", "ply": "application/zip",
                "mesh": "application/zip", "manifest": "application/json"}
RESULT_FILES = {"npz": "sequence.npz", "pc2": "sequence.pc2", "pc2_base": "sequence_base.ply", "glb": "sequence.glb",
                "usd": "sequence.usd", "ply": "ply", "mesh": "mesh", "manifest": "sequence.json"}
#: output bytes a job is assumed to need per frame and point per stored copy (points and normals, float32),
#: for the disk quota before the job's folder can be measured
BYTES_PER_POINT_FRAME = 24
#: bytes a frame file holds whatever the point count (the npz container's own members and headers)
BYTES_PER_FRAME_FILE = 4096


def new_job_id() -> str:
    return uuid.uuid4().hex


def valid_job_id(job_id: str) -> bool:
    """A job id is exactly 32 lower-case hex digits: never a path component other than a job folder."""
    return isinstance(job_id, str) and JOB_ID.fullmatch(job_id) is not None


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def parse_iso(text: str | None) -> float | None:
    """Seconds since the epoch of an ISO 8601 time written by :func:`now_iso` (None if absent or unreadable)."""
    if not text:
        return None
    try:
        return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None


def atomic_write_json(path: Path, obj: dict) -> None:
    from ..animation.files import atomic_write

    atomic_write(path, json.dumps(obj, indent=1, sort_keys=True).encode())


@dataclass
class JobRecord:
    """One job as stored in ``job.json``. ``options``: ``fps`` (None: the file's own rate), ``num_points``,
    ``formats`` (in the requested order), ``mesh``, ``z_up``, ``up`` (None: the input's own), ``floor``,
    ``labels``; ``input``: ``kind`` (pose | vertices), ``media_type``, ``file``, ``bytes``, ``sha256``,
    ``frames`` (as uploaded) and ``fps`` (the file's rate, or None). ``owner``: the owning key's id (None
    without keys), ``owner_name`` its configured name; ``disk_bytes``: the folder's size when last measured;
    ``checks``: per output file, its size and sha256 as the run wrote it (verified before serving);
    ``damaged``: the record could not be read (a placeholder); ``seq``: how many transitions the job has
    made (the first part of its event ids, so that they grow across restarts); ``executor``: where its latest
    run computes its frames (``local`` or ``ray``; None before the first run); ``error_field``: with ``error``,
    the input or setting at fault (e.g. ``jobs_ray_address``), None when it is the job as a whole."""

    id: str
    outfit: str
    options: dict
    input: dict
    fps: float
    frames_total: int
    state: str = State.QUEUED
    created: str = field(default_factory=now_iso)
    started: str | None = None
    finished: str | None = None
    runs: int = 0
    frames_done: int = 0
    error: str | None = None
    error_code: str | None = None
    exit_code: int | None = None
    outputs: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    checks: dict = field(default_factory=dict)
    pid: int | None = None
    owner: str | None = None
    owner_name: str | None = None
    disk_bytes: int = 0
    damaged: bool = False
    seq: int = 0
    executor: str | None = None
    error_field: str | None = None

    @classmethod
    def from_json(cls, obj: dict) -> JobRecord:
        if not isinstance(obj, dict):
            raise ValueError("not a job document")
        known = {k: obj[k] for k in cls.__dataclass_fields__ if k in obj}
        job = cls(**known)
        if not valid_job_id(job.id) or job.state not in STATES:
            raise ValueError(f"not a job document (id {job.id!r}, state {job.state!r})")
        return job

    @classmethod
    def placeholder(cls, job_id: str, finished: str) -> JobRecord:
        """A job whose record is unreadable: failed, owned by nobody (only admins see it), deletable."""
        return cls(id=job_id, outfit="", options={"fps": None, "num_points": 1, "formats": [], "mesh": False,
                                                  "z_up": True, "up": None, "floor": False, "labels": False},
                   input={"kind": "pose", "media_type": "", "bytes": 0, "sha256": "", "frames": None, "fps": None},
                   fps=0.0, frames_total=0, state=State.FAILED, created=finished, finished=finished,
                   error="the job's record (job.json) is unreadable; delete the job", error_code="damaged_record",
                   damaged=True)

    def estimated_bytes(self) -> int:
        """Bytes the job's folder is assumed to reach: the upload, plus for an unfinished job its frame files
        (the points and normals of every frame) and each output (points x frames x
        :data:`BYTES_PER_POINT_FRAME` per copy)."""
        if self.state in FINAL_STATES:
            return int(self.disk_bytes)
        copies = 2 + len(self.options.get("formats", ())) + bool(self.options.get("mesh"))
        per_frame = int(self.options.get("num_points", 0)) * BYTES_PER_POINT_FRAME * copies + BYTES_PER_FRAME_FILE
        return int(self.input.get("bytes", 0)) + int(self.frames_total) * per_frame


def result_formats(options: dict) -> list[str]:
    """The results a done job offers: its formats in the requested order (``pc2`` with its base mesh
    ``pc2_base``), ``mesh`` when asked for, and always ``manifest`` (``sequence.json``: axes, units, timing)."""
    out: list[str] = []
    for f in options.get("formats", []):
        out += [f, "pc2_base"] if f == "pc2" else [f]
    return out + (["mesh"] if options.get("mesh") else []) + ["manifest"]


@dataclass
class Download:
    """An open result: the file (read from this handle even if the job is deleted meanwhile) and its size."""

    fh: object
    size: int
    name: str
    etag: str | None


def transition(job: JobRecord, to: str, **fields) -> JobRecord:
    """The one place a job changes state: checks the move against :data:`TRANSITIONS`, stamps ``started``
    (running) or ``finished`` (final states; cleared when queued again), clears the child's pid outside
    ``running``, and sets ``fields``. Raises ValueError for a move the state machine does not have."""
    if to not in TRANSITIONS.get(job.state, ()):
        raise ValueError(f"job {job.id}: no transition {job.state} -> {to}")
    job.state = to
    job.seq += 1
    if to == State.RUNNING:
        job.started = now_iso()
    elif to in FINAL_STATES:
        job.finished = now_iso()
    else:
        job.finished = None
    if to != State.RUNNING:
        job.pid = None
    if to in (State.QUEUED, State.RUNNING, State.DONE):
        job.error = job.error_code = job.exit_code = job.error_field = None
    for k, v in fields.items():
        if k not in JobRecord.__dataclass_fields__:
            raise ValueError(f"unknown job field {k!r}")
        setattr(job, k, v)
    return job


def encode_cursor(pos: tuple[str, str]) -> str:
    """A listing cursor: the ``(created, id)`` of a page's last job, as an opaque URL-safe token."""
    return base64.urlsafe_b64encode(f"{pos[0]}|{pos[1]}".encode()).decode().rstrip("=")


def decode_cursor(token: str) -> tuple[str, str] | None:
    """The position in a cursor from :func:`encode_cursor` (None if it is not one)."""
    try:
        created, _, job_id = base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)).decode().partition("|")
    except (ValueError, UnicodeDecodeError):
        return None
    return (created, job_id) if valid_job_id(job_id) and parse_iso(created) is not None else None


def folder_bytes(path: Path) -> int:
    """Bytes of the regular files under ``path`` (links not followed)."""
    total = 0
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            try:
                st = os.lstat(os.path.join(dirpath, name))
            except OSError:
                continue
            total += st.st_size
    return total


class JobStore:
    """The index of the jobs under ``root`` and their folders. Holds an exclusive ``flock`` on
    ``<root>/.lock`` so that one server process owns the folder; :attr:`unavailable` says why not when
    another holds it."""

    def __init__(self, root: Path):
        self.root = root
        self.jobs: dict[str, JobRecord] = {}  # in creation order (the scan sorts, new jobs are appended)
        self.unavailable: str | None = None
        self._lock_fh = None

    # ---- paths and lock ------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        if not valid_job_id(job_id):  # every path below the root goes through here
            raise ValueError("invalid job id")
        return self.root / job_id

    def out_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "out"

    def take_lock(self) -> None:
        """Create the root and take its lock (or set :attr:`unavailable`)."""
        if self._lock_fh is not None:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        fh = open(self.root / LOCK_FILE, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            self.unavailable = "the jobs folder is in use by another server process; give each server its own jobs_dir"
            log.error("jobs: %s (%s)", self.unavailable, self.root)
            return
        self.unavailable = None
        self._lock_fh = fh

    def release_lock(self) -> None:
        if self._lock_fh is not None:
            self._lock_fh.close()
            self._lock_fh = None

    # ---- records -------------------------------------------------------------------------------
    def save(self, job: JobRecord) -> None:
        if job.damaged:
            return  # never overwrite what is left of a damaged record
        d = self.job_dir(job.id)
        if d.is_dir():
            atomic_write_json(d / JOB_FILE, asdict(job))

    def add(self, job: JobRecord) -> None:
        self.jobs[job.id] = job

    def get(self, job_id: str) -> JobRecord | None:
        return self.jobs.get(job_id) if valid_job_id(job_id) else None

    def scan(self) -> list[JobRecord]:
        """(worker thread) Every job under the root, oldest first; leftovers of interrupted uploads and
        deletions removed, cancelled jobs' files removed, unreadable records indexed as damaged jobs."""
        for leftover in (self.root / INCOMING, self.root / TRASH):
            shutil.rmtree(leftover, ignore_errors=True)
        found = []
        for d in self.root.iterdir():
            if not (d.is_dir() and valid_job_id(d.name)):
                continue
            try:
                job = JobRecord.from_json(json.loads((d / JOB_FILE).read_text()))
                if job.id != d.name:
                    raise ValueError(f"job.json names job {job.id}")
            except (OSError, ValueError, TypeError, UnicodeDecodeError) as exc:
                log.warning("jobs: the record of job %s is unreadable (%s); it is listed as damaged", d.name, exc)
                mtime = datetime.fromtimestamp(d.stat().st_mtime, UTC).isoformat(timespec="milliseconds")
                found.append(JobRecord.placeholder(d.name, mtime.replace("+00:00", "Z")))
                continue
            if job.state == State.CANCELLED:
                self.remove_files(job.id)
            found.append(job)
        found.sort(key=lambda j: (j.created, j.id))
        return found

    def remove_files(self, job_id: str) -> None:
        """Every file of a job but its record."""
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

    def delete(self, job_id: str) -> None:
        """(worker thread) Remove a job's folder: renamed into ``.trash`` first (one step), then removed, so
        that a crash leaves either the whole job or nothing of it. Open files (downloads) stay readable."""
        self.jobs.pop(job_id, None)
        src = self.job_dir(job_id)
        trash = self.root / TRASH / f"{job_id}.{uuid.uuid4().hex[:8]}"
        trash.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(src, trash)
        except FileNotFoundError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    def measure(self, job: JobRecord) -> int:
        """(worker thread) Measure the job's folder into ``disk_bytes``."""
        try:
            job.disk_bytes = folder_bytes(self.job_dir(job.id))
        except OSError:
            pass
        return job.disk_bytes

    # ---- owners, quotas, expiry, listing -------------------------------------------------------
    @staticmethod
    def visible(job: JobRecord, owner: str | None, admin: bool) -> bool:
        """Whether a caller sees ``job``: admins and servers without keys (``owner`` None and not admin is
        only passed then) see every job, a key only its own."""
        return admin or owner is None or job.owner == owner

    def usage(self, owner: str | None) -> tuple[int, int]:
        """``(queued or running jobs, bytes on disk)`` of one owner (None: the jobs made without keys)."""
        active = size = 0
        for j in self.jobs.values():
            if j.owner != owner:
                continue
            active += j.state in (State.QUEUED, State.RUNNING)
            size += j.estimated_bytes()
        return active, size

    def expired(self, now: float, after_s: float) -> list[str]:
        """Finished jobs whose ``finished`` time is more than ``after_s`` seconds before ``now``."""
        out = []
        for j in self.jobs.values():
            t = parse_iso(j.finished) if j.state in FINAL_STATES else None
            if t is not None and now - t > after_s:
                out.append(j.id)
        return out

    def page(self, owner: str | None, admin: bool, state: str | None, after: tuple[str, str] | None,
             limit: int) -> tuple[list[JobRecord], tuple[str, str] | None]:
        """Up to ``limit`` jobs the caller sees, oldest first (by ``(created, id)``), after the position
        ``after`` (the cursor of the previous page, which stays valid when its job is deleted); and the
        next page's cursor (None at the end)."""
        out: list[JobRecord] = []
        for j in self.jobs.values():
            if after is not None and (j.created, j.id) <= after:
                continue
            if (state is None or j.state == state) and self.visible(j, owner, admin):
                if len(out) == limit:
                    return out, (out[-1].created, out[-1].id)
                out.append(j)
        return out, None

    def open_output(self, job: JobRecord, fmt: str, verified: dict[str, tuple[int, int]]) -> Download | None:
        """(worker thread) Output ``fmt`` of a done job, opened, once its size (and, the first time it is seen
        with this size and mtime, its sha256: ``verified``) matches what the run recorded; None if missing or
        damaged. Folders (``ply``, ``mesh``) are zipped once (stored, fixed timestamps) next to them."""
        out = self.out_dir(job.id)
        target = out / RESULT_FILES[fmt]
        if fmt in ("ply", "mesh"):
            if not target.is_dir():
                return None
            z = out / f"{RESULT_FILES[fmt]}.zip"
            if not z.is_file():
                _zip_folder(target, z)
            target = z
        try:
            fh = open(target, "rb")
        except FileNotFoundError:
            return None
        st = os.fstat(fh.fileno())
        want = job.checks.get(target.name)
        if want is not None:
            key = str(target)
            if st.st_size != want["bytes"] or (verified.get(key) != (st.st_size, st.st_mtime_ns)
                                               and _sha256(fh) != want["sha256"]):
                fh.close()
                return None
            verified[key] = (st.st_size, st.st_mtime_ns)
            fh.seek(0)
        etag = f'"{want["sha256"][:32]}"' if want else None
        return Download(fh, st.st_size, target.name, etag)


def _sha256(fh) -> str:
    h = hashlib.sha256()
    fh.seek(0)
    while block := fh.read(1 << 20):
        h.update(block)
    return h.hexdigest()


def _zip_folder(src: Path, dst: Path) -> None:
    """Zip the files of ``src`` (sorted, stored, fixed 1980-01-01 timestamps) atomically into ``dst``."""
    tmp = dst.with_name(f".{dst.name}.{uuid.uuid4().hex}.tmp")
    try:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as zf:
            for p in sorted(src.iterdir()):
                if p.is_file() and not p.name.startswith("."):
                    info = zipfile.ZipInfo(f"{src.name}/{p.name}", date_time=(1980, 1, 1, 0, 0, 0))
                    info.external_attr = 0o644 << 16
                    with zf.open(info, "w") as w, open(p, "rb") as r:
                        shutil.copyfileobj(r, w, 1 << 20)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
