"""Live posing: ``WS /v1/outfits/{name}/stream`` and the browser viewer (``GET /viewer``).

The socket takes pose messages (JSON text, the ``clothe`` route's ``pose`` plus ``num_points``) and answers each
clothed pose with one binary message (:func:`encode_frame`; the layout is in ``docs/api.md``, "Streaming").

* **Newest pose wins**: one pose is clothed at a time per socket (through the outfit's micro-batcher, like
  every other request); a pose that arrives while another waits replaces it, and the replaced one is counted
  as dropped (every frame carries the socket's total).
* **Bad messages** get a JSON error message (``{"type": "error", ...}``, the REST error object) and the socket
  stays open.
* **Bounded memory**: the socket is always read (so nothing queues up in the server's receive buffer), a
  socket holds at most one waiting pose, one frame being sent and a few error messages (more are dropped),
  and a frame the client does not read within ``stream_send_timeout_s`` closes the socket.
* **API keys** as on the other routes (scope ``infer``): ``Authorization: Bearer`` on the upgrade request,
  or, for browsers (which cannot set that header on a WebSocket), a first message ``{"api_key": "..."}``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import APIRouter, FastAPI, WebSocket
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.security import HTTPAuthorizationCredentials
from fastapi.staticfiles import StaticFiles
from starlette.websockets import WebSocketDisconnect, WebSocketState

from ..model.body.pose import POSE_FIELDS, preset_poses
from .auth import authorise
from .errors import MAX_FIELD_CHARS, MAX_MESSAGE_CHARS, ApiError, clip
from .validation import ClotheInput, check_num_points, parse_pose_json
from .work import ClotheRequest

log = logging.getLogger("closet.service")

#: the binary frame: magic, then little-endian uint32 seq, num_points, flags, dropped, received, float32
#: compute_ms, server_ms, uint32 reserved; then points (n,3) float32, normals (n,3) float32, labels (n,) uint8
MAGIC = b"CLS1"
HEADER = struct.Struct("<4sIIIIIffI")
HEADER_BYTES = HEADER.size  # 36: every array starts 4-byte aligned (Float32Array views work in place)
FLAG_LABELS = 1
MAX_SEQ = 2**32 - 1
#: a socket with keys on the server and no Authorization header waits this long for its {"api_key"} message
AUTH_TIMEOUT_S = 10.0
#: error messages waiting to be sent on one socket; more are dropped (a client that does not read)
OUTBOX = 8
MESSAGE_KEYS = ("seq", "pose", "num_points", "labels", "api_key")
STATIC = Path(__file__).resolve().parent / "static"


def encode_frame(seq: int, points: np.ndarray, normals: np.ndarray, labels: np.ndarray | None, dropped: int,
                 received: int, compute_ms: float, server_ms: float) -> bytes:
    """One clothed frame as the socket's binary message (see the module docstring and docs/api.md)."""
    n = int(points.shape[0])
    flags = FLAG_LABELS if labels is not None else 0
    head = HEADER.pack(MAGIC, seq & MAX_SEQ, n, flags, min(dropped, MAX_SEQ), min(received, MAX_SEQ),
                       compute_ms, server_ms, 0)
    parts = [head, np.ascontiguousarray(points, "<f4").tobytes(), np.ascontiguousarray(normals, "<f4").tobytes()]
    if labels is not None:
        parts.append(np.ascontiguousarray(labels, np.uint8).tobytes())
    return b"".join(parts)


def parse_frame(buf: bytes) -> dict:
    """A binary frame back into its fields and arrays (for clients, tests and the bench)."""
    magic, seq, n, flags, dropped, received, compute_ms, server_ms, _ = HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ValueError(f"not a stream frame (magic {magic!r})")
    o = HEADER_BYTES
    pts = np.frombuffer(buf, "<f4", n * 3, o).reshape(n, 3)
    nrm = np.frombuffer(buf, "<f4", n * 3, o + 12 * n).reshape(n, 3)
    labels = np.frombuffer(buf, np.uint8, n, o + 24 * n) if flags & FLAG_LABELS else None
    return {"seq": seq, "num_points": n, "flags": flags, "dropped": dropped, "received": received,
            "compute_ms": compute_ms, "server_ms": server_ms, "points": pts, "normals": nrm, "labels": labels}


def error_message(exc: ApiError, seq: int | None = None) -> str:
    return json.dumps({"type": "error", "seq": seq, "status": exc.status,
                       "error": {"code": exc.code, "message": clip(exc.message, MAX_MESSAGE_CHARS),
                                 "field": None if exc.field is None else clip(exc.field, MAX_FIELD_CHARS)}},
                      allow_nan=False)


class StreamHub:
    """The open sockets of one app: the connection limit, and closing them all at shutdown."""

    def __init__(self) -> None:
        self.sockets: set[WebSocket] = set()

    async def close_all(self) -> None:
        for ws in list(self.sockets):
            try:
                await ws.close(1001, "server shutting down")
            except Exception:  # already gone
                pass


def _abort(ws: WebSocket) -> None:
    """Drop the connection of a client that does not read: a graceful close would wait for the unsent frame to
    drain first, which never happens (uvicorn's protocol object is behind the ASGI ``receive``; without it the
    socket is still closed for the app and holds at most the frame it was sending)."""
    proto = getattr(getattr(ws, "_receive", None), "__self__", None)
    transport = getattr(proto, "transport", None)
    if transport is not None and hasattr(transport, "abort"):
        transport.abort()


@dataclass(frozen=True, eq=False)  # holds arrays: compared by identity
class _Pending:
    """The pose waiting to be clothed on a socket: its sequence number, the admitted request, whether the
    frame carries labels, and its arrival (``time.perf_counter()``)."""

    seq: int
    request: ClotheRequest
    labels: bool
    t: float


class StreamSession:
    """One socket: the reader (always reading), the clother (one pose at a time, newest first) and the
    error outbox, sharing one send lock."""

    def __init__(self, ws: WebSocket, state, outfit, settings):
        self.ws, self.state, self.outfit, self.settings = ws, state, outfit, settings
        self.metrics = state.metrics
        self.pending: _Pending | None = None
        self.wake = asyncio.Event()
        self.outbox: asyncio.Queue[str] = asyncio.Queue(OUTBOX)
        self.send_lock = asyncio.Lock()
        self.received = 0  # pose messages accepted
        self.dropped = 0  # poses replaced before they were clothed, or over the rate
        self.frames = 0
        self.num_points = min(settings.stream_default_points, outfit.max_points)
        self.closed = False
        self._bucket = float(max(1.0, settings.stream_max_messages_per_s))
        self._bucket_t = time.monotonic()
        self._rate_told = 0.0

    # ---- sending -------------------------------------------------------------------------------
    async def _send(self, data: bytes | str) -> None:
        async with self.send_lock:
            if self.closed:
                return
            try:
                coro = self.ws.send_bytes(data) if isinstance(data, bytes) else self.ws.send_text(data)
                await asyncio.wait_for(coro, self.settings.stream_send_timeout_s)
            except TimeoutError:
                log.info("stream %s: client not reading for %.0f s, closing", self.outfit.name,
                         self.settings.stream_send_timeout_s)
                self.closed = True
                await self._close(1008, "client not reading")
                _abort(self.ws)
                raise WebSocketDisconnect(1008) from None

    async def _close(self, code: int, reason: str) -> None:
        try:
            if self.ws.application_state != WebSocketState.DISCONNECTED:
                await asyncio.wait_for(self.ws.close(code, reason), 1.0)
        except Exception:
            pass


    def tell(self, exc: ApiError, seq: int | None = None) -> None:
        """Queue an error message (never waits: a client that does not read loses the surplus)."""
        self.metrics.stream_errors.labels(exc.code).inc()
        try:
            self.outbox.put_nowait(error_message(exc, seq))
        except asyncio.QueueFull:
            pass

    async def send_errors(self) -> None:
        while True:
            msg = await self.outbox.get()
            await self._send(msg)

    # ---- receiving -----------------------------------------------------------------------------
    def _rate_ok(self) -> bool:
        now = time.monotonic()
        rate = self.settings.stream_max_messages_per_s
        self._bucket = min(max(1.0, rate), self._bucket + (now - self._bucket_t) * rate)
        self._bucket_t = now
        if self._bucket >= 1.0:
            self._bucket -= 1.0
            return True
        return False

    def on_message(self, text: str | None, data: bytes | None, t: float) -> None:
        """Validate one message; a valid pose becomes the pending pose (replacing, and dropping, the one
        waiting). Every problem is an error message, and the socket stays open."""
        if not self._rate_ok():
            self.dropped += 1
            self.metrics.stream_dropped.labels(self.outfit.name).inc()
            if t - self._rate_told > 1.0:
                self._rate_told = t
                self.tell(ApiError(429, f"more than {self.settings.stream_max_messages_per_s:g} messages per second "
                                        "on this socket: the excess is dropped unread", code="rate_limited"))
            return
        if text is None:
            self.tell(ApiError(400, "binary messages are not accepted: send pose messages as JSON text",
                               field="message", code="bad_message"))
            return
        limit = self.settings.stream_max_message_bytes
        if len(text) > limit:
            self.tell(ApiError(413, f"a pose message is at most {limit} bytes, got {len(text)}", field="message",
                               code="message_too_large"))
            return
        seq = None
        try:
            try:
                obj = json.loads(text)
            except ValueError as exc:
                raise ApiError(400, f"not valid JSON ({clip(exc, 200)})", field="message", code="invalid_json") from None
            if not isinstance(obj, dict):
                raise ApiError(422, "a message must be a JSON object with 'pose' (and optionally 'num_points', 'seq', "
                                    "'labels')", field="message")
            if set(obj) == {"api_key"}:  # a key on a server without keys (or sent again): nothing to do
                return
            seq = obj.get("seq")
            if seq is not None and (isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq <= MAX_SEQ):
                seq = None
                raise ApiError(422, f"seq must be an integer in [0, {MAX_SEQ}]", field="seq")
            unknown = sorted(set(obj) - set(MESSAGE_KEYS))
            if unknown:
                names = [clip(k, 64) for k in unknown[:5]]
                raise ApiError(422, f"unknown field(s) {names}; known: {list(MESSAGE_KEYS)}", field=names[0])
            if "api_key" in obj:
                raise ApiError(400, "api_key goes in the first message only, and only when the server asks for one",
                               field="api_key")
            if "pose" not in obj:
                raise ApiError(422, "a message needs 'pose' (SMPL-X parameters, as on the clothe route)", field="pose")
            n = obj.get("num_points", self.num_points)
            if isinstance(n, bool) or not isinstance(n, int):
                raise ApiError(422, "num_points must be an integer", field="num_points")
            n = check_num_points(n, self.outfit.max_points)
            labels = obj.get("labels", False)
            if not isinstance(labels, bool):
                raise ApiError(422, "labels must be true or false", field="labels")
            pose = parse_pose_json(obj["pose"], self.outfit.body, self.outfit.limits, many=False)
            if pose.batch_size != 1:
                raise ApiError(422, "a stream message carries one pose", field="pose")
            req = self.state.admit(ClotheInput.of_pose(pose, False), n)
        except ApiError as exc:
            self.tell(exc, seq)
            return
        self.received += 1
        self.num_points = n
        if self.pending is not None:
            self.dropped += 1
            self.metrics.stream_dropped.labels(self.outfit.name).inc()
        self.pending = _Pending(self.received if seq is None else seq, req, labels, t)
        self.wake.set()

    # ---- clothing ------------------------------------------------------------------------------
    async def clothe_loop(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            item, self.pending = self.pending, None
            if item is None:
                continue
            try:
                res = await self.state.clothe(self.outfit, item.request, self.state.deadline())
                labels = None
                if item.labels:
                    labels = await asyncio.to_thread(self.outfit.bundle.point_labels, item.request.num_points)
            except ApiError as exc:
                self.tell(exc, item.seq)
                if exc.status == 503:  # the server is shutting down
                    return
                continue
            server_ms = (time.perf_counter() - item.t) * 1e3
            blob = encode_frame(item.seq, res.points[0], res.normals[0], labels, self.dropped, self.received,
                                res.timings.compute_s * 1e3, server_ms)
            await self._send(blob)
            self.frames += 1
            self.metrics.stream_frames.labels(self.outfit.name).inc()
            self.metrics.stream_latency.labels(self.outfit.name).observe(time.perf_counter() - item.t)

    def hello(self) -> str:
        o = self.outfit
        s = self.settings
        return json.dumps({
            "type": "hello", "outfit": o.name, "version": o.version, "body": o.body.name,
            "max_points": o.max_points, "num_points": self.num_points, "pose_fields": list(POSE_FIELDS),
            "body_joints": o.body.body_joints,
            "frame": {"magic": MAGIC.decode(), "header_bytes": HEADER_BYTES, "flags": {"labels": FLAG_LABELS}},
            "limits": {"max_message_bytes": s.stream_max_message_bytes,
                       "max_messages_per_s": s.stream_max_messages_per_s,
                       "idle_timeout_s": s.stream_idle_timeout_s, "send_timeout_s": s.stream_send_timeout_s}})


async def _authenticate(ws: WebSocket, state) -> ApiError | None:
    """None when the socket may stream (no keys on the server, or a key with ``infer``); else the error."""
    if not state.keys.enabled:
        return None
    header = ws.headers.get("authorization") or ""
    scheme, _, token = header.partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        key = token.strip()
    else:  # browsers: the first message
        try:
            msg = await asyncio.wait_for(ws.receive(), AUTH_TIMEOUT_S)
        except TimeoutError:
            return ApiError(401, f"missing API key: send 'Authorization: Bearer <key>' or, as the first message, "
                                 f"{{\"api_key\": \"<key>\"}} within {AUTH_TIMEOUT_S:g} s", field="authorization")
        if msg["type"] == "websocket.disconnect":
            raise WebSocketDisconnect(msg.get("code", 1000))
        try:
            obj = json.loads(msg.get("text") or "")
            key = obj["api_key"] if isinstance(obj, dict) and isinstance(obj.get("api_key"), str) else None
        except ValueError:
            key = None
        if not key:
            return ApiError(401, "missing API key: the first message must be {\"api_key\": \"<key>\"} on this "
                                 "server (or send 'Authorization: Bearer <key>')", field="authorization")
    try:
        authorise(ws, HTTPAuthorizationCredentials(scheme="Bearer", credentials=key), ("infer",))
    except ApiError as exc:
        return exc
    return None


def make_router(settings) -> APIRouter:
    router = APIRouter(prefix="/v1", tags=["outfits"])

    @router.websocket("/outfits/{name}/stream", name="stream")
    async def stream(ws: WebSocket, name: str) -> None:
        state = ws.app.state.closet
        hub: StreamHub = ws.app.state.closet_streams
        await ws.accept()

        async def refuse(exc: ApiError) -> None:
            state.metrics.stream_errors.labels(exc.code).inc()
            try:
                await ws.send_text(error_message(exc))
                await ws.close(4000 + exc.status if exc.status < 1000 else 1011, clip(exc.message, 120))
            except Exception:
                pass

        try:
            outfit = state.outfit(name)
        except ApiError as exc:
            await refuse(exc)
            return
        try:
            err = await _authenticate(ws, state)
        except WebSocketDisconnect:
            return
        if err is not None:
            await refuse(err)
            return
        if state.draining:
            await refuse(ApiError(503, "shutting down: not accepting new streams; retry on another instance"))
            return
        if len(hub.sockets) >= settings.stream_max_connections:
            await refuse(ApiError(429, f"{len(hub.sockets)} streams are open, the most this server takes "
                                       f"(stream_max_connections); retry later", code="too_many_streams"))
            return
        sess = StreamSession(ws, state, outfit, settings)
        hub.sockets.add(ws)
        state.metrics.stream_connections.inc()
        tasks: list[asyncio.Task] = []
        try:
            await ws.send_text(sess.hello())
            tasks = [asyncio.create_task(sess.clothe_loop()), asyncio.create_task(sess.send_errors())]
            while True:
                recv = asyncio.ensure_future(ws.receive())
                done, _ = await asyncio.wait([recv, *tasks], timeout=settings.stream_idle_timeout_s,
                                             return_when=asyncio.FIRST_COMPLETED)
                if recv not in done:
                    recv.cancel()
                    for t in tasks:
                        if t in done:  # a send timed out (client not reading) or the server is shutting down
                            if t.exception() is None or isinstance(t.exception(), WebSocketDisconnect):
                                await sess._close(1001 if state.draining else 1008, "stream ended")
                                return
                            raise t.exception()
                    await sess._close(1000, f"no message for {settings.stream_idle_timeout_s:g} s")
                    return
                msg = recv.result()
                if msg["type"] == "websocket.disconnect":
                    return
                sess.on_message(msg.get("text"), msg.get("bytes"), time.perf_counter())
        except WebSocketDisconnect:
            pass
        except Exception:  # pragma: no cover - a bug: the socket ends, the server goes on
            log.exception("stream %s failed", name)
            await sess._close(1011, "internal error")
        finally:
            sess.closed = True
            for t in tasks:
                t.cancel()
            hub.sockets.discard(ws)
            state.metrics.stream_connections.dec()
            log.debug("stream %s closed: %d received, %d frames, %d dropped", name, sess.received, sess.frames,
                      sess.dropped)

    return router


# ---- the viewer ------------------------------------------------------------------------------------------
def _presets() -> dict:
    out = {}
    for k, p in preset_poses().items():
        d = {f: getattr(p, f)[0].round(6).tolist() for f in ("global_orient", "body_pose", "transl")}
        out[k] = {f: (sum(v, []) if f == "body_pose" else v) for f, v in d.items()}
    return out


def mount_viewer(app: FastAPI) -> None:
    """``GET /viewer`` (the page), ``/viewer/assets/*`` (its script, three.js and licence, served from
    ``closet/service/static``: no CDN) and ``/viewer/presets.json`` (the named poses of ``preset_poses``)."""
    app.mount("/viewer/assets", StaticFiles(directory=STATIC), name="viewer-assets")
    presets = _presets()
    for v in presets.values():
        assert all(math.isfinite(x) for x in v["body_pose"])

    @app.get("/viewer", include_in_schema=False)
    async def viewer() -> FileResponse:
        return FileResponse(STATIC / "viewer.html", media_type="text/html",
                            headers={"Cache-Control": "no-cache"})

    @app.get("/viewer/", include_in_schema=False)
    async def viewer_slash() -> RedirectResponse:
        return RedirectResponse("/viewer")

    @app.get("/viewer/presets.json", include_in_schema=False)
    async def viewer_presets() -> JSONResponse:
        return JSONResponse(presets)
