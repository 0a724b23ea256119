"""What the openvino runtime's own levers give at bf16, side by side with onnxruntime fp32 (issue 33).

    python bench/openvino_levers.py [--bundle export/default/skirt ...] [--points 50000] [--rounds 15] [--threads 2]

Per default bundle, frames from the posed body (the encode and decode graphs) at 50K points, interleaved one
frame each per round over ``--rounds`` rounds (the three bench poses in turn), median and range, and the
process's CPU time per frame:

* ``onnxruntime fp32``: the reference, the service's options;
* ``openvino bf16, every graph``: the manifest's bf16 record with the body and encode graphs on OpenVINO too and
  the decoder's input-layer GEMM split by OpenVINO's own kernel (the runtime before these levers);
* ``openvino bf16``: the runtime as it serves (only the decoder on OpenVINO, the GEMM split into one per part);
* ``openvino bf16, ReLU for SiLU`` (speed only): the same with every SiLU of the decoder replaced by ReLU in
  OpenVINO's graph: the trained weights then give wrong points, so it has no deviation; it measures what a
  decoder trained with ReLU would run at, the activation being the bf16 layers' largest cost besides the
  dot products.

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


def relu_for_silu(model) -> int:
    """Replace every Swish (SiLU) of ``model`` by a ReLU of the same input, in place; returns how many."""
    import openvino.opset13 as ops

    done = 0
    for op in model.get_ordered_ops():
        if op.get_type_name() == "Swish":
            r = ops.relu(op.input_value(0))
            r.set_friendly_name(f"{op.get_friendly_name()}/relu")
            for t in list(op.output(0).get_target_inputs()):
                t.replace_source_output(r.output(0))
            done += 1
    model.validate_nodes_and_infer_types()
    return done


def configurations(path: Path, threads: int) -> dict:
    """Name -> (bundle with its sessions open, whether its points are comparable)."""
    from closet.export import bundle as bundle_mod
    from closet.export import runtime_openvino as rov
    from closet.export.bundle import load_bundle

    def opened(precision: str = "fp32", graphs: tuple[str, ...] | None = None, split=None):
        b = load_bundle(path, verify=False, threads=threads, spinning=False,
                        runtime="onnxruntime" if precision == "fp32" else "openvino", precision=precision)
        keep = bundle_mod.OPENVINO_GRAPHS, rov.split_matmul_outputs
        bundle_mod.OPENVINO_GRAPHS = graphs or keep[0]
        rov.split_matmul_outputs = split or keep[1]
        try:
            b.open_sessions()  # the sessions are made now, with the lever in place
        finally:
            bundle_mod.OPENVINO_GRAPHS, rov.split_matmul_outputs = keep
        return b

    split = rov.split_matmul_outputs

    def no_split(model) -> int:  # the decoder as OpenVINO reads it, its input-layer GEMM's output split by OpenVINO
        return 0

    def split_then_relu(model) -> int:  # the serving graph with ReLU in place of SiLU
        done = split(model)
        relu_for_silu(model)
        return done

    return {"onnxruntime fp32": (opened(), True),
            "openvino bf16, every graph": (opened("bf16", ("body", "encode", "decode"), no_split), True),
            "openvino bf16": (opened("bf16"), True),
            "openvino bf16, ReLU for SiLU": (opened("bf16", None, split_then_relu), False)}


def measure(path: Path, points: int, rounds: int, threads: int) -> dict:
    from closet.model.body.pose import preset_poses

    cfg = configurations(path, threads)
    ref = cfg["onnxruntime fp32"][0]
    bodies = [ref.pose_to_body(preset_poses()[k]) for k in POSES]
    base = [ref.clothe(v, A, points)[0] for v, A in bodies]
    rows = {}
    for name, (b, comparable) in cfg.items():
        got = [b.clothe(v, A, points)[0] for v, A in bodies]  # also the warm-up
        dev = max(float(np.linalg.norm(g - r, axis=-1).max()) for g, r in zip(got, base)) * 1e3
        rows[name] = {"times": [], "cpu": [], "max_mm": dev if comparable else None}
    for i in range(rounds):
        v, A = bodies[i % len(bodies)]
        for name, (b, _) in cfg.items():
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
            dev = "(other weights' points)" if r["max_mm"] is None else f"{r['max_mm']:.3f}"
            lines.append(f"| {bundle} | {name} | {t * 1e3:.1f} ({min(r['times']) * 1e3:.0f}-{max(r['times']) * 1e3:.0f}) | "
                         f"{t / t0:.2f} | {c * 1e3:.0f} ({c / c0:.2f}) | {dev} |")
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
