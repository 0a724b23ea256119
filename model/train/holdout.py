"""Unseen outfits, evaluated (POP's protocol): is a garment code fitted to one scan, with a network that never
saw the outfit, as good as a model trained on that outfit's whole training split?

:func:`run_holdout` trains, with one set of training settings (same network, budget and seed):

* **base**: one multi-outfit model on every outfit of ``train.outfits`` except ``holdout``;
* **specific**: the outfit-specific model on ``holdout`` alone (or takes one given as a checkpoint, for
  example the ``csf_etd`` run of ``closet ablate``, which has the same settings);

then fits a new garment code of ``holdout`` into the frozen base network
(:func:`closet.model.train.fit.fit_garment_code`) from ``fit_frames`` scans of its training split (frames
``0, fit_stride, ...``), and
evaluates the fitted and the specific model on the held-out outfit's unseen test motions, beside the posed
body and, where the dataset has the rest garment, the skinned template. Every training run is resumable (a
checkpoint every epoch) and a finished fit is reused. Writes ``holdout.md``, ``holdout.json``, ``fit.png``
(the fit's loss curves) and ``renders.png`` (specific vs fitted on one unseen frame) into ``out_dir``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..config import check_fields
from .fit import FitConfig, fit_garment_code, with_garment_code, write_report
from .frames import load_frames
from .trainer import TrainConfig, load_checkpoint_model, train_resumable

__all__ = ["HoldoutConfig", "run_holdout", "holdout_table"]

#: ``frame_source(outfits, split, max_frames, stride) -> frames`` (the dict of :func:`load_frames`)
FrameSource = Callable[[list, str, "int | None", int], dict]


@dataclass
class HoldoutConfig:
    """One held-out-outfit study. ``train.outfits`` lists every outfit of the study, ``holdout`` among them."""

    train: TrainConfig = field(default_factory=TrainConfig)
    holdout: str = "skirt"
    specific: str | None = None  #: checkpoint of an outfit-specific model; None: trained into out/specific
    fit: FitConfig = field(default_factory=FitConfig)
    fit_frames: int = 1  #: scans of the held-out outfit the code is fitted to (POP: one)
    fit_stride: int = 200  #: they are training frames 0, fit_stride, 2 fit_stride, ... of the held-out outfit
    #: the base model's frame stride (None: train.frame_stride); train.frame_stride x the number of base outfits
    #: gives it the specific model's number of steps per epoch
    base_frame_stride: int | None = None
    out_dir: str = "runs/holdout"
    eval_points: int = 50_000
    eval_stride: int = 4  #: every k-th test frame
    eval_max_frames: int | None = None

    def __post_init__(self):
        if self.holdout not in self.train.outfits:
            raise ValueError(f"holdout outfit {self.holdout!r} is not in train.outfits {self.train.outfits}")
        if len(self.train.outfits) < 2:
            raise ValueError("a held-out-outfit study needs at least one other outfit to train the base model on")
        if self.fit_frames < 1 or self.fit_stride < 1:
            raise ValueError(f"fit_frames and fit_stride must be at least 1, got {self.fit_frames}, {self.fit_stride}")

    def run_config(self, which: str) -> TrainConfig:
        """Training settings of ``'base'`` (the other outfits) or ``'specific'`` (the held-out outfit alone): the
        shared ones, their outfits and folder, and a checkpoint every epoch (exact resume)."""
        cfg = TrainConfig.from_dict(self.train.to_dict())
        if which == "base":
            cfg.outfits = [o for o in self.train.outfits if o != self.holdout]
            cfg.frame_stride = self.base_frame_stride or cfg.frame_stride
        elif which == "specific":
            cfg.outfits = [self.holdout]
        else:
            raise ValueError(f"run is 'base' or 'specific', got {which!r}")
        cfg.out_dir = str(Path(self.out_dir) / which)
        cfg.save_every = 1
        return cfg

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> HoldoutConfig:
        d = dict(d)
        check_fields(cls, d, "held-out-outfit settings")
        if isinstance(d.get("train"), dict):
            d["train"] = TrainConfig.from_dict(d["train"])
        if isinstance(d.get("fit"), dict):
            d["fit"] = FitConfig.from_dict(d["fit"])
        return cls(**d)


#: training settings that must agree between the base and the outfit-specific model
SHARED = ("network", "epochs", "batch_size", "lr", "lr_codes", "lr_schedule", "lr_final", "normal_start", "query_points",
          "scan_points", "seed", "loss", "body")


def _differences(base: dict, spec: dict) -> list[str]:
    """Network-config fields (the outfit count aside) and shared training settings in which two checkpoints
    differ."""
    a, b = base["network_config"], spec["network_config"]
    net = [k for k in set(a) | set(b) if k != "num_outfits" and a.get(k) != b.get(k)]
    ta, tb = base["train_config"], spec["train_config"]
    return sorted(net + [f"train.{k}" for k in SHARED if ta.get(k) != tb.get(k)])


def run_holdout(cfg: HoldoutConfig, body=None, frame_source: FrameSource | None = None, progress: bool = True) -> dict:
    """Train (resumably), fit, evaluate and report one held-out-outfit study; returns the ``holdout.json`` dict.

    ``frame_source`` supplies frames (tests pass in-memory ones); by default they are loaded from
    ``cfg.train.data_root`` with :func:`load_frames`, test frames in their own outfit order."""
    from ..body import load_body_model
    from .evaluate import baseline_inputs, evaluate, render_rows

    t = cfg.train
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "holdout_config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    body = body if body is not None else load_body_model(t.body)
    from_disk = frame_source is None
    if from_disk:
        def frame_source(outfits, split, max_frames, stride):
            return load_frames(t.data_root, outfits, split, body, max_frames, stride, t.seed)

    base_cfg = cfg.run_config("base")
    base_ck = train_resumable(base_cfg, body, frame_source(base_cfg.outfits, "train", t.max_frames,
                                                           base_cfg.frame_stride), progress)
    base, base_d, _ = load_checkpoint_model(base_ck, body=body)
    if cfg.specific:
        spec_ck = Path(cfg.specific)
    else:
        spec_cfg = cfg.run_config("specific")
        spec_ck = train_resumable(spec_cfg, body, frame_source([cfg.holdout], "train", t.max_frames, t.frame_stride),
                                  progress)
    specific, spec_d, _ = load_checkpoint_model(spec_ck, body=body)
    if list(spec_d["outfits"]) != [cfg.holdout]:
        raise ValueError(f"{spec_ck}: the outfit-specific model is trained on {list(spec_d['outfits'])}, "
                         f"not on {cfg.holdout!r} alone")
    differ = _differences(base_d, spec_d) + (["epochs done"] if int(spec_d["epoch"]) != int(base_d["epoch"]) else [])
    if differ:
        raise ValueError(f"{spec_ck}: the outfit-specific model must share the base model's network and training "
                         f"settings; it differs in {differ}")

    # the fit: a few scans of the held-out outfit's training split (never seen by the base network)
    scans = frame_source([cfg.holdout], "train", cfg.fit_frames, cfg.fit_stride)
    code_path = out / "fitted_code.pt"
    stamp = {"base": str(base_ck), "base_epoch": int(base_d["epoch"]), "scans": list(scans["names"]),
             "fit": cfg.fit.to_dict()}
    previous = torch.load(code_path, weights_only=True) if code_path.is_file() else None
    if previous is not None and previous["stamp"] == json.loads(json.dumps(stamp)):
        code = previous["code"]
    else:
        code, history = fit_garment_code(base, scans, cfg.fit, progress=progress)
        write_report(history, cfg.fit, out)
        torch.save({"code": code, "stamp": stamp}, code_path)
    fitted = with_garment_code(base, code)

    test = frame_source([cfg.holdout], "test", cfg.eval_max_frames, cfg.eval_stride)
    garments, transforms = baseline_inputs(t.data_root, [cfg.holdout], test["names"], body) if from_disk else (None, None)
    with torch.no_grad():
        res_spec = evaluate(specific, body, test, [cfg.holdout], cfg.eval_points, garments, transforms)
        res_fit = evaluate(fitted, body, test, [cfg.holdout], cfg.eval_points)
    result = {
        "holdout": cfg.holdout,
        "base_outfits": base_cfg.outfits,
        "epochs": int(base_d["epoch"]),
        "fit_scans": list(scans["names"]),
        "fit_steps": cfg.fit.steps,
        "frames": res_spec["frames"],
        "n_points": res_spec["n_points"],
        "methods": {"specific": res_spec["methods"]["closet"], "fitted": res_fit["methods"]["closet"],
                    **{k: v for k, v in res_spec["methods"].items() if k != "closet"}},
        "checkpoints": {"base": str(base_ck), "specific": str(spec_ck)},
    }
    (out / "holdout.json").write_text(json.dumps(result, indent=2))
    (out / "holdout.md").write_text(holdout_table(result, cfg))
    render_rows({f"specific ({cfg.holdout})": specific, f"fitted ({len(scans['names'])} scan)": fitted}, body, test,
                out / "renders.png", cfg.eval_points)
    return result


def holdout_table(result: dict, cfg: HoldoutConfig) -> str:
    """Markdown: the outfit-specific model, the fitted code and the baselines on the held-out outfit's unseen
    motions (paper units), and the fitted/specific ratio."""
    h, base = result["holdout"], ", ".join(result["base_outfits"])
    labels = {"specific": f"outfit-specific model (trained on {h})",
              "fitted": f"fitted code, network trained on {base} ({len(result['fit_scans'])} scan(s), "
                        f"{result['fit_steps']} steps)",
              "skinned_template": "skinned template (no network)", "body": "posed body alone"}
    rows = ["| method | Chamfer mean (1e-4 m^2) | Chamfer max | normal mean (1e-1) | normal max | outliers > 3 cm (%) |",
            "|---|---|---|---|---|---|"]
    for key, r in result["methods"].items():
        m, x = r["summary"]["mean"], r["summary"]["max"]
        out = f"{100 * m['outliers']:.2f}" if "outliers" in m else ""
        rows.append(f"| {labels.get(key, key)} | {m['chamfer']:.3f} | {x['chamfer']:.3f} | {m['normal_l1']:.3f} | "
                    f"{x['normal_l1']:.3f} | {out} |")
    s, f = (result["methods"][k]["summary"]["mean"] for k in ("specific", "fitted"))
    t = cfg.train
    rows += ["", f"Fitted / specific: Chamfer {f['chamfer'] / s['chamfer']:.2f}x, normals "
                 f"{f['normal_l1'] / s['normal_l1']:.2f}x. {len(result['frames'])} unseen-motion frames of {h}, "
                 f"{result['n_points']} predicted points; both networks {t.network!r}, {result['epochs']} epochs, "
                 f"seed {t.seed}; training frame stride {cfg.base_frame_stride or t.frame_stride} over {base} (base), "
                 f"{t.frame_stride} over {h} (specific); fitted to {', '.join(result['fit_scans'])}."]
    return "\n".join(rows) + "\n"
