"""The paper's ablation (Table 5 and the backbone study): UV features (the POP baseline) against continuous
surface features, each with and without the explicit template decomposition, trained and evaluated on the
same data with the same budget and seeds.

Variants (:data:`VARIANTS`, network fields over the run's ``network``):

=============  =========================================================================
``pop``        UV position map -> UNet, UV garment code, one query per valid UV pixel, one decoder
``pop_etd``    the same with the garment and pose decoders (ETD)
``pointnet``   PointNet global-feature backbone on the body vertices, with ETD
``csf``        PointNet++ continuous surface features, one decoder (CloSET without ETD)
``csf_etd``    CloSET
=============  =========================================================================

:func:`run_ablation` trains each variant into ``out/<variant>/`` (resumable: a run continues from its
``last.pt``, saved every epoch, and a finished variant's ``eval.json`` is reused), evaluates it on the test
split, and writes ``out/ablation.md`` (Chamfer and normal error, mean and max, outliers), ``out/ablation.json``
and ``out/renders.png`` (one unseen frame per variant: where UV seams show, points gather or gap).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..config import check_fields
from .frames import load_frames
from .trainer import TrainConfig, load_checkpoint_model, train_resumable

__all__ = ["VARIANTS", "AblationConfig", "run_ablation", "ablation_table"]

VARIANTS: dict[str, dict] = {
    "pop": {"encoder": "uv", "etd": False},
    "pop_etd": {"encoder": "uv", "etd": True},
    "pointnet": {"encoder": "pointnet", "etd": True},
    "csf": {"encoder": "pointnet2", "etd": False},
    "csf_etd": {"encoder": "pointnet2", "etd": True},
}

LABELS = {"pop": "POP (UV UNet)", "pop_etd": "POP + ETD", "pointnet": "PointNet (global) + ETD",
          "csf": "CSF (PointNet++), no ETD", "csf_etd": "CSF + ETD (CloSET)"}


@dataclass
class AblationConfig:
    """One ablation: every variant trains with ``train`` (same data, budget, seed), with its
    :data:`VARIANTS` fields set over ``train.network_overrides``."""

    train: TrainConfig = field(default_factory=TrainConfig)
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    out_dir: str = "runs/ablation"
    eval_points: int = 50_000
    eval_stride: int = 4  #: every k-th test frame
    eval_max_frames: int | None = None

    def __post_init__(self):
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"unknown ablation variants {unknown} (known: {', '.join(VARIANTS)})")
        if not self.variants:
            raise ValueError("an ablation needs at least one variant")

    def variant_config(self, name: str) -> TrainConfig:
        """The training settings of one variant: the shared ones, its network fields, its own folder, and a
        checkpoint every epoch (exact resume after an interruption)."""
        cfg = TrainConfig.from_dict(self.train.to_dict())
        cfg.network_overrides = {**cfg.network_overrides, **VARIANTS[name]}
        cfg.out_dir = str(Path(self.out_dir) / name)
        cfg.save_every = 1
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> AblationConfig:
        d = dict(d)
        check_fields(cls, d, "ablation settings")
        if isinstance(d.get("train"), dict):
            d["train"] = TrainConfig.from_dict(d["train"])
        return cls(**d)


def run_ablation(cfg: AblationConfig, body=None, train_frames: dict | None = None, test_frames: dict | None = None,
                 progress: bool = True) -> dict:
    """Train and evaluate every variant of ``cfg`` (resumable), then write the table and renders.

    ``train_frames`` / ``test_frames`` (from :func:`load_frames`) and ``body`` may be passed in (tests);
    otherwise they are loaded from ``cfg.train.data_root``. Returns ``{variant: eval result}``."""
    from ..body import load_body_model
    from .evaluate import evaluate, render_rows

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ablation_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    t = cfg.train
    body = body if body is not None else load_body_model(t.body)
    if train_frames is None:
        train_frames = load_frames(t.data_root, t.outfits, "train", body, t.max_frames, t.frame_stride, t.seed)
    if test_frames is None:
        test_frames = load_frames(t.data_root, t.outfits, "test", body, cfg.eval_max_frames, cfg.eval_stride)
    results: dict[str, dict] = {}
    models = {}
    for name in cfg.variants:
        vcfg = cfg.variant_config(name)
        done = Path(vcfg.out_dir) / "eval.json"
        ck = train_resumable(vcfg, body, train_frames, progress)
        model, ckd, _ = load_checkpoint_model(ck, body=body)
        models[name] = model
        previous = json.loads(done.read_text()) if done.is_file() else None
        if previous is not None and previous.get("epochs") == int(ckd["epoch"]):
            results[name] = previous
            continue
        with torch.no_grad():
            res = evaluate(model, body, test_frames, list(t.outfits), n_points=cfg.eval_points)
        res["epochs"] = int(ckd["epoch"])
        res["parameters"] = model.parameter_summary()
        res["train_seconds"] = float(sum(h.get("seconds", 0.0) for h in ckd["history"]))
        done.write_text(json.dumps(res, indent=2))
        results[name] = res
    (out / "ablation.json").write_text(json.dumps({k: {"summary": r["methods"]["closet"]["summary"],
                                                       "epochs": r["epochs"], "parameters": r["parameters"],
                                                       "train_seconds": r["train_seconds"]}
                                                   for k, r in results.items()}, indent=2))
    (out / "ablation.md").write_text(ablation_table(results, cfg))
    render_rows({LABELS[k]: m for k, m in models.items()}, body, test_frames, out / "renders.png", cfg.eval_points)
    return results


def ablation_table(results: dict[str, dict], cfg: AblationConfig) -> str:
    """Markdown: one row per variant (the model's own numbers on the unseen motions), paper units."""
    rows = ["| variant | Chamfer mean (1e-4 m^2) | Chamfer max | normal mean (1e-1) | normal max | outliers > 3 cm (%) "
            "| network parameters | train time (min) |", "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        s = r["methods"]["closet"]["summary"]
        m, x = s["mean"], s["max"]
        rows.append(f"| {LABELS[name]} | {m['chamfer']:.3f} | {x['chamfer']:.3f} | {m['normal_l1']:.3f} | "
                    f"{x['normal_l1']:.3f} | {100 * m.get('outliers', float('nan')):.2f} | "
                    f"{r['parameters']['network'] / 1e6:.2f}M | {r['train_seconds'] / 60:.1f} |")
    any_r = next(iter(results.values()))
    body_s = any_r["methods"]["body"]["summary"]["mean"]
    t = cfg.train
    rows += ["", f"Posed body alone: Chamfer {body_s['chamfer']:.3f}, normals {body_s['normal_l1']:.3f}. "
                 f"{len(any_r['frames'])} unseen-motion frames of {', '.join(t.outfits)}, {any_r['n_points']} predicted "
                 f"points (POP: its valid UV pixels, up to that many); every variant: network {t.network!r}, "
                 f"{t.epochs} epochs, seed {t.seed}, {t.query_points} query / {t.scan_points} scan points per step."]
    return "\n".join(rows) + "\n"
