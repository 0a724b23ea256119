"""Fitting an unseen outfit: the network frozen, a garment code optimised to scans; scan loading."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from closet.export.bundle import load_bundle
from closet.model.body.pose import parse_pose
from closet.model.data.ply import write_ply_points
from closet.model.data.synth import offset_frames
from closet.model.ops.canonical import canonical_body, points_to_world
from closet.model.train.fit import FitConfig, fit_garment_code, load_scans, with_garment_code
from closet.model.train.losses import closet_loss
from closet.model.train.trainer import TrainConfig, Trainer


@pytest.fixture(scope="module")
def trained(small_body, tmp_path_factory):
    """A small network trained on two outfits: the body pushed out by 1 cm and by 4 cm. On one torch thread, like
    the rest of the suite (conftest.py): two OpenMP threads on a shared 2-core machine made a step 10x slower."""
    a, b = offset_frames(small_body, 4, seed=0, offset=0.01), offset_frames(small_body, 4, seed=1, offset=0.04)
    frames = {k: (torch.cat([a[k], b[k]]) if torch.is_tensor(a[k]) else a[k] + b[k]) for k in a}
    frames["outfit"] = torch.tensor([0] * 4 + [1] * 4)
    cfg = TrainConfig(out_dir=str(tmp_path_factory.mktemp("fit") / "run"), outfits=["tight", "loose"], network="small",
                      epochs=40, batch_size=2, lr=3e-3, lr_codes=3e-3, query_points=1500, scan_points=1500,
                      save_every=40, seed=0, body="anny-10pc", threads=1)
    tr = Trainer(cfg, frames=frames, body=small_body, progress=False)
    tr.fit()
    return tr.model.eval()


def _chamfer(model, code, frames):
    g = torch.Generator().manual_seed(9)
    from closet.model.ops.sampling import sample_random

    fi, b = sample_random(model.template, model.faces, 3000, g)
    with torch.no_grad():
        gb = model.garment_branch(None, fi, b, code=code[None])
        out = model.pose_branch(frames["verts"], frames["vtransf"], gb["phi_g"], gb["r_g"], gb["n_g"], fi, b)
        _, terms = closet_loss(out, frames["scan"], frames["scan_n"], code[None].expand(len(frames["verts"]), -1, -1))
    return float(terms["chamfer"])


def test_fit_recovers_an_outfit_with_the_network_frozen(trained, small_body, tmp_path):
    target = offset_frames(small_body, 2, seed=5, offset=0.04)  # unseen poses of the loose outfit
    before = {k: v.clone() for k, v in trained.state_dict().items()}
    cfg = FitConfig(steps=80, lr=3e-2, query_points=1500, scan_points=1500, threads=1)  # one thread: see `trained`
    code, history = fit_garment_code(trained, target, cfg)
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in before.items())  # frozen, untouched
    assert all(p.requires_grad for p in trained.parameters()) and not trained.training
    assert code.shape == (small_body.num_vertices, trained.config.code_dim) and len(history) == 80
    start = torch.randn(code.shape, generator=torch.Generator().manual_seed(0)) * trained.config.code_init_std
    fitted, initial = _chamfer(trained, code, target), _chamfer(trained, start, target)
    tight, loose = (_chamfer(trained, trained.garment_codes[i].detach(), target) for i in (0, 1))
    assert fitted < 0.5 * initial and fitted < tight  # the fit finds the loose outfit, not the tight one
    assert fitted < 1.5 * loose
    again, _ = fit_garment_code(trained, target, cfg)
    assert torch.equal(code, again)  # seeded: deterministic
    from closet.export.build import export_bundle

    path = export_bundle(with_garment_code(trained, code), small_body, tmp_path / "fitted", outfit="fitted",
                         num_points=500, program=False)
    b = load_bundle(path)
    assert b.name == "fitted" and b.manifest["network"]["config"]["num_outfits"] == 1


def test_world_space_scans_are_canonicalised_with_their_body(small_body, tmp_path):
    pose = {"global_orient": [0.3, 1.2, -0.2], "body_pose": (np.random.default_rng(0).normal(size=63) * 0.2).tolist(),
            "transl": [0.5, 0.1, -2.0]}
    p = parse_pose(pose)
    with torch.no_grad():
        out = small_body.forward_pose(p)
        v, A, R, o = canonical_body(out.vertices, out.joint_transforms, small_body.rest_joints[0])
    rng = np.random.default_rng(1)
    can = torch.as_tensor(v[0, rng.choice(v.shape[1], 400)].numpy() + rng.normal(size=(400, 3)) * 0.01, dtype=torch.float32)
    cn = torch.nn.functional.normalize(torch.as_tensor(rng.normal(size=(400, 3)), dtype=torch.float32), dim=-1)
    wp, wn = points_to_world(can[None], cn[None], R, o)
    write_ply_points(tmp_path / "scan.ply", wp[0].numpy(), wn[0].numpy())
    np.savez(tmp_path / "scan.npz", points=wp[0].numpy(), normals=wn[0].numpy())
    packed = tmp_path / "frame.npz"
    np.savez(packed, body_verts=v[0].numpy(), vtransf=small_body.vertex_frames(A)[0].numpy(), scan_pc=can.numpy(),
             scan_n=cn.numpy())
    fr = load_scans([tmp_path / "scan.ply", tmp_path / "scan.npz", packed], small_body, pose)
    assert fr["scan"].shape == (3, 400, 3) and fr["names"] == ["scan", "scan", "frame"]
    for k in range(2):  # world scans moved into the canonical frame, independently of the stored frame
        assert torch.allclose(torch.sort(fr["scan"][k], 0)[0], torch.sort(can, 0)[0], atol=2e-5)
        assert torch.allclose(fr["verts"][k], v[0], atol=1e-6)
    assert torch.allclose(fr["vtransf"][0], fr["vtransf"][2], atol=1e-6)
    with pytest.raises(ValueError, match="needs the body's pose"):
        load_scans([tmp_path / "scan.ply"], small_body)
    np.savez(tmp_path / "bad.npz", xyz=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="needs points and normals"):
        load_scans([tmp_path / "bad.npz"], small_body, pose)
    write_ply_points(tmp_path / "nonormals.ply", wp[0].numpy())
    with pytest.raises(ValueError, match="needs normals"):
        load_scans([tmp_path / "nonormals.ply"], small_body, pose)
    with pytest.raises(ValueError, match="unknown scan format"):
        load_scans([tmp_path / "scan.obj"], small_body, pose)
