"""What limits the evaluation targets (docs/results/skirt_study.md section 9), on a packed test split:

* ``floor``: the ground truth itself (each frame's solved garment and the exposed body) scanned again with
  ``--points`` points of another seed, scored against the frame's stored scan: what a perfect model scores.
* ``normals``: a checkpoint's points with its own normals, and with the posed body's normal at each point's
  query instead: whether the normal error comes from the normal head or from the positions.
* ``gap``: one model's evaluations on the training motions and on the unseen ones (``closet eval --split
  train`` and the default), the targets per outfit and per pair of like motions (a training clip and its
  unseen counterpart): whether a target misses because the model cannot fit the data or because the unseen
  motion is unlike what it saw. Also a PNG (``--out``).

Prints per outfit the means (Chamfer 1e-4 m^2, normals 1e-1) over every ``--stride``-th test frame.

    python bench/eval_limits.py floor --data datasets/synth --outfit trousers --stride 40
    python bench/eval_limits.py normals --data datasets/synth --checkpoint runs/outfits_friction/epoch_0024.pt --stride 16
    python bench/eval_limits.py gap --train runs/gap_train/eval.json --test runs/gap_test/eval.json --out gap.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from closet.model.train.metrics import CHAMFER_SCALE, NORMAL_SCALE, chamfer_pop


def floor(data: Path, outfits: list[str], stride: int, points: int) -> None:
    from closet.model.body import load_body_model
    from closet.model.data.packed import load_garment
    from closet.model.data.scan import ScanPart, make_scan

    body = load_body_model("anny")
    faces_body = body.faces.numpy()
    print("| outfit | frames | Chamfer, ground truth re-scanned | normals | outliers (%) |\n|---|---|---|---|---|")
    for outfit in outfits:
        garment = load_garment(data, outfit)
        if garment is None:
            raise SystemExit(f"{data}/{outfit} has no garment.npz: the floor needs the solved garments")
        _, faces, _, cover = garment
        rows = []
        for f in sorted((data / outfit / "test").glob("*.npz"))[::stride]:
            d = np.load(f)
            sc = make_scan(d["body_verts"], faces_body, [ScanPart(d["garment_verts"], np.asarray(faces), 1, cover)],
                           num_points=points, seed=987)
            rows.append(chamfer_pop(sc.points, sc.normals, d["scan_pc"], d["scan_n"], d["scan_labels"]))
        m = {k: np.mean([r[k] for r in rows]) for k in ("chamfer", "normal_l1", "outliers")}
        print(f"| {outfit} | {len(rows)} | {CHAMFER_SCALE * m['chamfer']:.3f} | {NORMAL_SCALE * m['normal_l1']:.3f} "
              f"| {100 * m['outliers']:.2f} |")


def normals(data: Path, checkpoint: Path, stride: int, points: int) -> None:
    from closet.model.ops.sampling import surface_points
    from closet.model.train.evaluate import NetworkPoints
    from closet.model.train.frames import load_frames
    from closet.model.train.trainer import load_checkpoint_model

    model, ck, body = load_checkpoint_model(checkpoint)
    model.eval()
    outfits = list(ck["outfits"])
    frames = load_frames(data, outfits, "test", body, None, stride)
    net = NetworkPoints(model, points)
    acc: dict[str, list] = {}
    with torch.no_grad():
        for i in range(len(frames["names"])):
            p, n = net(frames, i)
            _, nb = surface_points(frames["verts"][i: i + 1], body.faces, net.face_idx, net.bary)
            gt, gtn = frames["scan"][i].numpy(), frames["scan_n"][i].numpy()
            lab = frames["scan_labels"][i].numpy() if "scan_labels" in frames else None
            own = chamfer_pop(p, n, gt, gtn, lab)["normal_l1"]
            prior = chamfer_pop(p, nb[0].numpy(), gt, gtn, lab)["normal_l1"]
            acc.setdefault(outfits[int(frames["outfit"][i])], []).append((own, prior))
    print("| outfit | frames | normals: CloSET's own | the posed body's at CloSET's queries |\n|---|---|---|---|")
    for outfit, v in acc.items():
        own, prior = NORMAL_SCALE * np.mean(v, axis=0)
        print(f"| {outfit} | {len(v)} | {own:.3f} | {prior:.3f} |")


#: like motions of the default split: a training clip and its unseen counterpart (frame names' clip parts)
PAIRS = (("dance_a", "dance_b"), ("walker-turn_left1", "walker-turn_right1"), ("kick", "spinkick"),
         ("getup_facedown", "getup_faceup"))


def gap(train: Path, test: Path, pairs, out: Path | None) -> None:
    import json

    from closet.model.train.compare import PANELS, TARGETS, per_frame, target_row
    from closet.model.train.evaluate import motion_of

    runs = {}
    for split, path in (("train", train), ("test", test)):
        res = json.loads(path.read_text())
        if res.get("split", "test") != split:
            raise SystemExit(f"{path} is an evaluation of the {res.get('split', 'test')} split, not {split}")
        runs[split] = per_frame([res])
    outfits = list(dict.fromkeys(n.split("/", 1)[0] for n in runs["test"]))
    groups = [("all", None)] + [(f"{a} / {b}", (a, b)) for a, b in pairs]
    table = {}  # (outfit, group) -> {split: row}
    for outfit in outfits:
        for label, pair in groups:
            cell = {}
            for k, split in enumerate(("train", "test")):
                names = [n for n in runs[split] if n.startswith(outfit + "/")
                         and (pair is None or motion_of(n).split("/", 1)[1] == pair[k])]
                if names:
                    cell[split] = target_row(runs[split], names)
            if len(cell) == 2:
                table[outfit, label] = cell
    print("| outfit | training / unseen motion | frames | Chamfer / skinned template | normals / posed body "
          "| outliers (%) |\n|---|---|---|---|---|---|")
    for (outfit, label), c in table.items():
        tr, te = c["train"], c["test"]
        print(f"| {outfit} | {label} | {tr['frames']} / {te['frames']} | {tr['chamfer_ratio']:.3f}x / "
              f"{te['chamfer_ratio']:.3f}x | {tr['normal_ratio']:.3f}x / {te['normal_ratio']:.3f}x "
              f"| {100 * tr['outliers']:.2f} / {100 * te['outliers']:.2f} |")
    if out is None:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(outfits), 3, figsize=(14, 3.2 * len(outfits)), squeeze=False)
    for i, outfit in enumerate(outfits):
        labels = [lb for lb, _ in groups if (outfit, lb) in table]
        x = np.arange(len(labels))
        for ax, (key, title, scale) in zip(axes[i], PANELS):
            for k, (split, colour) in enumerate((("train", "tab:blue"), ("test", "tab:red"))):
                ax.bar(x + (k - 0.5) * 0.38, [scale * table[outfit, lb][split][key] for lb in labels], 0.38,
                       color=colour, label="training motions" if split == "train" else "unseen motions")
            ax.axhline(scale * TARGETS[key], color="k", ls="--", lw=1)
            ax.set_title(f"{outfit}: {title}", fontsize=9)
            ax.set_xticks(x, [lb.replace(" / ", "\n") for lb in labels], fontsize=7)
            ax.grid(alpha=0.3, axis="y")
    axes[0][0].legend(fontsize=8)
    fig.suptitle("one model on its training motions and on unseen ones (dashed: the target)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    print(f"\nwritten {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("floor", "normals", "gap"))
    ap.add_argument("--data", type=Path, default=Path("datasets/synth"), help="packed dataset root")
    ap.add_argument("--outfit", action="append", help="outfits for 'floor' (repeat; default: skirt, tshirt, trousers)")
    ap.add_argument("--checkpoint", type=Path, help="the checkpoint for 'normals'")
    ap.add_argument("--stride", type=int, default=16, help="every k-th test frame")
    ap.add_argument("--points", type=int, default=50_000, help="points per frame (the evaluation's 50K)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--train", type=Path, help="'gap': the evaluation of the training motions (closet eval --split train)")
    ap.add_argument("--test", type=Path, help="'gap': the evaluation of the unseen motions (closet eval)")
    ap.add_argument("--out", type=Path, help="'gap': the PNG to write")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    if a.what == "gap":
        if a.train is None or a.test is None:
            ap.error("'gap' needs --train and --test")
        gap(a.train, a.test, PAIRS, a.out)
    elif a.what == "floor":
        floor(a.data, a.outfit or ["skirt", "tshirt", "trousers"], a.stride, a.points)
    else:
        if a.checkpoint is None:
            ap.error("'normals' needs --checkpoint")
        normals(a.data, a.checkpoint, a.stride, a.points)


if __name__ == "__main__":
    main()
