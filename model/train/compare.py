"""Several evaluations side by side: checkpoints of one run (where is the curve heading?), or a checkpoint
against exported bundles, on the frames that all of them scored (of one split: the test motions, or the training ones).

Each evaluation is the result of :func:`closet.model.train.evaluate.evaluate` (``eval.json``); one run may
be spread over several results (``closet eval --bundle`` writes one per outfit). Per outfit and run the
comparison gives the project's targets (docs/results/default_outfits.md): Chamfer as a fraction of the skinned
template's, CloSET's normal error against the posed body's, and the outlier fraction, over all shared frames
and per motion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .evaluate import SPLITS, motion_of
from .metrics import summarize

#: the targets the comparison plots: Chamfer / skinned template, normal error / the posed body's, outliers
TARGETS = {"chamfer_ratio": 0.3, "normal_ratio": 1.0, "outliers": 0.02}
#: one plot panel per target: (row key, title, scale to the plotted unit)
PANELS = (("chamfer_ratio", "Chamfer / skinned template", 1.0), ("normal_ratio", "normal error / posed body's", 1.0),
          ("outliers", "outliers > 3 cm (%)", 100.0))


def per_frame(results: list[dict]) -> dict[str, dict[str, dict]]:
    """``{frame name: {method: metrics}}`` of one run's results (raw units, as stored). A frame scored twice
    is refused: the results would disagree on which to use."""
    out: dict[str, dict[str, dict]] = {}
    for r in results:
        for i, name in enumerate(r["frames"]):
            if name in out:
                raise ValueError(f"frame {name} is in more than one result of the same run")
            out[name] = {m: v["per_frame"][i] for m, v in r["methods"].items()}
    return out


def target_row(frames: dict[str, dict[str, dict]], names: list[str]) -> dict:
    """The targets over the frames ``names`` of one run's :func:`per_frame` table (a row of :func:`compare`)."""
    s = {m: summarize([frames[n][m] for n in names])["mean"] for m in frames[names[0]]}
    c = s["closet"]
    row = {"frames": len(names), "chamfer": c["chamfer"], "normal": c["normal_l1"], "outliers": c.get("outliers", np.nan),
           "body_normal": s["body"]["normal_l1"], "normal_ratio": c["normal_l1"] / s["body"]["normal_l1"]}
    tpl = s.get("skinned_template")
    row["chamfer_ratio"] = c["chamfer"] / tpl["chamfer"] if tpl else np.nan
    # the garment measures, where the evaluations have them (mm; the Poisson mesh against the scan's own)
    row["thickness_p90"] = c.get("thickness_p90", np.nan)
    scan = s.get("scan_poisson", {})
    row["poisson_ratio"] = c["poisson_p90"] / scan["poisson_p90"] if "poisson_p90" in c and "poisson_p90" in scan else np.nan
    return row


def compare(runs: dict[str, list[dict]]) -> dict:
    """The runs on the frames all of them scored.

    Args:
        runs: ``{label: [eval result, ...]}`` in the order to show them (e.g. by epoch).
    Returns:
        ``{"frames": [shared names], "split": "test" | "train", "outfits": {outfit: {label: row}}, "motions":
        {motion: {label: row}}}``,
        a row holding ``frames``, ``chamfer`` (1e-4 m^2), ``chamfer_ratio`` (CloSET / skinned template; NaN
        without that baseline), ``normal``, ``body_normal`` (1e-1), ``normal_ratio``, ``outliers`` (fraction),
        ``thickness_p90`` (mm) and ``poisson_ratio`` (the Poisson mesh's p90 / the scan's own; both NaN where
        the evaluations lack the garment measures).
    """
    if len(runs) < 1:
        raise ValueError("nothing to compare: give at least one run")
    splits = {r.get("split", "test") for rs in runs.values() for r in rs}
    if len(splits) > 1:
        raise ValueError(f"the results are of different splits ({', '.join(sorted(splits))}): compare one at a time")
    tables = {label: per_frame(rs) for label, rs in runs.items()}
    shared = sorted(set.intersection(*(set(t) for t in tables.values())))
    if not shared:
        raise ValueError("the runs share no frame (other data, or other --frame-stride)")
    out = {"frames": shared, "split": splits.pop() if splits else "test", "outfits": {}, "motions": {}}
    for key, group in (("outfits", lambda n: n.split("/", 1)[0]), ("motions", motion_of)):
        for g in dict.fromkeys(group(n) for n in shared):
            names = [n for n in shared if group(n) == g]
            out[key][g] = {label: target_row(t, names) for label, t in tables.items()}
    return out


def markdown(cmp: dict) -> str:
    """Per outfit, then per motion: a row per run."""
    head = ("| {} | run | frames | Chamfer (1e-4 m^2) | / skinned template | normals (1e-1) | / posed body "
            "| outliers > 3 cm (%) | garment p90 (mm) | Poisson p90 / scan's |")
    rows = []
    for key in ("outfits", "motions"):
        rows += ["", head.format(key[:-1]), "|---|---|---|---|---|---|---|---|---|---|"]
        for g, per in cmp[key].items():
            for label, r in per.items():
                thick = "" if np.isnan(r.get("thickness_p90", np.nan)) else f"{r['thickness_p90']:.1f}"
                pois = "" if np.isnan(r.get("poisson_ratio", np.nan)) else f"{r['poisson_ratio']:.2f}x"
                rows.append(f"| {g} | {label} | {r['frames']} | {r['chamfer']:.3f} | {r['chamfer_ratio']:.3f}x "
                            f"| {r['normal']:.3f} | {r['normal_ratio']:.3f}x | {100 * r['outliers']:.2f} | {thick} | {pois} |")
    return (f"{len(cmp['frames'])} {SPLITS[cmp.get('split', 'test')]} frames scored by every run. Targets: Chamfer at most "
            f"{TARGETS['chamfer_ratio']}x the skinned template's, normals below the posed body's, outliers at most "
            f"{100 * TARGETS['outliers']:.0f}%.\n" + "\n".join(rows) + "\n")


def plot(cmp: dict, path: str | Path) -> Path:
    """The three targets per outfit across the runs (in their order), the target as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(next(iter(cmp["outfits"].values())))
    x = np.arange(len(labels))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (key, title, scale) in zip(axes, PANELS):
        for outfit, per in cmp["outfits"].items():
            ax.plot(x, [scale * per[lb][key] for lb in labels], marker="o", label=outfit)
        ax.axhline(scale * TARGETS[key], color="k", ls="--", lw=1, label="target")
        ax.set_title(title)
        ax.set_xticks(x, labels, rotation=20, ha="right")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{len(cmp['frames'])} shared {SPLITS[cmp.get('split', 'test')]} frames", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
