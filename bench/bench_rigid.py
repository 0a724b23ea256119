"""Rigid-motion error of a bundle: does the clothing move rigidly with the body?

For a body pose, the clothed points of the rigidly moved body are compared with the rigidly moved clothed
points. Cases: the three root changes of the frame issue (turn 90 degrees about the vertical, a
translation, a forward tilt; each applied through the pose parameters, about the pelvis) and random
rigid motions (any axis, translations up to 10 m). Prints a markdown table of the point error (mean,
p95, max in mm) and the largest normal deviation.

    python bench/bench_rigid.py --bundle export/default/skirt
    git show 38aca65:export/default/skirt/clothe.onnx > /tmp/clothe_v1.onnx   # the format-1 graph
    python bench/bench_rigid.py --bundle export/default/skirt --clothe /tmp/clothe_v1.onnx
"""

from __future__ import annotations

import argparse
import platform

import numpy as np
from scipy.spatial.transform import Rotation

from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose, preset_poses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", default="export/default/skirt")
    ap.add_argument("--clothe", default=None, help="another clothe.onnx with the same inputs (e.g. a format-1 graph)")
    ap.add_argument("--num-points", type=int, default=50_000)
    ap.add_argument("--random", type=int, default=4, help="random rigid motions")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    b = load_bundle(a.bundle)
    n = min(a.num_points, b.max_points)
    idx = np.arange(n, dtype=np.int64)
    if a.clothe:
        import onnxruntime as ort

        sess = ort.InferenceSession(a.clothe, providers=["CPUExecutionProvider"])

        def clothe(v, A):
            return sess.run(["points", "normals"], {"body_vertices": v, "joint_transforms": A, "point_index": idx})
    else:
        def clothe(v, A):
            return b.clothe(v, A, n)

    base = preset_poses()["walk"]
    v0, A0 = b.pose_to_body(base)
    P0, N0 = clothe(v0, A0)
    pelvis = A0[0, 0] @ np.r_[np.asarray(b.manifest.get("canonical", {}).get("rest_root", [0, 0, 0])), 1.0]
    rows = []

    def record(name, v, A, M):
        P, N = clothe(v.astype(np.float32), A.astype(np.float32))
        d = np.linalg.norm(P - (P0.astype(np.float64) @ M[:3, :3].T + M[:3, 3]), axis=-1) * 1e3
        dn = np.abs(N - N0.astype(np.float64) @ M[:3, :3].T).max()
        rows.append((name, d.mean(), np.percentile(d, 95), d.max(), dn))

    for name, go, tr in (("global_orient [0, 1.57, 0]", [0, 1.57, 0], [0, 0, 0]), ("transl [1, 0.2, -0.5]", [0, 0, 0], [1, 0.2, -0.5]),
                         ("global_orient [1.2, 0, 0]", [1.2, 0, 0], [0, 0, 0])):
        p = SMPLXPose(**{k: v.copy() for k, v in base.as_dict().items()})
        p.global_orient[0], p.transl[0] = go, tr
        v, A = b.pose_to_body(p)
        # the rigid motion that took the zero-root body there: rotation about the pelvis, then transl
        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(go).as_matrix()
        M[:3, 3] = pelvis[:3] + np.asarray(tr) - M[:3, :3] @ pelvis[:3]
        record(name, v, A, M)
    rng = np.random.default_rng(a.seed)
    for k in range(a.random):
        M = np.eye(4)
        M[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        M[:3, 3] = rng.uniform(-10, 10, 3)
        record(f"random rigid {k} (translation {np.linalg.norm(M[:3, 3]):.1f} m)", v0.astype(np.float64) @ M[:3, :3].T + M[:3, 3],
               M @ A0.astype(np.float64), M)
    print(f"bundle {a.bundle} ({b.manifest['format']}), clothe {a.clothe or 'bundle'}, {n} points, {platform.processor() or platform.machine()}")
    print("| motion | mean (mm) | p95 (mm) | max (mm) | normal max abs |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.4f} | {r[2]:.4f} | {r[3]:.4f} | {r[4]:.2e} |")


if __name__ == "__main__":
    main()
