"""Animation jobs: the supervisor, the lifecycle of the jobs' processes. Motion uploads become jobs
(:mod:`.jobs_upload`), jobs live on disk (:mod:`.jobs_store`: records, the state machine, owners, quotas,
expiry), the API reads them through the board (:mod:`.jobs_board`: documents, ETAs, admission of uploads) and
they run as child processes (:mod:`.jobs_child`) that report their own progress and errors.

:class:`JobRunner` lives on the server's event loop (``start`` in the lifespan start-up, ``stop`` in its
shutdown). It runs at most ``jobs_workers`` children at a time in arrival order, each
``python -m closet.service.jobs_child <job>/run.json`` in its own process group with only the environment it
needs, tied to the server's life by a parent-death signal. At start-up it takes the folder's lock (a second
server on the same folder answers 503 on every job route), indexes the jobs, queues again every job found
queued or running (the run is resumable and deterministic: a resumed job ends with the same bytes) and
deletes expired ones; a sweep repeats the expiry while it runs. At shutdown running children get SIGTERM
(SIGKILL ``jobs_kill_after_s`` later) and their jobs go back to ``queued`` on disk.

Results are checked against the sizes and digests the child recorded before they are served; a damaged
result sends its job back to the queue (recomputed to the same bytes).

Where a child computes its frames is ``jobs_executor``: ``local`` (in the child itself) or ``ray`` (the child
is the Ray driver of the cluster at ``jobs_ray_address``, one task per frame, the frames written here by the
child as they come back: :mod:`closet.animation.run`). Either way the supervisor sees the same child: the
same progress file, the same resume from the frames on disk, the same bytes. A Ray job's child also gets
the ``RAY_*`` variables (the cluster's token) and is cancelled with SIGTERM first, so that it cancels its
tasks before it exits (SIGKILL ``jobs_kill_after_s`` later).
"""

from __future__ import annotations

import asyncio
import errno
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import asdict
from pathlib import Path

from .jobs_board import JobBoard, Running
from .jobs_child import CHECKS_FILE, ERROR_FILE, RUN_FILE, child_env, kill_orphan, read_json, read_progress, signal_child
from .jobs_store import (
    FINAL_STATES,
    INCOMING,
    JOB_FILE,
    RESULT_FILES,
    RESULT_TYPES,
    STATES,
    Download,
    JobRecord,
    JobStore,
    State,
    atomic_write_json,
    new_job_id,
    result_formats,
    transition,
    valid_job_id,
)
from .jobs_upload import NPY_TYPES, NPZ_TYPES, SNIFF_TYPES, container_of, receive, storage_error, validate
from .settings import Settings

__all__ = ["JobRunner", "JobRecord", "State", "STATES", "FINAL_STATES", "NPZ_TYPES", "NPY_TYPES", "SNIFF_TYPES",
           "RESULT_TYPES", "RESULT_FILES", "result_formats", "new_job_id", "valid_job_id", "child_env"]

log = logging.getLogger("closet.service.jobs")

CHILD_MODULE = "closet.service.jobs_child"


class JobRunner(JobBoard):
    """The jobs' supervisor (see the module docstring) on top of the board's bookkeeping (documents, ETAs,
    admission: :class:`~.jobs_board.JobBoard`). ``outfits`` maps outfit names to objects with a ``bundle``
    (whose ``path`` the child loads)."""

    def __init__(self, settings: Settings, outfits: dict, metrics=None):
        self.outfits = outfits
        self.root = Path(settings.jobs_dir).expanduser().resolve()
        super().__init__(settings, JobStore(self.root))
        self._tasks: list[asyncio.Task] = []
        self._cancelling: set[str] = set()
        self._changed: asyncio.Event | None = None
        self._verified: dict[str, tuple[int, int]] = {}  # file -> (size, mtime_ns) whose digest was checked
        if metrics is not None:
            self._export_metrics(metrics)

    # ---- paths ---------------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        return self.store.job_dir(job_id)

    def out_dir(self, job_id: str) -> Path:
        return self.store.out_dir(job_id)

    # ---- lifecycle -----------------------------------------------------------------------------
    async def start(self) -> None:
        """Take the folder lock, index the jobs, queue again every job found queued or running (oldest
        first), delete expired ones; then start the workers and the expiry sweep."""
        self._queue = asyncio.Queue()
        self._changed = asyncio.Event()
        self.closing = False
        try:
            await asyncio.to_thread(self.store.take_lock)
        except OSError as exc:
            self.store.unavailable = f"the jobs folder cannot be created ({exc.strerror or 'error'})"
            log.error("jobs: %s: %s", self.store.unavailable, self.root)
        if self.store.unavailable is None:
            found = await asyncio.to_thread(self._scan)
            for job in found:
                self.store.add(job)
                if job.state == State.QUEUED:
                    self._queue.put_nowait(job.id)
            if found:
                log.info("jobs: %d found in %s, %d queued again", len(found), self.root,
                         sum(j.state == State.QUEUED for j in found))
            await self.expire()
        self._tasks = [asyncio.create_task(self._worker(), name=f"closet-jobs-{i}")
                       for i in range(self.settings.jobs_workers)]
        if self.settings.jobs_expire_s > 0:
            self._tasks.append(asyncio.create_task(self._sweep(), name="closet-jobs-expiry"))

    def _scan(self) -> list[JobRecord]:
        """(worker thread) The store's jobs, with those interrupted while running (their old child killed)
        put back to queued with their progress."""
        found = self.store.scan()
        for job in found:
            if job.state == State.RUNNING:
                if job.pid:
                    kill_orphan(job.pid, job.id)
                transition(job, State.QUEUED)
            if job.state == State.QUEUED:
                job.frames_done = read_progress(self.out_dir(job.id)) or 0
                self.store.save(job)
        return found

    async def stop(self) -> None:
        """SIGTERM every running child (continuing stopped ones so that they see it), SIGKILL after
        ``jobs_kill_after_s``; their jobs go back to ``queued`` on disk and resume at the next start."""
        self.closing = True
        procs = [r.proc for r in self.running.values()]
        for p in procs:
            signal_child(p, signal.SIGTERM)
            signal_child(p, signal.SIGCONT)
        deadline = time.monotonic() + self.settings.jobs_kill_after_s
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        for p in procs:
            if p.poll() is None:
                log.warning("jobs: child %d did not stop on SIGTERM; killing it", p.pid)
                signal_child(p, signal.SIGKILL)
                await asyncio.to_thread(p.wait)
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        for job_id in list(self.running):
            job = self.store.get(job_id)
            if job is not None and job.state == State.RUNNING:
                transition(job, State.QUEUED)
                self.store.save(job)
        self.running.clear()
        self.store.release_lock()
        self._notify()

    # ---- change notification -------------------------------------------------------------------
    def _notify(self) -> None:
        if self._changed is not None:
            ev, self._changed = self._changed, asyncio.Event()
            ev.set()

    def changed(self) -> asyncio.Event:
        """An event set at the next change of any job's state or progress."""
        if self._changed is None:
            self._changed = asyncio.Event()
        return self._changed

    def _move(self, job: JobRecord, to: str, **fields) -> None:
        """A state change: :func:`transition`, the record saved, watchers woken."""
        transition(job, to, **fields)
        self.store.save(job)
        self._notify()

    # ---- submission ----------------------------------------------------------------------------
    async def submit(self, chunks: AsyncIterator[bytes], container: str, media_type: str, outfit_name: str,
                     options: dict, limit: int, caller=None) -> JobRecord:
        """Receive an upload (``chunks``, at most ``limit`` bytes) into a scratch folder, validate it, and
        queue the job, owned by ``caller``. ``container``: ``npz``, ``npy`` or ``sniff``. Raises
        :class:`ApiError` for a refused upload, leaving nothing on disk (507 when the disk is full)."""
        self.check_available(submitting=True)
        s = self.settings
        job_id = new_job_id()
        tmp = self.root / INCOMING / job_id
        owner = None if caller is None else caller.owner
        try:
            await asyncio.to_thread(tmp.mkdir, parents=True)
            raw = tmp / "upload"
            size, digest, head = await receive(chunks, raw, limit, s.jobs_upload_timeout_s, s.jobs_upload_min_rate)
            container = container_of(container, head, media_type)
            name = f"motion.{container}"
            await asyncio.to_thread(os.replace, raw, tmp / name)
            bundle = self.outfits[outfit_name].bundle
            v = await asyncio.to_thread(validate, tmp / name, container, bundle, options, s)
            job = JobRecord(id=job_id, outfit=outfit_name, options=options,
                      input={"kind": v.kind, "media_type": media_type, "file": name, "bytes": size,
                             "sha256": digest, "frames": v.info.frames, "fps": v.info.fps},
                      fps=v.fps, frames_total=v.frames_total, owner=owner,
                      owner_name=None if caller is None else caller.name)
            self._check_bytes(self.store.usage(owner)[1], job.estimated_bytes())
            self.check_available(submitting=True)
            self._check_queue()
            await asyncio.to_thread(atomic_write_json, tmp / JOB_FILE, asdict(job))
            await asyncio.to_thread(os.replace, tmp, self.job_dir(job_id))
        except OSError as exc:
            await asyncio.to_thread(shutil.rmtree, tmp, True)
            err = storage_error(exc)
            if err is None:
                raise
            raise err from None
        except BaseException:
            await asyncio.to_thread(shutil.rmtree, tmp, True)
            raise
        self.store.add(job)
        self._queue.put_nowait(job_id)
        self._notify()
        log.info("job %s queued: outfit %s, %d frames at %g fps, %d points", job_id, outfit_name, job.frames_total,
                 job.fps, options["num_points"])
        return job

    # ---- cancel / delete / expiry --------------------------------------------------------------
    async def cancel_or_delete(self, job: JobRecord) -> JobRecord | None:
        """Cancel a queued or running job (its child killed, its files removed, its record kept with state
        ``cancelled``; returns it) or delete a finished one (returns None). A Ray job's child gets SIGTERM first
        and up to ``jobs_kill_after_s`` to cancel its Ray tasks and exit."""
        if job.state in FINAL_STATES and job.id not in self._cancelling:
            await asyncio.to_thread(self.store.delete, job.id)
            self._notify()
            log.info("job %s deleted", job.id)
            return None
        r = self.running.get(job.id)
        if r is not None:
            self._cancelling.add(job.id)
            if r.executor == "ray":  # the child cancels its Ray tasks on SIGTERM
                signal_child(r.proc, signal.SIGTERM)
                signal_child(r.proc, signal.SIGCONT)
                try:
                    await asyncio.wait_for(asyncio.shield(r.done.wait()), self.settings.jobs_kill_after_s)
                except TimeoutError:
                    log.warning("job %s: child %d did not stop on SIGTERM; killing it", job.id, r.proc.pid)
            signal_child(r.proc, signal.SIGKILL)
            await r.done.wait()  # the worker marks it cancelled
        elif job.state == State.QUEUED:
            await self._mark_cancelled(job)
        return job

    async def _mark_cancelled(self, job: JobRecord) -> None:
        if job.state in (State.QUEUED, State.RUNNING):
            self._move(job, State.CANCELLED, frames_done=0)
        await asyncio.to_thread(self.store.remove_files, job.id)
        await asyncio.to_thread(self.store.measure, job)
        self._cancelling.discard(job.id)
        self._notify()
        log.info("job %s cancelled", job.id)

    async def expire(self, now: float | None = None) -> list[str]:
        """Delete the jobs that finished more than ``jobs_expire_s`` ago (0: none), files and all."""
        after = self.settings.jobs_expire_s
        if after <= 0 or self.store.unavailable:
            return []
        gone = [i for i in self.store.expired(time.time() if now is None else now, after)
                if i not in self.running and i not in self._cancelling]
        for job_id in gone:
            await asyncio.to_thread(self.store.delete, job_id)
            log.info("job %s expired", job_id)
        if gone:
            self._notify()
        return gone

    async def _sweep(self) -> None:
        every = min(60.0, max(0.05, self.settings.jobs_expire_s / 4))
        while True:
            await asyncio.sleep(every)
            try:
                await self.expire()
            except OSError as exc:  # pragma: no cover - a disk error must not stop the sweep
                log.warning("jobs: expiry failed: %s", exc)

    # ---- results -------------------------------------------------------------------------------
    async def open_result(self, job: JobRecord, fmt: str) -> Download | None:
        """The output ``fmt`` of a done job, opened (a download then completes even if the job is deleted),
        after checking it against the size and digest the run recorded. None when it is missing or damaged:
        the job is then queued again to recompute it, unless it was deleted meanwhile."""
        try:
            dl = await asyncio.to_thread(self.store.open_output, job, fmt, self._verified)
        except OSError:
            dl = None
        if dl is None and self.store.get(job.id) is job and job.state == State.DONE:
            log.warning("job %s: its %s output is missing or damaged; computing it again", job.id, fmt)
            await asyncio.to_thread(self._forget_outputs, job)
            self._move(job, State.QUEUED, frames_done=0, outputs={}, stats={}, checks={})
            self._queue.put_nowait(job.id)
        return dl

    def _forget_outputs(self, job: JobRecord) -> None:
        out = self.out_dir(job.id)
        for name in ("ply.zip", "mesh.zip", CHECKS_FILE):
            (out / name).unlink(missing_ok=True)
        self._verified = {k: v for k, v in self._verified.items() if job.id not in k}

    # ---- running -------------------------------------------------------------------------------
    def run_spec(self, job: JobRecord) -> dict:
        """What the child is told (``run.json``): absolute paths only, resolved here (the child runs in the
        job's folder)."""
        d = self.job_dir(job.id)
        s = self.settings
        ex = ({"kind": "ray", "address": s.jobs_ray_address, "workers": s.jobs_ray_workers, "cpus": s.jobs_ray_cpus}
              if s.jobs_executor == "ray" else {"kind": "local"})
        return {"job": job.id, "parent": os.getpid(), "motion": str(d / job.input["file"]), "out": str(d / "out"),
                "bundle": str(Path(self.outfits[job.outfit].bundle.path).expanduser().resolve()),
                "fps": job.options["fps"], "z_up": bool(job.options.get("z_up", True)),
                "max_frames": s.jobs_max_frames, "max_fit_residual_m": float(s.max_fit_residual_m),
                "threads": int(s.onnx_threads), "options": dict(job.options), "executor": ex}

    async def _worker(self) -> None:
        while True:
            job_id = await self._queue.get()
            job = self.store.get(job_id)
            if job is None or job.state != State.QUEUED or self.closing:
                continue
            try:
                await self._run(job)
            except asyncio.CancelledError:
                raise
            except Exception:  # pragma: no cover - a bug here must not stop the other jobs
                log.exception("job %s: runner error", job.id)
                if job.state in (State.QUEUED, State.RUNNING):
                    self._move(job, State.FAILED, error="internal error while running the job",
                               error_code="internal_error")

    def _fail(self, job: JobRecord, code: str, message: str, exit_code: int | None = None,
              field: str | None = None) -> None:
        self._move(job, State.FAILED, error=message, error_code=code, exit_code=exit_code, error_field=field)
        log.warning("job %s failed (%s): %s", job.id, code, message)

    async def _run(self, job: JobRecord) -> None:
        from ..animation.files import read_state

        if job.outfit not in self.outfits:
            self._fail(job, "outfit_unavailable", f"outfit {job.outfit!r} is not served by this server")
            return
        d = self.job_dir(job.id)
        out = d / "out"
        spec = self.run_spec(job)
        executor = spec["executor"]["kind"]
        try:
            await asyncio.to_thread(atomic_write_json, d / RUN_FILE, spec)
            (d / ERROR_FILE).unlink(missing_ok=True)
            with open(d / "stdout.log", "ab") as fo, open(d / "stderr.log", "ab") as fe:  # every run's log kept
                # started from the event loop's thread: the parent-death signal follows the thread that forks
                proc = subprocess.Popen([sys.executable, "-m", CHILD_MODULE, str(d / RUN_FILE)], stdin=subprocess.DEVNULL,
                                        stdout=fo, stderr=fe, cwd=d, env=child_env(ray=executor == "ray"),
                                        start_new_session=True)
        except OSError as exc:
            code = "insufficient_storage" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else "internal_error"
            self._fail(job, code, "could not start the job's process" + (": no space left" if code != "internal_error"
                                                                          else ""))
            return
        run = Running(proc, asyncio.Event(), executor, rate_d0=job.frames_done)
        self.running[job.id] = run
        self._move(job, State.RUNNING, pid=proc.pid, runs=job.runs + 1, executor=executor)
        log.info("job %s running (child %d, %s executor, run %d, %d of %d frames already done)", job.id, proc.pid,
                 executor, job.runs, job.frames_done, job.frames_total)
        try:
            while proc.poll() is None:
                await asyncio.sleep(self.settings.jobs_poll_s)
                n = await asyncio.to_thread(read_progress, out)
                if n is not None and n != job.frames_done:
                    run.observe(n, time.monotonic())
                    self.frames_computed += max(0, n - job.frames_done)
                    job.frames_done = n
                    self._notify()
            if job.id in self._cancelling:
                self.running.pop(job.id, None)
                await self._mark_cancelled(job)
                return
            if self.closing:
                return  # queued again on disk by stop(): resumed at the next start
            rc = proc.returncode
            st = await asyncio.to_thread(read_state, out) if rc == 0 else None
            err = await asyncio.to_thread(read_json, d / ERROR_FILE)
            checks = await asyncio.to_thread(read_json, out / CHECKS_FILE) if rc == 0 else None
            if job.id in self._cancelling:
                self.running.pop(job.id, None)
                await self._mark_cancelled(job)
                return
            if rc == 0 and st is not None and st.done and isinstance(checks, dict):
                await asyncio.to_thread(self.store.measure, job)
                self._move(job, State.DONE, frames_done=job.frames_total, outputs=dict(st.outputs),
                           stats=dict(st.stats), checks=checks)
                log.info("job %s done (%d frames)", job.id, job.frames_total)
                return
            field = None
            if isinstance(err, dict) and isinstance(err.get("message"), str):
                code, message = str(err.get("code") or "job_failed")[:64], err["message"][:400]
                field = str(err["field"])[:64] if isinstance(err.get("field"), str) else None
            else:
                code = "job_failed"
                message = (f"the job's process was killed by signal {-rc}" if rc < 0 else
                           f"the job's process exited with status {rc}" if rc else "the job's process did not finish")
            job.frames_done = read_progress(out) or 0
            await asyncio.to_thread(self.store.measure, job)
            self._fail(job, code, message, rc, field)
        finally:
            if not self.closing:
                self.running.pop(job.id, None)
            run.done.set()
