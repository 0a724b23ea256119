"""A job's child process: ``python -m closet.service.jobs_child <job folder>/run.json``.

It runs :func:`closet.animation.animate` exactly as ``closet animate`` does (the same loading, options
and outputs, so the bytes are the same) and reports to the server through files in the run's folder, never
through the wording of its messages:

* ``progress.json``: ``{"frames_done", "frames_total"}``, replaced after every frame;
* ``checks.json``: at the end, each single-file output's size and sha256 (the server verifies a result
  against them before serving it); the frame files are then removed (the outputs hold everything);
* ``error.json``: on failure, ``{"code", "field", "message"}``, one line, with no server path in it.

Before a run continues, frame files left by an earlier run are verified (each is a zip whose members carry
a CRC) and damaged ones removed, so they are computed again instead of failing the assembly. Its life is
tied to the server's: the kernel kills it when the server process dies (``PR_SET_PDEATHSIG``), so no child
runs on unsupervised after a crash. Exit status 0 (done), 2 (the job's own error, in ``error.json``), 1
(anything else; the traceback goes to ``stderr.log`` for the operator).

With ``"executor": {"kind": "ray", ...}`` in ``run.json`` the child is the job's Ray driver: it connects to
the cluster (an ``error.json`` saying ``executor_unavailable`` is written before it tries, so that a connection
that ends the process still leaves a coded error), sends one task per missing frame and writes the frames
the tasks return, so the run's folder, its progress reports and the assembly stay here, as with the local
executor. SIGTERM (shutdown, cancel) cancels the tasks in flight before the child exits; if the child is
killed outright, Ray ends the tasks of a driver that has gone.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
import zipfile
from pathlib import Path

PROGRESS_FILE = "progress.json"
CHECKS_FILE = "checks.json"
ERROR_FILE = "error.json"
RUN_FILE = "run.json"
#: the most characters of a child's error message kept
ERROR_CHARS = 300
_PR_SET_PDEATHSIG = 1
#: environment variables a child keeps (everything else, API keys included, stays in the server)
CHILD_ENV = ("PATH", "PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "HOME", "LANG", "LC_ALL", "LC_CTYPE", "TMPDIR",
             "TZ", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LD_LIBRARY_PATH")


def child_env(env: dict[str, str] | None = None, ray: bool = False) -> dict[str, str]:
    """What a job's child is given of the server's environment: :data:`CHILD_ENV` only, and for a Ray job
    (``ray``) also the ``RAY_*`` variables (the cluster's authentication token, :func:`.jobs_ray.ray_env`)."""
    from .jobs_ray import ray_env

    env = os.environ if env is None else env
    return {**{k: env[k] for k in CHILD_ENV if k in env}, **(ray_env(env) if ray else {})}


def die_with_parent(parent: int) -> None:
    """Ask the kernel to SIGKILL this process when its parent dies; exit at once if it already has."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != parent:
        os._exit(1)


def _write_json(path: Path, obj: dict, durable: bool = True) -> None:
    from ..animation.files import atomic_write

    data = json.dumps(obj, sort_keys=True).encode()
    if durable:
        atomic_write(path, data)
        return
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def one_line(message: str, *paths: str) -> str:
    """``message`` on one line, at most :data:`ERROR_CHARS` characters, with the given server paths removed."""
    for p in sorted((p for p in paths if p), key=len, reverse=True):
        message = message.replace(p + os.sep, "").replace(p, "the job folder")
    text = " ".join(message.split())
    return text if len(text) <= ERROR_CHARS else text[: ERROR_CHARS - 1] + "\u2026"


def drop_damaged_frames(out: Path) -> list[int]:
    """Remove frame files that are not intact (unreadable zip or bad CRC) and temporary files; returns the
    removed frames' numbers."""
    frames = out / "frames"
    bad: list[int] = []
    if not frames.is_dir():
        return bad
    for p in sorted(frames.iterdir()):
        if p.name.startswith("."):
            p.unlink(missing_ok=True)
            continue
        if p.suffix != ".npz" or not p.stem.isdigit():
            continue
        try:
            with zipfile.ZipFile(p) as zf:
                ok = zf.testzip() is None and bool(zf.namelist())
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, RuntimeError):
            ok = False
        if not ok:
            p.unlink(missing_ok=True)
            bad.append(int(p.stem))
    return bad


def remove_temporaries(out: Path) -> None:
    """Temporary files (``.name.*.tmp``) an interrupted write left anywhere in the run's folder."""
    for p in out.rglob(".*.tmp"):
        p.unlink(missing_ok=True)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def output_checks(out: Path) -> dict:
    """``{file name: {"bytes", "sha256"}}`` of the run's single-file outputs (``sequence*`` in ``out``)."""
    checks = {}
    for p in sorted(out.glob("sequence*")):
        if p.is_file():
            checks[p.name] = {"bytes": p.stat().st_size, "sha256": _sha256(p)}
    return checks


def run(spec: dict) -> int:
    """Run one job from its ``run.json``; returns the exit status."""
    from ..animation import AnimateOptions, AnimationError, animate, load_motion
    from ..export.bundle import BundleError, load_bundle
    from .jobs_upload import NO_SPACE

    out = Path(spec["out"])
    folder = str(out.parent)
    error = out.parent / ERROR_FILE
    error.unlink(missing_ok=True)

    def fail(code: str, field: str | None, message: str) -> int:
        try:
            remove_temporaries(out)
            _write_json(error, {"code": code, "field": field, "message": one_line(message, folder, spec["bundle"])})
        except OSError:
            print(f"closet job: {message}", file=sys.stderr)
        return 2

    ex = spec.get("executor") or {"kind": "local"}
    try:
        drop_damaged_frames(out)
        b = load_bundle(spec["bundle"], threads=int(spec["threads"]))
        m = load_motion(spec["motion"], b, fps=spec["fps"], z_up=bool(spec["z_up"]), max_frames=int(spec["max_frames"]))
        o = spec["options"]
        opts = AnimateOptions(num_points=int(o["num_points"]), formats=tuple(o["formats"]), mesh=bool(o["mesh"]),
                              max_fit_residual_m=float(spec["max_fit_residual_m"]), threads=int(spec["threads"]),
                              up=o.get("up"), floor=bool(o.get("floor")), labels=bool(o.get("labels")))
        if ex["kind"] == "ray":
            opts.executor, opts.address = "ray", ex["address"]
            opts.workers, opts.threads = int(ex.get("workers", 0)), int(ex.get("cpus", 1))
            connect_ray(ex["address"], error)

        def progress(done: int, total: int) -> None:
            _write_json(out / PROGRESS_FILE, {"frames_done": done, "frames_total": total}, durable=False)

        animate(b, m, out, opts, progress=progress)
        _write_json(out / CHECKS_FILE, output_checks(out))
        shutil.rmtree(out / "frames", ignore_errors=True)  # the frame files are spent once the outputs are assembled
    except AnimationError as exc:
        field = "jobs_ray_address" if exc.field == "address" and ex["kind"] == "ray" else exc.field
        return fail(exc.code, field, str(exc))
    except (BundleError, FileNotFoundError) as exc:
        return fail("unavailable", None, f"the job's files are missing or unreadable: {exc}")
    except OSError as exc:
        if exc.errno in NO_SPACE:
            return fail("insufficient_storage", None, "the server ran out of disk space while writing the job")
        traceback.print_exc()
        return fail("internal_error", None, f"the job failed with an I/O error ({exc.strerror or exc})")
    return 0


def connect_ray(address: str, error: Path) -> None:
    """Connect this child to the Ray cluster at ``address`` as the job's driver. ``error`` holds a coded
    ``executor_unavailable`` error while it connects (``ray.init`` ends the process when it gives up on a
    cluster), removed once connected; a refused connection raises :class:`AnimationError`. From then on
    SIGTERM raises :class:`SystemExit` in the run, whose Ray executor then cancels its tasks."""
    from ..animation.run import ray_connect

    _write_json(error, {"code": "executor_unavailable", "field": "jobs_ray_address",
                        "message": f"the job's process ended while connecting to the Ray cluster at {address!r}"})
    ray_connect(address)
    error.unlink(missing_ok=True)
    signal.signal(signal.SIGTERM, _terminated)


def _terminated(signum, _frame) -> None:
    raise SystemExit(128 + signum)


def read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def read_progress(out: Path) -> int | None:
    """Frames the child reported done (``progress.json``), None when it has not reported."""
    p = read_json(out / PROGRESS_FILE)
    n = p.get("frames_done") if isinstance(p, dict) else None
    return n if isinstance(n, int) and n >= 0 else None


def signal_child(proc: subprocess.Popen, sig: int) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)  # the child leads its own process group (start_new_session)
        except (ProcessLookupError, PermissionError):
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                pass


def kill_orphan(pid: int, job_id: str) -> None:
    """A child left running by a server that died without its shutdown (recognised by its module and the
    job id on its command line) is killed before its job is queued again."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return
    if job_id.encode() not in cmdline or not (b"closet.service.jobs_child" in cmdline or b"closet.cli.animate" in cmdline):
        return
    logging.getLogger("closet.service.jobs").warning("jobs: killing child %d left over from a previous server (job %s)", pid, job_id)
    try:
        os.killpg(pid, signal.SIGKILL)
    except OSError:
        return
    for _ in range(200):
        if not Path(f"/proc/{pid}").exists():
            return
        time.sleep(0.01)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    spec = json.loads(Path(argv[0]).read_text())
    die_with_parent(int(spec["parent"]))
    try:
        return run(spec)
    except Exception:  # a bug: the traceback is for the operator, the job gets a short error
        traceback.print_exc()
        out = Path(spec["out"])
        try:
            _write_json(out.parent / ERROR_FILE, {"code": "internal_error", "field": None,
                                                  "message": "the animate run failed unexpectedly (see the "
                                                             "server's job log)"})
        except OSError:
            pass
        return 1


if __name__ == "__main__":  # pragma: no cover - run as the job's child
    sys.exit(main())
