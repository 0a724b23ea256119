"""Decoder activation and reduced precision, per 50K-point frame in onnxruntime (batch 1).

A. The default outfit's network (``ClosetConfig.small`` with the posed normal prior, random weights) with
   each decoder activation, exported as a bundle: seconds per frame and the ratio to its GEMM floor
   (model FLOPs over this machine's measured fp32 matmul rate).
B. A trained bundle (default: the committed skirt) in fp32 and with onnxruntime's dynamic int8
   quantisation of its MatMul/Gemm weights: time and the largest point deviation (mm) over a few poses.
   Int8 pays only where the CPU has int8 dot-product instructions (``avx512_vnni``, ``amx_int8``);
   the CPU line says which it has.

    python bench/bench_activation.py [--points 50000] [--threads 2] [--bundle export/default/skirt]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch
from bench_export import count_flops, matmul_rate, timeit
from machine import cpu


def activation_table(points: int, threads: int, repeat: int) -> list[tuple]:
    from closet.export.build import export_bundle, query_points
    from closet.export.bundle import load_bundle
    from closet.export.graphs import ClotheGraph, graph_activations_
    from closet.model.body import load_body_model
    from closet.model.body.pose import SMPLXPose
    from closet.model.network.closet import ClosetConfig, ClosetModel
    from closet.model.network.decoder import ACTIVATIONS

    body = load_body_model("anny")
    rate = matmul_rate()
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        for act in ACTIVATIONS:
            torch.manual_seed(0)
            model = ClosetModel(ClosetConfig.small(normal_prior=True, normal_prior_space="posed", decoder_activation=act),
                                body.rest_vertices, body.faces).eval()
            path = export_bundle(model, body, Path(tmp) / act, outfit=act, num_points=points, program=False)
            bundle = load_bundle(path, threads=threads)
            v, A = bundle.pose_to_body(SMPLXPose.zeros(1))
            bundle.clothe(v, A)  # warm-up
            runs[act] = (bundle, v, A)
            if len(runs) == 1:  # FLOPs are the same for every activation
                import copy

                fused = graph_activations_(copy.deepcopy(model).fuse_batchnorm_())
                fi, b = query_points(fused.template, fused.faces, points)
                with torch.no_grad():
                    baked = fused.garment_branch(torch.tensor([0]), fi, b)
                g = ClotheGraph(fused, body.weights, body.rest_joints[0], fi, b, baked).eval()
                flops = count_flops(g, (torch.as_tensor(v), torch.as_tensor(A), torch.arange(points)))
        times = {act: [] for act in runs}
        for _ in range(repeat):  # interleaved, so that load changes hit every activation alike
            for act, (bundle, v, A) in runs.items():
                times[act].append(timeit(lambda bundle=bundle, v=v, A=A: bundle.clothe(v, A), 1, warmup=0))
    return [(act, statistics.median(ts), flops / rate, flops) for act, ts in times.items()]


def quantised_table(bundle_dir: str, points: int, threads: int, repeat: int) -> list[tuple]:
    import onnxruntime as ort
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from closet.export.bundle import load_bundle
    from closet.model.body.pose import preset_poses

    b = load_bundle(bundle_dir, threads=threads)
    idx = np.arange(points, dtype=np.int64)
    poses = [preset_poses()[k] for k in ("walk", "squat", "arms_down")]
    bodies = [b.pose_to_body(p) for p in poses]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        q = Path(tmp) / "clothe_int8.onnx"
        quantize_dynamic(str(Path(bundle_dir) / "clothe.onnx"), str(q), weight_type=QuantType.QInt8,
                         op_types_to_quantize=["MatMul", "Gemm"], per_channel=True)
        sessions = {"fp32": b.session("clothe"), "int8 dynamic (MatMul/Gemm weights)": ort.InferenceSession(
            str(q), opts, providers=["CPUExecutionProvider"])}
        ref = None
        for name, s in sessions.items():
            outs = [s.run(["points"], {"body_vertices": v, "joint_transforms": A, "point_index": idx})[0] for v, A in bodies]
            v, A = bodies[0]
            t = timeit(lambda s=s, v=v, A=A: s.run(["points"], {"body_vertices": v, "joint_transforms": A,
                                                                "point_index": idx}), repeat)
            if ref is None:
                ref = outs
            dev = max(float(np.linalg.norm(o - r, axis=-1).max()) for o, r in zip(outs, ref)) * 1e3
            mean = float(np.mean([np.linalg.norm(o - r, axis=-1).mean() for o, r in zip(outs, ref)])) * 1e3
            rows.append((name, t, dev, mean))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--bundle", nargs="*", default=["export/default/skirt"], help="trained bundles for part B")
    ap.add_argument("--no-activations", action="store_true", help="skip part A")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    print(f"CPU: {cpu()}; {a.threads} threads; {a.points} points, batch 1\n")
    if not a.no_activations:
        rows = activation_table(a.points, a.threads, a.repeat)
        base = rows[0][1]
        print(f"A. decoder activation (default outfit's network, random weights; {rows[0][3] / 1e9:.1f} GFLOP per "
              f"frame, floor {rows[0][2] * 1e3:.0f} ms)\n")
        print("| activation | s / frame | x softplus | x GEMM floor |\n|---|---|---|---|")
        for act, t, floor, _ in rows:
            print(f"| {act} | {t:.3f} | {t / base:.2f} | {t / floor:.2f} |")
    for bundle in a.bundle:
        q = quantised_table(bundle, a.points, a.threads, a.repeat)
        print(f"\nB. reduced precision on the trained bundle {bundle}\n")
        print("| graph | s / frame | x fp32 | max deviation (mm) | mean deviation (mm) |\n|---|---|---|---|---|")
        for name, t, dev, mean in q:
            print(f"| {name} | {t:.3f} | {t / q[0][1]:.2f} | {dev:.3f} | {mean:.4f} |")


if __name__ == "__main__":
    main()
