"""Ray for the jobs API: what a job's child needs to run its frames on a Ray cluster, and a cluster of several
Ray nodes on this one machine for the tests and the benchmark.

The executor itself is :func:`closet.animation.run.ray_connect` and its Ray tasks (one per frame, results
written by the job's child, the Ray driver); this module holds what the service adds around it:

* :func:`ray_installed`: whether the ``ray`` extra is here (without importing ray, which takes a second);
* :func:`ray_env`: the ``RAY_*`` variables a Ray job's child is given (the cluster's authentication token
  above all: a cluster with token authentication, Ray 2.61's default, refuses drivers without it);
* :class:`LocalRayCluster`: a head node that computes nothing and worker nodes of a few CPUs each, each
  started by ``ray start`` in its own process group and stopped by signalling exactly those groups (``ray
  stop`` stops every Ray of the machine's user, other people's included).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Ray worker processes that are the node's own agents, not a job's workers
AGENT_TITLES = ("ray::DashboardAgent", "ray::RuntimeEnvAgent")
#: the most seconds one ``ray start`` may take (a loaded 2-core machine takes 10-60 s for a head)
START_TIMEOUT_S = 180.0
#: how many times a node is started before the cluster gives up
START_TRIES = 3


def ray_installed() -> bool:
    """Whether the ``ray`` extra is installed (``closet.model.extras``; ray is not imported)."""
    from ..model.extras import missing_modules

    return not missing_modules("ray")


def ray_env(env: dict[str, str] | None = None) -> dict[str, str]:
    """The ``RAY_*`` variables of ``env`` (default: this process's): what a Ray job's child needs of the
    server's environment to reach the cluster (``RAY_AUTH_TOKEN_PATH`` or ``RAY_AUTH_TOKEN``,
    ``RAY_AUTH_MODE``) and any other Ray setting the operator gave the server."""
    env = os.environ if env is None else env
    return {k: v for k, v in env.items() if k.startswith("RAY_")}


def free_port() -> int:
    """A TCP port that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _ray_cli() -> list[str]:
    exe = Path(sys.executable).with_name("ray")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "ray.scripts.scripts"]


def _stat(pid: int) -> tuple[str, int, int] | None:
    """``(state, ppid, pgid)`` of a process (None when it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) ": state ppid pgrp ...
    return fields[0], int(fields[1]), int(fields[2])


def _kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL a ``ray start`` that failed and everything in its process group, and reap it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except OSError:
        pass
    proc.wait()


def _argv(pid: int) -> list[str]:
    """A process's command line (a Ray worker's title is its first word, padded with NULs)."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a]


class LocalRayCluster:
    """A Ray cluster of ``nodes`` worker nodes of ``cpus`` CPUs each on this machine, with a head node of no
    CPUs (so that frames run on the worker nodes only, as on a real cluster whose head schedules).

    Everything lives in one short temporary folder (Ray's socket paths must stay under 107 characters, so it
    is made under ``/tmp`` rather than a test's deep ``tmp_path``): Ray's session, the authentication token
    (``RAY_AUTH_TOKEN_PATH`` in :attr:`env`, which drivers need too) and the nodes' ``TMPDIR`` (where the
    workers cache the bundles they are sent). :meth:`stop` ends every process of the cluster and removes
    the folder. Use as a context manager."""

    def __init__(self, nodes: int = 1, cpus: int = 1, object_store_bytes: int = 100 * 1024 * 1024):
        self.nodes, self.cpus, self.object_store_bytes = nodes, cpus, object_store_bytes
        self.root: Path | None = None
        self.address: str | None = None
        self.procs: list[subprocess.Popen] = []  # one `ray start --block` per node, each its own process group
        self.env: dict[str, str] = {}

    def __enter__(self) -> LocalRayCluster:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc) -> None:
        self.stop()

    def _ray_start(self, args: list[str], tries: int = START_TRIES) -> None:
        """``ray start ARGS --block`` in its own process group, its output in the cluster's folder; returns once
        it reports its node running. Blocking keeps the node's processes children of that ``ray start``, which
        reaps them when it stops. A start that fails (Ray gives a node 30 s to register, which a loaded machine
        can miss) is cleared away, its whole process group killed, and tried again."""
        env = {**os.environ, **self.env, "RAY_USAGE_STATS_ENABLED": "0"}
        for attempt in range(1, tries + 1):
            log = self.root / f"ray-start-{len(self.procs)}-{attempt}.log"
            with open(log, "wb") as fh:
                proc = subprocess.Popen([*_ray_cli(), "start", *args, "--block", "--disable-usage-stats"], env=env,
                                        stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                        start_new_session=True)
            deadline = time.monotonic() + START_TIMEOUT_S
            while b"Ray runtime started" not in log.read_bytes():
                if proc.poll() is not None or time.monotonic() > deadline:
                    break
                time.sleep(0.1)
            else:
                self.procs.append(proc)
                return
            _kill_group(proc)
            if attempt == tries:
                text = log.read_bytes().decode(errors="replace")[-1500:]
                raise RuntimeError(f"ray start failed {tries} times; the last: {text}")

    def start(self) -> LocalRayCluster:
        """Start the head, then the worker nodes (each ``ray start`` returns once its node is up)."""
        self.root = Path(tempfile.mkdtemp(prefix="closet-ray-", dir="/tmp" if Path("/tmp").is_dir() else None))
        token = self.root / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        (self.root / "tmp").mkdir()
        self.env = {"RAY_AUTH_TOKEN_PATH": str(token), "TMPDIR": str(self.root / "tmp")}
        port = free_port()
        self._ray_start(["--head", f"--port={port}", "--num-cpus=0", f"--temp-dir={self.root / 'ray'}",
                         "--include-dashboard=false", f"--dashboard-port={free_port()}",
                         f"--object-store-memory={self.object_store_bytes}"])
        self.address = (self.root / "ray" / "ray_current_cluster").read_text().strip()
        for _ in range(self.nodes):
            self.add_node(self.cpus)
        return self

    def add_node(self, cpus: int | None = None) -> None:
        """One more worker node of ``cpus`` CPUs (default: the cluster's)."""
        self._ray_start([f"--address={self.address}", f"--num-cpus={cpus or self.cpus}",
                         f"--dashboard-agent-listen-port={free_port()}", f"--dashboard-agent-grpc-port={free_port()}",
                         f"--object-store-memory={self.object_store_bytes}"])

    def driver_env(self) -> dict[str, str]:
        """What a driver of this cluster needs in its environment (the token's path)."""
        return {"RAY_AUTH_TOKEN_PATH": self.env["RAY_AUTH_TOKEN_PATH"]}

    def processes(self) -> list[int]:
        """Every live process of the cluster: those in its ``ray start`` process groups and their children."""
        groups = {p.pid for p in self.procs}
        procs = {int(d.name): st for d in Path("/proc").iterdir() if d.name.isdigit() and (st := _stat(int(d.name)))}
        found = {p for p, (_, _, g) in procs.items() if g in groups}
        while more := {p for p, (_, pp, _) in procs.items() if pp in found and p not in found}:
            found |= more
        return sorted(p for p in found if procs[p][0] != "Z")

    def worker_pids(self) -> list[int]:
        """The cluster's Ray worker processes, the ones that run jobs' tasks: those still starting
        (``default_worker.py`` on their command line) and those running (a ``ray::...`` title other than the
        nodes' agents')."""
        out = []
        for p in self.processes():
            argv = _argv(p)
            title = argv[0] if argv else ""
            if any(a.endswith("workers/default_worker.py") for a in argv[:3]) or (
                    title.startswith("ray::") and not title.startswith(AGENT_TITLES)):
                out.append(p)
        return out

    def stop(self, grace_s: float = 20.0) -> None:
        """Stop the nodes (worker nodes first): SIGTERM to each ``ray start``, which shuts its node down and
        reaps its processes; SIGKILL to whatever of the cluster is left after ``grace_s``. Removes the folder."""
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for proc in reversed(self.procs):
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.processes():
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        self.procs = []
        if self.root is not None:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None
