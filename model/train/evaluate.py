"""Evaluation on unseen motions (or, to measure the fit, the training ones): the model and two trivial
baselines, in the paper's units.

* **CloSET** - the trained model at a fixed set of 50K query points (``ClosetModel.fixed_queries``: stratified
  surface samples; for the POP baseline its valid UV pixels);
* **body** - the posed unclothed body surface at 50K stratified points (what you get with no garment at all);
* **skinned template** - the rest garment mesh skinned to the pose by LBS with weights borrowed from the
  body (what you get with no network and no cloth solve), "scanned" exactly like the ground truth (the
  exposed body plus the garment, covered skin dropped; :func:`closet.model.data.scan.make_scan`) with 50K points.

The CloSET rows come from a trained network (:class:`NetworkPoints`) or from exported bundles through
onnxruntime, driven the way the service drives them from posed vertices (:class:`BundlePoints`).

Metrics are :mod:`closet.model.train.metrics` (POP's Chamfer and normal discrepancy), reported as
mean and max over the evaluated frames, Chamfer in 1e-4 m^2 and normals in 1e-1.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..ops.lbs import skin
from ..ops.sampling import sample_fixed, surface_points
from .metrics import chamfer_pop, summarize
from .trainer import gravity_of


@torch.no_grad()
def predict(model, verts: torch.Tensor, vtransf: torch.Tensor, outfit_idx: int, face_idx, bary, chunk: int = 2,
            gravity: torch.Tensor | None = None):
    """Model points/normals for frames ``(N,V,3)`` at fixed query points, in small batches: ``(N,M,3)`` x2.
    ``gravity (N,3)`` for a ``gravity_input`` network."""
    pts, nrm = [], []
    for s in range(0, len(verts), chunk):
        v = verts[s: s + chunk]
        g = None if gravity is None else gravity[s: s + chunk]
        out = model(v, vtransf[s: s + chunk], torch.full((len(v),), outfit_idx, dtype=torch.long), face_idx, bary, g)
        pts.append(out["points"])
        nrm.append(out["normals"])
    return torch.cat(pts).numpy(), torch.cat(nrm).numpy()


class NetworkPoints:
    """A trained :class:`ClosetModel` as the evaluation sees it: frame ``i``'s points and normals ``(M,3)`` x2 at
    the model's ``M`` fixed queries; ``template (V,3)`` and ``faces`` are the rest body the body baseline samples."""

    def __init__(self, model, n_points: int):
        self.model = model
        self.template, self.faces = model.template, model.faces
        self.face_idx, self.bary = model.fixed_queries(n_points)

    def __call__(self, frames: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
        sl = slice(i, i + 1)
        p, n = predict(self.model, frames["verts"][sl], frames["vtransf"][sl], int(frames["outfit"][i]), self.face_idx,
                       self.bary, gravity=gravity_of(self.model, frames, sl))
        return p[0], n[0]


class BundlePoints:
    """Exported bundles, one per outfit, as the evaluation sees them: each frame's posed vertices go in as a
    ``vertices`` request does (joint transforms recovered from them, :meth:`Bundle.transforms_from_vertices`),
    and the ONNX graphs give the first ``n_points`` of the bundle's baked queries: at the bundle's maximum the
    same stratified set as :meth:`ClosetModel.fixed_queries`, in another order; below it an even subset of
    that set, not the network's own ``fixed_queries(n_points)``, so a network and its bundle score the same
    only at the maximum.

    ``bundles`` maps each name of ``outfit_names`` that the frames use to a loaded
    :class:`closet.export.bundle.Bundle` on the frames' body."""

    def __init__(self, bundles: dict, outfit_names: list[str], n_points: int):
        first = next(iter(bundles.values()))
        for name, b in bundles.items():
            if name not in outfit_names:
                raise ValueError(f"bundle for outfit {name!r}, which is not among {outfit_names}")
            if not 1 <= n_points <= b.max_points:
                raise ValueError(f"bundle {name!r} serves at most {b.max_points} points, asked for {n_points}")
            if b.body.topology_sha256 != first.body.topology_sha256:
                raise ValueError(f"bundles {first.name!r} and {name!r} are on different bodies")
            if "gravity_up" in b.manifest.get("canonical", {}):
                # packed frames are canonical: the bundle would see no root rotation, so the wrong down direction
                raise ValueError(f"bundle {name!r} takes the gravity direction, which canonical packed frames do "
                                 "not carry; evaluate its checkpoint instead")
        self.bundles, self.outfit_names, self.n_points = bundles, list(outfit_names), n_points
        self.template = torch.as_tensor(first.rest_vertices, dtype=torch.float32)
        self.faces = torch.as_tensor(first.faces)

    def __call__(self, frames: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
        name = self.outfit_names[int(frames["outfit"][i])]
        if name not in self.bundles:
            raise ValueError(f"frame {frames['names'][i]} is of outfit {name!r}, which has no bundle")
        b = self.bundles[name]
        v = frames["verts"][i : i + 1].numpy()
        A, _ = b.transforms_from_vertices(v)
        p, n = b.clothe(v, A, self.n_points)
        return p[0], n[0]


def as_points(model, n_points: int):
    """``model`` as a frame -> points callable: a :class:`BundlePoints` as is, a network wrapped in
    :class:`NetworkPoints`."""
    return model if isinstance(model, BundlePoints) else NetworkPoints(model, n_points)


def body_surface(body, verts: torch.Tensor, face_idx, bary):
    """The posed body at the query points: ``(N,M,3)`` points and normals."""
    p, n = surface_points(verts, body.faces, face_idx, bary)
    return p.numpy(), n.numpy()


def skinned_template(garment, body_verts: torch.Tensor, body_faces, joint_transforms: torch.Tensor, n_points: int,
                     seed: int = 0):
    """The rest garment skinned by LBS and scanned with the exposed body: ``(N,M,3)`` points and normals.

    ``garment`` is ``(rest (G,3), faces, weights (G,J), cover_distance)`` (:func:`closet.model.data.packed.load_garment`)."""
    from ..data.scan import ScanPart, make_scan

    rest, faces, weights, cover = garment
    posed = skin(torch.as_tensor(rest, dtype=torch.float32), torch.as_tensor(weights, dtype=torch.float32),
                 joint_transforms.float()).numpy()
    pts, nrm = [], []
    for i in range(len(posed)):
        sc = make_scan(body_verts[i].numpy(), np.asarray(body_faces), [ScanPart(posed[i], np.asarray(faces), 1, cover)],
                       num_points=n_points, seed=seed)
        pts.append(sc.points)
        nrm.append(sc.normals)
    return np.stack(pts), np.stack(nrm)


def baseline_inputs(root, outfits: list[str], names: list[str], body, split: str = "test"):
    """Rest garments ``{outfit: (rest, faces, weights, cover_distance)}`` and joint transforms ``(N,J,4,4)`` of
    the frames ``names`` of ``split`` for the skinned-template baseline; ``(None, None)`` when the dataset has no
    rest garments (real ReSynth/CAPE folders)."""
    from ..data.packed import load_garment, load_joint_transforms

    garments = {}
    for o in outfits:
        g = load_garment(root, o)
        if g is None:
            return None, None
        garments[o] = g
    return garments, load_joint_transforms(root, names, body, split)


#: the splits an evaluation runs on, and how the markdown names their frames (results without "split" are "test")
SPLITS = {"test": "unseen-motion", "train": "training-motion"}

#: what :func:`evaluate`'s ``flagged`` frames are, by default (the markdown's "Without the N frames ...")
FLAG_RULE = "whose ground truth has a limb through the garment"


def evaluate(model, body, frames: dict, outfit_names: list[str], n_points: int = 50_000,
             garments: dict | None = None, joint_transforms: torch.Tensor | None = None,
             flagged: list[bool] | None = None, flag_rule: str = FLAG_RULE, split: str = "test",
             ) -> dict:
    """Per-frame metrics and summaries for the model and the baselines.

    Args:
        model: a trained network or a :class:`BundlePoints`.
        frames: from :func:`closet.model.train.trainer.load_frames`: the test split (unseen motions), or the
            training split to measure how well the model fits the motions it was trained on (``split``).
        garments: optional ``{outfit: (rest_verts, faces, weights, cover_distance)}`` for the skinned-template baseline,
            which also needs ``joint_transforms (N,J,4,4)`` of the frames.
        flagged: optional, per frame: its ground truth has a limb through the garment
            (:func:`closet.model.data.check.flag_frames`). The result then also summarises the other frames.
        flag_rule: what the flagged frames are, for the markdown ("Without the N frames <flag_rule>").
        split: the frames' split, ``"test"`` or ``"train"``, recorded in the result and named by the markdown.
    Returns:
        ``{"methods": {name: {"summary": ..., "per_frame": [...]}}, "outfits": ..., "motions": ..., "n_points": M,
        "frames": names, "split": split}``, with ``flagged`` given also ``"valid": {"frames", "flagged": [names], "methods",
        "outfits"}`` over the unflagged frames.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {' | '.join(SPLITS)}, got {split!r}")
    if flagged is not None and len(flagged) != len(frames["outfit"]):
        raise ValueError(f"flagged has {len(flagged)} entries for {len(frames['outfit'])} frames")
    points = as_points(model, n_points)
    body_fi, body_b = sample_fixed(points.template, points.faces, n_points)
    methods: dict[str, list] = {"closet": [], "body": []}
    if garments and joint_transforms is not None:
        methods["skinned_template"] = []
    for i in range(len(frames["outfit"])):
        sl = slice(i, i + 1)
        oid = int(frames["outfit"][i])
        gt, gtn = frames["scan"][i].numpy(), frames["scan_n"][i].numpy()
        lab = frames["scan_labels"][i].numpy() if "scan_labels" in frames else None
        p, n = points(frames, i)
        methods["closet"].append(chamfer_pop(p, n, gt, gtn, lab))
        p, n = body_surface(body, frames["verts"][sl], body_fi, body_b)
        methods["body"].append(chamfer_pop(p[0], n[0], gt, gtn, lab))
        if "skinned_template" in methods:
            p, n = skinned_template(garments[outfit_names[oid]], frames["verts"][sl], body.faces.numpy(),
                                    joint_transforms[sl], n_points)
            methods["skinned_template"].append(chamfer_pop(p[0], n[0], gt, gtn, lab))
    oids = [int(o) for o in frames["outfit"]]
    result = {
        "methods": {k: {"summary": summarize(v), "per_frame": v} for k, v in methods.items()},
        "outfits": by_outfit(methods, oids, outfit_names),
        "motions": by_motion(methods, list(frames["names"])),
        "n_points": n_points,
        "frames": list(frames["names"]),
        "split": split,
    }
    if flagged is not None:
        keep = [j for j, f in enumerate(flagged) if not f]
        sub = {m: [v[j] for j in keep] for m, v in methods.items()}
        result["valid"] = {
            "frames": len(keep),
            "flagged": [n for n, f in zip(frames["names"], flagged) if f],
            "rule": flag_rule,
            "methods": {m: summarize(v) for m, v in sub.items()} if keep else {},
            "outfits": by_outfit(sub, [oids[j] for j in keep], outfit_names),
        }
    return result


def by_outfit(methods: dict[str, list], oids: list[int], outfit_names: list[str]) -> dict:
    """Summaries per outfit: ``{outfit: {"frames": n, "methods": {name: summary}}}`` (outfits with frames)."""
    out = {}
    for k, name in enumerate(outfit_names):
        rows = [j for j, o in enumerate(oids) if o == k]
        if rows:
            out[name] = {"frames": len(rows), "methods": {m: summarize([v[j] for j in rows]) for m, v in methods.items()}}
    return out


def motion_of(name: str) -> str:
    """The motion clip of a frame id ``outfit/<clip>_<frame>``: ``"skirt/dance_b_0016"`` -> ``"skirt/dance_b"``."""
    head, _, tail = name.rpartition("_")
    return head if head and tail.isdigit() else name


def by_motion(methods: dict[str, list], names: list[str]) -> dict:
    """Summaries per motion (``outfit/clip``): ``{motion: {"frames": n, "methods": {name: summary}}}``. One
    motion can dominate a mean (a body lying on the floor), so the tables show them apart."""
    clips = [motion_of(n) for n in names]
    out = {}
    for clip in dict.fromkeys(clips):
        rows = [j for j, c in enumerate(clips) if c == clip]
        out[clip] = {"frames": len(rows), "methods": {m: summarize([v[j] for j in rows]) for m, v in methods.items()}}
    return out


def motion_table(result: dict) -> list[str]:
    """Markdown rows: Chamfer, normal and outlier means of every method per motion."""
    motions = result.get("motions") or {}
    if not motions:
        return []
    names = list(result["methods"])
    rows = ["| motion | frames | " + " | ".join(f"{m}: Chamfer / normal / outliers %" for m in names) + " |",
            "|---|---|" + "---|" * len(names)]
    for clip, o in motions.items():
        cells = []
        for m in names:
            a = o["methods"][m]["mean"]
            out = f" / {100 * a['outliers']:.1f}" if "outliers" in a else ""
            cells.append(f"{a['chamfer']:.3f} / {a['normal_l1']:.3f}{out}")
        rows.append(f"| {clip} | {o['frames']} | " + " | ".join(cells) + " |")
    return rows


def markdown_table(result: dict) -> str:
    """The summary as markdown (paper units; outliers in percent): one table over all frames, one per
    outfit when there are several, and the means per motion."""

    def table(summaries: dict) -> list[str]:
        rows = ["| method | Chamfer mean (1e-4 m^2) | Chamfer max | normal mean (1e-1) | normal max | outliers > 3 cm (%) "
                "| garment / skin (%) |", "|---|---|---|---|---|---|---|"]
        for name, s in summaries.items():
            m, x = s["mean"], s["max"]
            split = (f"{100 * m['outliers_garment']:.2f} / {100 * m['outliers_skin']:.2f}"
                     if "outliers_garment" in m else "")
            out = f"{100 * m['outliers']:.2f}" if "outliers" in m else ""
            rows.append(f"| {name} | {m['chamfer']:.3f} | {x['chamfer']:.3f} | {m['normal_l1']:.3f} | {x['normal_l1']:.3f} "
                        f"| {out} | {split} |")
        return rows

    def per_outfit(outfits: dict) -> list[str]:
        return [r for name, o in outfits.items() for r in ("", f"{name} ({o['frames']} frames):", "", *table(o["methods"]))]

    rows = table({k: r["summary"] for k, r in result["methods"].items()})
    several = len(result.get("outfits", {})) > 1
    if several:
        rows += per_outfit(result["outfits"])
    valid = result.get("valid")
    if valid and valid["flagged"]:
        rule = valid.get("rule", FLAG_RULE)
        rows += ["", f"Without the {len(valid['flagged'])} frames {rule} "
                     f"(`closet data check`; {valid['frames']} frames left):", ""]
        if valid["methods"]:
            rows += table(valid["methods"])
        if several:
            rows += per_outfit(valid["outfits"])
    split = result.get("split", "test")
    per_motion = motion_table(result)
    if per_motion:
        rows += ["", f"Per {'test' if split == 'test' else 'training'} motion (means; Chamfer 1e-4 m^2, normals 1e-1, "
                     "outliers > 3 cm in %):", "", *per_motion]
    kind = SPLITS[split]
    return "\n".join(rows) + f"\n\n{len(result['frames'])} {kind} frames, {result['n_points']} predicted points.\n"


def write_results(result: dict, out_dir: str | Path) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(result, indent=2))
    (out / "eval.md").write_text(markdown_table(result))
    return out / "eval.json", out / "eval.md"


def render_predictions(model, body, frames: dict, out_path: str | Path, n_frames: int = 3, n_points: int = 50_000) -> Path:
    """PNG: for a few frames, prediction (red) next to the ground-truth scan (green), front and side."""
    from ..viz.render import frame_bounds, render_points, save_png

    points = as_points(model, n_points)
    N = len(frames["outfit"])
    sel = np.unique(np.linspace(0, N - 1, min(n_frames, N)).round().astype(int))
    grid, grid_titles = [], []
    for i in sel:
        images, titles = [], []
        p, n = points(frames, int(i))
        gt, gtn = frames["scan"][i].numpy(), frames["scan_n"][i].numpy()
        for view in ("front", "side"):
            bounds = frame_bounds(p, gt, view=view)
            images += [render_points(p, "pred", n, view=view, size=(300, 400), bounds=bounds),
                       render_points(gt, "gt", gtn, view=view, size=(300, 400), bounds=bounds)]
            titles += [f"{frames['names'][i]} pred {view}", f"scan {view}"]
        grid.append(images)
        grid_titles.append(titles)
    return save_png(grid, out_path, grid_titles)


def render_rows(models: dict, body, frames: dict, path: str | Path, n_points: int = 50_000, frame: int | None = None
                ) -> Path:
    """PNG comparing models on one unseen frame (default: the middle one), one row per model: its prediction
    front and side, then the scan. ``models`` maps a row label to a network or a :class:`BundlePoints`; each
    predicts at its own ``n_points`` queries (:func:`as_points`) for the frame's outfit."""
    from ..viz.render import frame_bounds, render_points, save_png

    i = len(frames["outfit"]) // 2 if frame is None else frame
    gt, gtn = frames["scan"][i].numpy(), frames["scan_n"][i].numpy()
    grid, titles = [], []
    for label, model in models.items():
        p, n = as_points(model, n_points)(frames, i)
        row, row_titles = [], []
        for view in ("front", "side"):
            bounds = frame_bounds(p, gt, view=view)
            row.append(render_points(p, "pred", n, view=view, size=(300, 400), bounds=bounds))
            row_titles.append(f"{label} {view}")
        row.append(render_points(gt, "gt", gtn, view="front", size=(300, 400), bounds=frame_bounds(p, gt)))
        row_titles.append(f"scan {frames['names'][i]}")
        grid.append(row)
        titles.append(row_titles)
    return save_png(grid, path, titles)
