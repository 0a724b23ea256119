"""Where a checkpoint's outliers come from: per body region, how often its query points land farther than 3 cm
from the scan (docs/results/skirt_template.md, "Learned query skinning, and where the flakes come from").

Regions: each query point's dominant skinning joint, and on the legs the side its rest normal faces (towards the
other leg: inner; away: outer; front; back). Prints a markdown table: points, outlier rate, share of all outliers.

    python bench/query_outliers.py --checkpoint runs/skirt_template/stage_term_skin/last.pt --data datasets/synth
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a training checkpoint (last.pt)")
    ap.add_argument("--data", type=Path, required=True, help="packed dataset root")
    ap.add_argument("--split", default="test", choices=("test", "train"))
    ap.add_argument("--stride", type=int, default=16, help="every k-th frame of the split")
    ap.add_argument("--points", type=int, default=50_000)
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from closet.model.ops.mesh import vertex_normals
    from closet.model.ops.sampling import interpolate
    from closet.model.train.frames import load_frames
    from closet.model.train.queries import outlier_rates
    from closet.model.train.trainer import load_checkpoint_model

    torch.set_num_threads(2)
    model, ck, body = load_checkpoint_model(args.checkpoint)
    frames = load_frames(args.data, list(ck["outfits"])[:1], args.split, body, stride=args.stride)
    fi, b = model.fixed_queries(args.points)
    rate = outlier_rates(model, frames, fi, b, progress=True)
    dom = interpolate(body.weights, body.faces, fi, b).argmax(-1).numpy()
    rest = model.rest_points(fi, b).numpy()
    nrm = interpolate(vertex_normals(body.rest_vertices, body.faces), body.faces, fi, b).numpy()
    total = rate.sum()
    names = body.joint_names
    rows = [(names[j], dom == j) for j in np.unique(dom)]
    legs = np.isin(dom, [j for j, n in enumerate(names) if n.endswith("UpLeg") or n.endswith("Leg")])
    towards_midline = -np.sign(rest[:, 0]) * nrm[:, 0]
    rows += [("legs, inner (normal to the other leg)", legs & (towards_midline > 0.3)),
             ("legs, outer", legs & (towards_midline < -0.3)),
             ("legs, front", legs & (nrm[:, 2] > 0.5)), ("legs, back", legs & (nrm[:, 2] < -0.5))]
    print(f"{len(frames['names'])} {args.split} frames (every {args.stride}th), {args.points} points, "
          f"mean outlier rate {rate.mean():.3f}\n")
    print("| region | points | outlier rate | share of all outliers |\n|---|---|---|---|")
    for name, sel in rows:
        if sel.sum() >= 300:
            print(f"| {name} | {int(sel.sum())} | {rate[sel].mean():.3f} | {rate[sel].sum() / max(total, 1e-12):.2f} |")


if __name__ == "__main__":
    main()
