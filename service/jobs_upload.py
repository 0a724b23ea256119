"""Job uploads: receiving a motion file and deciding, before any of its data is resampled, whether it
becomes a job.

* :func:`receive` streams the body into a scratch file within the byte limit, with a read timeout and a
  minimum average rate (a stalled or trickling client gets 408 and its queue slot back), and answers a full
  disk with 507.
* :func:`inspect_upload` reads only the container: the ``.npy`` header, or for a ``.npz`` its member count
  (from the end record, before the central directory is parsed), every member's header and its whole
  compressed stream (CRC checked, a chunk at a time), and the frame rate the loader will use. It decides the
  frame count the way the loader will read it: sequence arrays must agree on their frame count (no
  broadcasting of a one-frame array against a long one), exactly one frame-rate member may be present, and
  it must hold one finite number in the accepted range.
* :func:`validate` reads the motion exactly as the child will (:func:`closet.animation.load_motion`)
  but at the file's own frame rate, so nothing is resampled in the server: validation memory follows the
  upload's size, never the requested output frame count, which comes from the headers
  (:func:`output_frames`) and is bounded (``jobs_max_frames``, ``jobs_max_points``) before the data is read.
"""

from __future__ import annotations

import asyncio
import errno
import hashlib
import math
import struct
import time
import zipfile
import zlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from starlette.requests import ClientDisconnect

from ..animation.motion import MAX_FPS, MIN_FPS  # the accepted frame rates: the loader's own
from .errors import ApiError
from .settings import Settings

#: upload media types: the canonical one first
NPZ_TYPES = ("application/x-npz", "application/npz", "application/zip")
NPY_TYPES = ("application/x-npy", "application/npy")
SNIFF_TYPES = ("application/octet-stream",)
#: keys of an upload's arrays that carry the frames, in the loader's order of preference
VERTEX_KEYS = ("vertices", "verts", "body_vertices")
#: keys the loader reads a frame rate from, per motion kind (in its order)
RATE_KEYS = {"vertices": ("fps",), "pose": ("mocap_frame_rate", "mocap_framerate", "fps")}
#: the most members a ``.npz`` upload may have (AMASS files have a few dozen at most)
MAX_NPZ_MEMBERS = 256
#: refused uploads: disk errors that mean "no space", answered 507
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
_CHUNK = 1 << 20


def _bad(status: int, message: str, field: str = "body", code: str = "invalid_motion") -> ApiError:
    return ApiError(status, message, field=field, code=code)


def storage_error(exc: OSError) -> ApiError | None:
    """The 507 for a write that found the disk (or the quota of the server's user) full, else None."""
    if exc.errno in NO_SPACE:
        return ApiError(507, "the server has no space left to store the job; try again later", field="body",
                        code="insufficient_storage", headers={"Retry-After": "60"})
    return None


# =====================================================================================================
# receiving
# =====================================================================================================
def _write(fh, h, data: bytes) -> None:
    h.update(data)
    fh.write(data)


async def receive(chunks: AsyncIterator[bytes], path: Path, limit: int, read_timeout_s: float,
                  min_rate: float) -> tuple[int, str, bytes]:
    """Stream a request body into ``path``: ``(bytes, sha256 hex, first 8 bytes)``.

    413 past ``limit`` (counted as it arrives, whatever Content-Length said); 408 ``upload_timeout`` when no
    byte arrives for ``read_timeout_s``, or when the upload falls behind ``min_rate`` bytes/s on average
    after a grace of ``read_timeout_s`` (0: no minimum rate); 400 for an empty body or a client that went
    away; 507 when the disk is full. Writes and hashing run in a worker thread, a megabyte at a time."""
    h = hashlib.sha256()
    total, head, buf, pending = 0, b"", [], 0
    t0 = time.monotonic()
    it = chunks.__aiter__()
    close = {"Connection": "close"}
    fh = await asyncio.to_thread(open, path, "wb")
    try:
        while True:
            try:
                chunk = await asyncio.wait_for(it.__anext__(), read_timeout_s)
            except StopAsyncIteration:
                break
            except TimeoutError:
                raise ApiError(408, f"the upload stalled: no data for {read_timeout_s:g} s "
                                    "(jobs_upload_timeout_s)", field="body", code="upload_timeout",
                               headers=close) from None
            except ClientDisconnect:
                raise ApiError(400, "the client disconnected before the upload was complete", field="body") from None
            if not chunk:
                continue
            total += len(chunk)
            if total > limit:
                raise ApiError(413, f"request body exceeds this route's limit of {limit} bytes", field="body",
                               code="body_too_large", headers=close)
            if min_rate > 0 and time.monotonic() - t0 > read_timeout_s + total / min_rate:
                raise ApiError(408, f"the upload is too slow: under {min_rate:g} bytes/s on average "
                                    "(jobs_upload_min_rate)", field="body", code="upload_timeout", headers=close)
            if len(head) < 8:
                head = (head + chunk)[:8]
            buf.append(chunk)
            pending += len(chunk)
            if pending >= _CHUNK:
                await asyncio.to_thread(_write, fh, h, b"".join(buf))
                buf, pending = [], 0
        if buf:
            await asyncio.to_thread(_write, fh, h, b"".join(buf))
    except OSError as exc:
        raise (storage_error(exc) or exc) from None
    finally:
        await asyncio.to_thread(fh.close)
    if total == 0:
        raise ApiError(400, "empty body: send the motion file (.npz or .npy) as the request body", field="body")
    return total, h.hexdigest(), head


def container_of(declared: str, head: bytes, media_type: str) -> str:
    """``npz`` or ``npy`` from the first bytes, checked against the declared Content-Type (``sniff``: any)."""
    sniffed = "npy" if head.startswith(b"\x93NUMPY") else ("npz" if head.startswith((b"PK\x03\x04", b"PK\x05\x06"))
                                                          else None)
    if sniffed is None:
        raise _bad(400, "body: neither a .npz (zip) archive nor a .npy array (the first bytes are not a zip "
                        "or .npy signature)", code="unreadable_motion")
    if declared != "sniff" and sniffed != declared:
        raise _bad(400, f"body: Content-Type {media_type} announces a .{declared} file but the body is a "
                        f".{sniffed}", field="content-type", code="unreadable_motion")
    return sniffed


# =====================================================================================================
# the container
# =====================================================================================================
@dataclass
class UploadInfo:
    """What an upload's headers say: ``container`` (``npz`` | ``npy``), the frame count of its sequence
    arrays as the loader will read them, the motion kind (``vertices`` | ``pose``, None: neither) and the
    frame rate stored in the file (None: none)."""

    container: str
    frames: int | None
    kind: str | None
    fps: float | None


def npy_header(fp, where: str) -> tuple[tuple[int, ...], np.dtype]:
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
    except Exception:  # numpy parses the header with ast/tokenize; its text quotes the header: not echoed
        raise _bad(400, f"{where}: not a readable .npy array (bad magic string or header)", field=where,
                   code="unreadable_motion") from None
    if dtype.hasobject:
        raise _bad(422, f"{where}: holds Python objects (dtype {dtype.str}); pickled data is never loaded: store "
                        "numbers only (np.savez without object arrays)", field=where, code="pickle_refused")
    return tuple(int(s) for s in shape), dtype


def check_fps(value: float, field: str, what: str) -> float:
    """``value`` as a frame rate: a finite number in [:data:`MIN_FPS`, :data:`MAX_FPS`], else 422."""
    if not (math.isfinite(value) and MIN_FPS <= value <= MAX_FPS):
        raise _bad(422, f"{what} must be a number of frames per second in [{MIN_FPS:g}, {MAX_FPS:g}], got "
                        f"{value!r:.30}", field=field)
    return float(value)


def zip_member_count(path: Path) -> int:
    """The entry count of a zip's end-of-central-directory record (read before the directory itself);
    a zip64 archive counts as over any bound. 400 when there is no end record."""
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - (22 + 65535)))
        tail = fh.read()
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < 22:
        raise _bad(400, "body: not a readable .npz (zip) archive (no end of central directory)",
                   code="unreadable_motion")
    (entries,) = struct.unpack_from("<H", tail, at + 10)
    return MAX_NPZ_MEMBERS + 1 if entries == 0xFFFF else int(entries)


def _member_error(key: str) -> ApiError:
    where = f"body.{key[:60]}"
    return _bad(400, f"{where}: unreadable member of the .npz (bad checksum or compressed data)", field=where,
                code="unreadable_motion")


def inspect_upload(path: Path, container: str, max_bytes: int) -> UploadInfo:
    """Check an uploaded motion's container without loading its arrays (see the module docstring). Raises
    :class:`ApiError`: 400 unreadable, 413 too large uncompressed, 422 pickles, too many members, members
    that are not arrays, sequence arrays of different lengths, an ambiguous or invalid frame rate."""
    if container == "npy":
        with open(path, "rb") as fh:
            shape, dtype = npy_header(fh, "body")
            data_at = fh.tell()
        need = data_at + math.prod(shape) * dtype.itemsize  # Python ints: no int64 wrap-around
        if path.stat().st_size < need:
            raise _bad(400, f"body: the .npy file is truncated ({path.stat().st_size} bytes, its header "
                            f"announces {need})", code="unreadable_motion")
        return UploadInfo("npy", shape[0] if shape else None, "vertices", None)
    n = zip_member_count(path)
    if n > MAX_NPZ_MEMBERS:
        raise _bad(422, f"body: the .npz has {n} members; at most {MAX_NPZ_MEMBERS} are accepted",
                   code="too_many_members")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, NotImplementedError):
        raise _bad(400, "body: not a readable .npz (zip) archive", code="unreadable_motion") from None
    shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    rates: dict[str, np.ndarray] = {}
    with zf:
        infos = zf.infolist()
        if len(infos) > MAX_NPZ_MEMBERS:
            raise _bad(422, f"body: the .npz has {len(infos)} members; at most {MAX_NPZ_MEMBERS} are accepted",
                       code="too_many_members")
        total = sum(i.file_size for i in infos)
        if total > max_bytes:
            raise _bad(413, f"body: the .npz unpacks to {total} bytes; uploads are limited to {max_bytes} bytes "
                            "uncompressed", code="body_too_large")
        for info in infos:
            name = info.filename
            if not name.endswith(".npy"):  # np.load would hand such a member's raw bytes to the loader
                raise _bad(422, f"body.{name[:60]}: not a .npy array; a .npz holds arrays only (np.savez)",
                           field=f"body.{name[:60]}")
            key = name[:-4]
            where = f"body.{key[:60]}"
            if key in shapes:
                raise _bad(422, f"{where}: the .npz holds this array twice", field=where)
            try:
                with zf.open(info) as fh:
                    shp, dt = npy_header(fh, where)
                    need = fh.tell() + math.prod(shp) * dt.itemsize  # numpy allocates this before reading
                    if need != info.file_size:
                        raise _bad(400, f"{where}: the member's header announces {need} bytes, the member "
                                        f"holds {info.file_size}", field=where, code="unreadable_motion")
                    if key in RATE_KEYS["pose"] and math.prod(shp) == 1 and dt.kind in "fiu":
                        fh.seek(0)
                        rates[key] = np.lib.format.read_array(fh, allow_pickle=False)
                    while fh.read(_CHUNK):  # the whole stream: its CRC is checked at the end
                        pass
            except ApiError:
                raise
            except (zipfile.BadZipFile, zlib.error, OSError, ValueError, EOFError, NotImplementedError,
                    RuntimeError):
                raise _member_error(key) from None
            shapes[key] = (shp, dt)
    if not shapes:
        raise _bad(422, "body: the .npz holds no arrays; send an AMASS-style pose file (poses, trans, "
                        "mocap_frame_rate) or a vertex sequence under 'vertices'")
    return _npz_info(shapes, rates)


def _npz_info(shapes: dict[str, tuple[tuple[int, ...], np.dtype]], rates: dict[str, np.ndarray]) -> UploadInfo:
    """Frame count, kind and rate of a ``.npz`` from its members' headers, read as the loader reads them."""
    from ..model.body.sequence import AMASS_KEYS

    vkey = next((k for k in VERTEX_KEYS if k in shapes), None)
    if vkey is not None:
        kind = "vertices"
        shp = shapes[vkey][0]
        frames = shp[0] if len(shp) == 3 else None  # the loader refuses other shapes, naming the expected one
    else:
        seq = [k for k in AMASS_KEYS if k in shapes]
        kind = "pose" if seq else None
        lengths = {}
        for k in seq:
            shp = shapes[k][0]
            if len(shp) < 2:
                raise _bad(422, f"body.{k}: must be a (T,...) sequence, one row per frame, got shape {list(shp)}",
                           field=f"body.{k}")
            lengths[k] = shp[0]
        if len(set(lengths.values())) > 1:
            desc = ", ".join(f"{k} {v}" for k, v in lengths.items())
            raise _bad(422, f"body: the sequence arrays disagree on the frame count ({desc}); every array "
                            "needs one row per frame (nothing is broadcast)", field=f"body.{seq[0]}")
        frames = next(iter(lengths.values()), None)
        if "betas" in shapes and frames is not None:
            bs = shapes["betas"][0]
            if len(bs) > 2 or (len(bs) == 2 and bs[0] not in (1, frames)):
                raise _bad(422, f"body.betas: shape {list(bs)} is neither (S,) nor one row per frame",
                           field="body.betas")
    fps = None
    if kind is not None:
        present = [k for k in RATE_KEYS[kind] if k in shapes]
        if len(present) > 1:
            raise _bad(422, f"body: the file has several frame rates ({', '.join(present)}); keep one",
                       field="fps")
        if present:
            k = present[0]
            if k not in rates:
                shp, dt = shapes[k]
                raise _bad(422, f"body.{k}: a frame rate is one number, got {dt.str} {list(shp)}", field="fps")
            fps = check_fps(float(np.asarray(rates[k], np.float64).reshape(-1)[0]), "fps", f"body.{k}")
    return UploadInfo("npz", frames, kind, fps)


def output_frames(frames: int, src_fps: float, fps: float | None) -> int:
    """Frames the loader makes of ``frames`` at ``src_fps`` resampled to ``fps`` (None: the file's rate),
    with the loader's own tolerance for "the same rate"."""
    from ..model.body.sequence import resampled_count

    if fps is None or abs(fps - src_fps) <= 1e-6 * src_fps or frames < 1:
        return frames
    return resampled_count(frames, src_fps, fps)


# =====================================================================================================
# validation
# =====================================================================================================
@dataclass
class Validated:
    """An accepted upload: its motion kind, the output's frame rate and frame count, and the headers."""

    kind: str
    fps: float
    frames_total: int
    info: UploadInfo


def _motion_error(exc: Exception, file_name: str) -> ApiError:
    """An ``AnimationError`` of ``load_motion`` as the API's 4xx, with the error's own ``field`` and ``code``
    (400 for an unreadable upload, else 422) and its message without the server's file name."""
    msg = str(exc)
    for prefix in (f"{file_name}: ", f"{Path(file_name).stem}: "):
        if msg.startswith(prefix):
            msg = msg[len(prefix):]
    msg = msg.replace(file_name, "the upload")
    field, code = getattr(exc, "field", "body"), getattr(exc, "code", "invalid_motion")
    return ApiError(400 if code == "unreadable_motion" else 422, f"{field}: {msg}", field=field, code=code)


def _check_work(s: Settings, frames: int, fps: float, num_points: int) -> None:
    if frames > s.jobs_max_frames:
        raise _bad(422, f"body: the motion has {frames} frames at {fps:g} fps; at most {s.jobs_max_frames} are "
                        "allowed (jobs_max_frames)", code="too_many_frames")
    if s.jobs_max_points and frames * num_points > s.jobs_max_points:
        raise _bad(422, f"num_points: {frames} frames x {num_points} points is {frames * num_points} points; a job "
                        f"may ask for at most {s.jobs_max_points} (jobs_max_points): fewer points or frames",
                   field="num_points", code="job_too_large")


def validate(path: Path, container: str, bundle, options: dict, s: Settings) -> Validated:
    """(worker thread) The upload's headers, its frame count and work bounded, then the motion read as the
    child will read it, at the file's own rate; for vertex sequences the joint-transform fit of frame 0."""
    from ..animation.motion import AnimationError, load_motion

    info = inspect_upload(path, container, s.body_limit("jobs"))
    fps = options["fps"]
    src = info.fps if info.fps is not None else fps  # a file without a rate is taken at the requested one
    if src is None:
        raise _bad(422, "fps: the file stores no frame rate; pass fps (the file's rate)", field="fps")
    if info.frames is not None:
        _check_work(s, output_frames(info.frames, src, fps), fps or src, options["num_points"])
    try:
        motion = load_motion(path, bundle, fps=src, z_up=options["z_up"])
    except AnimationError as exc:
        raise _motion_error(exc, path.name) from None
    except MemoryError:  # a header the checks above let through that still announces more than fits
        raise _bad(413, "body: the motion's arrays do not fit in this server's memory", code="body_too_large") from None
    frames = output_frames(motion.num_frames, motion.fps, fps)
    _check_work(s, frames, fps or src, options["num_points"])
    if motion.kind == "vertices":  # refuse a foreign mesh now rather than at its first frame in the child
        _A, fit = bundle.transforms_from_vertices(motion.vertices[:1])
        rms = float(fit.rms[0])
        if not rms <= s.max_fit_residual_m:
            raise _bad(422, f"body: frame 0: the joint transforms recovered from the vertices reproduce them "
                            f"only to {rms:.3g} m RMS (tolerance {s.max_fit_residual_m:g} m): not a posing of "
                            f"body {bundle.body.name!r} (another shape, vertex order, or not LBS)",
                       code="fit_residual_too_large")
    return Validated(motion.kind, float(fps or motion.fps), int(frames), info)
