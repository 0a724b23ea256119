"""The jobs API: animating motion sequences (``/v1/jobs``). Uploads are validated before a job exists;
jobs run as child processes (:mod:`closet.service.jobs`) and survive server restarts. Each job belongs to
the API key that made it: other keys get 404 for it, ``admin`` keys see and manage every job."""

from __future__ import annotations

import asyncio
import json
import re
from typing import Any, Literal

from fastapi import APIRouter, Depends, Path, Query, Request
from fastapi.responses import Response, StreamingResponse
from pydantic import BaseModel, Field

from ..animation.formats import FORMATS
from . import codecs, meshing
from .auth import Caller, caller
from .body import check_declared_length
from .deps import get_state
from .errors import ApiError
from .jobs import NPY_TYPES, NPZ_TYPES, RESULT_FILES, RESULT_TYPES, SNIFF_TYPES, JobRunner, result_formats
from .jobs_store import FINAL_STATES, decode_cursor, encode_cursor
from .jobs_upload import MAX_FPS, MIN_FPS
from .schemas import ErrorBody
from .state import ServiceState
from .validation import check_num_points

#: points per frame when the request does not say (at most the outfit's maximum)
DEFAULT_NUM_POINTS = 10_000
JOB_ID_PATTERN = r"^[0-9a-f]{32}$"
#: jobs per page of ``GET /v1/jobs``: the default and the most
PAGE_DEFAULT, PAGE_MAX = 100, 1000
_CHUNK = 1 << 20
_RANGE = re.compile(r"^bytes=(\d*)-(\d*)$")
_EVENT_ID = re.compile(r"^(\d{1,12})-(\d{1,12}|end)$")


# ---- documents -------------------------------------------------------------------------------------
class JobOptions(BaseModel):
    fps: float | None = Field(..., description="output frame rate (the motion is resampled); null: the file's own")
    num_points: int = Field(..., description="clothed points per frame")
    formats: list[str] = Field(..., description="sequence outputs, in the requested order: npz, pc2, glb, usd, ply")
    mesh: bool = Field(..., description="also a Poisson mesh per frame")
    z_up: bool = Field(..., description="AMASS-style pose files were read as Z-up (AMASS's world)")
    up: Literal["y", "z"] | None = Field(None, description="up axis of the outputs (null: the input's own: z for Z-up "
                                                           "AMASS files, y otherwise)")
    floor: bool = Field(False, description="the outputs moved so the first frame's lowest body vertex is at height 0")
    labels: bool = Field(False, description="per-point labels (0 body, 1 garment) in the npz, glb, usd and ply outputs")


class JobInput(BaseModel):
    kind: Literal["pose", "vertices"] = Field(..., description="SMPL-X pose parameters or posed vertices")
    media_type: str
    bytes: int = Field(..., description="size of the upload")
    sha256: str = Field(..., description="sha256 of the upload (hex)")
    frames: int | None = Field(None, description="frames in the file, before resampling")
    fps: float | None = Field(None, description="the frame rate stored in the file (null: none)")


class JobDocument(BaseModel):
    id: str = Field(..., description="32 hex digits", examples=["3f2a0c5e9b7d4e1f8a6b2c0d9e8f7a6b"])
    url: str
    events: str = Field(..., description="the job's server-sent event stream")
    state: Literal["queued", "running", "done", "failed", "cancelled"]
    outfit: str
    owner: str | None = Field(None, description="the name of the API key that made the job (null without keys)")
    options: JobOptions
    input: JobInput
    fps: float = Field(..., description="frame rate of the output")
    frames_total: int
    frames_done: int = Field(..., description="frames the job's process reports done (resumed runs keep theirs)")
    eta_s: float | None = Field(None, description="running: seconds until every frame is written, from the frame "
                                                  "rate observed in this run (null until it is known)")
    frames_per_s: float | None = Field(None, description="running: the observed frame rate")
    created: str = Field(..., description="ISO 8601, UTC")
    started: str | None = Field(None, description="when the latest run started")
    finished: str | None = Field(None, description="when it ended; finished jobs expire jobs_expire_s after this")
    runs: int = Field(..., description="child processes started for this job (more than 1: it was resumed)")
    executor: Literal["local", "ray"] | None = Field(None, description="where the latest run computes the frames: "
                                                                       "local (the job's process) or ray (a Ray "
                                                                       "cluster, jobs_executor); null before it runs")
    error: str | None = Field(None, description="failed: why, one line (the job process's own message)")
    error_code: str | None = Field(None, description="failed: what kind of error (e.g. invalid_motion, "
                                                     "insufficient_storage, damaged_record, executor_unavailable)")
    error_field: str | None = Field(None, description="failed: the input or server setting at fault (e.g. "
                                                      "jobs_ray_address); null when it is the job as a whole")
    exit_code: int | None = Field(None, description="failed: the job process's exit status (negative: signal)")
    result: str | None = Field(None, description="done: download URL of the first output")
    results: dict[str, str] = Field(default_factory=dict, description="done: download URL per output")
    stats: dict[str, Any] | None = Field(None, description="done: the run's statistics (temporal jitter: mean and "
                                                           "p95 per-point acceleration of the clothed points and of "
                                                           "the body, m/s^2, and their ratio)")
    disk_bytes: int | None = Field(None, description="finished: bytes its folder takes (counted in the key's quota)")


class JobList(BaseModel):
    jobs: list[JobDocument]
    next: str | None = Field(None, description="cursor of the next page (?cursor=); null on the last page")


_TEXT = {
    400: "Unreadable upload (not a .npz/.npy, corrupt archive or compressed data, bad checksum, bad .npy header, "
         "body that does not match its Content-Type), empty body, a Content-Length that is not an integer, a bad "
         "cursor or Range header",
    401: "Missing or unknown API key (only when the server has keys); see WWW-Authenticate",
    403: "The API key lacks this route's scope",
    404: "No such job, or one that belongs to another API key (or deleted, or expired), or an unknown outfit",
    408: "The upload stalled or was too slow (code upload_timeout)",
    409: "The job is not done (yet): no result to download (code not_done), or its result was found damaged and is "
         "being computed again (code result_damaged)",
    413: "Upload larger than the jobs body limit (max_body_bytes.jobs), also counted uncompressed for a .npz",
    415: "Content-Type is not application/x-npz, application/x-npy or application/octet-stream",
    416: "A Range that does not overlap the file (code range_not_satisfiable)",
    422: "Invalid parameters or motion: unknown format, num_points or fps out of range, wrong shape for the outfit's "
         "body, an invalid or ambiguous frame rate (field fps), sequence arrays of different lengths, too many "
         "frames (too_many_frames) or frames x points (job_too_large), too many archive members "
         "(too_many_members), Python objects (pickle_refused), vertices that are not a posing of the outfit's "
         "body (fit_residual_too_large); a malformed job id",
    429: "Job queue full (queue_full) or the API key's quota of jobs or bytes reached (quota_exceeded); retry after "
         "the Retry-After seconds",
    501: "mesh=true without the optional mesh extra (open3d) installed, or format usd without the usd extra",
    503: "Shutting down, or the jobs folder is used by another server process (every job route)",
    507: "The server's disk is full (code insufficient_storage)",
}


def _errors(*codes: int) -> dict[int | str, dict]:
    return {c: {"model": ErrorBody, "description": _TEXT[c]} for c in codes}


_binary = {"schema": {"type": "string", "format": "binary"}}
UPLOAD_BODY = {
    "required": True,
    "description": "The motion file itself (no multipart).",
    "content": {
        "application/x-npz": {**_binary, "description": "AMASS-style SMPL-X poses (poses (T,165|156), trans, "
                                                       "mocap_frame_rate; or named SMPL-X fields), or a posed-vertex "
                                                       "sequence under 'vertices' (T,V,3) with optional 'fps'"},
        "application/x-npy": {**_binary, "description": "a posed-vertex sequence (T,V,3) in the outfit's body "
                                                       "topology; needs ?fps= as its frame rate"},
        "application/octet-stream": {**_binary, "description": "either of the above, told apart by its first bytes"},
    },
}
RESULT_200 = {
    "description": "The output file of a done job (206 with Content-Range for a satisfiable Range)",
    "content": {
        "application/x-npz": {**_binary, "description": "sequence.npz: points, normals (T,M,3), fps, times (T,), up, "
                                                     "offset"},
        "application/octet-stream": {**_binary, "description": "sequence.pc2: PC2 point cache; sequence.usd: USD "
                                                             "stage (binary crate)"},
        "application/x-ply": {**_binary, "description": "sequence_base.ply: frame 0, the mesh the point cache drives"},
        "model/gltf-binary": {**_binary, "description": "sequence.glb: animated glTF point cloud (one node, a morph "
                                                       "target per frame)"},
        "application/json": {"schema": {"type": "object"}, "description": "sequence.json: the outputs' axes, units "
                                                                          "and frame timing"},
        "application/zip": {**_binary, "description": "ply/ (per-frame PLY point clouds) or mesh/ (per-frame Poisson "
                                                     "meshes), stored with fixed timestamps"},
    },
}
EVENTS_200 = {
    "description": "text/event-stream: `event: progress` with the job document whenever its state or frames_done "
                   "changes (first at once), a `: keep-alive` comment after jobs_keepalive_s without events, and a "
                   "final `event: done`, `failed` or `cancelled` with the document. Every event has an `id:`; a "
                   "reconnect with `Last-Event-ID` gets only what changed after that event (nothing twice, the final "
                   "event always). The stream also ends when the server shuts down",
    "content": {"text/event-stream": {"schema": {"type": "string"}}},
}


def _job_id():
    return Path(..., description="the job id (32 hex digits)", pattern=JOB_ID_PATTERN, max_length=32)


def _runner(state: ServiceState) -> JobRunner:
    runner = getattr(state, "jobs", None)
    if runner is None:
        raise ApiError(404, "the jobs API is disabled on this server (jobs_enabled)")
    runner.check_available()
    return runner


def _job(runner: JobRunner, job_id: str, who: Caller | None):
    job = runner.get(job_id, who)
    if job is None:
        raise ApiError(404, f"no job {job_id}", field="job_id")
    return job


def _formats(values: list[str]) -> list[str]:
    out: list[str] = []
    for v in values:
        for f in (x.strip().lower() for x in v.split(",")):
            if not f:
                continue
            if f not in FORMATS:
                raise ApiError(422, f"format {f[:20]!r} is not an animation output; choose from {', '.join(FORMATS)} "
                                    "(repeat format= or separate them by commas)", field="format")
            if f not in out:
                out.append(f)
    if not out:
        raise ApiError(422, f"no output format; choose from {', '.join(FORMATS)}", field="format")
    return out


def _sse(event: str, data: dict, event_id: str) -> str:
    return f"event: {event}\nid: {event_id}\ndata: {json.dumps(data, separators=(',', ':'), allow_nan=False)}\n\n"


def _event_key(text: str | None) -> tuple[int, int] | None:
    """The position of an event id (``<seq>-<frames>`` or ``<seq>-end``; None when absent or not ours)."""
    m = _EVENT_ID.fullmatch((text or "").strip())
    if m is None:
        return None
    return int(m[1]), (1 << 62) if m[2] == "end" else int(m[2])


def byte_range(header: str | None, size: int) -> tuple[int, int] | None:
    """The one range ``[start, end]`` a ``Range`` header asks of ``size`` bytes (None: the whole file; a list
    of several ranges is answered whole). 400 ``invalid_range`` when malformed, 416 when it misses the file."""
    if header is None:
        return None
    h = header.strip().replace(" ", "")
    if "," in h and h.startswith("bytes="):
        return None
    m = _RANGE.fullmatch(h)
    if m is None or (m[1] == "" and m[2] == ""):
        raise ApiError(400, "Range must be 'bytes=START-END', 'bytes=START-' or 'bytes=-SUFFIX'", field="range",
                       code="invalid_range")
    if m[1] == "":
        n = int(m[2])
        start, end = max(0, size - n), size - 1
        if n == 0:
            start = size
    else:
        start, end = int(m[1]), min(int(m[2]) if m[2] else size - 1, size - 1)
        if m[2] and int(m[2]) < start:
            raise ApiError(400, "Range: the end is before the start", field="range", code="invalid_range")
    if start >= size or start > end:
        raise ApiError(416, f"Range is outside the file ({size} bytes)", field="range", code="range_not_satisfiable",
                       headers={"Content-Range": f"bytes */{size}"})
    return start, end


async def _file_body(fh, start: int, length: int):
    """The bytes ``[start, start + length)`` of an open file, a megabyte at a time; closes it."""
    try:
        await asyncio.to_thread(fh.seek, start)
        left = length
        while left > 0:
            block = await asyncio.to_thread(fh.read, min(_CHUNK, left))
            if not block:
                break
            left -= len(block)
            yield block
    finally:
        await asyncio.to_thread(fh.close)


def make_router(settings) -> APIRouter:
    router = APIRouter(prefix="/v1", tags=["jobs"])
    limit = settings.body_limit("jobs")
    reader = caller("read", "infer")
    writer = caller("infer")

    @router.post("/jobs", status_code=202, response_model=JobDocument, summary="Animate a motion sequence",
                 description=(
                     "The body is the motion file itself: an AMASS-style SMPL-X `.npz`, or a posed-vertex sequence "
                     "(`.npz` with `vertices`, or `.npy` (T,V,3)) in the outfit's body topology. It is validated "
                     "before the job exists (a refused upload leaves nothing behind); the job then runs in the "
                     "background, resumably, and belongs to the calling API key. Answers 202 with "
                     f"`Location: /v1/jobs/{{id}}` and the job document. Limits: {limit} bytes per upload, "
                     f"{settings.jobs_max_frames} frames per job (after resampling), {settings.jobs_max_points} "
                     f"frames x points per job, {settings.jobs_max_queued} queued jobs, "
                     f"{settings.jobs_max_queued_per_key} unfinished jobs and {settings.jobs_max_bytes_per_key} bytes "
                     "on disk per API key."),
                 responses={202: {"description": "Accepted: the job document",
                                  "headers": {"Location": {"description": "the job's URL", "schema": {"type": "string"}}}},
                            **_errors(400, 401, 403, 404, 408, 413, 415, 422, 429, 501, 503, 507)},
                 openapi_extra={"requestBody": UPLOAD_BODY})
    async def create_job(
        request: Request,
        response: Response,
        outfit: str | None = Query(None, max_length=200, description="outfit name (GET /v1/outfits); may be left out "
                                                                      "when the server serves one outfit"),
        format: list[str] = Query(["npz"], description=f"outputs, repeatable or comma-separated: {', '.join(FORMATS)}"),
        fps: float = Query(30.0, ge=0, le=MAX_FPS, description=f"output frame rate (the motion is resampled), "
                                                               f"{MIN_FPS:g}-{MAX_FPS:g}; 0 keeps the file's own"),
        num_points: int | None = Query(None, ge=1, le=100_000_000, description="points per frame (default: "
                                       f"{DEFAULT_NUM_POINTS} or the outfit's maximum if smaller)"),
        z_up: bool = Query(True, description="AMASS-style pose files are Z-up (AMASS); false: already Y-up"),
        up: Literal["y", "z"] | None = Query(None, description="up axis of the outputs (default: the input's own: z "
                                                               "for Z-up AMASS files, y for Y-up files and vertex "
                                                               "sequences); docs/animation.md"),
        floor: bool = Query(False, description="move the outputs along the up axis so that the first frame's lowest "
                                               "body vertex is at height 0 (the ground plane)"),
        mesh: bool = Query(False, description="also a Poisson mesh per frame (needs the mesh extra)"),
        labels: bool = Query(False, description="per-point labels, 0 body and 1 garment, in the npz (labels), glb "
                                                "(_LABEL), usd (primvars:label) and ply (label) outputs; "
                                                "docs/animation.md"),
        who: Caller | None = Depends(writer),
        state: ServiceState = Depends(get_state),
    ) -> dict:
        runner = _runner(state)
        if state.draining:
            raise ApiError(503, "shutting down: not accepting jobs", headers={"Retry-After": "1"})
        if fps != 0 and not MIN_FPS <= fps <= MAX_FPS:
            raise ApiError(422, f"fps must be 0 (the file's own rate) or in [{MIN_FPS:g}, {MAX_FPS:g}]", field="fps",
                           code="invalid_parameter")
        if outfit is None:
            if len(state.outfits) != 1:
                raise ApiError(422, f"outfit is required: this server serves {sorted(state.outfits)}", field="outfit")
            outfit = next(iter(state.outfits))
        o = state.outfits.get(outfit)
        if o is None:
            raise ApiError(404, f"no outfit {outfit[:100]!r}; served: {sorted(state.outfits)}", field="outfit")
        fmts = _formats(format)
        n = check_num_points(min(DEFAULT_NUM_POINTS, o.max_points) if num_points is None else num_points,
                             o.max_points, outfit)
        if "usd" in fmts:
            try:
                import pxr  # noqa: F401
            except ImportError:
                raise ApiError(501, "format usd needs usd-core (the usd extra), which this server does not have",
                               field="format", code="missing_extra") from None
        if mesh and not meshing.available():
            raise ApiError(501, "mesh=true needs Poisson reconstruction (open3d, the mesh extra), which this server "
                                "does not have", field="mesh")
        media = codecs.media_type(request.headers.get("content-type")) or ""
        if media in NPZ_TYPES:
            container = "npz"
        elif media in NPY_TYPES:
            container = "npy"
        elif media in SNIFF_TYPES:
            container = "sniff"
        else:
            raise ApiError(415, f"Content-Type {media[:100] or '(none)'} is not a motion file; send "
                                "application/x-npz, application/x-npy or application/octet-stream",
                           field="content-type")
        check_declared_length(request, limit)
        options = {"fps": float(fps) or None, "num_points": int(n), "formats": fmts, "mesh": bool(mesh),
                   "z_up": bool(z_up), "up": up, "floor": bool(floor), "labels": bool(labels)}
        owner = None if who is None else who.owner
        runner.reserve_slot(owner, keyed=who is not None and not who.admin)
        try:
            job = await runner.submit(request.stream(), container, media, outfit, options, limit, caller=who)
        finally:
            runner.release_slot(owner)
        response.headers["Location"] = f"/v1/jobs/{job.id}"
        return runner.document(job)

    @router.get("/jobs", response_model=JobList, summary="List the jobs (oldest first), a page at a time",
                description="The caller's jobs (an admin key: every job), oldest first. A page holds at most `limit` "
                            "jobs; `next` is the cursor of the following page (null on the last).",
                responses=_errors(400, 401, 403, 422, 503))
    async def list_jobs(
        job_state: Literal["queued", "running", "done", "failed", "cancelled"] | None = Query(
            None, alias="state", description="only jobs in this state"),
        limit_: int = Query(PAGE_DEFAULT, alias="limit", ge=1, le=PAGE_MAX, description="jobs per page"),
        cursor: str | None = Query(None, max_length=200, description="the `next` of the previous page"),
        who: Caller | None = Depends(reader),
        state: ServiceState = Depends(get_state),
    ) -> dict:
        runner = _runner(state)
        after = None
        if cursor is not None:
            after = decode_cursor(cursor)
            if after is None:
                raise ApiError(400, "cursor is not one this server gave (the `next` of a previous page)",
                               field="cursor", code="invalid_cursor")
        jobs, nxt = runner.page(who, job_state, after, limit_)
        return {"jobs": [runner.document(j) for j in jobs], "next": encode_cursor(nxt) if nxt else None}

    @router.get("/jobs/{job_id}", response_model=JobDocument, summary="A job: state, progress, ETA, result",
                responses=_errors(401, 403, 404, 422, 503))
    async def get_job(job_id: str = _job_id(), who: Caller | None = Depends(reader),
                      state: ServiceState = Depends(get_state)) -> dict:
        runner = _runner(state)
        return runner.document(_job(runner, job_id, who))

    @router.get("/jobs/{job_id}/events", summary="A job's progress as server-sent events",
                response_class=StreamingResponse, responses={200: EVENTS_200, **_errors(401, 403, 404, 422, 503)})
    async def job_events(request: Request, job_id: str = _job_id(), who: Caller | None = Depends(reader),
                         state: ServiceState = Depends(get_state)) -> StreamingResponse:
        runner = _runner(state)
        _job(runner, job_id, who)
        keepalive = settings.jobs_keepalive_s
        seen = _event_key(request.headers.get("last-event-id"))

        async def stream():
            nonlocal seen
            loop = asyncio.get_running_loop()
            yield "retry: 2000\n\n"
            sent = loop.time()
            while True:
                changed = runner.changed()  # taken before reading, so no change is missed
                job = runner.get(job_id, who)
                if job is None:
                    return
                key = (job.seq, job.frames_done)
                if seen is None or key > seen:
                    yield _sse("progress", runner.document(job), f"{key[0]}-{key[1]}")
                    seen, sent = key, loop.time()
                if job.state in FINAL_STATES:
                    end = (job.seq, 1 << 62)
                    if seen < end:
                        yield _sse(job.state, runner.document(job), f"{job.seq}-end")
                    return
                if runner.closing or state.draining:
                    return
                wait = min(1.0, max(0.01, keepalive - (loop.time() - sent)))
                try:
                    await asyncio.wait_for(changed.wait(), wait)
                except TimeoutError:
                    if loop.time() - sent >= keepalive:
                        yield ": keep-alive\n\n"
                        sent = loop.time()

        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @router.get("/jobs/{job_id}/result", summary="Download a done job's output (HEAD: its headers only)",
                response_class=Response, responses={200: RESULT_200, 206: {"description": "the requested range"},
                                                    **_errors(400, 401, 403, 404, 409, 416, 422, 503)})
    async def job_result(
        request: Request,
        job_id: str = _job_id(),
        format: Literal["npz", "pc2", "pc2_base", "glb", "usd", "ply", "mesh", "manifest"] | None = Query(
            None, description="which output (default: the first requested); pc2_base is the PLY a point cache "
                              "drives, manifest the run's sequence.json (axes, units, frame timing)"),
        who: Caller | None = Depends(reader),
        state: ServiceState = Depends(get_state),
    ) -> Response:
        runner = _runner(state)
        job = _job(runner, job_id, who)
        if job.state != "done":
            raise ApiError(409, f"job {job_id} is {job.state}, not done: no result "
                                f"({job.frames_done} of {job.frames_total} frames)", field="job_id", code="not_done")
        have = result_formats(job.options)
        fmt = format or have[0]
        if fmt not in have:
            raise ApiError(404, f"job {job_id} has no {fmt} output; it has {', '.join(have)}", field="format")
        dl = await runner.open_result(job, fmt)
        if dl is None:
            if runner.get(job_id, who) is None:
                raise ApiError(404, f"no job {job_id}", field="job_id")
            raise ApiError(409, f"the {fmt} output of job {job_id} was found damaged or missing; the job is queued "
                                "to compute it again", field="format", code="result_damaged",
                           headers={"Retry-After": str(runner.retry_after())})
        try:
            rng = byte_range(request.headers.get("range"), dl.size)
        except ApiError:
            await asyncio.to_thread(dl.fh.close)
            raise
        ext = "zip" if fmt in ("ply", "mesh") else RESULT_FILES[fmt].rsplit(".", 1)[-1]
        name = f"{job.outfit}-{job_id[:8]}{'-' + fmt if ext == 'zip' or fmt == 'pc2_base' else ''}.{ext}"
        start, end = rng if rng else (0, dl.size - 1)
        headers = {"Content-Disposition": f'attachment; filename="{name}"', "Accept-Ranges": "bytes",
                   "Content-Length": str(max(0, end - start + 1)), "X-Frame-Count": str(job.frames_total),
                   "X-Point-Count": str(job.options["num_points"])}
        if dl.etag:
            headers["ETag"] = dl.etag
        if rng:
            headers["Content-Range"] = f"bytes {start}-{end}/{dl.size}"
        status = 206 if rng else 200
        if request.method == "HEAD":
            await asyncio.to_thread(dl.fh.close)
            return Response(status_code=status, headers=headers, media_type=RESULT_TYPES[fmt])
        return StreamingResponse(_file_body(dl.fh, start, end - start + 1), status_code=status, headers=headers,
                                 media_type=RESULT_TYPES[fmt])

    router.add_api_route("/jobs/{job_id}/result", job_result, methods=["HEAD"], include_in_schema=False,
                         response_class=Response)

    @router.delete("/jobs/{job_id}", response_model=JobDocument, summary="Cancel a job, or delete a finished one",
                   description="A queued or running job is cancelled (its process killed, its files removed) and "
                               "answered with its document (state cancelled); a finished job (done, failed, "
                               "cancelled) is deleted: 204, and 404 from then on. Downloads already started complete.",
                   responses={204: {"description": "deleted"}, **_errors(401, 403, 404, 422, 503)})
    async def delete_job(job_id: str = _job_id(), who: Caller | None = Depends(writer),
                         state: ServiceState = Depends(get_state)):
        runner = _runner(state)
        job = await runner.cancel_or_delete(_job(runner, job_id, who))
        if job is None:
            return Response(status_code=204)
        return runner.document(job)

    return router
