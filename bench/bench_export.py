"""Per-frame inference time at 50K points: eager vs the torch.export twins vs onnxruntime, baked vs unbaked, and the
floor given by the model's FLOPs over this machine's measured fp32 matmul rate. Prints one table of
ratios measured side by side in one run.

    python bench/bench_export.py [--checkpoint runs/skirt/last.pt] [--network paper|small] [--points 50000]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch


def timeit(fn, repeat: int = 5, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def matmul_rate(n: int = 2048, repeat: int = 5) -> float:
    """Measured fp32 GEMM rate (FLOP/s) with the current torch thread count."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = timeit(lambda: a @ b, repeat)
    return 2 * n**3 / t


def count_flops(module, args) -> float:
    """FLOPs (2 x MACs) of the matmul-like ops in one forward, from torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc, torch.no_grad():
        module(*args)
    return float(fc.get_total_flops())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=None, help="trained checkpoint; default: a random network")
    ap.add_argument("--network", default="paper", choices=["paper", "small"], help="size of the random network")
    ap.add_argument("--body", default="anny")
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from closet.export.build import export_bundle, query_points
    from closet.export.bundle import load_bundle
    from closet.export.graphs import ClotheGraph, UnbakedGraph, graph_activations_
    from closet.model.body import load_body_model
    from closet.model.body.pose import SMPLXPose
    from closet.model.network.closet import ClosetConfig, ClosetModel
    from closet.model.train.trainer import load_checkpoint_model

    if args.checkpoint:
        model, _, body = load_checkpoint_model(args.checkpoint)
    else:
        body = load_body_model(args.body)
        cfg = ClosetConfig() if args.network == "paper" else ClosetConfig.small()
        model = ClosetModel(cfg, body.rest_vertices, body.faces).eval()
    M = args.points
    with tempfile.TemporaryDirectory() as tmp:
        path = export_bundle(model, body, Path(tmp) / "b", outfit="bench", num_points=M)
        bundle = load_bundle(path, threads=args.threads)
        v, A = bundle.pose_to_body(SMPLXPose.zeros(1))
        vt, At = torch.as_tensor(v), torch.as_tensor(A)
        idx = torch.arange(M)
        import copy

        fused = graph_activations_(copy.deepcopy(model).eval().fuse_batchnorm_())
        fi, b = query_points(fused.template, fused.faces, M)
        with torch.no_grad():
            baked = fused.garment_branch(torch.tensor([0]), fi, b)
        eager = ClotheGraph(fused, body.weights, body.rest_joints[0], fi, b, baked).eval()
        unbaked = UnbakedGraph(fused, body.weights, body.rest_joints[0], fi, b, 0).eval()
        enc, dec = (torch.export.load(str(path / f"{g}.pt2")).module() for g in ("encode", "decode"))
        flops = count_flops(eager, (vt, At, idx))
        flops_unbaked = count_flops(unbaked, (vt, At, idx))
        rate = matmul_rate()
        with torch.no_grad():
            rows = {
                "eager (baked)": timeit(lambda: eager(vt, At, idx), args.repeat),
                "eager (unbaked: garment branch every frame)": timeit(lambda: unbaked(vt, At, idx), args.repeat),
                "torch.export twins (baked)": timeit(lambda: dec(*enc(vt, At), idx), args.repeat),
                "onnxruntime (baked)": timeit(lambda: bundle.clothe(v, A), args.repeat),
            }
    floor = flops / rate
    ort = rows["onnxruntime (baked)"]
    print(f"\nbody {body.name} ({body.num_vertices} vertices), {M} points, batch 1, {args.threads} threads; "
          f"network {sum(p.numel() for p in model.network_parameters()) / 1e6:.2f}M parameters")
    print(f"model FLOPs per frame: {flops / 1e9:.1f} GFLOP baked, {flops_unbaked / 1e9:.1f} GFLOP unbaked; "
          f"measured fp32 matmul rate {rate / 1e9:.0f} GFLOP/s -> floor {floor * 1e3:.0f} ms\n")
    print(f"| {'runtime':45s} | {'s / frame':>9s} | {'x onnxruntime':>13s} | {'x floor':>8s} |")
    print(f"|{'-' * 47}|{'-' * 11}|{'-' * 15}|{'-' * 10}|")
    for k, t in rows.items():
        print(f"| {k:45s} | {t:9.3f} | {t / ort:13.2f} | {t / floor:8.2f} |")
    print(f"\nbaked vs unbaked (eager): {rows['eager (unbaked: garment branch every frame)'] / rows['eager (baked)']:.2f}x; "
          f"onnxruntime vs floor: {ort / floor:.2f}x (target <= 1.3x)")


if __name__ == "__main__":
    main()
