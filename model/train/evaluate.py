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

Where the data has its garments (synthetic data), the garment measures come too (:func:`garment_measures`):
the learned template against the rest garment (:func:`closet.model.train.metrics.template_coverage`), the
predicted garment layer's thickness against each frame's true garment mesh, and, with ``poisson``, the p90
distance of a Poisson mesh of the prediction to the scan beside that of the scan's own Poisson mesh (the
service's ``output=mesh`` at :data:`POISSON_DEPTH` and :data:`POISSON_TRIM`; the ``scan_poisson`` method).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..ops.canonical import to_canonical, to_world
from ..ops.lbs import skin
from ..ops.sampling import sample_fixed, surface_points
from .frames import gravity_of, transforms_of
from .metrics import chamfer_pop, garment_thickness, mesh_distance, summarize, template_coverage

#: the Poisson settings the mesh measure uses: the service's default depth, and the density trim that removes the caps
#: Poisson invents over holes (docs/api.md, "Output")
POISSON_DEPTH = 8
POISSON_TRIM = 0.02


@torch.no_grad()
def predict(model, verts: torch.Tensor, vtransf: torch.Tensor, outfit_idx: int, face_idx, bary, chunk: int = 2,
            gravity: torch.Tensor | None = None, joint_transforms: torch.Tensor | None = None):
    """Model points/normals for frames ``(N,V,3)`` at fixed query points, in small batches: ``(N,M,3)`` x2.
    ``gravity (N,3)`` for a ``gravity_input`` network, ``joint_transforms (N,J,4,4)`` for learned query skinning."""
    pts, nrm = [], []
    for s in range(0, len(verts), chunk):
        v = verts[s: s + chunk]
        g = None if gravity is None else gravity[s: s + chunk]
        A = None if joint_transforms is None else joint_transforms[s: s + chunk]
        out = model(v, vtransf[s: s + chunk], torch.full((len(v),), outfit_idx, dtype=torch.long), face_idx, bary, g, A)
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
                       self.bary, gravity=gravity_of(self.model, frames, sl), joint_transforms=transforms_of(frames, sl))
        return p[0], n[0]

    @torch.no_grad()
    def garment_template(self, outfit_idx: int, outfit: str) -> tuple[np.ndarray, np.ndarray]:
        """The learned garment template of an outfit at the fixed queries, rest space: points, unit normals ``(M,3)``."""
        m = self.model
        g = m.garment_branch(torch.tensor([outfit_idx]), self.face_idx, self.bary)
        pts = m.rest_points(self.face_idx, self.bary) + m.config.frame_scale * g["r_g"][0]
        return pts.numpy(), m.garment_template_normals(g["n_g"], self.face_idx, self.bary)[0].numpy()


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
        self.bundles, self.outfit_names, self.n_points = bundles, list(outfit_names), n_points
        self.template = torch.as_tensor(first.rest_vertices, dtype=torch.float32)
        self.faces = torch.as_tensor(first.faces)

    def __call__(self, frames: dict, i: int) -> tuple[np.ndarray, np.ndarray]:
        name = self.outfit_names[int(frames["outfit"][i])]
        if name not in self.bundles:
            raise ValueError(f"frame {frames['names'][i]} is of outfit {name!r}, which has no bundle")
        b = self.bundles[name]
        v = frames["verts"][i : i + 1].numpy()
        R = None
        if "gravity_up" in b.manifest.get("canonical", {}):
            # a canonical frame has no root rotation, so it would give the bundle the wrong down direction: pose
            # the body in the world with the frame's root rotation, and bring the points back (the frame turns
            # about the canonical origin, the root, so no translation enters)
            if "root_rotation" not in frames:
                raise ValueError(f"bundle {name!r} takes the gravity direction, and these frames do not record their "
                                 "root rotation (no global_orient)")
            R = frames["root_rotation"][i : i + 1].double()
            v = to_world(torch.as_tensor(v).double(), R).float().numpy()
        A, _ = b.transforms_from_vertices(v)
        p, n = b.clothe(v, A, self.n_points)
        if R is not None:
            p, n = (to_canonical(torch.as_tensor(x).double(), R).float().numpy() for x in (p, n))
        return p[0], n[0]

    def garment_template(self, outfit_idx: int, outfit: str) -> tuple[np.ndarray, np.ndarray]:
        """The bundle's baked garment template (``template.ply``), its first ``n_points`` points and normals."""
        p, n = self.bundles[outfit].template()
        return p[: self.n_points], n[: self.n_points]


def as_points(model, n_points: int):
    """``model`` as a frame -> points callable: a network wrapped in :class:`NetworkPoints`; anything else (a
    :class:`BundlePoints`, or another callable with its interface: ``template``, ``faces``, ``garment_template``)
    as is."""
    return NetworkPoints(model, n_points) if isinstance(model, torch.nn.Module) else model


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


def garment_meshes(root, names: list[str], split: str, garments: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each frame's true garment mesh ``(vertices (G,3), faces)``: the frame file's ``garment_verts`` (canonical,
    as its scan) with the rest garment's faces; ``names`` as ``outfit/scan_name``."""
    from ..data.packed import frame_path, read_frame

    out = []
    for name in names:
        outfit, scan = name.split("/", 1)
        z = read_frame(frame_path(root, outfit, split, scan), ("garment_verts",))
        if z.get("garment_verts") is None:
            raise ValueError(f"frame {name} has no garment_verts: its garment measures cannot be computed")
        out.append((np.asarray(z["garment_verts"], np.float64), np.asarray(garments[outfit][1])))
    return out


def garment_measures(points, body, outfit_names: list[str], garments: dict, reference_points: int = 50_000,
                     seed: int = 0) -> dict:
    """``{outfit: template_coverage}`` of the model's (or bundle's) garment template against each outfit's
    rest garment scanned with the exposed rest body (:func:`closet.model.data.scan.rest_scan`)."""
    from ..data.scan import rest_scan

    out = {}
    for k, name in enumerate(outfit_names):
        if name in garments:
            ref = rest_scan(body, garments[name], reference_points, seed)
            out[name] = template_coverage(points.garment_template(k, name)[0], ref.points, ref.labels)
    return out


def render_templates(model, body, outfit_names: list[str], garments: dict, path: str | Path, n_points: int = 50_000
                     ) -> Path:
    """PNG, one row per outfit with a rest garment: the learned garment template (red) front and side, each beside
    the rest reference it is scored against (green)."""
    from ..data.scan import rest_scan
    from ..viz.render import frame_bounds, render_points, save_png

    points = as_points(model, n_points)
    grid, titles = [], []
    for k, name in enumerate(outfit_names):
        if name not in garments:
            continue
        tp, tn = points.garment_template(k, name)
        ref = rest_scan(body, garments[name])
        row, row_titles = [], []
        for view in ("front", "side"):
            bounds = frame_bounds(tp, ref.points, view=view)
            row += [render_points(tp, "pred", tn, view=view, size=(300, 400), bounds=bounds),
                    render_points(ref.points, "gt", ref.normals, view=view, size=(300, 400), bounds=bounds)]
            row_titles += [f"{name} template {view}", f"rest garment {view}"]
        grid.append(row)
        titles.append(row_titles)
    if not grid:
        raise ValueError("no outfit has a rest garment to render the template against")
    return save_png(grid, path, titles)


def poisson_p90(points: np.ndarray, normals: np.ndarray, ref: np.ndarray) -> float:
    """The p90 distance (m) of the Poisson mesh of oriented points (the service's ``output=mesh``) to ``ref``."""
    from closet.service.meshing import reconstruct

    v, f, _ = reconstruct(points, normals, POISSON_DEPTH, POISSON_TRIM)
    return mesh_distance(v, f, ref)


def evaluate(model, body, frames: dict, outfit_names: list[str], n_points: int = 50_000,
             garments: dict | None = None, joint_transforms: torch.Tensor | None = None,
             flagged: list[bool] | None = None, flag_rule: str = FLAG_RULE, split: str = "test",
             meshes: list | None = None, poisson: bool = False,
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
        meshes: optional, per frame, its true garment mesh (:func:`garment_meshes`): the CloSET rows then carry
            ``thickness_p50`` / ``thickness_p90``. With ``garments`` the result has ``"template"``
            (:func:`garment_measures`).
        poisson: also the Poisson mesh measure (needs the ``[mesh]`` extra): ``poisson_p90`` in the CloSET rows
            and a ``scan_poisson`` method, the scan's own Poisson mesh against the scan.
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
    if meshes is not None and len(meshes) != len(frames["outfit"]):
        raise ValueError(f"meshes has {len(meshes)} entries for {len(frames['outfit'])} frames")
    methods: dict[str, list] = {"closet": [], "body": []}
    if garments and joint_transforms is not None:
        methods["skinned_template"] = []
    if poisson:
        methods["scan_poisson"] = []
    for i in range(len(frames["outfit"])):
        sl = slice(i, i + 1)
        oid = int(frames["outfit"][i])
        gt, gtn = frames["scan"][i].numpy(), frames["scan_n"][i].numpy()
        lab = frames["scan_labels"][i].numpy() if "scan_labels" in frames else None
        p, n = points(frames, i)
        row = chamfer_pop(p, n, gt, gtn, lab)
        if meshes is not None and lab is not None:
            row.update(garment_thickness(p, gt, lab, *meshes[i]))
        if poisson:
            row["poisson_p90"] = poisson_p90(p, n, gt)
            methods["scan_poisson"].append({"poisson_p90": poisson_p90(gt, gtn, gt)})
        methods["closet"].append(row)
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
    if garments:
        result["template"] = garment_measures(points, body, outfit_names, garments)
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
    names = [m for m, r in result["methods"].items() if "chamfer" in r["summary"]["mean"]]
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


def garment_table(result: dict) -> list[str]:
    """Markdown rows of the garment measures per outfit (empty where the evaluation has none): the template against
    the rest garment, the predicted garment's thickness, and the Poisson mesh against the scan's own."""
    templates = result.get("template") or {}
    outfits = result.get("outfits") or {}
    if not templates and not any("thickness_p90" in o["methods"]["closet"]["mean"] for o in outfits.values()):
        return []
    rows = ["", "Garment measures (template: rest garment farther than 1 / 2 cm from the learned template, and their "
                "Chamfer in 1e-4 m^2; thickness: predicted garment points to the true garment surface, p50 / p90 mm; "
                f"Poisson mesh (depth {POISSON_DEPTH}, trim {POISSON_TRIM}) to the scan, p90 mm, CloSET / the scan's own):",
            "", "| outfit | template far 1 cm (%) | far 2 cm (%) | template Chamfer | thickness p50 / p90 (mm) "
                "| Poisson p90 (mm) | x the scan's own |", "|---|---|---|---|---|---|---|"]
    for name in dict.fromkeys([*templates, *outfits]):
        t = templates.get(name)
        cells = [f"{100 * t['far_1cm']:.1f}", f"{100 * t['far_2cm']:.1f}", f"{1e4 * t['chamfer']:.3f}"] if t else ["", "", ""]
        o = outfits.get(name, {}).get("methods", {})
        c = o.get("closet", {}).get("mean", {})
        cells.append(f"{c['thickness_p50']:.1f} / {c['thickness_p90']:.1f}" if "thickness_p90" in c else "")
        sc = o.get("scan_poisson", {}).get("mean", {})
        if "poisson_p90" in c and "poisson_p90" in sc:
            cells += [f"{c['poisson_p90']:.1f} / {sc['poisson_p90']:.1f}", f"{c['poisson_p90'] / sc['poisson_p90']:.2f}x"]
        else:
            cells += ["", ""]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return rows


def markdown_table(result: dict) -> str:
    """The summary as markdown (paper units; outliers in percent): one table over all frames, one per
    outfit when there are several, and the means per motion."""

    def table(summaries: dict) -> list[str]:
        rows = ["| method | Chamfer mean (1e-4 m^2) | Chamfer max | normal mean (1e-1) | normal max | outliers > 3 cm (%) "
                "| garment / skin (%) |", "|---|---|---|---|---|---|---|"]
        for name, s in summaries.items():
            m, x = s["mean"], s["max"]
            if "chamfer" not in m:  # scan_poisson: only the mesh measure
                continue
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
    rows += garment_table(result)
    split = result.get("split", "test")
    per_motion = motion_table(result)
    if per_motion:
        rows += ["", f"Per {'test' if split == 'test' else 'training'} motion (means; Chamfer 1e-4 m^2, normals 1e-1, "
                     "outliers > 3 cm in %):", "", *per_motion]
    kind = SPLITS[split]
    return "\n".join(rows) + f"\n\n{len(result['frames'])} {kind} frames, {result['n_points']} predicted points.\n"


def manifest_metrics(result: dict, outfit: str) -> dict:
    """One outfit's summaries of an evaluation, as a bundle manifest's ``metrics`` holds them: method -> summary
    (``closet export --metrics``, ``closet eval --record``)."""
    own = result.get("outfits", {}).get(outfit)
    return dict(own["methods"]) if own else {k: v["summary"] for k, v in result["methods"].items()}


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
