"""Where one training step's time goes, and what the speed options buy (issue: default outfits).

A. The step of the default-outfit recipe (``configs/default_outfits.json``: ``ClosetConfig.small`` with the
   posed normal prior and SiLU decoders, batch 4, 4,000 query and 4,000 scan points, the whole scan for the
   normal loss) split into its parts:
   forward of each sub-network (timed by forward hooks), the nearest-neighbour searches of the loss (timed
   around ``losses.nn_indices``), the rest of the forward (interpolation, frames, loss arithmetic), the
   backward pass, and the optimiser step. The backward pass of each encoder is measured by difference: the
   same step with that encoder's parameters frozen skips its backward pass entirely.
B. The whole step under each speed option, side by side in this run, as a ratio to the recipe.
C. The pose decoder alone, eager against ``torch.compile``.
``--profile`` prints torch.profiler's operator table of three steps instead.

Frames are real training frames when ``--data`` holds a synthetic dataset (``closet data synth``), else the
posed body with Gaussian noise as the "scan" (same sizes; the KD-tree times then differ a little).

    python bench/bench_train_step.py [--data /path/to/synth] [--steps 6] [--threads 2] [--profile]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from machine import cpu

ROOT = Path(__file__).resolve().parent.parent


def recipe() -> dict:
    return json.loads((ROOT / "configs" / "default_outfits.json").read_text())


def make_frames(body, data: str | None, outfits: list[str], n: int, scan_points: int) -> dict:
    """``n`` frames per outfit: real ones from ``data`` where it has them, else the posed body plus noise."""
    from closet.model.train.frames import load_frames

    if data and all((Path(data) / o / "train").is_dir() for o in outfits):
        return load_frames(data, outfits, "train", body, max_frames=n, stride=7)
    g = torch.Generator().manual_seed(0)
    N = n * len(outfits)
    pose = 0.3 * torch.randn(N, body.num_joints, 3, generator=g)
    with torch.no_grad():
        out = body(pose)
        verts, frames = out.vertices, body.vertex_frames(out.joint_transforms)  # (N, V, 3), (N, V, 3, 3)
    pick = torch.randint(verts.shape[1], (scan_points * 10,), generator=g)
    scan = verts[:, pick] + 0.01 * torch.randn(N, pick.numel(), 3, generator=g)
    nrm = torch.nn.functional.normalize(torch.randn(N, pick.numel(), 3, generator=g), dim=-1)
    return {"verts": verts, "vtransf": frames, "scan": scan, "scan_n": nrm,
            "outfit": torch.arange(len(outfits)).repeat_interleave(n), "names": [str(i) for i in range(N)]}


class PartTimer:
    """Forward times of named sub-modules (hooks) and of the loss's nearest-neighbour searches."""

    def __init__(self, model):
        import closet.model.train.losses as losses

        self.t: dict[str, float] = {}
        self._start: dict[str, float] = {}
        self.handles = []
        for name in ("pose_encoder", "garment_encoder", "garment_decoder", "pose_decoder"):
            mod = getattr(model, name, None)
            if mod is None:
                continue
            self.handles.append(mod.register_forward_pre_hook(lambda m, a, n=name: self._begin(n)))
            self.handles.append(mod.register_forward_hook(lambda m, a, o, n=name: self._end(n)))
        self.losses = losses
        self.orig = losses.nn_indices

        def timed_nn(a, b, trees=None):
            t0 = time.perf_counter()
            out = self.orig(a, b, trees)
            self.t["nn_search"] = self.t.get("nn_search", 0.0) + time.perf_counter() - t0
            return out

        losses.nn_indices = timed_nn

    def _begin(self, name):
        self._start[name] = time.perf_counter()

    def _end(self, name):
        self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - self._start.pop(name)

    def close(self):
        for h in self.handles:
            h.remove()
        self.losses.nn_indices = self.orig


def trainer_for(cfg_dict: dict, body, frames, overrides: dict | None = None, train: dict | None = None):
    from closet.model.train.trainer import TrainConfig, Trainer

    d = dict(cfg_dict)
    d["network_overrides"] = {**d.get("network_overrides", {}), **(overrides or {})}
    d.update(train or {})
    d["out_dir"] = "/tmp/bench_train_step"  # never written: the bench calls step(), not fit()
    return Trainer(TrainConfig.from_dict(d), frames=frames, body=body, progress=False)


def rebuild_trees(tr) -> None:
    """The step as it was: the KD-tree of each frame's whole scan built anew every step."""
    from closet.model.train.losses import point_tree

    tr.scan_tree = lambda i: point_tree(tr.frames["scan"][i])


def unfused_adam(tr) -> None:
    """The step as it was: Adam's per-parameter update loop."""
    tr.optim = torch.optim.Adam([{"params": g["params"], "lr": g["lr"]} for g in tr.optim.param_groups], fused=False)


def compiled(tr) -> None:
    """The dense parts (both encoders and decoders) compiled in place by ``torch.compile`` (inductor): BatchNorm,
    activation and their backward fused into generated kernels; parameter names unchanged."""
    for part in (tr.model.pose_encoder, tr.model.garment_encoder, tr.model.garment_decoder, tr.model.pose_decoder):
        if part is not None:
            part.compile()


def time_steps(tr, steps: int, use_normal: bool = True, parts: bool = False) -> tuple[float, dict]:
    """Median seconds of ``steps`` training steps (after two warm-ups) and, with ``parts``, the median
    seconds of each part's forward and of the backward and optimiser step. The steps alternate between
    two batches, so that they time the steady state of an epoch after the first (per-frame caches built)."""
    N = len(tr.frames["outfit"])
    bs = tr.cfg.batch_size
    times, rows, phase = [], [], {}
    timer = PartTimer(tr.model) if parts else None
    orig_backward, orig_step = torch.Tensor.backward, tr.optim.step

    def backward(self, *a, **k):
        t0 = time.perf_counter()
        orig_backward(self, *a, **k)
        phase["backward"] = time.perf_counter() - t0

    def opt_step(*a, **k):
        t0 = time.perf_counter()
        out = orig_step(*a, **k)
        phase["optimizer"] = time.perf_counter() - t0
        return out

    if timer:
        torch.Tensor.backward, tr.optim.step = backward, opt_step
    try:
        for s in range(steps + 2):
            idx = (torch.arange(bs) + (s % 2) * bs) % N
            if timer:
                timer.t.clear()
                phase.clear()
            t0 = time.perf_counter()
            tr.step(idx, use_normal)
            dt = time.perf_counter() - t0
            if s < 2:
                continue
            times.append(dt)
            if timer:
                row = {**timer.t, **phase}
                row["rest of forward + loss"] = dt - sum(row.values())
                rows.append(row)
    finally:
        if timer:
            torch.Tensor.backward, tr.optim.step = orig_backward, orig_step
            timer.close()
    med = {k: statistics.median(r.get(k, 0.0) for r in rows) for k in (rows[0] if rows else {})}
    return (statistics.median(times) if times else float("nan")), med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help="a `closet data synth` root with skirt/tshirt/trousers")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per variant (after two warm-ups)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=8, help="frames per outfit to load")
    ap.add_argument("--profile", action="store_true", help="print torch.profiler's operator table of three steps")
    a = ap.parse_args()

    from closet.model.body import load_body_model

    torch.set_num_threads(a.threads)
    cfg = {**recipe(), "threads": a.threads}  # every variant runs at --threads unless it sets its own
    body = load_body_model(cfg["body"])
    frames = make_frames(body, a.data, cfg["outfits"], a.frames, cfg["scan_points"])
    src = "real frames" if "scan_labels" in frames else "posed body + noise"
    print(f"CPU: {cpu()}; torch {torch.__version__}, {a.threads} threads; body {body.name} "
          f"({body.num_vertices} vertices); {src}; scan {frames['scan'].shape[1]} points")

    tr = trainer_for(cfg, body, frames)
    if a.profile:
        from torch.profiler import ProfilerActivity, profile

        time_steps(tr, 1)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            time_steps(tr, 1)  # three steps: two warm-ups and one timed
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
        return
    total, parts = time_steps(tr, a.steps, parts=True)
    tr_pose = trainer_for(cfg, body, frames)
    for p in tr_pose.model.pose_encoder.parameters():
        p.requires_grad_(False)
    t_nopose, _ = time_steps(tr_pose, a.steps)
    tr_g = trainer_for(cfg, body, frames)
    for p in [*tr_g.model.garment_encoder.parameters(), tr_g.model.garment_codes]:
        p.requires_grad_(False)
    t_nog, _ = time_steps(tr_g, a.steps)
    print(f"\nA. One step of the recipe (batch {cfg['batch_size']}, {cfg['query_points']} queries, "
          f"{cfg['scan_points']} scan points, normal loss on): {total:.3f} s (median of {a.steps})\n")
    print("| part | seconds | share |\n|---|---:|---:|")
    for k, v in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"| {k} | {v:.3f} | {v / total:.0%} |")
    print(f"| (backward of the pose encoder, by difference) | {total - t_nopose:.3f} | {(total - t_nopose) / total:.0%} |")
    print(f"| (backward of the garment encoder and codes, by difference) | {total - t_nog:.3f} | {(total - t_nog) / total:.0%} |")

    variants = [
        ("recipe", {}, {}, None),
        ("before: the whole scan's KD-tree built every step", {}, {}, rebuild_trees),
        ("before: Adam's per-parameter loop (not fused)", {}, {}, unfused_adam),
        ("normal loss on the 4K subset (normal_full_scan off)", {}, {"normal_full_scan": False}, None),
        ("batch 8 x 2,000 queries", {}, {"batch_size": 8, "query_points": 2000, "scan_points": 2000}, None),
        ("batch 2 x 8,000 queries", {}, {"batch_size": 2, "query_points": 8000, "scan_points": 8000}, None),
        ("1 thread", {}, {"threads": 1}, None),
        ("torch.compile of the encoders and decoders", {}, {}, compiled),
        ("the paper's network sizes (11.8M parameters; network: paper)", {}, {"network": "paper"}, None),
    ]
    print("\nB. The whole step per option (same frames, this run)\n")
    print("| option | s/step | ratio | s per 1,000 predicted points |\n|---|---:|---:|---:|")
    base, warm = None, {}
    for name, ov, train, tweak in variants:
        tr = trainer_for(cfg, body, frames, ov, train)
        if tweak is not None:
            tweak(tr)
        if tweak is compiled:  # the first two steps compile (forward and backward of each part), timed apart
            t0 = time.perf_counter()
            time_steps(tr, 0)
            warm[name] = time.perf_counter() - t0
        t, _ = time_steps(tr, a.steps)
        torch.set_num_threads(a.threads)
        base = base or t
        pts = tr.cfg.batch_size * tr.cfg.query_points
        print(f"| {name} | {t:.3f} | {t / base:.2f} | {t / pts * 1000:.4f} |")
    for name, sec in warm.items():
        print(f"\n{name}: the first two steps, which compile, took {sec:.0f} s")
    decoder_alone(trainer_for(cfg, body, frames), a.steps)


def decoder_alone(tr, steps: int) -> None:
    """C. The pose decoder by itself on one step's points (batch x queries), forward + backward + Adam, eager
    against ``torch.compile``: where compiling could gain most (BatchNorm and activation around every GEMM)."""
    import copy

    c = tr.cfg
    dec = tr.model.pose_decoder
    g = torch.Generator().manual_seed(0)
    x = torch.randn(c.batch_size * c.query_points, dec.in_channels, generator=g)
    print(f"\nC. The pose decoder alone ({x.shape[0]} points x {dec.in_channels} inputs, {dec.hidden} wide): "
          "forward, backward and Adam\n")
    print("| decoder | s/step | ratio |\n|---|---:|---:|")
    base = None
    for name in ("eager", "torch.compile"):
        d = copy.deepcopy(dec).train()
        if name != "eager":
            d.compile()
        opt = torch.optim.Adam(d.parameters(), lr=1e-3, fused=True)
        times = []
        for _ in range(steps + 2):
            t0 = time.perf_counter()
            r, n = d(x)
            loss = r.square().mean() + n.square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        t = statistics.median(times[2:]) if steps > 0 else float("nan")
        base = base or t
        print(f"| {name} | {t:.3f} | {t / base:.2f} |")


if __name__ == "__main__":
    main()
