"""Renders for the template study (docs/results/skirt_template.md): models side by side on unseen frames and
their garment templates beside the rest garment.

Each ``--run LABEL=PATH`` is a training checkpoint (``.pt``) or an exported bundle folder of one outfit. Writes
``OUT/renders.png`` (a row per model: every ``--frame`` front and side, then the scans) and
``OUT/templates.png`` (a row per model: its template front and side beside the rest garment it is scored
against). ``--skinned-template`` adds, for each checkpoint, a row of its garment template placed by the body's
local frames alone (the pose residual ``r_p`` set to zero), and prints the Chamfer, outliers and garment
thickness of both over every ``--stride``-th test frame: how much of the posed garment the template carries.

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
    """``(points callable, body)`` for a checkpoint or a bundle folder, loaded as ``closet eval`` loads it."""
    from closet.cli.train import _eval_model
    from closet.model.train.evaluate import as_points

    model, outfits, body = _eval_model(None, [path], 50_000) if path.is_dir() else _eval_model(path, None, 50_000)
    if outfits[:1] != [outfit]:
        raise SystemExit(f"{path} has outfits {outfits}: this script takes models whose first outfit is {outfit!r}")
    return as_points(model, 50_000), body


class TemplateOnly:
    """A checkpoint's garment template placed by its query points' frames alone, ``x = p^u + T s r_g``: its
    prediction with the pose residual ``r_p`` set to zero (normals from ``n_g`` and the normal prior alone). The
    frames are the body's, or with learned query skinning the learned table's (``ClosetModel.query_frames``)."""

    def __init__(self, points):
        self.inner = points
        self.model = points.model
        self.face_idx, self.bary = points.face_idx, points.bary

    @torch.no_grad()
    def __call__(self, frames: dict, i: int):
        from closet.model.ops.sampling import blend

        m, fi, b = self.model, self.face_idx, self.bary
        sl = slice(i, i + 1)
        g = m.garment_branch(frames["outfit"][sl], fi, b)
        v = frames["verts"][sl]
        place = m.placement(fi, b, g["r_g"])
        prior_v = m.posed_prior_vertices(v)
        prior = None if prior_v is None else blend(prior_v, *place)
        T, p_u = m.query_frames(v, frames["vtransf"][sl], frames["joint_transforms"][sl], m.rest_points(fi, b), fi, b,
                                placement=place)
        x, n = m.place(T, p_u, g["r_g"], g["n_g"], prior)
        return x[0].numpy(), n[0].numpy()

    def garment_template(self, outfit_idx: int, outfit: str):
        return self.inner.garment_template(outfit_idx, outfit)


def template_scores(runs: dict, data: Path, outfit: str, stride: int) -> None:
    """Chamfer (1e-4 m^2), outliers (%) and garment thickness p50 / p90 (mm) of each run over every ``stride``-th
    test frame, as a markdown table."""
    from closet.model.data.packed import load_garment
    from closet.model.train.evaluate import garment_meshes
    from closet.model.train.frames import load_frames
    from closet.model.train.metrics import chamfer_pop, garment_thickness, summarize

    body = next(iter(runs.values()))[1]
    frames = load_frames(data, [outfit], "test", body, stride=stride)
    meshes = garment_meshes(data, frames["names"], "test", {outfit: load_garment(data, outfit)})
    print("| model | Chamfer (1e-4 m^2) | outliers > 3 cm (%) | garment p50 / p90 (mm) |\n|---|---|---|---|")
    for label, (pts, _) in runs.items():
        rows = []
        for i in range(len(frames["names"])):
            p, n = pts(frames, i)
            gt, lab = frames["scan"][i].numpy(), frames["scan_labels"][i].numpy()
            r = chamfer_pop(p, n, gt, frames["scan_n"][i].numpy(), lab)
            r.update(garment_thickness(p, gt, lab, *meshes[i]))
            rows.append(r)
        m = summarize(rows)["mean"]
        print(f"| {label} | {m['chamfer']:.3f} | {100 * m['outliers']:.2f} | {m['thickness_p50']:.1f} / {m['thickness_p90']:.1f} |")
    print(f"\n{len(frames['names'])} test frames (every {stride}th), 50,000 points")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="packed dataset root (with OUTFIT/garment.npz)")
    ap.add_argument("--outfit", default="skirt")
    ap.add_argument("--run", action="append", required=True, help="LABEL=CHECKPOINT.pt or LABEL=BUNDLE_DIR; repeat")
    ap.add_argument("--frame", action="append", required=True, help="a test frame's scan name; repeat")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--skinned-template", action="store_true",
                    help="also each checkpoint's template placed by the body's frames alone (r_p = 0), with scores")
    ap.add_argument("--stride", type=int, default=16, help="--skinned-template scores every k-th test frame")
    args = ap.parse_args(argv)

    from closet.model.data.packed import frame_path, load_garment, read_frame
    from closet.model.data.scan import rest_scan
    from closet.model.train.frames import frame_joint_transforms
    from closet.model.viz.render import frame_bounds, render_points, save_png

    torch.set_num_threads(2)
    runs = {}
    for spec in args.run:
        label, sep, path = spec.partition("=")
        if not sep:
            raise SystemExit(f"--run {spec!r}: expected LABEL=PATH")
        runs[label] = load_model(Path(path), args.outfit)
        if args.skinned_template and not Path(path).is_dir():
            runs[f"{label}, r_p = 0"] = (TemplateOnly(runs[label][0]), runs[label][1])
    body = next(iter(runs.values()))[1]
    if args.skinned_template:
        template_scores(runs, args.data, args.outfit, args.stride)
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
    frames["joint_transforms"] = frame_joint_transforms(next(iter(runs.values()))[1], frames["verts"])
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
        if isinstance(pts, TemplateOnly):  # the same template as its own model's row
            continue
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
