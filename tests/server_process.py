"""A real ``closet serve`` process for the tests and benches that need one: a free port, starting it, waiting for
readiness, stopping."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

SERVE = [sys.executable, "-m", "closet.cli.serve"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 90) -> None:
    """Poll ``url``/readyz until it answers 200; RuntimeError (with the server's stderr) if the process exits
    or ``timeout`` seconds pass first."""
    import httpx

    t0 = time.time()
    while time.time() - t0 < timeout:
        if proc.poll() is not None:
            err = proc.stderr.read()[-2000:] if proc.stderr else ""
            raise RuntimeError(f"server exited with {proc.returncode}: {err}")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"server not ready in {timeout:g} s")


def stop(proc: subprocess.Popen, timeout: float = 30) -> None:
    """SIGTERM, then SIGKILL after ``timeout`` seconds."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()


def start(bundle, *args: str, env: dict | None = None, timeout: float = 90) -> tuple[subprocess.Popen, str]:
    """``closet serve --bundle BUNDLE ARGS`` on a free port at log level warning, ``env`` added to this process's
    environment; returns the process and its URL once it is ready (the process killed if it never is)."""
    port = free_port()
    proc = subprocess.Popen(SERVE + ["--bundle", str(bundle), "--port", str(port), "--log-level", "warning", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, timeout)
    except Exception:
        proc.kill()
        raise
    return proc, url
