"""The POP baseline (UV features) inside the CloSET network, and ``closet ablate`` at a tiny size."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from closet.model.data.synth import offset_frames
from closet.model.network.closet import ClosetConfig, ClosetModel
from closet.model.ops.uv import pixel_centres, points_uv
from closet.model.train.ablate import LABELS, VARIANTS, AblationConfig, run_ablation
from closet.model.train.trainer import TrainConfig, Trainer


def _pop(body, etd: bool = True, **kw) -> ClosetModel:
    torch.manual_seed(0)
    return ClosetModel(ClosetConfig.small(encoder="uv", etd=etd, **kw), body.rest_vertices, body.faces, body.uv,
                       body.uv_faces)


def test_pop_needs_a_uv_layout(small_body):
    with pytest.raises(ValueError, match="UV layout"):
        ClosetModel(ClosetConfig.small(encoder="uv"), small_body.rest_vertices, small_body.faces)


def test_pop_queries_are_valid_uv_pixels(small_body):
    m = _pop(small_body)
    S = m.config.query_uv_size
    fi, b = m.fixed_queries(10 ** 6)  # all of them
    assert fi.shape[0] == m.query_face.shape[0] > 0.2 * S * S
    # each query's UV is its pixel's centre (an independent route: the rasteriser's pixel index)
    assert np.abs(points_uv(m.uv, m.uv_faces, fi, b).numpy() - pixel_centres(m.query_pixel, S)).max() < 1e-5
    fi2, _ = m.fixed_queries(100)
    assert fi2.shape == (100,)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b1 = m.sample_queries(500, g1)
    c, b2 = m.sample_queries(500, g2)
    assert torch.equal(a, c) and torch.equal(b1, b2) and a.shape == (500,)


def test_pop_pose_features_read_the_uv_position_map(small_body):
    """The pose encoder's input is the posed body rasterised into UV: a pixel holds the barycentric blend of its
    face's posed vertices (computed here by hand), and pose features change with the pose."""
    m = _pop(small_body).eval()
    frames = offset_frames(small_body, 2, seed=1)
    v = frames["verts"]
    captured = {}
    h = m.pose_encoder.register_forward_pre_hook(lambda mod, inp: captured.update(x=inp[0]))  # returns None
    with torch.no_grad():
        feat = m.encode_pose(v)
    h.remove()
    x, S = captured["x"], m.config.uv_size
    for k in (0, len(m.map_face) // 2, len(m.map_face) - 1):
        r, c = m.map_pixel[k].tolist()
        f = small_body.faces[m.map_face[k]]
        want = (m.map_bary[k][:, None] * v[1, f]).sum(0)
        assert torch.allclose(x[1, :, r, c], want, atol=1e-6)
    mask = torch.zeros(S * S, dtype=torch.bool)
    mask[m.map_pixel[:, 0] * S + m.map_pixel[:, 1]] = True
    assert (x.reshape(2, 3, -1)[:, :, ~mask] == 0).all()
    assert feat.shape == (2, m.config.pose_dim, S, S) and (feat[0] - feat[1]).abs().mean() > 1e-4


@pytest.mark.parametrize("etd", [False, True])
def test_pop_learns_an_offset_surface(small_body, tmp_path, etd):
    frames = offset_frames(small_body, 4, seed=0, offset=0.03)
    cfg = TrainConfig(out_dir=str(tmp_path / "pop"), outfits=["loose"], network="small", epochs=25, batch_size=2,
                      lr=3e-3, lr_codes=3e-3, query_points=800, scan_points=1500, save_every=25, seed=0,
                      body="anny-10pc", network_overrides={"encoder": "uv", "etd": etd}, threads=1)
    tr = Trainer(cfg, frames=frames, body=small_body, progress=False)
    hist = tr.fit()
    # the CSF backbone gets to about 0.45x in this budget (12.6e-4 from 27.7e-4 m^2), POP to 0.5x
    assert hist[-1]["chamfer"] < 0.65 * hist[0]["chamfer"]
    assert (tr.model.garment_decoder is not None) == etd


def test_uv_models_are_not_exported(small_body, tmp_path):
    from closet.export.build import export_bundle

    with pytest.raises(ValueError, match="not exported"):
        export_bundle(_pop(small_body).eval(), small_body, tmp_path / "x", outfit="x", num_points=10)


def test_ablation_config_refuses_unknown_variants():
    with pytest.raises(ValueError, match="unknown ablation variants"):
        AblationConfig(variants=["pop", "unet3d"])
    with pytest.raises(ValueError, match="unknown ablation settings"):
        AblationConfig.from_dict({"epochs": 3})
    cfg = AblationConfig.from_dict({"train": {"epochs": 3, "network_overrides": {"etd": True, "lr_scale": 1}}})
    v = cfg.variant_config("pop")
    assert v.network_overrides["encoder"] == "uv" and v.network_overrides["etd"] is False and v.save_every == 1
    assert cfg.train.network_overrides["etd"] is True  # the shared settings are not modified


def test_tiny_ablation_trains_every_variant_writes_the_table_and_resumes(small_body, tmp_path):
    train = offset_frames(small_body, 4, seed=0, offset=0.03)
    test = offset_frames(small_body, 2, seed=7, offset=0.03)
    t = TrainConfig(outfits=["loose"], network="small", epochs=2, batch_size=2, lr=3e-3, lr_codes=3e-3,
                    query_points=400, scan_points=600, seed=0, body="anny-10pc", threads=1)
    cfg = AblationConfig(train=t, variants=list(VARIANTS), out_dir=str(tmp_path / "abl"), eval_points=800)
    res = run_ablation(cfg, body=small_body, train_frames=train, test_frames=test, progress=False)
    assert set(res) == set(VARIANTS)
    table = (tmp_path / "abl" / "ablation.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + len(VARIANTS) and all(any(LABELS[v] in r for r in rows) for v in VARIANTS)
    for name in VARIANTS:
        r = res[name]
        assert r["epochs"] == 2 and np.isfinite(r["methods"]["closet"]["summary"]["mean"]["chamfer"])
        assert (tmp_path / "abl" / name / "last.pt").is_file()
    # POP is evaluated at its valid UV pixels, the others at 800 stratified surface points
    assert res["csf_etd"]["n_points"] == 800
    from PIL import Image

    im = Image.open(tmp_path / "abl" / "renders.png")
    assert im.height >= len(VARIANTS) * 400  # one row per variant
    summary = json.loads((tmp_path / "abl" / "ablation.json").read_text())
    assert set(summary) == set(VARIANTS)
    # run again: nothing retrains (the checkpoints are at the budget) and the evaluations are reused
    stamp = {n: (tmp_path / "abl" / n / "last.pt").stat().st_mtime_ns for n in VARIANTS}
    again = run_ablation(cfg, body=small_body, train_frames=train, test_frames=test, progress=False)
    assert {n: (tmp_path / "abl" / n / "last.pt").stat().st_mtime_ns for n in VARIANTS} == stamp
    assert again["pop"]["methods"] == res["pop"]["methods"]
    # a larger budget continues from the checkpoints (exact resume) instead of starting over
    cfg.train.epochs = 3
    cfg.variants = ["csf"]
    more = run_ablation(cfg, body=small_body, train_frames=train, test_frames=test, progress=False)
    hist = torch.load(tmp_path / "abl" / "csf" / "last.pt", weights_only=True)["history"]
    assert more["csf"]["epochs"] == 3 and [h["epoch"] for h in hist] == [1, 2, 3]
