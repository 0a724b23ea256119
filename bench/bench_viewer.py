"""Where the viewer's live frame goes: the server, the socket, the page's JavaScript and the drawing.

    python bench/bench_viewer.py [--points 10000,2000] [--seconds 8] [--rounds 2] [--bundle export/default]
                                 [--variants shipped,no-draw,...] [--small-variants socket,shipped,before]
                                 [--ready-timeout 900] [--json out.json]

One ``closet serve`` (the committed default bundles unless ``--bundle``, no jobs) and one headless Chromium (the
system browser, software WebGL, as ``tests/test_viewer.py`` drives it) on the same machine. Every variant runs for
``--seconds``, the variants interleaved round after round (``--rounds``), so load drift on a shared machine hits
them alike; the tables give the median over rounds. The variants:

* ``idle``: the page open and still (nothing moves): the browser's cost per second of doing nothing.
* ``socket``: the same closed loop without a browser, a Python WebSocket client (``bench_stream.run_client``):
  the server and the socket alone.
* ``shipped``: ``/viewer`` as served, with its default settings. A loop inside the page moves the ``rz`` slider
  of the left shoulder once per animation frame the way a drag does (the value set, an ``input`` event
  dispatched), so the poses take the page's real path: the slider handler, the newest-pose-wins send, the
  frame's parse, upload and render.
* ``no-draw``: the same with ``viewer.options.draw = false``: frames are received and parsed, never drawn.
* ``finish``: the same with ``viewer.options.finish = true``: every render waits until the drawing is done, so
  the render column is the drawing's whole cost (not only its submission).
* ``before``: the page's earlier settings (antialiased, drawing buffer preserved, one pose in flight), and one
  change from them at a time: ``aa-off`` (``?antialias=0``), ``no-preserve`` (``?preserve=0``) and
  ``two-in-flight`` (``viewer.options.inFlight = 2``).
* ``orbit``, ``orbit-before`` and ``orbit-no-preserve``: no socket; the page (as served, with the earlier
  settings, and without antialiasing nor a preserved drawing buffer) re-renders its last received cloud with the camera orbiting every animation
  frame (``viewer.orbit`` turned, ``viewer.redraw()``) and ``finish`` on: the render-only cost.

Columns: frames/s received; latency (pose sent to frame received, in the page or the client); server (the frame
header's ``server_ms``: pose arrival to frame encoded, queueing included) and compute (its ``compute_ms``);
transfer (latency minus server: the pose's and the frame's way through the socket and the page's queue); page JS
per frame (parse and copy into the point buffers); render per render (``renderer.render``, the buffer upload
included); renders/s; moves/s (slider moves or camera turns: the page's animation frames); and CPU time per
received frame of each process group, read from ``/proc``: the server, the page's renderer process, the GPU
process (SwiftShader draws on the CPU), the browser's other processes, and the drivers (this process and Playwright's). CPU time per frame is what decides the rate when the server and the
browser share the machine's cores: their sum over the core count is the shortest frame the machine sustains
(``idle`` gives the same per second, and ``cores busy`` is each variant's CPU time over its wall time).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

from machine import cpu  # noqa: E402

DEFAULT_BUNDLES = HERE.parent / "export" / "default"
JOINT = 15  # left shoulder in the page's joint list
GROUPS = ("server", "page", "gpu", "browser", "drivers")
TICK_MS = 1000.0 / os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Variant:
    """One way of running the live loop: ``kind`` socket (Python client), page (slider loop) or orbit (no
    socket); the page's URL query (drawing-buffer settings) and the ``viewer.options`` it sets."""

    name: str
    kind: str
    query: str = ""
    options: dict = field(default_factory=dict)


#: the page as it was before the trials: antialiased, drawing buffer preserved, one pose in flight
BEFORE = "antialias=1&preserve=1"
VARIANTS = {v.name: v for v in (
    Variant("idle", "idle"),
    Variant("socket", "socket"),
    Variant("shipped", "page"),
    Variant("no-draw", "page", options={"draw": False}),
    Variant("finish", "page", options={"finish": True}),
    Variant("before", "page", BEFORE, {"inFlight": 1}),
    Variant("aa-off", "page", "antialias=0&preserve=1", {"inFlight": 1}),
    Variant("no-preserve", "page", "antialias=1&preserve=0", {"inFlight": 1}),
    Variant("two-in-flight", "page", BEFORE, {"inFlight": 2}),
    Variant("orbit", "orbit", options={"finish": True}),
    Variant("orbit-before", "orbit", BEFORE, {"finish": True}),
    Variant("orbit-no-preserve", "orbit", "antialias=0&preserve=0", {"finish": True}),
)}

# ---- CPU time per process group ----------------------------------------------------------------------------------


def _procs() -> dict[int, tuple[int, str, float]]:
    """Every process: pid -> (parent pid, command line, CPU ms so far)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        rest = stat[stat.rindex(")") + 2 :].split()  # fields after the command name
        out[int(d.name)] = (int(rest[1]), cmd, (int(rest[11]) + int(rest[12])) * TICK_MS)
    return out


def _group(cmd: str) -> str:
    if "chromium" not in cmd:
        return "drivers"
    if "--type=renderer" in cmd:
        return "page"
    if "--type=gpu-process" in cmd:
        return "gpu"
    return "browser"


def cpu_split(server_pid: int) -> dict[int, tuple[str, float]]:
    """CPU ms so far of this process and each of its descendants, with its group: the server's tree, Chromium's
    renderer, GPU and other processes, and the drivers (this process, Playwright's)."""
    procs = _procs()
    kids: dict[int, list[int]] = {}
    for pid, (ppid, _, _) in procs.items():
        kids.setdefault(ppid, []).append(pid)

    def tree(root: int) -> set[int]:
        seen, todo = set(), [root]
        while todo:
            p = todo.pop()
            if p in procs and p not in seen:
                seen.add(p)
                todo += kids.get(p, [])
        return seen

    server = tree(server_pid)
    return {pid: ("server" if pid in server else _group(procs[pid][1]), procs[pid][2]) for pid in tree(os.getpid())}


def cpu_used(before: dict, after: dict) -> dict[str, float]:
    """CPU ms by group between two :func:`cpu_split` reads, over the processes alive at the second (one that
    ended in between, such as a closed page's renderer, takes its time with it)."""
    out = dict.fromkeys(GROUPS, 0.0)
    for pid, (group, ms) in after.items():
        out[group] += ms - (before[pid][1] if pid in before else 0.0)
    return out


# ---- the page -------------------------------------------------------------------------------------------------------
DRIVE = """async ({seconds, joint, kind}) => {
  // once per animation frame: the rz slider moves as a drag moves it (page), or the camera turns (orbit), or
  // nothing happens (idle)
  const v = window.viewer, el = document.getElementById("rz"), j = document.getElementById("joint");
  if (j.value !== String(joint)) { j.value = String(joint); j.dispatchEvent(new Event("change")); }
  const t0 = performance.now();
  let moves = 0;
  for (let k = 1; performance.now() - t0 < seconds * 1000; k++) {
    await new Promise((r) => requestAnimationFrame(r));
    if (kind === "orbit") { v.orbit.theta += 0.02; v.redraw(); }
    else if (kind === "page") { el.value = String(1.3 * Math.sin(k / 15)); el.dispatchEvent(new Event("input")); }
    moves = k;
  }
  const until = performance.now() + 5000; // the poses still on their way
  while ((v.state.inFlight > 0 || v.state.dirty) && performance.now() < until)
    await new Promise((r) => setTimeout(r, 5));
  return {wall: performance.now() - t0, moves};
}"""
SNAP = "() => ({...window.viewer.stats, timing: {...window.viewer.stats.timing}})"


def open_page(browser, url: str, v: Variant, points: int):
    """A fresh page of ``v`` (its query and options), live at ``points`` points, first frame drawn."""
    ctx = browser.new_context(viewport={"width": 1200, "height": 800})
    pg = ctx.new_page()
    pg.errors = []
    # the server runs without jobs: the page's job list answers 404, which the page expects
    pg.on("console", lambda m: pg.errors.append(m.text) if m.type == "error" and "404" not in m.text else None)
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    pg.goto(f"{url}/viewer" + (f"?{v.query}" if v.query else ""))
    pg.wait_for_function("() => window.viewer.stats.drawn > 0 && window.viewer.presets !== undefined",
                         timeout=300_000)
    if pg.input_value("#points") != str(points):
        pg.select_option("#points", str(points))
        pg.wait_for_function(f"() => window.viewer.state.labelsFor === {points}", timeout=300_000)
    pg.evaluate("(o) => Object.assign(window.viewer.options, o)", v.options)
    return ctx, pg


def run_page(browser, url: str, server_pid: int, v: Variant, points: int, seconds: float) -> dict:
    ctx, pg = open_page(browser, url, v, points)
    try:
        pg.evaluate(DRIVE, {"seconds": 1.0, "joint": JOINT, "kind": v.kind})  # warm-up
        s0, c0 = pg.evaluate(SNAP), cpu_split(server_pid)
        drove = pg.evaluate(DRIVE, {"seconds": seconds, "joint": JOINT, "kind": v.kind})
        s1, c1 = pg.evaluate(SNAP), cpu_split(server_pid)
        if pg.errors:
            raise RuntimeError(f"{v.name}: the page logged errors: {pg.errors[:3]}")
    finally:
        ctx.close()
    t0, t1 = s0["timing"], s1["timing"]
    frames = t1["frames"] - t0["frames"]
    renders = t1["renders"] - t0["renders"]
    wall_ms = drove["wall"]
    per = {"page": max(1, frames), "orbit": max(1, renders), "idle": wall_ms / 1e3}[v.kind]
    used = cpu_used(c0, c1)
    return {"moves": drove["moves"] * 1e3 / wall_ms if v.kind != "idle" else None, "frames": frames,
            "fps": frames * 1e3 / wall_ms, "renders": renders, "rps": renders * 1e3 / wall_ms,
            "busy": sum(used.values()) / wall_ms, "render_ms": (t1["renderMs"] - t0["renderMs"]) / max(1, renders),
            "dropped": s1["dropped"] - s0["dropped"], "cpu": {g: used[g] / per for g in GROUPS},
            **{k: (t1[k] - t0[k]) / frames if frames else None
               for k in ("latencyMs", "serverMs", "computeMs", "frameJsMs")}}


def run_socket(url: str, server_pid: int, points: int, seconds: float, outfit: str) -> dict:
    """The Python client's closed loop (in a thread of its own: Playwright's loop owns this one)."""
    import asyncio

    from bench_stream import run_client

    ws = url.replace("http://", "ws://") + f"/v1/outfits/{outfit}/stream"
    out: dict = {}
    c0, t0 = cpu_split(server_pid), time.perf_counter()
    th = threading.Thread(target=lambda: out.update(asyncio.run(run_client(ws, points, seconds, None))))
    th.start()
    th.join()
    c1, wall = cpu_split(server_pid), time.perf_counter() - t0
    frames, used = max(1, out["frames"]), cpu_used(c0, c1)
    return {"frames": out["frames"], "fps": out["fps"], "latencyMs": out["p50"], "dropped": out["dropped"],
            "busy": sum(used.values()) / wall / 1e3, "cpu": {g: used[g] / frames for g in GROUPS}}


# ---- the table ---------------------------------------------------------------------------------------------------
def _med(rows: list[dict], key: str, sub: str | None = None) -> float | None:
    vals = [(r[key][sub] if sub else r.get(key)) for r in rows]
    vals = [x for x in vals if x is not None]
    return statistics.median(vals) if vals else None


def _f(x: float | None, fmt: str = ".1f") -> str:
    return "–" if x is None else format(x, fmt)


def print_table(results: dict, points: int, seconds: float, rounds: int) -> None:
    print(f"\n### The viewer's live frame at {points:,} points (headless Chromium, SwiftShader WebGL; {seconds:g} s "
          f"per variant, median of {rounds} interleaved rounds)\n")
    print("| variant | frames/s | latency (ms) | server (compute) (ms) | transfer (ms) | page JS / frame (ms) | "
          "render / render (ms) | renders/s | moves/s | CPU ms per frame: server + page + GPU + browser + drivers = total | "
          "cores busy | frames | dropped |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        lat, srv, comp = _med(rows, "latencyMs"), _med(rows, "serverMs"), _med(rows, "computeMs")
        tr = None if lat is None or srv is None else lat - srv
        c = {g: _med(rows, "cpu", g) for g in GROUPS}
        cpu_txt = " + ".join(f"{c[g]:.1f}" for g in GROUPS) + f" = {sum(c.values()):.1f}"
        per = {"orbit": " per render", "idle": " per second"}.get(VARIANTS[name].kind, "")
        print(f"| {name} | {_f(_med(rows, 'fps'))} | {_f(lat)} | {_f(srv)} ({_f(comp)}) | {_f(tr)} | "
              f"{_f(_med(rows, 'frameJsMs'), '.2f')} | {_f(_med(rows, 'render_ms'), '.2f')} | "
              f"{_f(_med(rows, 'rps'))} | {_f(_med(rows, 'moves'))} | {cpu_txt}{per} | {_f(_med(rows, 'busy'), '.2f')} | "
              f"{sum(r['frames'] for r in rows)} | {_f(_med(rows, 'dropped'), '.0f')} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLES, help="as closet serve --bundle")
    ap.add_argument("--outfit", default="skirt", help="the outfit the page and the client pose")
    ap.add_argument("--points", default="10000,2000", help="comma-separated point counts")
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds per variant and round")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated, of: {', '.join(VARIANTS)}")
    ap.add_argument("--small-variants", default="socket,shipped,before",
                    help="the variants run at the point counts after the first")
    ap.add_argument("--ready-timeout", type=float, default=900.0, help="seconds the server may take to start")
    ap.add_argument("--json", type=Path, default=None, help="also write every round's numbers here")
    a = ap.parse_args()

    from playwright.sync_api import sync_playwright
    from server_process import start, stop
    from test_viewer import CHROMIUM, CHROMIUM_ARGS

    if CHROMIUM is None:
        sys.exit("no system chromium (apt-get install chromium)")
    counts = [int(x) for x in a.points.split(",")]
    everything: dict = {}
    proc, url = start(a.bundle, "--no-jobs", timeout=a.ready_timeout)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
            pid = proc.pid
            for i, n in enumerate(counts):
                names = (a.variants if i == 0 else a.small_variants).split(",")
                results: dict[str, list[dict]] = {k: [] for k in names}
                for _ in range(a.rounds):
                    for k in names:
                        v = VARIANTS[k]
                        results[k].append(run_socket(url, pid, n, a.seconds, a.outfit) if v.kind == "socket"
                                          else run_page(browser, url, pid, v, n, a.seconds))
                everything[n] = results
                print_table(results, n, a.seconds, a.rounds)
            browser.close()
    finally:
        stop(proc)
    load = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"\nCPU: {cpu()}; {os.cpu_count()} cores; load average {load} at the end")
    if a.json:
        a.json.write_text(json.dumps(everything, indent=1))


if __name__ == "__main__":
    main()
