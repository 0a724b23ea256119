"""Training CloSET on packed datasets (the synthetic default or a user's ReSynth/CAPE-style data).

One step: a batch of frames ``(posed body, vtransf, scan)``; fresh random query points on the body
surface (a benefit of the continuous surface: every step sees new points); a random subset of the scan;
the paper's loss (:func:`closet.model.train.losses.closet_loss`). Adam with lr 3e-4 for the network and
5e-4 for the garment codes (POP), batch 4, the normal term from 250/400 of the schedule.

Point counts per step (``TrainConfig.query_points``, ``scan_points``) are below the 50K used for
evaluation to keep a CPU step fast; Chamfer terms are means, so their scale does not depend on them.

Outputs in ``out_dir``: ``config.json``, ``log.csv`` (one row per epoch), ``curves.png``, checkpoints
``last.pt`` (and ``epoch_XXXX.pt`` every ``save_every``), loadable with ``torch.load(weights_only=True)``.
Deterministic for a fixed seed (seeded init, data order, query points, scan subsets, and the load-time
subsets that cut scans of uneven size to a common one, see :func:`load_frames`); ``--resume`` continues
from ``last.pt`` with the same random streams.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import check_fields
from .frames import gravity_of, load_frames, rest_references, transforms_of
from .losses import LossWeights, closet_loss, point_tree, smoothness_loss, subsample_scan, template_loss


@dataclass
class TrainConfig:
    """Training settings; defaults are the paper's where it gives them."""

    data_root: str = "datasets/synth"
    outfits: list[str] = field(default_factory=lambda: ["skirt"])
    body: str = "anny"  #: body model spec (closet.model.body.load_body_model)
    out_dir: str = "runs/skirt"
    network: str = "paper"  #: "paper" (ClosetConfig defaults) or "small" (ClosetConfig.small())
    network_overrides: dict = field(default_factory=dict)  #: ClosetConfig fields to override
    epochs: int = 400
    batch_size: int = 4
    lr: float = 3e-4
    lr_codes: float = 5e-4  #: POP's garment-code learning rate
    lr_skin: float = 1e-2  #: the learned query-skinning table's rate (``query_skinning="learned"`` networks only)
    normal_start: float = 250 / 400  #: fraction of the epochs after which L_n is on
    lr_schedule: str = "constant"  #: "constant" (the paper) | "cosine": both rates decay to lr_final x over the run
    lr_final: float = 0.05  #: the cosine schedule's last rate, as a fraction of the first
    #: the fraction of the run that the cosine schedule holds the first rate before it decays (0: it decays over
    #: the whole run; e.g. 26/30 with init_from an epoch-26 checkpoint of a constant-rate run: a decaying tail)
    lr_decay_start: float = 0.0
    query_points: int = 10_000  #: fresh random surface points per step (evaluation uses 50K)
    scan_points: int = 10_000  #: scan points per step (random subset of the ~40K)
    normal_full_scan: bool = True  #: L_n looks up normals in the whole scan, not the subset (as the paper)
    max_frames: int | None = None  #: use only the first N training frames (quick runs)
    frame_stride: int = 1  #: use every k-th training frame (consecutive 30 fps frames are near duplicates)
    seed: int = 0
    #: a checkpoint whose weights, optimiser state, epoch count and history start this run: fine-tuning a
    #: trained model on other data (same outfits, network and body); None starts from a seeded initialisation
    init_from: str | None = None
    save_every: int = 50
    threads: int = 2
    #: steps of the template stage before the first epoch: the garment branch alone (codes, garment encoder and
    #: decoder) fitted to each outfit's rest garment scanned with the exposed rest body (needs the dataset's
    #: ``garment.npz``); 0: the paper (no template stage). docs/method.md, "The template stage"
    template_steps: int = 0
    #: weight of the same template term in every training step, relative to the frame's own terms (``lambda_p`` and
    #: ``lambda_n`` x this); 0: the paper (no data term on the template)
    template_weight: float = 0.0
    template_reference_points: int = 50_000  #: points of each outfit's rest reference scan
    loss: LossWeights = field(default_factory=LossWeights)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        check_fields(cls, d, "training settings")
        if "loss" in d and isinstance(d["loss"], dict):
            # configs saved before the one schedule carry loss.normal_start_epoch: TrainConfig.normal_start rules
            d["loss"] = LossWeights(**{k: v for k, v in d["loss"].items() if k != "normal_start_epoch"})
        return cls(**d)

    def normal_start_epoch(self) -> int:
        return int(round(self.epochs * self.normal_start))

    def lr_factor(self, progress: float) -> float:
        """The learning-rate multiplier at ``progress`` in [0, 1] (steps done / all steps of the run): 1 for
        ``constant``; for ``cosine``, ``f + (1 - f) (1 + cos(pi q)) / 2`` with ``f = lr_final`` and ``q`` the
        progress through the decay, ``(progress - s) / (1 - s)`` clipped to [0, 1] with ``s = lr_decay_start``.
        A pure function of the step, so a resumed run follows the same schedule."""
        if self.lr_schedule == "constant":
            return 1.0
        if self.lr_schedule == "cosine":
            s = self.lr_decay_start
            q = min(max((float(progress) - s) / (1.0 - s), 0.0), 1.0)
            return self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * q))
        raise ValueError(f"lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}")

    @property
    def uses_template(self) -> bool:
        """Whether this run fits the garment template to the rest garment (stage or term)."""
        return self.template_steps > 0 or self.template_weight > 0

    def __post_init__(self):
        if self.template_steps < 0 or self.template_weight < 0:
            raise ValueError(f"template_steps and template_weight must be >= 0, got {self.template_steps}, "
                             f"{self.template_weight}")
        if not 0.0 <= self.lr_decay_start < 1.0:
            raise ValueError(f"lr_decay_start must be in [0, 1), got {self.lr_decay_start}")
        self.lr_factor(0.0)  # an unknown schedule is refused when the settings are made, not mid-run
        if not 0.0 < self.lr_final <= 1.0:
            raise ValueError(f"lr_final must be in (0, 1], got {self.lr_final}")


def build_network(cfg: TrainConfig, body, num_outfits: int):
    from ..network.closet import ClosetConfig

    base = ClosetConfig.small if cfg.network == "small" else ClosetConfig
    if cfg.network not in ("small", "paper"):
        raise ValueError(f"network must be 'paper' or 'small', got {cfg.network!r}")
    return network_for(base(num_outfits=num_outfits, **cfg.network_overrides), body)


def network_for(ncfg, body):
    """The :class:`~closet.model.network.closet.ClosetModel` of network settings ``ncfg`` on ``body`` (the one
    place a network meets its body: template, faces, UV layout, skinning weights)."""
    from ..network.closet import ClosetModel

    return ClosetModel(ncfg, body.rest_vertices, body.faces, getattr(body, "uv", None), getattr(body, "uv_faces", None),
                       body.weights if ncfg.query_skinning == "learned" else None)


class Trainer:
    """``Trainer(config).fit()``; also usable on in-memory frames (``frames=`` from :func:`load_frames`)."""

    def __init__(self, cfg: TrainConfig, frames: dict | None = None, body=None, progress: bool = True):
        from ..body import load_body_model

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.body = body if body is not None else load_body_model(cfg.body)
        # the rest references first: a dataset without rest garments is refused before its frames load
        self.references = (rest_references(cfg.data_root, cfg.outfits, self.body, cfg.template_reference_points, cfg.seed)
                           if cfg.uses_template else None)
        self.frames = frames if frames is not None else load_frames(cfg.data_root, cfg.outfits, "train", self.body,
                                                                    cfg.max_frames, cfg.frame_stride, cfg.seed)
        self._ref_trees = None if self.references is None else [point_tree(p) for p in self.references["points"]]
        self.model = build_network(cfg, self.body, len(cfg.outfits))
        # the fused kernel updates all parameters in one pass, not one by one (bench/bench_train_step.py)
        self.optim = torch.optim.Adam([
            {"params": self.model.network_parameters(), "lr": cfg.lr},
            {"params": [self.model.garment_codes], "lr": cfg.lr_codes},
        ] + ([{"params": [self.model.skin_logits], "lr": cfg.lr_skin}] if self.model.learned_skinning else []),
            fused=True)
        self.gen = torch.Generator().manual_seed(cfg.seed + 1)  # data order, query points, scan subsets
        self.epoch = 0
        self.template_step = 0  # steps of the template stage done
        self.history: list[dict] = []
        self.template_history: list[dict] = []
        self.progress = progress
        self.out = Path(cfg.out_dir)
        self._scan_trees: dict[int, object] = {}  # frame -> KD-tree of its whole scan (constant; built once)

    # ---- checkpoints ---------------------------------------------------------------------------
    def state(self) -> dict:
        return {"model": self.model.state_dict(), "optim": self.optim.state_dict(), "epoch": self.epoch,
                "template_step": self.template_step, "template_history": self.template_history,
                "generator": self.gen.get_state(), "torch_rng": torch.get_rng_state(), "history": self.history,
                "train_config": self.cfg.to_dict(), "network_config": self.model.config.to_dict(),
                "outfits": list(self.cfg.outfits), "body": self.body.name, "topology": self.body.topology_hash()}

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        tmp.replace(path)

    def resume(self, path: Path) -> None:
        """Continue from a checkpoint exactly: weights, optimiser, epoch, random streams and history. Also the
        start of a fine-tuning run (``init_from``): the same state, trained on this run's data."""
        from ..network.closet import ClosetConfig

        ck = torch.load(path, weights_only=True)
        if ck["topology"] != self.body.topology_hash():
            raise ValueError(f"{path}: checkpoint was trained on another body topology ({ck['body']})")
        if list(ck["outfits"]) != list(self.cfg.outfits):
            raise ValueError(f"{path}: checkpoint has outfits {list(ck['outfits'])}, this run {list(self.cfg.outfits)}")
        theirs, ours = ClosetConfig.from_dict(ck["network_config"]).to_dict(), self.model.config.to_dict()
        if theirs != ours:
            diff = sorted(k for k in ours if theirs.get(k) != ours[k])
            raise ValueError(f"{path}: checkpoint has another network (differs in {', '.join(diff)})")
        self.model.load_state_dict(ck["model"])
        self.optim.load_state_dict(ck["optim"])
        self.epoch = int(ck["epoch"])
        # checkpoints from before the template stage had none; one that is past epoch 0 is past its stage
        self.template_step = int(ck.get("template_step", 0))
        self.template_history = list(ck.get("template_history", []))
        if self.epoch > 0:
            self.template_step = max(self.template_step, self.cfg.template_steps)
        self.gen.set_state(ck["generator"])
        torch.set_rng_state(ck["torch_rng"])
        self.history = list(ck["history"])

    # ---- training ------------------------------------------------------------------------------
    def scan_tree(self, i: int):
        """The KD-tree of frame ``i``'s whole scan, in which the normal loss looks up normals: built on first
        use and kept, since the scan never changes (memory: bench/RESULTS.md, "One training step")."""
        if i not in self._scan_trees:
            self._scan_trees[i] = point_tree(self.frames["scan"][i])
        return self._scan_trees[i]

    def step(self, idx: torch.Tensor, use_normal: bool) -> dict[str, float]:
        f, c = self.frames, self.cfg
        fi, b = self.model.sample_queries(c.query_points, self.gen)
        full, full_n = f["scan"][idx], f["scan_n"][idx]
        scan, scan_n = subsample_scan(full, full_n, c.scan_points, self.gen)
        oid = f["outfit"][idx]
        out = self.model(f["verts"][idx], f["vtransf"][idx], oid, fi, b, gravity_of(self.model, f, idx),
                         transforms_of(f, idx))
        ref = (full, full_n) if (use_normal and c.normal_full_scan) else None
        trees = None if ref is None else [self.scan_tree(int(i)) for i in idx]
        loss, terms = closet_loss(out, scan, scan_n, self.model.garment_code(oid), c.loss, use_normal=use_normal,
                                  pose_reg=self.model.config.etd, normal_ref=ref, normal_ref_trees=trees)
        if self.model.learned_skinning and c.loss.lambda_skin > 0:
            lw = self.model.skin_regulariser()
            loss = loss + c.loss.lambda_skin * lw
            terms["skin"] = lw.detach()
        if c.loss.lambda_smooth > 0:
            ls = smoothness_loss(out["offset"], self.model.rest_points(fi, b))
            loss = loss + c.loss.lambda_smooth * ls
            terms["smooth"] = ls.detach()
        if c.template_weight > 0:
            # the template is the same for every item of an outfit: score each distinct outfit's once
            first = {int(o): j for j, o in reversed(list(enumerate(oid.tolist())))}
            rows = torch.as_tensor(list(first.values()))
            lt, ln_t = self._template_terms(out["template_points"][rows],
                                            self.model.garment_template_normals(out["n_g"][rows], fi, b), list(first))
            loss = loss + c.template_weight * (c.loss.lambda_p * lt + (c.loss.lambda_n * ln_t if use_normal else 0.0))
            terms["template"] = lt.detach()
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        return {k: float(v) for k, v in terms.items()}

    def _template_terms(self, template_pts: torch.Tensor, template_n: torch.Tensor, outfits: list[int]):
        """The template's ``(L_p, L_n)`` on the rest references of ``outfits`` (one row of ``template_pts`` each)."""
        ref = self.references
        sel = torch.as_tensor(outfits, dtype=torch.long)
        return template_loss(template_pts, template_n, ref["points"][sel], ref["normals"][sel],
                             [self._ref_trees[o] for o in outfits])

    def template_stage_step(self) -> dict[str, float]:
        """One step of the template stage: every outfit's garment branch at fresh query points, fitted to its rest
        reference (Chamfer and normals, the garment codes' regulariser; the pose branch is not run)."""
        c, w = self.cfg, self.cfg.loss
        fi, b = self.model.sample_queries(c.query_points, self.gen)
        oid = torch.arange(len(c.outfits))
        g = self.model.garment_branch(oid, fi, b)
        pts = self.model.rest_points(fi, b)[None] + self.model.config.frame_scale * g["r_g"]
        lt, ln_t = self._template_terms(pts, self.model.garment_template_normals(g["n_g"], fi, b), oid.tolist())
        code = self.model.garment_code(oid)
        rgl = ((self.model.config.frame_scale * g["r_g"]) ** 2).mean() + w.lambda_gc * (code**2).mean()
        loss = w.lambda_p * lt + w.lambda_n * ln_t + w.lambda_rgl * rgl
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        return {k: float(v.detach()) for k, v in (("template", lt), ("template_normal", ln_t), ("rgl", rgl), ("total", loss))}

    def fit_template(self) -> None:
        """Run the template stage up to ``template_steps`` (from where a resumed run left it); its history goes to
        ``template_log.csv`` and the stage's end is saved as ``template.pt`` and ``last.pt`` (epoch 0)."""
        from tqdm.auto import tqdm

        c = self.cfg
        if self.template_step >= c.template_steps:
            return
        self.model.train()
        for group, lr in zip(self.optim.param_groups, self.base_lrs()):
            group["lr"] = lr
        bar = tqdm(total=c.template_steps, initial=self.template_step, desc="template", unit="step",
                   disable=not self.progress)
        while self.template_step < c.template_steps:
            terms = self.template_stage_step()
            self.template_step += 1
            if self.template_step % 10 == 0 or self.template_step == c.template_steps:
                self.template_history.append({"step": self.template_step, **terms})
            bar.update(1)
            bar.set_postfix(chamfer=f"{terms['template'] * 1e4:.2f}e-4")
        bar.close()
        keys = list(self.template_history[-1])
        with open(self.out / "template_log.csv", "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=keys)
            wr.writeheader()
            wr.writerows(self.template_history)
        self.save(self.out / "template.pt")
        self.save(self.out / "last.pt")

    def base_lrs(self) -> tuple[float, ...]:
        """The first learning rate of each optimiser group: network, garment codes (and the skinning table)."""
        c = self.cfg
        return (c.lr, c.lr_codes) + ((c.lr_skin,) if self.model.learned_skinning else ())

    def fit(self, epochs: int | None = None) -> list[dict]:
        from tqdm.auto import tqdm

        c = self.cfg
        total = c.epochs if epochs is None else epochs
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.json").write_text(json.dumps(c.to_dict(), indent=2))
        if self.epoch == 0:
            self.fit_template()
        N = len(self.frames["outfit"])
        # batches of one frame are skipped (BatchNorm), so a last partial batch of >= 2 frames counts
        steps_per_epoch = max(1, N // c.batch_size + (1 if N % c.batch_size >= 2 else 0))
        bar = tqdm(total=total * steps_per_epoch, initial=self.epoch * steps_per_epoch, desc="train", unit="step",
                   disable=not self.progress)
        self.model.train()
        base_lrs = self.base_lrs()
        while self.epoch < total:
            t0 = time.perf_counter()
            use_normal = self.epoch >= c.normal_start_epoch()
            order = torch.randperm(N, generator=self.gen)
            sums: dict[str, float] = {}
            steps = 0
            for s in range(0, N, c.batch_size):
                idx = order[s: s + c.batch_size]
                if len(idx) < 2 and N >= 2:  # BatchNorm needs more than one frame per batch
                    continue
                factor = c.lr_factor((self.epoch * steps_per_epoch + steps) / (c.epochs * steps_per_epoch))
                for group, lr in zip(self.optim.param_groups, base_lrs):
                    group["lr"] = lr * factor
                terms = self.step(idx, use_normal)
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v
                steps += 1
                bar.update(1)
                bar.set_postfix(epoch=self.epoch + 1, chamfer=f"{terms['chamfer'] * 1e4:.2f}e-4", total=f"{terms['total']:.3f}")
            self.epoch += 1
            row = {"epoch": self.epoch, **{k: v / max(steps, 1) for k, v in sums.items()},
                   "normal_on": int(use_normal), "lr": self.optim.param_groups[0]["lr"],
                   "seconds": time.perf_counter() - t0}
            self.history.append(row)
            if self.epoch % c.save_every == 0 or self.epoch == total:
                self.save(self.out / "last.pt")
                if self.epoch % c.save_every == 0:
                    self.save(self.out / f"epoch_{self.epoch:04d}.pt")
                self.write_log()
        bar.close()
        self.write_log()
        return self.history

    def write_log(self) -> None:
        if not self.history:
            return
        keys = list(self.history[-1])
        with open(self.out / "log.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(self.history)
        plot_curves(self.history, self.out / "curves.png")


def plot_curves(history: list[dict], path: Path, x: str = "epoch") -> None:
    """Loss curves (log scale) as a PNG, over the history's ``x`` key (``epoch``, or ``step`` for a fit)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h[x] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, key, label in zip(axes, ("chamfer", "normal", "rgl"), ("Chamfer L_p (m^2)", "normal L_n", "regulariser L_rgl")):
        vals = [h.get(key, np.nan) for h in history]
        ax.plot(ep, vals)
        if all(v > 0 for v in vals if v == v):
            ax.set_yscale("log")
        ax.set_title(label)
        ax.set_xlabel(x)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def train_resumable(cfg: TrainConfig, body=None, frames: dict | None = None, progress: bool = True) -> Path:
    """Train ``cfg`` into ``cfg.out_dir``, continuing from its ``last.pt`` where one exists (exact resume) and
    not at all where that checkpoint is at the budget already. Returns the checkpoint path."""
    ck = Path(cfg.out_dir) / "last.pt"
    trainer = Trainer(cfg, frames=frames, body=body, progress=progress)
    if ck.is_file():
        trainer.resume(ck)
    elif cfg.init_from:
        trainer.resume(Path(cfg.init_from))
    if trainer.epoch < cfg.epochs:
        trainer.fit()
    return ck


def load_checkpoint_model(path: str | Path, body=None):
    """A trained model (eval mode) and its checkpoint dict from ``last.pt``-style checkpoints."""
    from ..body import load_body_model
    from ..network.closet import ClosetConfig

    ck = torch.load(path, weights_only=True)
    body = body if body is not None else load_body_model(ck["train_config"]["body"])
    if ck["topology"] != body.topology_hash():
        raise ValueError(f"{path}: trained on body {ck['body']}, which is not {body.name}")
    model = network_for(ClosetConfig.from_dict(ck["network_config"]), body)
    model.load_state_dict(ck["model"])
    return model.eval(), ck, body
