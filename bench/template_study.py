"""Renders for the template study (docs/results/skirt_template.md): models side by side on unseen frames and
their garment templates beside the rest garment.

Each ``--run LABEL=PATH`` is a training checkpoint (``.pt``) or an exported bundle folder of one outfit. Writes
``OUT/renders.png`` (a row per model: every ``--frame`` front and side, then the scans) and
``OUT/templates.png`` (a row per model: its template front and side beside the rest garment it is scored
against).

    python bench/template_study.py --data datasets/synth --outfit skirt \\
        --run "paper=runs/skirt_template/paper/last.pt" --run "stage+term=runs/skirt_template/stage_term/last.pt" \\
        --frame walker-turn_right1_0020 --frame getup_faceup_0100 --out docs/results/skirt_template
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def load_model(path: Path, outfit: str):
    """``(points callable, body)`` for a checkpoint or a bundle folder, as ``closet eval`` scores it."""
    from closet.model.train.evaluate import BundlePoints, NetworkPoints

    if path.is_dir():
        from closet.export.bundle import load_bundle
        from closet.model.body import load_body_model

        b = load_bundle(path)
        if b.name != outfit:
            raise SystemExit(f"{path} is a bundle of {b.name!r}, not {outfit!r}")
        return BundlePoints({outfit: b}, [outfit], 50_000), load_body_model(path / "body.npz")
    from closet.model.train.trainer import load_checkpoint_model

    model, ck, body = load_checkpoint_model(path)
    if list(ck["outfits"])[:1] != [outfit]:
        raise SystemExit(f"{path} has outfits {ck['outfits']}: this script takes models whose first outfit is {outfit!r}")
    return NetworkPoints(model, 50_000), body


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="packed dataset root (with OUTFIT/garment.npz)")
    ap.add_argument("--outfit", default="skirt")
    ap.add_argument("--run", action="append", required=True, help="LABEL=CHECKPOINT.pt or LABEL=BUNDLE_DIR; repeat")
    ap.add_argument("--frame", action="append", required=True, help="a test frame's scan name; repeat")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    args = ap.parse_args(argv)

    from closet.model.data.packed import frame_path, load_garment, read_frame
    from closet.model.data.scan import rest_scan
    from closet.model.viz.render import frame_bounds, render_points, save_png

    torch.set_num_threads(2)
    runs = {}
    for spec in args.run:
        label, sep, path = spec.partition("=")
        if not sep:
            raise SystemExit(f"--run {spec!r}: expected LABEL=PATH")
        runs[label] = load_model(Path(path), args.outfit)
    body = next(iter(runs.values()))[1]
    garment = load_garment(args.data, args.outfit)
    if garment is None:
        raise SystemExit(f"{args.data / args.outfit / 'garment.npz'} does not exist")
    frames = {"verts": [], "vtransf": [], "scan": [], "scan_n": []}
    for name in args.frame:
        z = read_frame(frame_path(args.data, args.outfit, "test", name), ("body_verts", "vtransf", "scan_pc", "scan_n"))
        for k, key in (("verts", "body_verts"), ("vtransf", "vtransf"), ("scan", "scan_pc"), ("scan_n", "scan_n")):
            frames[k].append(torch.as_tensor(np.asarray(z[key], np.float32)))
    frames = {k: torch.stack(v) for k, v in frames.items()}
    frames["outfit"] = torch.zeros(len(args.frame), dtype=torch.long)
    frames["names"] = [f"{args.outfit}/{n}" for n in args.frame]

    size = (240, 320)
    grid, titles = [], []
    preds = {label: [pts(frames, i) for i in range(len(args.frame))] for label, (pts, _) in runs.items()}
    for label, per in preds.items():
        row, row_titles = [], []
        for i, (p, n) in enumerate(per):
            gt = frames["scan"][i].numpy()
            for view in ("front", "side"):
                row.append(render_points(p, "pred", n, view=view, size=size, bounds=frame_bounds(p, gt, view=view)))
                row_titles.append(f"{label}: {args.frame[i]} {view}")
        grid.append(row)
        titles.append(row_titles)
    row, row_titles = [], []
    for i in range(len(args.frame)):
        gt, gtn = frames["scan"][i].numpy(), frames["scan_n"][i].numpy()
        p = preds[next(iter(preds))][i][0]
        for view in ("front", "side"):
            row.append(render_points(gt, "gt", gtn, view=view, size=size, bounds=frame_bounds(p, gt, view=view)))
            row_titles.append(f"scan: {args.frame[i]} {view}")
    grid.append(row)
    titles.append(row_titles)
    args.out.mkdir(parents=True, exist_ok=True)
    print(save_png(grid, args.out / "renders.png", titles))

    ref = rest_scan(body, garment)
    grid, titles = [], []
    for label, (pts, _) in runs.items():
        tp, tn = pts.garment_template(0, args.outfit)
        row, row_titles = [], []
        for view in ("front", "side"):
            b = frame_bounds(tp, ref.points, view=view)
            row += [render_points(tp, "pred", tn, view=view, size=size, bounds=b),
                    render_points(ref.points, "gt", ref.normals, view=view, size=size, bounds=b)]
            row_titles += [f"{label}: template {view}", f"rest garment {view}"]
        grid.append(row)
        titles.append(row_titles)
    print(save_png(grid, args.out / "templates.png", titles))


if __name__ == "__main__":
    main()
