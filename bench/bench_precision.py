"""Every runtime and precision of the default bundles, per 50K-point frame, side by side (issues 33 and 32).

    python bench/bench_precision.py [--bundle export/default/skirt ...] [--points 50000] [--rounds 9] [--threads 2]

For each bundle: onnxruntime fp32 (the reference, with the service's options), OpenVINO fp32, bf16 and int8 as
the bundle's manifest records them (``closet calibrate``; a reduced precision runs even where serving refuses
it, and the table says so). A frame is the posed body to clothed points (the encode and decode graphs). The
configurations run interleaved, one frame each per round over ``--rounds`` rounds, so that a background load
on shared cores falls on all of them alike; the table gives the median and the range. ``x GEMM floor``: the
frame's matmul FLOPs (torch's counter on the same network) over this machine's fp32 2048^3 matmul rate, timed
once in every round beside the frames. ``CPU ms``: the process's CPU time per frame, all threads.
Deviation: the largest and mean point distance from onnxruntime fp32 over the bench poses (the manifest's record
is over the held-out test clips). The header has the CPU, its ISA flags and the load average (``uptime``)
before and after.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from machine import cpu_info  # noqa: E402

POSES = ("walk", "squat", "arms_down")


def load_line() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f}, {five:.2f}, {fifteen:.2f}"


def frame_flops(bundle_path: Path, n: int, threads: int) -> float:
    """The matmul FLOPs of one frame of the bundle's network at ``n`` points (torch's counter, random weights)."""
    import copy

    import torch
    from bench_export import count_flops

    from closet.export.build import query_points
    from closet.export.bundle import load_bundle
    from closet.export.graphs import DecodeGraph, EncodeGraph, graph_activations_
    from closet.model.body import load_body_model
    from closet.model.body.pose import preset_poses
    from closet.model.network.closet import ClosetConfig, ClosetModel

    torch.set_num_threads(threads)
    b = load_bundle(bundle_path)
    body = load_body_model(str(b.path / "body.npz"))
    torch.manual_seed(0)
    # the FLOPs depend on the shapes alone, so random weights (and the body's skinning weights for a learned table) do
    model = ClosetModel(ClosetConfig.from_dict(b.manifest["network"]["config"]), body.rest_vertices, body.faces,
                        skin_weights=body.weights).eval()
    model = graph_activations_(copy.deepcopy(model).fuse_batchnorm_())
    fi, bary = query_points(model.template, model.faces, n)
    enc = EncodeGraph(model, body.weights, body.rest_joints[0]).eval()
    dec = DecodeGraph(model, fi, bary, 0).eval()
    v, A = (torch.as_tensor(x) for x in b.pose_to_body(preset_poses()["walk"]))
    with torch.no_grad():
        return count_flops(lambda: dec(*enc(v, A), torch.arange(n)), ())


def gemm(threads: int):
    """One fp32 2048^3 torch matmul (the floor's rate, timed in the rounds beside the frames) and its FLOPs."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    return (lambda: a @ b), 2 * 2048**3


def configurations(path: Path, threads: int) -> dict:
    """``runtime/precision`` -> (bundle or None, note): every configuration this machine can run."""
    from closet.export.bundle import load_bundle
    from closet.export.runtime_openvino import check_record, cpu_support, openvino_version, record_key, records

    ref = load_bundle(path, threads=threads, spinning=False)
    out = {"onnxruntime/fp32": (ref, "")}
    if openvino_version() is None:
        return out
    recs = records(ref.manifest)
    for prec in ("fp32", "bf16", "int8"):
        key = record_key("openvino", prec)
        if prec != "fp32" and key not in recs:
            out[key] = (None, "no accuracy record (closet calibrate)")
            continue
        if prec == "bf16" and cpu_support("bf16"):
            out[key] = (None, cpu_support("bf16"))
            continue
        b = load_bundle(path, verify=False, threads=threads, runtime="openvino", precision="fp32")
        b.run_as_recorded(prec)  # whether or not serving allows it
        why = check_record(recs.get(key)) if prec != "fp32" else None
        out[key] = (b, f"serving refuses it: {why}" if why else "")
    return out


def measure(path: Path, points: int, rounds: int, threads: int) -> dict:
    """Per configuration: median, min and max seconds per frame (interleaved rounds), and the deviation from
    onnxruntime fp32 over the bench poses."""
    from closet.export.runtime_openvino import record_key, records
    from closet.model.body.pose import preset_poses

    cfg = configurations(path, threads)
    ref = cfg["onnxruntime/fp32"][0]
    n = min(points, ref.max_points)
    presets = preset_poses()
    bodies = [ref.pose_to_body(presets[k]) for k in POSES]
    base = [ref.clothe(v, A, n) for v, A in bodies]
    rows = {}
    for key, (b, note) in cfg.items():
        if b is None:
            rows[key] = {"skipped": note}
            continue
        got = [b.clothe(v, A, n) for v, A in bodies]  # also the warm-up (compilation, per-point stage)
        d = np.concatenate([np.linalg.norm(g[0] - r[0], axis=-1).ravel() for g, r in zip(got, base)]) * 1e3
        rec = records(ref.manifest).get(key) or {}
        rows[key] = {"times": [], "cpu": [], "max_mm": float(d.max()), "mean_mm": float(d.mean()), "note": note,
                     "record": {k: rec[k] for k in ("max_mm", "mean_mm") if k in rec},
                     "layers": rec.get("layers"), "precisions": _precisions(b)}
    mm, mm_flops = gemm(threads)
    mm()
    rates = []
    for r in range(rounds):
        v, A = bodies[r % len(bodies)]
        t = time.perf_counter()
        mm()
        rates.append(mm_flops / (time.perf_counter() - t))
        for key, (b, _) in cfg.items():
            if b is None:
                continue
            t, c = time.perf_counter(), time.process_time()
            b.clothe(v, A, n)
            rows[key]["times"].append(time.perf_counter() - t)
            rows[key]["cpu"].append(time.process_time() - c)
    for row in rows.values():
        if "times" in row:
            row["s"], row["cpu_s"] = statistics.median(row["times"]), statistics.median(row["cpu"])
    return {"points": n, "rows": rows, "reference": record_key("onnxruntime", "fp32"),
            "gemm_rate": statistics.median(rates)}


def _precisions(b) -> str:
    if b.runtime != "openvino":
        return ""
    p = b.session("decode").runtime_precisions()
    return ", ".join(f"{k} {v}" for k, v in sorted(p.items()) if k in ("f32", "bf16", "u8", "i8"))


def table(results: dict, flops: dict) -> str:
    """The markdown table: wall time (median and range of the interleaved frames), the ratios, the process's CPU
    time per frame (all its threads: less sensitive than wall time to other jobs on the cores) and deviations."""
    lines = ["| bundle | runtime / precision | ms per frame, median (range) | x onnxruntime fp32 | x GEMM floor | "
             "CPU ms per frame (x onnxruntime fp32) | max / mean deviation (mm), bench poses | "
             "manifest record: max / mean (mm) | note |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, res in results.items():
        t0, c0 = res["rows"]["onnxruntime/fp32"]["s"], res["rows"]["onnxruntime/fp32"]["cpu_s"]
        floor = flops[name] / res["gemm_rate"]
        for key, r in res["rows"].items():
            if "s" not in r:
                lines.append(f"| {name} | {key} | n/a | | | | | | {r['skipped']} |")
                continue
            rec = r["record"]
            rec_s = f"{rec['max_mm']:.3f} / {rec['mean_mm']:.4f}" if rec else ""
            note = "; ".join(x for x in (r["note"], f"decoder layers by precision: {r['precisions']}" if r["precisions"] else "") if x)
            lines.append(f"| {name} | {key} | {r['s'] * 1e3:.1f} ({min(r['times']) * 1e3:.0f}-{max(r['times']) * 1e3:.0f}) | "
                         f"{r['s'] / t0:.2f} | {r['s'] / floor:.2f} | {r['cpu_s'] * 1e3:.0f} ({r['cpu_s'] / c0:.2f}) | "
                         f"{r['max_mm']:.3f} / {r['mean_mm']:.4f} | {rec_s} | {note} |")
    return "\n".join(lines) + "\n"


def parse_args(doc: str, argv: list[str] | None, rounds: int) -> argparse.Namespace:
    """The runtime benches' options: ``--bundle``, ``--points``, ``--rounds``, ``--threads``."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0], epilog=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", nargs="*", type=Path, default=None, help="default: the committed default bundles")
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--rounds", type=int, default=rounds)
    ap.add_argument("--threads", type=int, default=2)
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    a = parse_args(__doc__, argv, rounds=9)
    from closet.export.runtime_openvino import openvino_version
    from closet.service.settings import resolve_bundle_dirs

    dirs = resolve_bundle_dirs([str(x) for x in a.bundle or []])
    model, flags = cpu_info()
    start = load_line()
    results, flops = {}, {}
    for d in dirs:
        flops[d.name] = frame_flops(d, a.points, a.threads)
        results[d.name] = measure(d, a.points, a.rounds, a.threads)
        print(f"{d.name}: done ({load_line()})", file=sys.stderr)
    import onnxruntime

    head = (f"{time.strftime('%Y-%m-%d')}, {model}; ISA: {', '.join(flags) or 'none of the listed'}; {a.threads} threads; "
            f"onnxruntime {onnxruntime.__version__}, openvino {openvino_version()}; {a.points} points, {a.rounds} "
            f"interleaved rounds; {start} at the start, {load_line()} at the end.\n\n"
            f"```bash\npython bench/bench_precision.py {' '.join(argv if argv is not None else sys.argv[1:])}\n```\n\n")
    floor_line = "; ".join(f"{k} {f / 1e9:.1f} GFLOP per frame at {results[k]['gemm_rate'] / 1e9:.0f} GFLOP/s "
                           f"(floor {f / results[k]['gemm_rate'] * 1e3:.1f} ms)" for k, f in flops.items())
    print(head + table(results, flops) + f"\nGEMM floor (the fp32 2048^3 matmul timed in every round, median): {floor_line}.")


if __name__ == "__main__":
    main()
