"""What the openvino runtime's own levers give at bf16, side by side with onnxruntime fp32 (issue 33).

    python bench/openvino_levers.py [--bundle export/default/skirt ...] [--points 50000] [--rounds 15] [--threads 2]

Per default bundle, frames from the posed body (the encode and decode graphs) at 50K points, interleaved one
frame each per round over ``--rounds`` rounds (the three bench poses in turn), median and range, and the
process's CPU time per frame:

* ``onnxruntime fp32``: the reference, the service's options;
* ``openvino bf16, no levers``: the manifest's bf16 record with the body and encode graphs on OpenVINO too, the
  decoder's input-layer GEMM split by OpenVINO's own kernel, and the decoder as one compile of its dynamic shapes
  whose per-point outputs are read-only arrays (which OpenVINO copies on every run);
* ``openvino bf16, dynamic shapes``: only the decoder on OpenVINO and the GEMM split into one per part, but still
  the one dynamic compile with read-only per-point arrays;
* ``openvino bf16``: the runtime as it serves (a static compile per input shape, the per-point outputs kept as
  OpenVINO tensors).

The deviation is the largest point distance from onnxruntime fp32 over the bench poses. The header has the CPU,
its ISA flags and the load average before and after. Needs the openvino extra and a CPU with bf16 dot products.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_precision import POSES, load_line, parse_args  # noqa: E402
from machine import cpu_info  # noqa: E402


def dynamic_session_class(rov):
    """:class:`OpenVINOSession` as it ran before its static compiles: one compile of the graph's dynamic shapes for
    every input, and the per-point outputs kept as read-only arrays."""

    class DynamicSession(rov.OpenVINOSession):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self._arrays: dict[int, tuple] = {}

        def _compiled(self, feed: dict):
            return super()._compiled({})  # one key: the graph as read

        def _per_point(self, req, compiled, keys_in, keys_out, values) -> dict:
            tensors = super()._per_point(req, compiled, keys_in, keys_out, values)  # the kept ones: the same objects
            hit = self._arrays.get(id(tensors))
            if hit is None or hit[0] is not tensors:
                hit = self._arrays[id(tensors)] = (tensors, {k: _read_only(t.data) for k, t in tensors.items()})
            return hit[1]

    return DynamicSession


def _read_only(a: np.ndarray) -> np.ndarray:
    a = a.view()
    a.flags.writeable = False
    return a


def configurations(path: Path, threads: int) -> dict:
    """Name -> bundle with its sessions open, each with its levers in place."""
    from closet.export import bundle as bundle_mod
    from closet.export import runtime_openvino as rov
    from closet.export.bundle import load_bundle

    def opened(precision: str = "fp32", graphs: tuple[str, ...] | None = None, split=None, session=None):
        b = load_bundle(path, verify=False, threads=threads, spinning=False,
                        runtime="onnxruntime" if precision == "fp32" else "openvino", precision=precision)
        keep = bundle_mod.OPENVINO_GRAPHS, rov.split_matmul_outputs, rov.OpenVINOSession
        bundle_mod.OPENVINO_GRAPHS = graphs or keep[0]
        rov.split_matmul_outputs = split or keep[1]
        rov.OpenVINOSession = session or keep[2]
        try:
            b.open_sessions()  # the sessions are made now, with the levers in place
        finally:
            bundle_mod.OPENVINO_GRAPHS, rov.split_matmul_outputs, rov.OpenVINOSession = keep
        return b

    def no_split(model) -> int:  # the decoder as OpenVINO reads it, its input-layer GEMM's output split by OpenVINO
        return 0

    dynamic = dynamic_session_class(rov)
    return {"onnxruntime fp32": opened(),
            "openvino bf16, no levers": opened("bf16", ("body", "encode", "decode"), no_split, dynamic),
            "openvino bf16, dynamic shapes": opened("bf16", None, None, dynamic),
            "openvino bf16": opened("bf16")}


def measure(path: Path, points: int, rounds: int, threads: int) -> dict:
    from closet.model.body.pose import preset_poses

    cfg = configurations(path, threads)
    ref = cfg["onnxruntime fp32"]
    bodies = [ref.pose_to_body(preset_poses()[k]) for k in POSES]
    base = [ref.clothe(v, A, points)[0] for v, A in bodies]
    rows = {}
    for name, b in cfg.items():
        got = [b.clothe(v, A, points)[0] for v, A in bodies]  # also the warm-up
        dev = max(float(np.linalg.norm(g - r, axis=-1).max()) for g, r in zip(got, base)) * 1e3
        rows[name] = {"times": [], "cpu": [], "max_mm": dev}
    for i in range(rounds):
        v, A = bodies[i % len(bodies)]
        for name, b in cfg.items():
            t, c = time.perf_counter(), time.process_time()
            b.clothe(v, A, points)
            rows[name]["times"].append(time.perf_counter() - t)
            rows[name]["cpu"].append(time.process_time() - c)
    return rows


def table(results: dict) -> str:
    lines = ["| bundle | configuration | ms per frame, median (range) | x onnxruntime fp32 | CPU ms per frame (x) | "
             "max deviation (mm) |", "|---|---|---|---|---|---|"]
    for bundle, rows in results.items():
        t0, c0 = (statistics.median(rows["onnxruntime fp32"][k]) for k in ("times", "cpu"))
        for name, r in rows.items():
            t, c = statistics.median(r["times"]), statistics.median(r["cpu"])
            lines.append(f"| {bundle} | {name} | {t * 1e3:.1f} ({min(r['times']) * 1e3:.0f}-{max(r['times']) * 1e3:.0f}) | "
                         f"{t / t0:.2f} | {c * 1e3:.0f} ({c / c0:.2f}) | {r['max_mm']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    a = parse_args(__doc__, argv, rounds=15)
    from closet.export.runtime_openvino import cpu_support, openvino_version, require_openvino
    from closet.service.settings import resolve_bundle_dirs

    require_openvino("bench/openvino_levers.py")
    if cpu_support("bf16"):
        sys.exit(f"bench/openvino_levers.py: {cpu_support('bf16')}")
    dirs = resolve_bundle_dirs([str(x) for x in a.bundle or []])
    model, flags = cpu_info()
    start = load_line()
    results = {}
    for d in dirs:
        results[d.name] = measure(d, a.points, a.rounds, a.threads)
        print(f"{d.name}: done ({load_line()})", file=sys.stderr)
    import onnxruntime

    print(f"{time.strftime('%Y-%m-%d')}, {model}; ISA: {', '.join(flags) or 'none of the listed'}; {a.threads} threads; "
          f"onnxruntime {onnxruntime.__version__}, openvino {openvino_version()}; {a.points} points, {a.rounds} "
          f"interleaved rounds; {start} at the start, {load_line()} at the end.\n\n"
          f"```bash\npython bench/openvino_levers.py {' '.join(argv if argv is not None else sys.argv[1:])}\n```\n\n"
          + table(results))


if __name__ == "__main__":
    main()
