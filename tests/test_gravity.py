"""The gravity input (``ClosetConfig.gravity_input``): the down direction in the canonical frame, against
independent rotations; the network's errors and its use of the input; the exported halves' invariance to
turns about the up axis and response to a tilt; the trainer and its learning-rate schedule; the per-motion
evaluation tables."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from closet.export.graphs import DecodeGraph, EncodeGraph
from closet.model.network.closet import ClosetConfig, ClosetModel
from closet.model.ops.canonical import gravity_direction, root_frame
from closet.model.ops.sampling import sample_fixed
from closet.model.train.evaluate import by_motion, markdown_table, motion_of
from closet.model.train.frames import frame_gravity, gravity_of
from closet.model.train.trainer import TrainConfig, Trainer

SEED = 11


def _model(body, gravity: bool) -> ClosetModel:
    torch.manual_seed(SEED)
    cfg = ClosetConfig.small(gravity_input=gravity, decoder_activation="silu")
    return ClosetModel(cfg, body.rest_vertices, body.faces).eval()


def _randomise_(model: ClosetModel) -> ClosetModel:
    """Give the zero- and identity-initialised layers (normal heads, BatchNorm) random values, so every
    input reaches the output."""
    g = torch.Generator().manual_seed(SEED + 1)
    with torch.no_grad():
        for name, t in model.state_dict().items():
            if t.dtype.is_floating_point and ("running_var" in name or "weight" in name or "bias" in name):
                t.add_(torch.randn(t.shape, generator=g) * 0.1)
                if "running_var" in name:
                    t.abs_().add_(0.5)
    return model


def test_gravity_direction_against_scipy_rotations():
    rng = np.random.default_rng(SEED)
    R = Rotation.random(5, random_state=rng).as_matrix()
    g = gravity_direction(torch.as_tensor(R)).numpy()
    np.testing.assert_allclose(g, np.einsum("bji,j->bi", R, [0.0, -1.0, 0.0]), atol=1e-12)  # R^T (0,-1,0)
    # a turn about the world's up axis leaves it unchanged; a tilt does not
    yaw = Rotation.from_rotvec([0.0, 1.3, 0.0]).as_matrix()
    np.testing.assert_allclose(gravity_direction(torch.as_tensor(yaw @ R)).numpy(), g, atol=1e-12)
    tilt = Rotation.from_rotvec([0.7, 0.0, 0.0]).as_matrix()
    assert np.abs(gravity_direction(torch.as_tensor(tilt @ R)).numpy() - g).max() > 0.1
    # upright: straight down the body's -Y; lying on the back (pitched -90 degrees about X): along the body's -Z
    np.testing.assert_allclose(gravity_direction(torch.eye(3)[None]).numpy(), [[0, -1, 0]], atol=1e-7)
    back = Rotation.from_rotvec([-np.pi / 2, 0, 0]).as_matrix()
    np.testing.assert_allclose(gravity_direction(torch.as_tensor(back)[None]).numpy(), [[0, 0, -1]], atol=1e-12)


def test_frame_gravity_matches_the_posed_root(small_body):
    """From ``global_orient`` alone, the same direction as the root of a fully posed body."""
    g = torch.Generator().manual_seed(SEED)
    go = torch.randn(4, 3, generator=g)
    body_pose = torch.randn(4, 21, 3, generator=g) * 0.3
    out = small_body.forward_smplx(go, body_pose, transl=torch.randn(4, 3, generator=g))
    R, _ = root_frame(out.joint_transforms, small_body.rest_joints[0])
    expected = np.einsum("bji,j->bi", R.double().numpy(), [0.0, -1.0, 0.0])
    np.testing.assert_allclose(frame_gravity(small_body, go).numpy(), expected, atol=1e-6)


def test_network_needs_exactly_the_inputs_it_was_built_for(small_body):
    fi, b = sample_fixed(small_body.rest_vertices, small_body.faces, 300)
    v = small_body.rest_vertices[None].float()
    vt = torch.eye(3).expand(1, small_body.num_vertices, 3, 3)
    oid = torch.zeros(1, dtype=torch.long)
    down = torch.tensor([[0.0, -1.0, 0.0]])
    with pytest.raises(ValueError, match="takes the gravity direction"):
        _model(small_body, True)(v, vt, oid, fi, b)
    with pytest.raises(ValueError, match="trained without the gravity direction"):
        _model(small_body, False)(v, vt, oid, fi, b, down)
    model = _randomise_(_model(small_body, True))
    with torch.no_grad():
        a = model(v, vt, oid, fi, b, down)["points"]
        c = model(v, vt, oid, fi, b, torch.tensor([[0.0, 0.0, -1.0]]))["points"]
    assert (a - c).abs().mean() > 1e-4, "the gravity input does not reach the points"  # 0.1 mm; a no-op is 0
    assert model.pose_encoder.in_channels == 6 and _model(small_body, False).pose_encoder.in_channels == 3


def _halves(model, body, n: int = 400):
    """The exported halves, eager: world-space body -> world-space points."""
    fi, b = sample_fixed(body.rest_vertices, body.faces, n)
    enc = EncodeGraph(model, body.weights, body.rest_joints[0]).eval()
    dec = DecodeGraph(model, fi, b).eval()
    idx = torch.arange(n)

    def clothe(v: np.ndarray, A: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            feats, root = enc(torch.as_tensor(v), torch.as_tensor(A))
            return dec(feats, root, idx)[0].double().numpy()
    return clothe


def _moved(v, A, M):
    return (v.astype(np.float64) @ M[:3, :3].T + M[:3, 3]).astype(np.float32), (M @ A.astype(np.float64)).astype(np.float32)


def test_exported_halves_turn_with_the_body_about_up_and_drape_anew_when_tilted(small_body):
    model = _randomise_(_model(small_body, True))
    clothe = _halves(model, small_body)
    g = torch.Generator().manual_seed(SEED + 2)
    with torch.no_grad():
        out = small_body.forward_smplx(torch.randn(1, 3, generator=g) * 0.5, torch.randn(1, 21, 3, generator=g) * 0.3)
    v, A = out.vertices.numpy(), out.joint_transforms.numpy()
    P = clothe(v, A)
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec([0.0, 2.0, 0.0]).as_matrix()  # a turn about the world's up axis
    M[:3, 3] = [1.5, -0.3, 4.0]
    P2 = clothe(*_moved(v, A, M))
    assert np.abs(P2 - (P @ M[:3, :3].T + M[:3, 3])).max() < 2e-5  # rigid, to float32 rounding
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([1.2, 0.0, 0.0]).as_matrix()  # tilted against gravity
    P3 = clothe(*_moved(v, A, T))
    assert np.abs(P3 - P @ T[:3, :3].T).max() > 2e-4  # the garment drapes anew, not merely rotated


def test_trainer_feeds_gravity_and_refuses_frames_without_it(tmp_path, small_body):
    from closet.model.data.synth import offset_frames

    frames = offset_frames(small_body, n_frames=4)
    cfg = TrainConfig(out_dir=str(tmp_path / "run"), network="small", epochs=1, batch_size=2, query_points=500,
                      scan_points=500, threads=1, body="anny-10pc", network_overrides={"gravity_input": True})
    with pytest.raises(ValueError, match="no global_orient"):
        Trainer(cfg, frames=frames, body=small_body, progress=False).fit()
    frames["gravity"] = frame_gravity(small_body, torch.randn(4, 3, generator=torch.Generator().manual_seed(SEED)))
    tr = Trainer(cfg, frames=frames, body=small_body, progress=False)
    hist = tr.fit()
    assert np.isfinite(hist[-1]["total"])
    assert gravity_of(tr.model, frames, slice(0, 2)).shape == (2, 3)


def test_cosine_schedule():
    cfg = TrainConfig(epochs=10, lr_schedule="cosine", lr_final=0.1)
    assert cfg.lr_factor(0.0) == pytest.approx(1.0)
    assert cfg.lr_factor(0.5) == pytest.approx(0.55)
    assert cfg.lr_factor(1.0) == pytest.approx(0.1)
    assert TrainConfig().lr_factor(0.7) == 1.0  # the paper's constant rate
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ValueError, match="lr_final"):
        TrainConfig(lr_schedule="cosine", lr_final=0.0)


def test_cosine_schedule_with_a_constant_head():
    cfg = TrainConfig(epochs=30, lr_schedule="cosine", lr_final=0.05, lr_decay_start=0.8)
    assert [cfg.lr_factor(p) for p in (0.0, 0.5, 0.8)] == [1.0, 1.0, 1.0]  # held until the decay starts
    assert cfg.lr_factor(0.9) == pytest.approx(0.05 + 0.95 * 0.5)  # half-way through the decay
    assert cfg.lr_factor(1.0) == pytest.approx(0.05)
    ref = TrainConfig(lr_schedule="cosine", lr_final=0.05)  # the decay is the whole-run cosine, squeezed
    assert cfg.lr_factor(0.85) == pytest.approx(ref.lr_factor(0.25))
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="lr_decay_start"):
            TrainConfig(lr_schedule="cosine", lr_decay_start=bad)


def test_cosine_schedule_resumes_exactly(tmp_path, small_body):
    from closet.model.data.synth import offset_frames

    frames = offset_frames(small_body, n_frames=4)

    def cfg(name):
        return TrainConfig(out_dir=str(tmp_path / name), network="small", epochs=4, batch_size=2, query_points=400,
                           scan_points=400, threads=1, save_every=2, body="anny-10pc", lr=3e-3, lr_codes=3e-3,
                           lr_schedule="cosine", lr_final=0.05)
    whole = Trainer(cfg("a"), frames=frames, body=small_body, progress=False).fit()
    lrs = [h["lr"] for h in whole]
    assert all(x > y for x, y in zip(lrs, lrs[1:])) and lrs[-1] < 0.2 * 3e-3  # decays over the run
    part = Trainer(cfg("b"), frames=frames, body=small_body, progress=False)
    part.fit(epochs=2)
    rest = Trainer(cfg("b"), frames=frames, body=small_body, progress=False)
    rest.resume(tmp_path / "b" / "last.pt")
    hist = rest.fit()
    np.testing.assert_allclose([h["total"] for h in hist], [h["total"] for h in whole], rtol=1e-5)
    assert [h["lr"] for h in hist] == lrs


def test_per_motion_tables():
    assert motion_of("skirt/dance_b_0016") == "skirt/dance_b"
    assert motion_of("skirt/walker-turn_right1_0004") == "skirt/walker-turn_right1"
    assert motion_of("f3") == "f3"
    names = ["s/a_0000", "s/a_0004", "s/b_0000"]
    m = {"closet": [{"chamfer": 1e-4, "normal_l1": 0.01}, {"chamfer": 3e-4, "normal_l1": 0.03},
                    {"chamfer": 10e-4, "normal_l1": 0.1}]}  # per-frame values in m^2; summaries in 1e-4 m^2, 1e-1
    out = by_motion(m, names)
    assert list(out) == ["s/a", "s/b"] and out["s/a"]["frames"] == 2
    assert out["s/a"]["methods"]["closet"]["mean"]["chamfer"] == pytest.approx(2.0)
    assert out["s/a"]["methods"]["closet"]["mean"]["normal_l1"] == pytest.approx(0.2)
    assert out["s/b"]["methods"]["closet"]["mean"]["chamfer"] == pytest.approx(10.0)
    res = {"methods": {"closet": {"summary": {"mean": {"chamfer": 14 / 3, "normal_l1": 0.4},
                                              "max": {"chamfer": 10.0, "normal_l1": 1.0}}}},
           "motions": out, "frames": names, "n_points": 10}
    md = markdown_table(res)
    assert "| s/b | 1 | 10.000 / 1.000 |" in md and "| s/a | 2 | 2.000 / 0.200 |" in md and "Per test motion" in md
