"""Benchmark of the quasi-static cloth solve (and the scan sampling) on a motion clip.

    python bench/bench_cloth.py [--body anny] [--garment-verts 6000] [--clip walk] [--frames 39]

Prints one row per garment: vertices, solve seconds per frame (first, settled, frame excluded),
distance of the solved garment to the simply-skinned rest garment (mean and p95 over vertices,
averaged over frames; and the same at the rest pose, for contrast), stretch (mean positive edge strain
and its 99th percentile), the fraction of garment vertices inside the posed body (exact signed distance
through the closest face), and the scan sampling time. Then the time to generate the default dataset
(3 outfits x every clip) extrapolated from those numbers.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--body", default="anny")
    ap.add_argument("--garments", default="skirt,tshirt,trousers")
    ap.add_argument("--garment-verts", type=int, default=6000)
    ap.add_argument("--clip", default="walk")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--frames", type=int, default=None, help="at most this many frames of the clip")
    ap.add_argument("--points", type=int, default=40000)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cores", type=int, default=2, help="parallel workers assumed in the dataset extrapolation")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from closet.model.body import load_body_model
    from closet.model.data import motions
    from closet.model.data.cloth import ClothConfig, ClothSolver, frame_stats
    from closet.model.data.garments import build_garment
    from closet.model.data.scan import ScanPart, make_scan, ray_backend
    from closet.model.data.synth import _transition

    body = load_body_model(args.body)
    mo = motions.load_deepmimic(args.clip, fps=args.fps)
    pose = mo.pose if args.frames is None else mo.pose[: args.frames]
    with torch.no_grad():
        out = body.forward_pose(pose)
        rot0 = body.smplx_to_pose(*[torch.as_tensor(getattr(pose, k)[:1]) for k in (
            "global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "jaw_pose", "leye_pose", "reye_pose")])[0]
        tv, tA = _transition(body, rot0, torch.as_tensor(pose.transl[0]), 8)
        rest = body.forward(torch.eye(3).expand(1, body.num_joints, 3, 3).contiguous())
    T = pose.batch_size
    print(f"body {args.body} ({body.num_vertices} vertices), clip {args.clip} ({T} frames at {args.fps:g} fps), "
          f"torch threads {args.threads}, ray backend {ray_backend()}, load average {os.getloadavg()[0]:.2f}")
    cfg = ClothConfig(threads=args.threads)
    rows = []
    for name in args.garments.split(","):
        t0 = time.perf_counter()
        g = build_garment(name, body, args.garment_verts)
        t_build = time.perf_counter() - t0
        solver = ClothSolver(g, body.faces, cfg)
        with torch.no_grad():
            xr, _ = solver.solve_sequence(rest.vertices, rest.joint_transforms)
            st_rest = frame_stats(xr[0], solver.skinned(rest.joint_transforms[0]), g, rest.vertices[0], body.faces)
            xt, _ = solver.solve_sequence(tv, tA)
            X, info = solver.solve_sequence(out.vertices, out.joint_transforms, init=(xt[-1], tA[-1]))
            sk = solver.skinned(out.joint_transforms)
        sts = [frame_stats(X[t], sk[t], g, out.vertices[t], body.faces) for t in range(T)]
        t_scan, c_scan = [], []
        for t in range(0, T, max(1, T // 5)):
            s0, c0 = time.perf_counter(), time.process_time()
            make_scan(out.vertices[t].numpy(), body.faces.numpy(), [ScanPart(X[t].numpy(), g.faces, g.label, g.cover_distance)],
                      num_points=args.points, seed=t)
            t_scan.append(time.perf_counter() - s0)
            c_scan.append(time.process_time() - c0)
        sec = np.array([r["seconds"] for r in info])
        cpu = np.array([r["cpu_seconds"] for r in info])
        rows.append({
            "garment": name, "vertices": g.num_vertices, "pins": len(g.pin_indices), "build_s": t_build,
            "s_per_frame": float(np.median(sec)), "s_per_frame_mean": float(sec.mean()), "cpu_per_frame": float(cpu.mean()),
            "dist_mean": np.mean([s["dist_mean"] for s in sts]), "dist_p95": np.mean([s["dist_p95"] for s in sts]),
            "dist_max": np.max([s["dist_max"] for s in sts]),
            "rest_dist_mean": st_rest["dist_mean"], "rest_dist_p95": st_rest["dist_p95"],
            "stretch_mean": np.mean([s["stretch_mean"] for s in sts]), "stretch_p99": np.mean([s["stretch_p99"] for s in sts]),
            "inside": np.mean([s["inside"] for s in sts]), "inside_max": np.max([s["inside"] for s in sts]),
            "scan_s": float(np.median(t_scan)), "scan_cpu": float(np.median(c_scan)),
        })
    hdr = (f"{'garment':9s} {'verts':>6s} {'s/frame':>8s} {'cpu_s':>7s} {'d_mean':>7s} {'d_p95':>7s} {'d_max':>7s} "
           f"{'rest_d':>7s} {'rest95':>7s} {'stretch':>8s} {'str_p99':>8s} {'inside':>8s} {'in_max':>8s} {'scan_s':>7s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['garment']:9s} {r['vertices']:6d} {r['s_per_frame']:8.3f} {r['cpu_per_frame']:7.3f} "
              f"{r['dist_mean'] * 100:6.2f}c {r['dist_p95'] * 100:6.2f}c {r['dist_max'] * 100:6.2f}c "
              f"{r['rest_dist_mean'] * 100:6.2f}c {r['rest_dist_p95'] * 100:6.2f}c "
              f"{r['stretch_mean'] * 100:7.2f}% {r['stretch_p99'] * 100:7.2f}% {r['inside'] * 100:7.3f}% {r['inside_max'] * 100:7.3f}% "
              f"{r['scan_s']:7.3f}")
    print("(s/frame: median wall clock of the solve; cpu_s: its mean CPU seconds, which other load on the machine does not inflate;")
    print(" distances in cm to the simply-skinned rest garment; rest_d = the same at the rest pose; scan_s: one 40K-point scan)")
    total = sum(motions.load_deepmimic(c, fps=args.fps).num_frames for c in motions.list_clips())
    for label, key_solve, key_scan in (("wall", "s_per_frame_mean", "scan_s"), ("cpu", "cpu_per_frame", "scan_cpu")):
        per_frame = np.mean([r[key_solve] + r[key_scan] for r in rows]) + 0.03  # + statistics and the write
        serial = 3 * total * per_frame
        print(f"default dataset ({label} times): 3 outfits x {total} frames ({len(motions.list_clips())} clips at {args.fps:g} fps) x "
              f"{per_frame:.3f} s/frame = {serial / 60:.1f} min serial, {serial / 60 / args.cores:.1f} min on {args.cores} workers")


if __name__ == "__main__":
    main()
