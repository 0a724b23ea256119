"""Is the garment a function of the canonical pose? For each training frame, the frame of another clip whose legs
are closest in the canonical frame (RMS distance of the leg vertices), and how far apart the two frames' garment
scans are (the share of one's garment points farther than 3 cm from the other's, and their p90 distance).

Two pairings: any other clip (``same gravity: no``), and only clips of another source motion whose down direction
in the canonical frame is within ``--max-tilt`` degrees (``yes``). A pose-only network (``gravity_input`` off)
sees a frame and its pair as the same input, so where the pairs' garments differ it is fitted to two answers at
once (docs/results/skirt_template.md, "The gravity input").

    python bench/pose_twins.py --data datasets/synth --outfit skirt
"""

from __future__ import annotations

import argparse
from pathlib import Path


def pairs(frames: dict, leg_vertices, clips, max_tilt: float | None):
    """``[(pose_rms_m, share_far_3cm, p90_m, name, name_of_pair)]`` sorted by pose distance; ``max_tilt``
    (degrees) also pairs only frames whose down directions are that close, and skips clips of one source motion."""
    import numpy as np
    from scipy.spatial import cKDTree

    V = frames["verts"][:, leg_vertices].double().numpy()
    F = V.reshape(len(V), -1)
    sq = (F ** 2).sum(1)
    D = np.sqrt(np.maximum(sq[:, None] + sq[None] - 2 * F @ F.T, 0) / leg_vertices.sum())
    base = np.array([c.replace("supine-", "") for c in clips])
    D[(clips[:, None] == clips[None]) if max_tilt is None else (base[:, None] == base[None])] = np.inf
    if max_tilt is not None:
        g = frames["gravity"].double().numpy()
        D[g @ g.T < np.cos(np.radians(max_tilt))] = np.inf
    labels, scans, names = frames["scan_labels"].numpy(), frames["scan"].numpy(), frames["names"]
    rows = []
    for i in np.where(np.isfinite(D).any(1))[0]:
        j = int(np.argmin(D[i]))
        d, _ = cKDTree(scans[j][labels[j] > 0]).query(scans[i][labels[i] > 0])
        rows.append((float(D[i, j]), float(np.mean(d > 0.03)), float(np.percentile(d, 90)), names[i], names[j]))
    return sorted(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="packed dataset root")
    ap.add_argument("--outfit", default="skirt")
    ap.add_argument("--split", default="train", choices=("train", "test"))
    ap.add_argument("--stride", type=int, default=2, help="every k-th frame of the split")
    ap.add_argument("--max-tilt", type=float, default=15.0, help="degrees between paired down directions")
    ap.add_argument("--examples", type=int, default=4, help="closest pairs to list per pairing")
    args = ap.parse_args(argv)

    import numpy as np

    from closet.model.body import load_body_model
    from closet.model.train.evaluate import motion_of
    from closet.model.train.frames import load_frames

    body = load_body_model("anny")
    frames = load_frames(args.data, [args.outfit], args.split, body, stride=args.stride)
    if "gravity" not in frames or "scan_labels" not in frames:
        raise SystemExit("the frames need global_orient and scan labels (closet data synth writes both)")
    clips = np.array([motion_of(n) for n in frames["names"]])
    legs = [j for j, n in enumerate(body.joint_names) if n.endswith("UpLeg") or n.endswith("Leg")]
    leg_vertices = np.isin(body.weights.argmax(-1).numpy(), legs)
    print(f"{len(clips)} {args.split} frames of {args.outfit} (every {args.stride}th), {leg_vertices.sum()} leg vertices\n")
    print("| same gravity | pairs | closest share | leg pose RMS up to (mm) | garment points > 3 cm apart (%) | "
          "p90 apart (mm) |\n|---|---|---|---|---|---|")
    examples = []
    for tilt in (None, args.max_tilt):
        rows = pairs(frames, leg_vertices, clips, tilt)
        a = np.array([r[:3] for r in rows])
        for q in (0.1, 0.25, 0.5):
            k = max(1, int(q * len(rows)))
            print(f"| {'no' if tilt is None else f'yes ({tilt:g} deg)'} | {len(rows)} | {q:.0%} | {a[k - 1, 0] * 1e3:.1f} | "
                  f"{a[:k, 1].mean() * 100:.1f} | {a[:k, 2].mean() * 1e3:.1f} |")
        examples += [(tilt, r) for r in rows[: args.examples]]
    print("\nclosest pairs: same gravity | pose RMS (mm) | apart > 3 cm (%) | frame ~ pair")
    for tilt, r in examples:
        print(f"  {'no' if tilt is None else 'yes'} | {r[0] * 1e3:.1f} | {r[1] * 100:.1f} | {r[3]} ~ {r[4]}")


if __name__ == "__main__":
    main()
