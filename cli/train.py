"""``closet train``, ``closet eval``, ``closet eval-compare``, ``closet export``, ``closet fit-outfit``, ``closet ablate`` and ``closet fit-eval``."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from . import need_extra

BODY_HELP = "Body model of the dataset: 'anny' (default), 'anny-10pc', 'smplx:PATH', ..."


def train(
    data: Path = typer.Option(None, help="Packed dataset root (<root>/<outfit>/<train|test>/*.npz) [datasets/synth]."),
    outfit: list[str] = typer.Option(None, help="Outfit(s) to train; several = one multi-outfit model [skirt]."),
    out: Path = typer.Option(None, help="Run folder (config, log.csv, curves.png, checkpoints) [runs/skirt]."),
    body: str = typer.Option(None, help=BODY_HELP),
    config: Path = typer.Option(None, help="JSON file of TrainConfig fields (flags given explicitly win)."),
    network: str = typer.Option(None, help="'paper' (default sizes) or 'small'."),
    epochs: int = typer.Option(None, help="Epochs (paper: 400)."),
    batch_size: int = typer.Option(None, help="Frames per step (paper: 4)."),
    lr: float = typer.Option(None, help="Network learning rate (paper: 3e-4)."),
    query_points: int = typer.Option(None, help="Fresh random surface points per step."),
    scan_points: int = typer.Option(None, help="Scan points per step."),
    max_frames: int = typer.Option(None, help="Use only the first N training frames per outfit."),
    frame_stride: int = typer.Option(None, help="Use every k-th training frame."),
    lr_codes: float = typer.Option(None, help="Garment-code learning rate (POP: 5e-4)."),
    lr_schedule: str = typer.Option(None, help="'constant' (paper) or 'cosine' (decays both rates to lr_final x)."),
    seed: int = typer.Option(None, help="Random seed (training is deterministic for a seed)."),
    save_every: int = typer.Option(None, min=1, help="Write epoch_NNNN.pt and last.pt every N epochs "
                                                    "(last.pt also after the last epoch)."),
    template_steps: int = typer.Option(None, min=0, help="Template stage: steps fitting the garment template to the "
                                                        "rest garment before the first epoch (needs the data's "
                                                        "garment.npz; paper: 0)."),
    template_weight: float = typer.Option(None, min=0.0, help="Weight of the template's rest-garment term in every "
                                                              "training step (paper: 0)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from <out>/last.pt."),
    init_from: Path = typer.Option(None, "--init-from", help="Fine-tune: start from another run's checkpoint "
                                   "(weights, optimiser, epoch count; same outfits and network) on this data."),
) -> None:
    """Train CloSET on a packed dataset, with a progress bar, CSV log, loss-curve PNG and checkpoints."""
    need_extra("train", "closet train")
    from closet.model.train.trainer import TrainConfig, Trainer

    d = json.loads(config.read_text()) if config else {}
    flags = dict(data_root=None if data is None else str(data), outfits=list(outfit) if outfit else None,
                 out_dir=None if out is None else str(out), body=body, network=network, epochs=epochs,
                 batch_size=batch_size, lr=lr, query_points=query_points, scan_points=scan_points, max_frames=max_frames,
                 frame_stride=frame_stride, lr_codes=lr_codes, lr_schedule=lr_schedule, seed=seed, save_every=save_every,
                 template_steps=template_steps, template_weight=template_weight,
                 init_from=None if init_from is None else str(init_from))
    try:
        cfg = TrainConfig.from_dict({**d, **{k: v for k, v in flags.items() if v is not None}})
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    # where the run starts, checked before the data loads
    ck = Path(cfg.out_dir) / "last.pt"
    if resume and not ck.is_file():
        raise typer.BadParameter(f"--resume: no checkpoint at {ck}")
    start = ck if resume else (Path(cfg.init_from) if cfg.init_from else None)
    if start is not None and not resume and ck.is_file():
        raise typer.BadParameter(f"{cfg.out_dir} already holds a run (last.pt): --resume continues it; "
                                 "fine-tune into an empty folder", param_hint="--init-from")
    if start is not None and not start.is_file():
        raise typer.BadParameter(f"no checkpoint at {start}", param_hint="--init-from")
    try:
        trainer = Trainer(cfg)
    except (ValueError, FileNotFoundError) as exc:
        raise typer.BadParameter(str(exc)) from None
    if start is not None:
        try:
            trainer.resume(start)
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--resume" if resume else "--init-from") from None
        if not resume and trainer.epoch >= cfg.epochs:
            raise typer.BadParameter(f"{start} is at epoch {trainer.epoch} already; --epochs {cfg.epochs} "
                                     "leaves nothing to train", param_hint="--epochs")
    trainer.fit()
    typer.echo(f"checkpoint: {Path(cfg.out_dir) / 'last.pt'}  curves: {Path(cfg.out_dir) / 'curves.png'}")


def evaluate(
    checkpoint: Path = typer.Option(None, help="A training checkpoint (last.pt)."),
    bundle: list[Path] = typer.Option(None, help="Instead of --checkpoint: an exported bundle folder, run through "
                                                 "onnxruntime from posed vertices as the service runs it; repeat "
                                                 "for several outfits (needs --out)."),
    data: Path = typer.Option(Path("datasets/synth"), help="Packed dataset root."),
    out: Path = typer.Option(None, help="Output folder (default: <checkpoint folder>/eval)."),
    points: int = typer.Option(50_000, help="Predicted points per frame (paper: 50K)."),
    max_frames: int = typer.Option(None, help="Evaluate only the first N frames per outfit."),
    frame_stride: int = typer.Option(1, help="Evaluate every k-th frame."),
    split: str = typer.Option("test", help="'test' (unseen motions) or 'train' (the training motions: how well the "
                                           "model fits what it saw; the gap to 'test' is its generalisation gap)."),
    renders: int = typer.Option(3, help="Frames rendered next to the ground truth (PNG)."),
    clip_history: bool = typer.Option(True, help="The summary without flagged frames also leaves out the "
                                                 "evaluated frames after a clip's first flagged one (the cloth "
                                                 "stays on the wrong side of the limb)."),
    poisson: bool = typer.Option(True, help="Also measure Poisson meshes of the predictions against the scan's own "
                                            "(output=mesh's reconstruction; needs the mesh extra, pip install -e '.[mesh]')."),
    record: bool = typer.Option(False, help="With --bundle: write each outfit's results into its bundle's manifest "
                                            "('metrics', and 'evaluation': the data, split, stride and frame count), "
                                            "as closet export --metrics does; the graph files do not change."),
) -> None:
    """Evaluate a checkpoint or exported bundles on the test split (unseen motions; --split train: the training
    motions): JSON, markdown table, PNG renders; with baselines, and where the data has its garments, also without the frames whose ground truth
    has a limb through the garment."""
    need_extra("train", "closet eval")
    from closet.model.data.check import after_first_failure, flag_frames
    from closet.model.train.evaluate import (
        FLAG_RULE,
        SPLITS,
        baseline_inputs,
        garment_meshes,
        markdown_table,
        render_predictions,
        render_templates,
        write_results,
    )
    from closet.model.train.evaluate import evaluate as run_eval
    from closet.model.train.frames import load_frames

    if (checkpoint is None) == (not bundle):
        raise typer.BadParameter("give either --checkpoint or --bundle (one or more)")
    if bundle and out is None:
        raise typer.BadParameter("--bundle needs --out (the bundle folders stay as they are)", param_hint="--out")
    if split not in SPLITS:
        raise typer.BadParameter(f"one of {' | '.join(SPLITS)}, not {split!r}", param_hint="--split")
    if record and not bundle:
        raise typer.BadParameter("--record writes into bundles' manifests: it needs --bundle", param_hint="--record")
    if poisson:
        from closet.service import meshing

        if not meshing.available():
            raise typer.BadParameter(f"the Poisson measure needs the mesh extra ({meshing.unavailable_reason()}); "
                                     "or pass --no-poisson", param_hint="--poisson")
    try:
        model, outfits, body = _eval_model(checkpoint, bundle, points)
        frames = load_frames(data, outfits, split, body, max_frames, frame_stride)
    except (ValueError, FileNotFoundError) as exc:
        raise typer.BadParameter(str(exc)) from None
    garments, transforms = baseline_inputs(data, outfits, frames["names"], body, split)
    flagged = None if transforms is None else flag_frames(data, frames["names"], body, transforms, split=split)
    rule = FLAG_RULE
    if flagged is not None and clip_history:
        flagged = after_first_failure(frames["names"], flagged)
        rule += " or follows such a frame in its clip"
    meshes = None if garments is None else garment_meshes(data, frames["names"], split, garments)
    res = run_eval(model, body, frames, outfits, n_points=points, garments=garments, joint_transforms=transforms,
                   flagged=flagged, flag_rule=rule, split=split, meshes=meshes, poisson=poisson)
    out = out or checkpoint.parent / ("eval" if split == "test" else "eval_train")
    write_results(res, out)
    if record:
        _record(bundle, res, data, split, frame_stride, max_frames, points)
    if renders:
        render_predictions(model, body, frames, out / "predictions.png", n_frames=renders, n_points=points)
        if garments:
            render_templates(model, body, outfits, garments, out / "templates.png", n_points=points)
    typer.echo(markdown_table(res))
    typer.echo(f"written to {out}")


def eval_compare(
    run: list[str] = typer.Option(..., help="LABEL=EVAL.json[,EVAL.json...]: one run's evaluation (several files for "
                                            "`closet eval --bundle` runs scored one outfit each); repeat, in the order "
                                            "to show them (e.g. by epoch)."),
    out: Path = typer.Option(..., help="Output folder: compare.md, compare.png."),
) -> None:
    """Evaluations (of one split) side by side on the frames all of them scored: per outfit and motion, Chamfer as a
    fraction of the skinned template's, normals against the posed body's, outliers; a table and a PNG of the
    three targets across the runs."""
    need_extra("train", "closet eval-compare")
    from closet.model.train import compare

    runs: dict[str, list[dict]] = {}
    for spec in run:
        label, sep, paths = spec.partition("=")
        if not sep or not label or not paths:
            raise typer.BadParameter(f"{spec!r}: expected LABEL=EVAL.json[,EVAL.json...]", param_hint="--run")
        if label in runs:
            raise typer.BadParameter(f"label {label!r} given twice", param_hint="--run")
        try:
            runs[label] = [json.loads(Path(p).read_text()) for p in paths.split(",")]
        except (OSError, json.JSONDecodeError) as exc:
            raise typer.BadParameter(f"{spec!r}: {exc}", param_hint="--run") from None
    try:
        cmp = compare.compare(runs)
    except (ValueError, KeyError) as exc:
        raise typer.BadParameter(f"cannot compare: {exc!r}") from None
    out.mkdir(parents=True, exist_ok=True)
    table = compare.markdown(cmp)
    (out / "compare.md").write_text(table)
    compare.plot(cmp, out / "compare.png")
    typer.echo(table)
    typer.echo(f"written to {out}")


def _record(bundles: list[Path], res: dict, data: Path, split: str, stride: int,
            max_frames: int | None, points: int) -> None:
    """``closet eval --record``: each bundle's own results into its manifest (``metrics`` and ``evaluation``)."""
    import time

    from closet.export.bundle import load_bundle, update_manifest
    from closet.model.train.evaluate import manifest_metrics

    for path in bundles:
        name = load_bundle(path, verify=False).name
        metrics = manifest_metrics(res, name)
        n = metrics.get("closet", {}).get("n_frames")
        update_manifest(path, {"metrics": metrics, "evaluation": {
            "command": "closet eval --bundle --record", "data": str(data), "split": split, "frame_stride": stride,
            "max_frames": max_frames, "frames": n, "points": points, "date": time.strftime("%Y-%m-%d")}})
        typer.echo(f"recorded in {Path(path) / 'manifest.json'}")


def _eval_model(checkpoint: Path | None, bundles: list[Path] | None, points: int):
    """What ``closet eval`` evaluates: ``(model, outfit names, body)`` of a checkpoint, or of bundles on one
    body (the body their ``body.npz`` holds)."""
    from closet.model.body import load_body_model
    from closet.model.train.evaluate import BundlePoints
    from closet.model.train.trainer import load_checkpoint_model

    if checkpoint is not None:
        model, ck, body = load_checkpoint_model(checkpoint)
        return model, list(ck["outfits"]), body
    from closet.export.bundle import load_bundle

    loaded = {}
    for path in bundles:
        b = load_bundle(path)
        if b.name in loaded:
            raise ValueError(f"two bundles for outfit {b.name!r}: {loaded[b.name].path} and {path}")
        loaded[b.name] = b
    outfits = list(loaded)
    return BundlePoints(loaded, outfits, points), outfits, load_body_model(Path(bundles[0]) / "body.npz")


def export(
    checkpoint: Path = typer.Option(..., help="A training checkpoint (last.pt)."),
    out: Path = typer.Option(..., help="Bundle folder to write (replaced)."),
    outfit: str = typer.Option(None, help="Which outfit of a multi-outfit model (default: the first)."),
    points: int = typer.Option(50_000, help="Baked maximum point count."),
    metrics: Path = typer.Option(None, help="eval.json to record in the manifest."),
    data: Path = typer.Option(None, help="Dataset root whose rest garment (<data>/<outfit>/garment.npz) scores the "
                                         "baked template in the manifest (default: the checkpoint's data_root; skipped "
                                         "where it has none)."),
    onnx_only: bool = typer.Option(False, "--onnx-only", help="Write only the ONNX graphs (no torch twins)."),
    reliable_queries: bool = typer.Option(False, "--reliable-queries/--all-queries",
                                          help="Bake the POINTS of --query-oversample x as many candidates that land "
                                               "off the training scans least (needs the data's train split; "
                                               "docs/method.md, 'Query points'). Default: every point, as the paper."),
    query_oversample: float = typer.Option(1.2, min=1.0, help="Candidates per baked point for --reliable-queries."),
    query_frame_stride: int = typer.Option(16, min=1, help="Every k-th training frame scores the candidates."),
    torchscript: bool = typer.Option(False, "--torchscript",
                                     help="Also write TorchScript twins (*.pt) for libtorch; torch.jit is deprecated "
                                          "upstream, the *.pt2 (torch.export) twins are the supported torch format."),
) -> None:
    """Export one outfit to a bundle: ONNX graphs with torch.export twins (*.pt2), manifest with hashes,
    template PLY."""
    need_extra("train", "closet export")
    from closet.export.build import export_bundle
    from closet.model.train.trainer import load_checkpoint_model

    model, ck, body = load_checkpoint_model(checkpoint)
    outfits = list(ck["outfits"])
    name = outfit or outfits[0]
    if name not in outfits:
        raise typer.BadParameter(f"outfit {name!r} not in this model: {outfits}", param_hint="--outfit")
    m = {}
    if metrics:  # this outfit's own summaries where the evaluation has them (multi-outfit models)
        from closet.model.train.evaluate import manifest_metrics

        m = manifest_metrics(json.loads(metrics.read_text()), name)
    tc = ck["train_config"]
    training = {k: tc[k] for k in ("data_root", "epochs", "batch_size", "lr", "query_points", "scan_points", "max_frames",
                                    "seed", "network") if k in tc}
    training["epochs_done"] = int(ck["epoch"])
    from closet.model.data.packed import load_garment
    from closet.model.data.scan import rest_scan

    garment = load_garment(data or tc.get("data_root", ""), name)
    ref = None
    if garment is not None:
        sc = rest_scan(body, garment, 50_000, 0)
        ref = (sc.points, sc.labels)
    elif data is not None:
        raise typer.BadParameter(f"{data / name / 'garment.npz'} does not exist", param_hint="--data")
    queries = None
    if reliable_queries:
        import torch

        from closet.export.build import query_points
        from closet.model.train.frames import load_frames
        from closet.model.train.queries import reliable_queries as choose

        root = data or Path(tc.get("data_root", ""))
        try:
            frames = load_frames(root, [name], "train", body, stride=query_frame_stride)
        except (FileNotFoundError, ValueError) as e:
            raise typer.BadParameter(f"--reliable-queries needs the training frames of {name!r} under {root}: {e}",
                                     param_hint="--data") from e
        frames["outfit"] = torch.full_like(frames["outfit"], outfits.index(name))
        candidates = query_points(model.template, model.faces, int(round(points * query_oversample)), 0)
        queries = choose(model, frames, candidates, points, progress=True)
        typer.echo(f"query points: kept {points} of {len(candidates[0])} (outlier rate {queries[2]['rate_kept']:.3f} "
                   f"kept, {queries[2]['rate_dropped'] or 0:.3f} dropped, {queries[2]['frames']} training frames)")
    path = export_bundle(model, body, out, outfit=name, outfit_idx=outfits.index(name), num_points=points, metrics=m,
                         training=training, program=not onnx_only, torchscript=torchscript, rest_reference=ref,
                         queries=queries)
    typer.echo(str(path))


def fit_outfit(
    checkpoint: Path = typer.Option(..., help="A trained checkpoint (last.pt): its network is frozen."),
    scan: list[Path] = typer.Option(..., help="Scan file(s): packed frame .npz, or PLY / .npz (points, normals) "
                                               "in the world frame of the body posed by --pose."),
    out: Path = typer.Option(..., help="Bundle folder to write (replaced); the fit report goes beside it."),
    name: str = typer.Option("fitted", help="Outfit name of the new bundle."),
    pose: Path = typer.Option(None, help="JSON of SMPL-X parameters of the body in world-space scans."),
    steps: int = typer.Option(400, help="Optimisation steps (each: one scan, fresh query points)."),
    lr: float = typer.Option(1e-3, help="Adam learning rate of the garment code."),
    points: int = typer.Option(50_000, help="Baked maximum point count of the bundle."),
    seed: int = typer.Option(0, help="Seed of the code initialisation and the sampling."),
) -> None:
    """Fit an unseen outfit: freeze the trained network, optimise a new garment code to the scan(s) with the
    training loss, and export it as a bundle (POP's procedure for unseen garments)."""
    need_extra("train", "closet fit-outfit")
    from closet.export.build import export_bundle
    from closet.model.train.fit import FitConfig, fit_garment_code, load_scans, with_garment_code, write_report
    from closet.model.train.trainer import load_checkpoint_model

    model, ck, body = load_checkpoint_model(checkpoint)
    pose_dict = None
    if pose is not None:
        try:
            pose_dict = json.loads(pose.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise typer.BadParameter(f"{pose}: {exc}", param_hint="--pose") from None
        pose_dict = pose_dict.get("pose", pose_dict)
    try:
        frames = load_scans(scan, body, pose_dict)
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--scan") from None
    cfg = FitConfig(steps=steps, lr=lr, seed=seed)
    code, history = fit_garment_code(model, frames, cfg, progress=True)
    report = write_report(history, cfg, out.with_name(out.name + ".fit"))
    path = export_bundle(with_garment_code(model, code), body, out, outfit=name, num_points=points,
                         training={"fitted_from": str(checkpoint), "scans": [str(s) for s in scan], "steps": steps,
                                   "final_chamfer": history[-1]["chamfer"]}, program=False)
    typer.echo(f"{path} (report: {report})")


def ablate(
    config: Path = typer.Option(Path("configs/ablation.json"), help="JSON of AblationConfig fields (train: TrainConfig)."),
    data: Path = typer.Option(None, help="Packed dataset root (overrides train.data_root)."),
    out: Path = typer.Option(None, help="Ablation folder: one run folder per variant, ablation.md/json, renders.png."),
    variants: str = typer.Option(None, help="Comma-separated subset of: pop, pop_etd, pointnet, csf, csf_etd."),
    epochs: int = typer.Option(None, help="Epochs per variant (overrides train.epochs)."),
    eval_stride: int = typer.Option(None, help="Evaluate every k-th test frame."),
) -> None:
    """The paper's ablation: POP (UV) and CloSET (continuous surface features), each with and without ETD, and
    the PointNet backbone, trained and evaluated with the same data, budget and seeds (resumable: run it again
    to continue). Writes a markdown table and renders."""
    need_extra("train", "closet ablate")
    from closet.model.train.ablate import AblationConfig, run_ablation

    try:
        cfg = AblationConfig.from_dict(json.loads(config.read_text()))
        if data is not None:
            cfg.train.data_root = str(data)
        if out is not None:
            cfg.out_dir = str(out)
        if variants:
            cfg.variants = [v.strip() for v in variants.split(",") if v.strip()]
            cfg.__post_init__()
        if epochs is not None:
            cfg.train.epochs = epochs
        if eval_stride is not None:
            cfg.eval_stride = eval_stride
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from None
    run_ablation(cfg)
    typer.echo((Path(cfg.out_dir) / "ablation.md").read_text())
    typer.echo(f"written to {cfg.out_dir}")


def fit_eval(
    config: Path = typer.Option(Path("configs/holdout.json"), help="JSON of HoldoutConfig fields (train: TrainConfig, "
                                                                    "fit: FitConfig)."),
    data: Path = typer.Option(None, help="Packed dataset root (overrides train.data_root)."),
    out: Path = typer.Option(None, help="Study folder: base/, specific/, holdout.md/json, fit.png, renders.png."),
    holdout: str = typer.Option(None, help="The outfit the base network never sees (one of train.outfits)."),
    specific: Path = typer.Option(None, help="Checkpoint of an outfit-specific model with the same settings (for "
                                             "example <ablation>/csf_etd/last.pt) instead of training one."),
    fit_frames: int = typer.Option(None, help="Scans of the held-out outfit the code is fitted to."),
    steps: int = typer.Option(None, help="Fit steps (overrides fit.steps)."),
    eval_stride: int = typer.Option(None, help="Evaluate every k-th test frame."),
) -> None:
    """Unseen outfits, evaluated (POP's protocol): train a network on the other outfits, fit a garment code of the
    held-out outfit to one scan with that network frozen, and compare it with the outfit-specific model on the
    held-out outfit's unseen motions (resumable: run it again to continue). Writes a markdown table and renders."""
    need_extra("train", "closet fit-eval")
    from closet.model.train.holdout import HoldoutConfig, run_holdout

    try:
        d = json.loads(config.read_text())
        for key, value in (("holdout", holdout), ("specific", None if specific is None else str(specific)),
                           ("fit_frames", fit_frames), ("eval_stride", eval_stride), ("out_dir", None if out is None
                                                                                       else str(out))):
            if value is not None:
                d[key] = value
        if data is not None:
            d.setdefault("train", {})["data_root"] = str(data)
        if steps is not None:
            d.setdefault("fit", {})["steps"] = steps
        cfg = HoldoutConfig.from_dict(d)
        if cfg.specific and not Path(cfg.specific).is_file():
            raise ValueError(f"--specific: no checkpoint at {cfg.specific}")
        run_holdout(cfg)
    except (OSError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from None
    typer.echo((Path(cfg.out_dir) / "holdout.md").read_text())
    typer.echo(f"written to {cfg.out_dir}")
