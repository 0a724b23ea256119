"""Animation throughput: frames/s of `closet animate` for 1 and 2 local workers and for Ray, against the
single-frame rate (one worker, one onnxruntime thread), at two clip lengths (linear in frames?).

    python bench/bench_animate.py                      # default skirt, 10K points, 100 and 1000 frames
    python bench/bench_animate.py --frames 100 --num-points 2000

Prints the CPU and a markdown table; ratios are measured side by side in one run. The target is
``workers x single-frame rate x 0.85`` for as many workers as cores.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from machine import cpu

from closet.animation import AnimateOptions, MotionInput, animate
from closet.export.bundle import load_bundle
from closet.model.body.sequence import loop_motion
from closet.model.data.motions import load_deepmimic


def timed_run(bundle_path: str, motion: MotionInput, opts: AnimateOptions, threads: int | None = None) -> float:
    """Seconds for a fresh run (outputs npz only)."""
    out = Path(tempfile.mkdtemp(prefix="bench-anim-"))
    try:
        b = load_bundle(bundle_path, threads=threads or 0)
        t0 = time.perf_counter()
        animate(b, motion, out / "run", opts)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default="export/default/skirt")
    ap.add_argument("--num-points", type=int, default=10_000)
    ap.add_argument("--frames", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--no-local", action="store_true", help="only the single-frame rate and Ray")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    walk = load_deepmimic("walk", fps=30)
    print(f"CPU: {cpu()}; {cores} cores; bundle {a.bundle}; {a.num_points} points per frame")
    print("| frames | executor | workers | seconds | frames/s | x single-frame rate | target |\n|---|---|---|---|---|---|---|")
    for T in a.frames:
        m = loop_motion(walk, (T - 1) / 30.0)
        motion = MotionInput(m.name, m.fps, pose=m.pose)
        base = timed_run(a.bundle, motion, AnimateOptions(num_points=a.num_points), threads=1)
        rate = T / base
        rows = [("single frame (1 thread)", 1, base)]
        if not a.no_local:
            rows.append(("local", 1, timed_run(a.bundle, motion, AnimateOptions(num_points=a.num_points))))
            rows.append(("local", cores, timed_run(a.bundle, motion, AnimateOptions(num_points=a.num_points,
                                                                                       workers=cores))))
        if not a.no_ray:
            rows.append(("ray", cores, timed_run(a.bundle, motion, AnimateOptions(num_points=a.num_points, workers=cores,
                                                                                     executor="ray"))))
        for name, w, s in rows:
            target = f"{0.85 * w:.2f}" if name != "single frame (1 thread)" and w > 1 else ""
            print(f"| {T} | {name} | {w} | {s:.1f} | {T / s:.2f} | {T / s / rate:.2f} | {target} |")


if __name__ == "__main__":
    main()
