"""Trainer: loss falls on a tiny fixture, determinism, resume, evaluation with baselines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from PIL import Image

from closet.model.data.synth import offset_frames as tiny_frames
from closet.model.train.evaluate import evaluate, markdown_table, render_predictions, write_results
from closet.model.train.frames import load_frames
from closet.model.train.trainer import TrainConfig, Trainer, load_checkpoint_model


def _cfg(tmp_path, **kw):
    base = dict(out_dir=str(tmp_path / "run"), network="small", epochs=30, batch_size=2, lr=3e-3, lr_codes=3e-3,
                query_points=1500, scan_points=1500, save_every=10, seed=0, body="anny-10pc")
    base.update(kw)
    return TrainConfig(**base)


def test_loss_falls_and_outputs_written(tmp_path, small_body):
    frames = tiny_frames(small_body)
    # one torch thread, like the rest of the suite (conftest.py); 30 epochs leave the network well below the body
    tr = Trainer(_cfg(tmp_path, threads=1), frames=frames, body=small_body, progress=False)
    hist = tr.fit()
    first, last = hist[0]["chamfer"], min(h["chamfer"] for h in hist[-3:])
    assert last < first / 2, (first, last)
    run = tmp_path / "run"
    assert (run / "log.csv").is_file()
    curves = np.asarray(Image.open(run / "curves.png").convert("RGB"))
    assert curves.shape[0] > 200 and curves.shape[1] > 300 and (curves.min(-1) < 128).mean() > 0.005  # axes and lines
    assert (run / "last.pt").is_file() and (run / "epoch_0010.pt").is_file()
    assert hist[-1]["normal_on"] == 1 and hist[0]["normal_on"] == 0
    model, ck, _ = load_checkpoint_model(run / "last.pt", body=small_body)
    n = len(frames["outfit"])
    with pytest.raises(ValueError, match="flagged has 1 entries"):
        evaluate(model, small_body, frames, ["test"], n_points=10, flagged=[True])
    flagged = [True] + [False] * (n - 1)  # as if the first frame's ground truth had a limb through the garment
    res = evaluate(model, small_body, frames, ["test"], n_points=2000, flagged=flagged)
    s = {k: v["summary"]["mean"]["chamfer"] for k, v in res["methods"].items()}
    assert s["closet"] < s["body"], s  # the network has learnt the 3 cm offset the body lacks
    valid = res["valid"]
    assert valid["frames"] == n - 1 and valid["flagged"] == [frames["names"][0]]
    rest = [r["chamfer"] for r in res["methods"]["closet"]["per_frame"][1:]]
    assert abs(valid["methods"]["closet"]["mean"]["chamfer"] - 1e4 * sum(rest) / len(rest)) < 1e-9  # in 1e-4 m^2
    j, md = write_results(res, tmp_path / "eval")
    assert "| closet |" in md.read_text() and "Without the 1 frames" in md.read_text()
    assert "closet" in markdown_table(res)
    png = render_predictions(model, small_body, frames, tmp_path / "eval" / "pred.png", n_frames=1, n_points=1000)
    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    red = (img[..., 0] > img[..., 1] + 40) & (img[..., 0] > img[..., 2] + 40)  # the prediction's colour
    green = (img[..., 1] > img[..., 0] + 20) & (img[..., 1] > img[..., 2] + 20)  # the scan's
    assert red.mean() > 0.005 and green.mean() > 0.005, (red.mean(), green.mean())


def test_training_is_deterministic_and_resumable(tmp_path, small_body):
    frames = tiny_frames(small_body)
    kw = dict(epochs=4, save_every=2, threads=1)  # one torch thread, like the rest of the suite (conftest.py)
    a = Trainer(_cfg(tmp_path / "a", **kw), frames=frames, body=small_body, progress=False).fit()
    b = Trainer(_cfg(tmp_path / "b", **kw), frames=frames, body=small_body, progress=False).fit()
    assert [h["total"] for h in a] == [h["total"] for h in b]
    c = Trainer(_cfg(tmp_path / "c", **kw), frames=frames, body=small_body, progress=False)
    c.fit(epochs=2)
    d = Trainer(_cfg(tmp_path / "c", **kw), frames=frames, body=small_body, progress=False)
    d.resume(tmp_path / "c" / "run" / "last.pt")
    assert d.epoch == 2
    hist = d.fit()
    np.testing.assert_allclose([h["total"] for h in hist], [h["total"] for h in a], rtol=1e-5)


def test_config_round_trip_and_errors():
    cfg = TrainConfig(epochs=7)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.normal_start_epoch() == 4
    old = TrainConfig.from_dict({"epochs": 8, "loss": {"lambda_p": 1.0, "normal_start_epoch": 250}})  # a saved config
    assert old.loss.lambda_p == 1.0 and old.normal_start_epoch() == 5 and not hasattr(old.loss, "normal_start_epoch")
    with pytest.raises(ValueError, match="unknown training settings"):
        TrainConfig.from_dict({"epochz": 3})


def test_normal_term_looks_up_the_whole_scan():
    """``normal_ref``: L_n takes each predicted point's nearest normal in the given (whole) scan, not in the
    Chamfer subset; checked against a brute-force nearest neighbour."""
    from closet.model.train.losses import closet_loss, subsample_scan

    g = torch.Generator().manual_seed(5)
    B, M, K = 2, 300, 2000
    pred = torch.rand(B, M, 3, generator=g)
    out = {"points": pred, "normals": torch.nn.functional.normalize(torch.randn(B, M, 3, generator=g), dim=-1),
           "offset": torch.zeros(B, M, 3), "offset_p": torch.zeros(B, M, 3)}
    scan = torch.rand(B, K, 3, generator=g)
    scan_n = torch.nn.functional.normalize(torch.randn(B, K, 3, generator=g), dim=-1)
    sub, sub_n = subsample_scan(scan, scan_n, 200, g)
    _, t_full = closet_loss(out, sub, sub_n, None, use_normal=True, normal_ref=(scan, scan_n))
    _, t_sub = closet_loss(out, sub, sub_n, None, use_normal=True)
    nn = torch.cdist(pred, scan).argmin(-1)  # brute force
    ref = (out["normals"] - torch.gather(scan_n, 1, nn[..., None].expand(-1, -1, 3))).abs().mean()
    assert abs(float(t_full["normal"]) - float(ref)) < 1e-6
    assert abs(float(t_sub["normal"]) - float(ref)) > 1e-3  # the subset's lookup is a different (noisier) target
    assert float(t_full["chamfer"]) == float(t_sub["chamfer"])  # the Chamfer term still uses the subset
    # prebuilt trees of the whole scans (the trainer's per-frame cache) give the same lookup
    from closet.model.train.losses import nn_indices, point_tree

    trees = [point_tree(x) for x in scan]
    _, t_tree = closet_loss(out, sub, sub_n, None, use_normal=True, normal_ref=(scan, scan_n), normal_ref_trees=trees)
    assert float(t_tree["normal"]) == float(t_full["normal"])
    assert torch.equal(nn_indices(pred, scan, trees), nn)
    with pytest.raises(ValueError, match="one tree of 2000 points per batch item"):
        nn_indices(pred, scan, trees[:1])
    with pytest.raises(ValueError, match="one tree of 200 points"):
        nn_indices(pred, sub, trees)


def _write_uneven_scans(root, body, sizes, seed=0):
    """Packed frames whose scans are stored skin-first (``sizes``: ``(skin, garment)`` point counts per frame),
    as real labelled scans are. Every point is distinct, so a kept point identifies its stored index.
    Returns ``{scan_name: (points, normals, labels)}`` as written."""
    from closet.model.data.packed import write_frame

    rng = np.random.default_rng(seed)
    rest = body.rest_vertices.detach().numpy()
    vt = np.broadcast_to(np.eye(3, dtype=np.float32), (len(rest), 3, 3))
    written = {}
    for i, (n_skin, n_garment) in enumerate(sizes):
        m = n_skin + n_garment
        pts = rng.normal(size=(m, 3)).astype(np.float32)
        nrm = rng.normal(size=(m, 3)).astype(np.float32)
        labels = np.r_[np.zeros(n_skin), np.ones(n_garment)].astype(np.int16)  # skin first, then garment
        name = f"frame_{i:02d}"
        write_frame(root / "skirt" / "train" / f"{name}.npz", body_verts=rest, vtransf=vt, scan_pc=pts, scan_n=nrm,
                    scan_name=name, scan_labels=labels)
        written[name] = (pts, nrm, labels)
    return written


def test_load_frames_keeps_a_seeded_random_subset_of_uneven_scans(tmp_path, small_body):
    """Scans of uneven size are cut to the smallest size by a seeded random subset, not a prefix: a prefix of a
    skin-first scan drops its garment points (here all of them in the largest frame)."""
    sizes = [(600, 600), (500, 300), (900, 900)]  # 1200, 800 (the smallest), 1800 points; half garment in 0 and 2
    written = _write_uneven_scans(tmp_path, small_body, sizes)
    fr = load_frames(tmp_path, ["skirt"], "train", small_body, seed=3)
    K = 800
    assert fr["scan"].shape == (3, K, 3) and fr["scan_n"].shape == (3, K, 3)
    assert fr["names"] == ["skirt/frame_00", "skirt/frame_01", "skirt/frame_02"]
    for i, name in enumerate(sorted(written)):
        pts, nrm, labels = written[name]
        where = {tuple(p): j for j, p in enumerate(pts.tolist())}
        kept = np.array([where[tuple(p)] for p in fr["scan"][i].numpy().tolist()])  # KeyError: not a scan point
        assert len(set(kept.tolist())) == K  # a subset: no point twice
        assert np.array_equal(fr["scan_n"][i].numpy(), nrm[kept])  # each normal stays with its point
        garment = float(labels[kept].mean())
        expect = sizes[i][1] / sum(sizes[i])
        assert abs(garment - expect) < 0.08, (name, garment, expect)
        if sum(sizes[i]) == K:
            assert sorted(kept.tolist()) == list(range(K))  # the smallest scan keeps every point
    # the same seed loads the same subsets; another seed other ones (the frame of exactly K points excepted)
    again = load_frames(tmp_path, ["skirt"], "train", small_body, seed=3)
    assert torch.equal(again["scan"], fr["scan"]) and torch.equal(again["scan_n"], fr["scan_n"])
    other = load_frames(tmp_path, ["skirt"], "train", small_body, seed=4)
    assert not torch.equal(other["scan"][0], fr["scan"][0]) and torch.equal(other["scan"][1], fr["scan"][1])
    # the trainer loads its frames with the config's seed
    tr = Trainer(_cfg(tmp_path, data_root=str(tmp_path), seed=3), body=small_body, progress=False)
    assert torch.equal(tr.frames["scan"], fr["scan"])


def test_fine_tuning_starts_from_another_runs_checkpoint(tmp_path, small_body):
    """``init_from`` continues a checkpoint on other data: on the same data it is the resumed run exactly;
    another outfit list or network is refused with the difference named."""
    from closet.model.train.trainer import train_resumable

    frames = tiny_frames(small_body)
    kw = dict(epochs=3, save_every=1, threads=1)
    full = Trainer(_cfg(tmp_path / "full", **kw), frames=frames, body=small_body, progress=False).fit()
    Trainer(_cfg(tmp_path / "base", **kw), frames=frames, body=small_body, progress=False).fit(epochs=1)
    base = tmp_path / "base" / "run" / "epoch_0001.pt"
    ft = _cfg(tmp_path / "ft", init_from=str(base), **kw)
    assert TrainConfig.from_dict(ft.to_dict()) == ft
    train_resumable(ft, body=small_body, frames=frames, progress=False)
    hist = torch.load(tmp_path / "ft" / "run" / "last.pt", weights_only=True)["history"]
    np.testing.assert_allclose([h["total"] for h in hist], [h["total"] for h in full], rtol=1e-5)
    # on other data (a thicker garment) the run goes on from the checkpoint's weights, not from scratch
    other = tiny_frames(small_body, offset=0.05)
    tr = Trainer(_cfg(tmp_path / "ft2", init_from=str(base), **kw), frames=other, body=small_body, progress=False)
    tr.resume(base)
    assert tr.epoch == 1 and len(tr.history) == 1
    fresh = Trainer(_cfg(tmp_path / "x", **kw), frames=other, body=small_body, progress=False)
    w = next(iter(tr.model.state_dict()))
    assert not torch.equal(tr.model.state_dict()[w], fresh.model.state_dict()[w])
    assert tr.fit()[-1]["epoch"] == 3
    with pytest.raises(ValueError, match=r"outfits \['skirt'\], this run \['skirt', 'tshirt'\]"):
        Trainer(_cfg(tmp_path / "y", outfits=["skirt", "tshirt"]), frames=frames, body=small_body, progress=False).resume(base)
    with pytest.raises(ValueError, match="another network .*decoder_hidden"):
        Trainer(_cfg(tmp_path / "z", network_overrides={"decoder_hidden": 32}), frames=frames, body=small_body,
                progress=False).resume(base)


def test_train_cli_fine_tunes_into_an_empty_folder(tmp_path, small_body):
    from typer.testing import CliRunner

    from closet.cli.main import app
    from closet.model.data.packed import write_frame

    frames = tiny_frames(small_body)
    root = tmp_path / "data"
    for i, name in enumerate(frames["names"]):
        write_frame(root / "skirt" / "train" / f"{name}.npz", body_verts=frames["verts"][i],
                    vtransf=frames["vtransf"][i], scan_pc=frames["scan"][i], scan_n=frames["scan_n"][i], scan_name=name)
    common = ["train", "--data", str(root), "--body", "anny-10pc", "--network", "small", "--batch-size", "2",
              "--query-points", "500", "--scan-points", "500"]
    runner = CliRunner()
    r = runner.invoke(app, common + ["--out", str(tmp_path / "base"), "--epochs", "1", "--save-every", "1"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "base" / "epoch_0001.pt").is_file()
    base = tmp_path / "base" / "last.pt"
    r = runner.invoke(app, common + ["--out", str(tmp_path / "base"), "--epochs", "2", "--init-from", str(base)])
    assert r.exit_code != 0 and "already holds a run" in r.output
    r = runner.invoke(app, common + ["--out", str(tmp_path / "ft"), "--epochs", "2", "--init-from", str(tmp_path / "no.pt")])
    assert r.exit_code != 0 and "no checkpoint at" in r.output
    r = runner.invoke(app, common + ["--out", str(tmp_path / "ft"), "--epochs", "1", "--init-from", str(base)])
    assert r.exit_code != 0 and "at epoch 1 already" in r.output
    r = runner.invoke(app, common + ["--out", str(tmp_path / "ft"), "--epochs", "2", "--init-from", str(base),
                                     "--network", "paper"])
    assert r.exit_code != 0 and "another network" in r.output
    assert not (tmp_path / "ft" / "last.pt").exists()
    r = runner.invoke(app, common + ["--out", str(tmp_path / "ft"), "--epochs", "2", "--init-from", str(base)])
    assert r.exit_code == 0, r.output
    ck = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)
    assert ck["epoch"] == 2 and len(ck["history"]) == 2 and ck["train_config"]["init_from"] == str(base)


def test_the_committed_training_configs_parse():
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    cfgs = {p.name: TrainConfig.from_dict(json.loads(p.read_text())) for p in sorted(root.glob("default_*.json"))}
    assert {"default_skirt.json", "default_outfits.json", "default_outfits_friction.json"} <= set(cfgs)
    base, ft = cfgs["default_outfits.json"], cfgs["default_outfits_friction.json"]
    # the fine-tune continues the default recipe: the same settings but where it starts and what it keeps
    assert ft.init_from and dataclasses.replace(ft, init_from=None, out_dir=base.out_dir, save_every=base.save_every) == base
    # the decaying tail continues the fine-tune from its epoch 26, with the rate falling over epochs 27-30
    tail = cfgs["default_outfits_decay.json"]
    assert tail.init_from.endswith(f"{ft.out_dir}/epoch_0026.pt")
    assert dataclasses.replace(tail, init_from=ft.init_from, out_dir=ft.out_dir, lr_schedule="constant",
                               lr_decay_start=0.0, lr_final=ft.lr_final) == ft
    steps = 353
    assert tail.lr_factor(26 * steps / (30 * steps)) == pytest.approx(1.0) and tail.lr_factor(1.0) == pytest.approx(0.05)


def test_the_template_study_configs_differ_only_in_the_lever():
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs" / "skirt_template"
    cfgs = {p.stem: TrainConfig.from_dict(json.loads(p.read_text())) for p in sorted(root.glob("*.json"))}
    paper, stage, term = cfgs["paper"], cfgs["stage"], cfgs["stage_term"]
    assert paper.template_steps == 0 and paper.template_weight == 0  # the paper: no template data term
    assert dataclasses.replace(stage, template_steps=0, out_dir=paper.out_dir) == paper
    assert dataclasses.replace(term, template_weight=0.0, out_dir=stage.out_dir) == stage
    pd = cfgs["pd10"]  # the regulariser's balance alone: the pose residual penalised 10x
    assert pd.loss.lambda_pd == 10.0 and dataclasses.replace(pd, loss=paper.loss, out_dir=paper.out_dir) == paper
    skin = cfgs["stage_term_skin"]  # learned query skinning on top of the stage and the term
    assert skin.network_overrides["query_skinning"] == "learned"
    assert dataclasses.replace(skin, network_overrides={k: v for k, v in skin.network_overrides.items() if k != "query_skinning"},
                               lr_skin=term.lr_skin, out_dir=term.out_dir) == term
    skin_pd = cfgs["stage_term_skin_pd10"]  # and the pose residual penalised 10x
    assert skin_pd.loss.lambda_pd == 10.0 and dataclasses.replace(skin_pd, loss=skin.loss, out_dir=skin.out_dir) == skin
    free = cfgs["stage_term_skin_free"]  # a freer table: a higher rate, a weaker pull towards the body
    assert free.loss.lambda_skin == 0.1 and free.lr_skin == 0.1
    assert dataclasses.replace(free, loss=skin.loss, lr_skin=skin.lr_skin, out_dir=skin.out_dir) == skin
    placed = cfgs["stage_term_skin_free_template"]  # and template placement: features and frames at the template
    assert placed.network_overrides["query_placement"] == "template"
    assert dataclasses.replace(placed, network_overrides=free.network_overrides, out_dir=free.out_dir) == free
    for lever, key, value in (("gravity", "gravity_input", True), ("wide", "decoder_hidden", 256)):
        cfg = cfgs[f"stage_term_skin_free_{lever}"]  # the gravity input; a decoder twice as wide
        assert cfg.network_overrides[key] == value
        assert dataclasses.replace(cfg, network_overrides=free.network_overrides, out_dir=free.out_dir) == free
    prod_gravity = cfgs["product_skin_gravity"]  # the gravity run's 30-epoch continuation
    assert prod_gravity.init_from.endswith(f"{cfgs['stage_term_skin_free_gravity'].out_dir}/epoch_0012.pt")
    assert dataclasses.replace(prod_gravity, network_overrides=free.network_overrides, out_dir=cfgs["product_skin"].out_dir,
                               init_from=cfgs["product_skin"].init_from) == cfgs["product_skin"]
    for name in ("stage_term_skin_free_gravity", "product_skin_gravity"):  # the same two runs with a ReLU decoder
        relu, silu = cfgs[f"{name}_relu"], cfgs[name]
        assert relu.network_overrides == {**silu.network_overrides, "decoder_activation": "relu"}
        assert dataclasses.replace(relu, network_overrides=silu.network_overrides, out_dir=silu.out_dir,
                                   init_from=silu.init_from) == silu
    assert cfgs["product_skin_gravity_relu"].init_from.endswith(
        f"{cfgs['stage_term_skin_free_gravity_relu'].out_dir}/epoch_0012.pt")
    prod_placed = cfgs["product_skin_template"]  # its 30-epoch continuation, as product_skin continues the freer table
    assert prod_placed.init_from.endswith(f"{placed.out_dir}/epoch_{placed.epochs:04d}.pt")
    assert dataclasses.replace(prod_placed, network_overrides=free.network_overrides, out_dir=cfgs["product_skin"].out_dir,
                               init_from=cfgs["product_skin"].init_from) == cfgs["product_skin"]
    # the learned-skinning product run continues the freer-table variant as the product run continues stage+term
    prod_skin = cfgs["product_skin"]
    assert prod_skin.init_from.endswith(f"{free.out_dir}/epoch_{free.epochs:04d}.pt")
    assert dataclasses.replace(prod_skin, init_from=cfgs["product"].init_from, out_dir=cfgs["product"].out_dir,
                               network_overrides=cfgs["product"].network_overrides, lr_skin=cfgs["product"].lr_skin,
                               loss=cfgs["product"].loss) == cfgs["product"]
    # the product run continues the stage+term variant from its last epoch, every 2nd frame, a decaying tail
    prod = cfgs["product"]
    assert prod.init_from.endswith(f"{term.out_dir}/epoch_{term.epochs:04d}.pt")
    assert dataclasses.replace(prod, init_from=None, out_dir=term.out_dir, epochs=term.epochs, frame_stride=term.frame_stride,
                               save_every=term.save_every, lr_schedule="constant", lr_decay_start=0.0) == term


def _rest_garment(root, body, outfit: str = "test"):
    from closet.model.data.garments import build_garment

    g = build_garment("skirt", body, 500)
    g.save(root / outfit / "garment.npz")
    return g


def test_template_stage_fits_the_rest_garment_and_resumes_exactly(tmp_path, small_body):
    """The template stage moves the garment template from the bare body towards the rest skirt (scored by
    template_coverage on its own rest scan, another seed than the stage's); a run stopped after the stage
    continues exactly as one that is not."""
    from closet.model.data.packed import load_garment
    from closet.model.data.scan import rest_scan
    from closet.model.train.evaluate import NetworkPoints
    from closet.model.train.metrics import template_coverage

    root = tmp_path / "data"
    _rest_garment(root, small_body)
    frames = tiny_frames(small_body)
    kw = dict(data_root=str(root), outfits=["test"], epochs=2, save_every=1, threads=1, template_weight=1.0,
              template_reference_points=4000)
    a = Trainer(_cfg(tmp_path / "a", template_steps=120, lr=1e-3, lr_codes=1e-3, **kw), frames=frames, body=small_body,
                progress=False)
    ref = rest_scan(small_body, load_garment(root, "test"), 4000, 1)

    def coverage():
        with torch.no_grad():
            return template_coverage(NetworkPoints(a.model.eval(), 2000).garment_template(0, "test")[0], ref.points,
                                     ref.labels)

    before = coverage()
    a.fit(epochs=0)  # the stage alone
    after = coverage()
    assert before["far_2cm"] > 0.8 and after["far_2cm"] < 0.7 * before["far_2cm"], (before, after)
    assert after["chamfer"] < before["chamfer"] / 3, (before, after)
    run = tmp_path / "a" / "run"
    assert (run / "template.pt").is_file() and (run / "template_log.csv").is_file()

    kw["template_steps"] = 10
    hist = Trainer(_cfg(tmp_path / "b", **kw), frames=frames, body=small_body, progress=False).fit()
    assert all("template" in h for h in hist)  # the term is in every training step
    Trainer(_cfg(tmp_path / "c", **kw), frames=frames, body=small_body, progress=False).fit(epochs=0)
    d = Trainer(_cfg(tmp_path / "c", **kw), frames=frames, body=small_body, progress=False)
    d.resume(tmp_path / "c" / "run" / "last.pt")
    assert d.epoch == 0 and d.template_step == 10
    np.testing.assert_allclose([h["total"] for h in d.fit()], [h["total"] for h in hist], rtol=1e-5)


def test_template_stage_needs_the_rest_garment(tmp_path, small_body):
    with pytest.raises(ValueError, match="needs the rest garment .*garment.npz"):
        Trainer(_cfg(tmp_path, data_root=str(tmp_path / "none"), outfits=["test"], template_steps=5),
                frames=tiny_frames(small_body), body=small_body, progress=False)
    with pytest.raises(ValueError, match="template_steps and template_weight must be >= 0"):
        TrainConfig(template_weight=-1.0)


def test_evaluate_reports_the_garment_measures(tmp_path, small_body):
    """A network whose decoders are zero puts its points on the posed body; against 'scans' and a true garment
    3 cm out along the normals, its garment layer is 3 cm thick, its Poisson mesh about 3 cm from the scan while
    the scan's own is within a few mm, and its template is the bare rest body."""
    from closet.model.data.packed import load_garment
    from closet.model.data.scan import rest_scan
    from closet.model.ops.mesh import vertex_normals
    from closet.model.train.evaluate import garment_table
    from closet.model.train.metrics import template_coverage
    from closet.model.train.trainer import build_network

    root = tmp_path / "data"
    _rest_garment(root, small_body)
    frames = tiny_frames(small_body, n_frames=2, points=30_000)  # dense enough for a Poisson mesh of the scan
    frames["scan_labels"] = torch.ones(frames["scan"].shape[:2], dtype=torch.int16)  # all garment
    cfg = _cfg(tmp_path, network_overrides={"normal_prior": True, "normal_prior_space": "posed"})
    model = build_network(cfg, small_body, 1).zero_decoders_().eval()
    faces = small_body.faces
    meshes = []
    for v in frames["verts"]:
        n = vertex_normals(v, faces)
        meshes.append(((v + 0.03 * n / n.norm(dim=-1, keepdim=True)).numpy(), faces.numpy()))
    garments = {"test": load_garment(root, "test")}
    res = evaluate(model, small_body, frames, ["test"], n_points=3000, garments=garments, meshes=meshes, poisson=True)
    c = res["methods"]["closet"]["summary"]["mean"]
    assert 25 < c["thickness_p50"] < 35 and c["thickness_p50"] <= c["thickness_p90"] < 40, c  # mm
    assert 20 < c["poisson_p90"] < 40, c
    own = res["methods"]["scan_poisson"]["summary"]["mean"]["poisson_p90"]
    assert own < 12 and c["poisson_p90"] > 2 * own, (own, c)
    fi, b = model.fixed_queries(3000)
    ref = rest_scan(small_body, garments["test"], 50_000, 0)
    want = template_coverage(model.rest_points(fi, b).numpy(), ref.points, ref.labels)
    assert res["template"]["test"] == pytest.approx(want)
    rows = garment_table(res)
    assert any(r.startswith("| test |") for r in rows) and "Garment measures" in markdown_table(res)
    assert "scan_poisson" not in markdown_table(res)  # the mesh-only method is not a row of the Chamfer tables
