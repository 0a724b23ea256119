"""The garment/body label threshold (closet.model.ops.labels) measured on bundles (docs/animation.md, "Labels").

For each bundle: its template points' distances to its rest body surface (``surface_distance``), and the truth, the
label of the nearest point of the rest garment scanned with the rest body (``rest_scan``: exposed skin 0,
garment 1), the garment built on the default body as the synthetic data builds it. Prints, per outfit and
threshold, the accuracy (share of template points whose label equals the truth's) and the garment and body
recalls; ``--json`` writes them too. Needs torch (the garment and the scan).

    python bench/label_threshold.py export/default/skirt export/default/tshirt export/default/trousers
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def measure(bundle_dir: Path, thresholds_mm: list[float], scan_points: int, garment_verts: int, seed: int) -> dict:
    from scipy.spatial import cKDTree

    from closet.export.bundle import load_bundle
    from closet.model.body import load_body_model
    from closet.model.data.garments import build_garment
    from closet.model.data.scan import rest_scan
    from closet.model.ops.labels import surface_distance

    b = load_bundle(bundle_dir)
    body = load_body_model("anny")
    if body.num_vertices != b.body.num_vertices:
        raise SystemExit(f"{bundle_dir}: body {b.body.name} has {b.body.num_vertices} vertices, the default body "
                         f"{body.num_vertices}")
    g = build_garment(b.name, body, garment_verts)
    ref = rest_scan(body, (g.vertices, g.faces, g.weights, g.cover_distance), scan_points, seed)
    tp, _ = b.template()
    _, nn = cKDTree(ref.points).query(tp)
    truth = (ref.labels[nn] > 0).astype(np.uint8)
    d = surface_distance(tp, b.rest_vertices, b.faces)
    rows = {}
    for mm in thresholds_mm:
        lab = (d > mm / 1000).astype(np.uint8)
        rows[f"{mm:g}"] = {"accuracy": float((lab == truth).mean()),
                           "garment_recall": float((lab[truth == 1] == 1).mean()),
                           "body_recall": float((lab[truth == 0] == 0).mean())}
    return {"outfit": b.name, "points": int(len(tp)), "garment_share": float(truth.mean()), "thresholds_mm": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundles", nargs="+", type=Path)
    ap.add_argument("--thresholds-mm", type=float, nargs="+", default=[1, 2, 4, 6, 8, 12])
    ap.add_argument("--scan-points", type=int, default=50_000)
    ap.add_argument("--garment-verts", type=int, default=6000, help="as closet data builds garments")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    res = [measure(p, args.thresholds_mm, args.scan_points, args.garment_verts, args.seed) for p in args.bundles]
    print("| threshold | " + " | ".join(f"{r['outfit']} (garment {r['garment_share']:.1%})" for r in res) + " |")
    print("|---|" + "---|" * len(res))
    for mm in args.thresholds_mm:
        cells = [r["thresholds_mm"][f"{mm:g}"] for r in res]
        print(f"| {mm:g} mm | " + " | ".join(f"{c['accuracy']:.2%} (garment {c['garment_recall']:.1%}, body "
                                             f"{c['body_recall']:.1%})" for c in cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
