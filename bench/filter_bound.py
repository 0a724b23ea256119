"""What dropping the flakes could give at best: a checkpoint's test predictions scored as they are and with every
point farther than ``--tau`` from the scan removed (an oracle that knows the truth, so the upper bound of any
per-point confidence filter; docs/results/skirt_template.md, "The gravity input"). Prints a markdown table.

    python bench/filter_bound.py --checkpoint runs/skirt_template/free/last.pt --data datasets/synth --stride 16
"""

from __future__ import annotations

import argparse
from pathlib import Path


class Oracle:
    """A frame -> points callable (the interface of :class:`closet.model.train.evaluate.BundlePoints`) that drops the
    points of ``base`` farther than ``tau`` from the frame's scan."""

    def __init__(self, base, tau: float):
        self.base, self.tau, self.kept = base, tau, []
        self.template, self.faces = base.template, base.faces

    def __call__(self, frames: dict, i: int):
        from scipy.spatial import cKDTree

        p, n = self.base(frames, i)
        keep = cKDTree(frames["scan"][i].numpy()).query(p)[0] <= self.tau
        self.kept.append(float(keep.mean()))
        return p[keep], n[keep]

    def garment_template(self, outfit_idx: int, outfit: str):
        return self.base.garment_template(outfit_idx, outfit)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a training checkpoint (last.pt)")
    ap.add_argument("--data", type=Path, required=True, help="packed dataset root")
    ap.add_argument("--stride", type=int, default=16, help="every k-th test frame")
    ap.add_argument("--tau", type=float, default=0.03, help="metres: the outlier distance")
    args = ap.parse_args(argv)

    import torch

    import closet.model.train.evaluate as ev
    from closet.model.train.frames import load_frames
    from closet.model.train.trainer import load_checkpoint_model

    torch.set_num_threads(2)
    model, ck, body = load_checkpoint_model(args.checkpoint)
    outfits = list(ck["outfits"])
    frames = load_frames(args.data, outfits, "test", body, None, args.stride)
    garments, transforms = ev.baseline_inputs(args.data, outfits, frames["names"], body, "test")
    meshes = ev.garment_meshes(args.data, frames["names"], "test", garments)
    net = ev.NetworkPoints(model, 50_000)
    print(f"{len(frames['names'])} test frames (every {args.stride}th), 50000 points\n")
    print("| points | kept | Chamfer (x skinned) | outliers (%) | garment p50 / p90 (mm) | Poisson p90 x the scan's own |")
    print("|---|---|---|---|---|---|")
    for label, points in (("all", net), (f"within {args.tau * 100:g} cm of the scan (oracle)", Oracle(net, args.tau))):
        r = ev.evaluate(points, body, frames, outfits, n_points=50_000, garments=garments, joint_transforms=transforms,
                        meshes=meshes, poisson=True)
        m = r["methods"]
        c, sk = m["closet"]["summary"]["mean"], m["skinned_template"]["summary"]["mean"]["chamfer"]
        own = m["scan_poisson"]["summary"]["mean"]["poisson_p90"]
        kept = getattr(points, "kept", [1.0])
        print(f"| {label} | {sum(kept) / len(kept):.3f} | {c['chamfer']:.2f} ({c['chamfer'] / sk:.3f}x) | "
              f"{c['outliers'] * 100:.2f} | {c['thickness_p50']:.1f} / {c['thickness_p90']:.1f} | "
              f"{c['poisson_p90'] / own:.2f}x |")


if __name__ == "__main__":
    main()
