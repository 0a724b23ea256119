"""Animation jobs: the board, what the API reads of the jobs and who may add one.

:class:`JobBoard` holds the bookkeeping beside the supervisor's processes (:class:`~.jobs.JobRunner` is a
board that also runs the jobs): a job's document as the API shows it, its ETA from the frame rate its child
reaches (:class:`Running`), the ``Retry-After`` a refused client gets, the admission of uploads (the queue
limit and each key's quotas, counting uploads still in progress), the job listing seen by a caller and the
jobs' gauges. Nothing here starts, signals or waits for a process.
"""

from __future__ import annotations

import asyncio
import math
import subprocess
from dataclasses import dataclass

from .errors import ApiError
from .jobs_store import FINAL_STATES, STATES, JobRecord, JobStore, State, result_formats
from .settings import Settings


@dataclass
class Running:
    """A job's live child: the process, an event set when the supervisor is done with it, its executor, and
    the frame rate seen since its first new frame (for the ETA; frames resumed from disk do not count)."""

    proc: subprocess.Popen
    done: asyncio.Event
    executor: str = "local"
    rate_t0: float | None = None
    rate_d0: int = 0
    rate: float | None = None

    def observe(self, frames_done: int, now: float) -> None:
        """A new frame count at monotonic time ``now``: the first one starts the clock, later ones set the rate."""
        if self.rate_t0 is None:
            self.rate_t0, self.rate_d0 = now, frames_done
        elif now > self.rate_t0 and frames_done > self.rate_d0:
            self.rate = (frames_done - self.rate_d0) / (now - self.rate_t0)


class JobBoard:
    """The jobs as the API reads them and the admission of new ones (see the module docstring), over ``store``.
    ``running`` and ``closing`` are kept by the supervisor; ``_queue`` is its queue, None until it starts."""

    def __init__(self, settings: Settings, store: JobStore):
        self.settings = settings
        self.store = store
        self.running: dict[str, Running] = {}
        self.closing = False
        self._queue: asyncio.Queue[str] | None = None
        self._uploads: dict[str | None, int] = {}  # owner -> uploads in progress
        self.frames_computed = 0

    @property
    def jobs(self) -> dict[str, JobRecord]:
        return self.store.jobs

    @property
    def unavailable(self) -> str | None:
        return self.store.unavailable

    # ---- access --------------------------------------------------------------------------------
    def check_available(self, submitting: bool = False) -> None:
        """503 when the folder is another server's (or unusable), and for new jobs while shutting down."""
        if self.store.unavailable:
            raise ApiError(503, f"jobs are unavailable: {self.store.unavailable}", headers={"Retry-After": "60"})
        if submitting and (self.closing or self._queue is None):
            raise ApiError(503, "shutting down: not accepting jobs", headers={"Retry-After": "1"})

    def get(self, job_id: str, caller=None) -> JobRecord | None:
        """The job if it exists and ``caller`` (an :class:`~closet.service.auth.Caller`, None without keys)
        may see it."""
        job = self.store.get(job_id)
        if job is None or caller is None:
            return job
        return job if self.store.visible(job, caller.owner, caller.admin) else None

    def page(self, caller, state: str | None, after, limit: int):
        owner, admin = (None, True) if caller is None else (caller.owner, caller.admin)
        return self.store.page(owner, admin, state, after, limit)

    def queued_count(self) -> int:
        return sum(j.state == State.QUEUED for j in self.store.jobs.values())

    # ---- documents and ETAs --------------------------------------------------------------------
    def eta_s(self, job: JobRecord) -> float | None:
        r = self.running.get(job.id)
        if job.state != State.RUNNING or r is None:
            return None
        left = job.frames_total - job.frames_done
        if left <= 0:
            return 0.0
        return round(left / r.rate, 2) if r.rate else None

    def document(self, job: JobRecord) -> dict:
        """The job as the API shows it (``routes_jobs.JobDocument``)."""
        r = self.running.get(job.id)
        url = f"/v1/jobs/{job.id}"
        doc = {"id": job.id, "url": url, "events": f"{url}/events", "state": job.state, "outfit": job.outfit,
               "owner": job.owner_name, "options": dict(job.options),
               "input": {k: v for k, v in job.input.items() if k != "file"}, "fps": job.fps,
               "frames_total": job.frames_total, "frames_done": job.frames_done, "eta_s": self.eta_s(job),
               "frames_per_s": round(r.rate, 3) if r and r.rate else None, "created": job.created,
               "started": job.started, "finished": job.finished, "runs": job.runs, "executor": job.executor,
               "error": job.error, "error_code": job.error_code, "error_field": job.error_field,
               "exit_code": job.exit_code, "result": None, "results": {},
               "stats": None, "disk_bytes": job.disk_bytes if job.state in FINAL_STATES else None}
        if job.state == State.DONE:
            doc["results"] = {f: f"{url}/result?format={f}" for f in result_formats(job.options)}
            doc["result"] = f"{url}/result"
            doc["stats"] = job.stats
        return doc

    def retry_after(self) -> int:
        """Seconds a refused client should wait: the soonest running job's ETA, 1-3600 (30 when unknown)."""
        etas = [e for j in self.store.jobs.values() if (e := self.eta_s(j)) is not None]
        return int(min(3600, max(1, math.ceil(min(etas))))) if etas else 30

    # ---- admission -----------------------------------------------------------------------------
    def reserve_slot(self, owner: str | None = None, keyed: bool = False) -> None:
        """Admit an upload: 429 ``queue_full`` when ``jobs_max_queued`` jobs are queued (checked again when
        the upload is complete: uploads in progress never hold the queue), 429 ``quota_exceeded`` past the
        owner's quotas (uploads in progress count for the key); pair with :meth:`release_slot`. Without keys
        (``keyed`` False) only the disk quota applies to the one owner."""
        self.check_available(submitting=True)
        self._check_queue()
        s = self.settings
        active, size = self.store.usage(owner)
        active += self._uploads.get(owner, 0)
        if keyed and active >= s.jobs_max_queued_per_key:
            raise ApiError(429, f"this API key has {active} jobs queued, running or uploading (at most "
                                f"{s.jobs_max_queued_per_key}, jobs_max_queued_per_key)", field="authorization",
                           code="quota_exceeded", headers={"Retry-After": str(self.retry_after())})
        self._check_bytes(size, 0)
        self._uploads[owner] = self._uploads.get(owner, 0) + 1

    def release_slot(self, owner: str | None = None) -> None:
        n = self._uploads.get(owner, 0) - 1
        if n > 0:
            self._uploads[owner] = n
        else:
            self._uploads.pop(owner, None)

    def _check_queue(self) -> None:
        limit = self.settings.jobs_max_queued
        if self.queued_count() >= limit:
            wait = self.retry_after()
            raise ApiError(429, f"job queue full: {self.queued_count()} jobs queued (at most {limit}); retry after "
                                f"{wait} s", headers={"Retry-After": str(wait)}, code="queue_full")

    def _check_bytes(self, used: int, more: int) -> None:
        cap = self.settings.jobs_max_bytes_per_key
        if cap and used + more > cap:
            raise ApiError(429, f"the jobs of this API key take {used} bytes on disk and this one would add about "
                                f"{more}; at most {cap} (jobs_max_bytes_per_key): delete finished jobs",
                           field="authorization", code="quota_exceeded", headers={"Retry-After": "60"})

    # ---- metrics -------------------------------------------------------------------------------
    def _export_metrics(self, m) -> None:
        def count(state: str) -> float:
            return float(sum(j.state == state for j in self.store.jobs.values()))

        for s in STATES:
            m.jobs.labels(s).set_function(lambda s=s: count(s))
        m.jobs_disk_bytes.set_function(lambda: float(sum(j.estimated_bytes() for j in self.store.jobs.values())))
        m.jobs_frames_per_second.set_function(lambda: float(sum(r.rate or 0.0 for r in self.running.values())))
        m.jobs_frames.set_function(lambda: float(self.frames_computed))
        m.jobs_uploads.set_function(lambda: float(sum(self._uploads.values())))
