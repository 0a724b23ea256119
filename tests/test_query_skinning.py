"""Learned query skinning (``query_skinning="learned"``): the weight table, the placement it gives, the joint
transforms the trainer recovers for it, training and resume, and the exported bundle's parity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from closet.model.body import load_body_model
from closet.model.network.closet import ClosetConfig, ClosetModel
from closet.model.ops.canonical import canonical_body
from closet.model.ops.lbs import relaxed_weights, skin
from closet.model.ops.sampling import interpolate

SEED = 20261222


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny-10pc")


def _posed(body, batch: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        out = body.forward_smplx(torch.randn(batch, 3, generator=g) * 0.5, torch.randn(batch, 21, 3, generator=g) * 0.4,
                                 torch.zeros(batch, 15, 3), torch.zeros(batch, 15, 3), torch.randn(batch, 3, generator=g))
    return out


def _learned(body, logit_scale: float = 0.0, **cfg) -> ClosetModel:
    torch.manual_seed(SEED)
    m = ClosetModel(ClosetConfig.small(query_skinning="learned", **cfg), body.rest_vertices, body.faces,
                    skin_weights=body.weights)
    with torch.no_grad():
        m.skin_logits.copy_(torch.randn(m.skin_logits.shape, generator=torch.Generator().manual_seed(SEED)) * logit_scale)
    return m.eval()


def test_relaxed_weights_start_at_the_given_weights_and_stay_convex(body):
    W = body.weights
    at0 = relaxed_weights(W, torch.zeros_like(W))
    assert (at0 - W).abs().max() < W.shape[1] * 1e-5 + 1e-7
    moved = relaxed_weights(W, torch.randn(W.shape, generator=torch.Generator().manual_seed(1)) * 3)
    assert (moved > 0).all() and torch.allclose(moved.sum(-1), torch.ones(W.shape[0]), atol=1e-5)
    # a joint without weight at the start gains one through its logit
    v, j = 0, int(torch.argmin(W[0]))
    logits = torch.zeros_like(W)
    logits[v, j] = 12.0
    assert relaxed_weights(W, logits)[v, j] > 0.3


def test_learned_placement_is_the_rest_point_skinned_by_the_blended_weights(body):
    """Frames and anchors against an independent computation: the query's weights blended from the table, the
    rest point skinned by :func:`closet.model.ops.lbs.skin` with them; and at a zero table, the paper's
    placement (the posed body point and the blended body frames) to within millimetres."""
    out = _posed(body, 2, SEED)
    v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
    m = _learned(body, logit_scale=2.0)
    fi, b = m.fixed_queries(500)
    p_t = m.rest_points(fi, b)
    with torch.no_grad():
        T, anchor = m.query_frames(v, None, A, p_t, fi, b)
        wq = interpolate(m.vertex_skin_weights(), m.faces, fi, b)
        ref = torch.stack([skin(p_t, wq, A[i:i + 1])[0] for i in range(2)])
        Rq = torch.einsum("mj,bjxy->bmxy", wq, A[:, :, :3, :3])
    assert torch.allclose(anchor, ref, atol=1e-5) and torch.allclose(T, Rq, atol=1e-5)
    zero = _learned(body, logit_scale=0.0)
    with torch.no_grad():
        T0, a0 = zero.query_frames(v, None, A, p_t, fi, b)
    w_body = interpolate(body.weights, body.faces, fi, b)
    skinned = torch.stack([skin(p_t, w_body, A[i:i + 1])[0] for i in range(2)])
    T_body = torch.einsum("mj,bjxy->bmxy", w_body, A[:, :, :3, :3])
    assert (a0 - skinned).norm(dim=-1).max() < 2e-3 and (T0 - T_body).abs().max() < 2e-3
    # the posed body point differs from the skinned rest point only by the blend's second-order term
    assert (a0 - interpolate(v, body.faces, fi, b)).norm(dim=-1).mean() < 3e-3
    # the moved table places the points elsewhere: the check above is not vacuous
    assert (anchor - a0).norm(dim=-1).max() > 1e-2


def test_learned_skinning_needs_the_joint_transforms_and_the_weights(body):
    m = _learned(body)
    out = _posed(body, 1, SEED + 1)
    v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
    fi, b = m.fixed_queries(50)
    with pytest.raises(ValueError, match="joint_transforms"):
        m(v, body.vertex_frames(A), torch.zeros(1, dtype=torch.long), fi, b)
    with pytest.raises(ValueError, match="skin_weights"):
        ClosetModel(ClosetConfig.small(query_skinning="learned"), body.rest_vertices, body.faces)
    with pytest.raises(ValueError, match="query_skinning"):
        ClosetModel(ClosetConfig.small(query_skinning="smooth"), body.rest_vertices, body.faces)


def test_recovered_frame_transforms_are_the_posing_transforms(body):
    """The trainer's joint transforms, recovered from canonical vertices alone, against the ones that posed them."""
    from closet.model.train.frames import frame_joint_transforms

    out = _posed(body, 5, SEED + 2)
    v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
    rec = frame_joint_transforms(body, v.float(), chunk=2)
    assert rec.shape == A.shape and rec.dtype == torch.float32
    assert torch.allclose(skin(body.rest_vertices, body.weights, rec), v, atol=1e-5)
    assert torch.allclose(body.vertex_frames(rec), body.vertex_frames(A.float()), atol=1e-5)


def _moved_template(body, **cfg) -> ClosetModel:
    """A learned-skinning network with template placement whose garment decoder moves the template far from the
    body (a large output bias), so that the nearest vertices of many template points are not their face's."""
    m = _learned(body, logit_scale=2.0, query_placement="template", **cfg)
    with torch.no_grad():
        for p in m.network_parameters():
            p.add_(torch.randn_like(p) * 0.05)
        m.garment_decoder.out_r.bias.copy_(torch.tensor([2.0, -1.5, 3.0]))  # 4-6 cm in rest space
    return m


def test_template_placement_blends_at_the_vertices_nearest_the_template_point(body):
    """Corners and weights against a brute-force search; frames and anchors against the rest point skinned by
    :func:`closet.model.ops.lbs.skin` with the table's weights blended at those vertices; pose features blended
    there too; and the body placement is the face's (so the template one is not vacuous)."""
    m = _moved_template(body)
    fi, b = m.fixed_queries(400)
    with torch.no_grad():
        g = m.garment_branch(torch.tensor([0]), fi, b)
    tp = (m.rest_points(fi, b) + 0.02 * g["r_g"][0]).double().numpy()
    corners, w = m.placement(fi, b, g["r_g"])
    assert corners.shape == (400, 3) and w.shape == (400, 3)
    d = np.linalg.norm(tp[:, None, :] - body.rest_vertices.double().numpy()[None], axis=-1)
    order = np.argsort(d, 1)[:, :3]
    np.testing.assert_array_equal(np.sort(corners.numpy(), 1), np.sort(order, 1))
    dn = np.take_along_axis(d, corners.numpy(), 1)
    np.testing.assert_allclose(w.numpy(), (1 / dn) / (1 / dn).sum(1, keepdims=True), rtol=1e-5)
    face_corners = m.faces[fi]
    assert (np.sort(corners.numpy(), 1) != np.sort(face_corners.numpy(), 1)).any(1).mean() > 0.5
    out = _posed(body, 2, SEED + 4)
    v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
    p_t = m.rest_points(fi, b)
    with torch.no_grad():
        T, anchor = m.query_frames(v, None, A, p_t, fi, b, placement=(corners, w))
        wq = (m.vertex_skin_weights()[corners] * w[..., None]).sum(1)
        ref = torch.stack([skin(p_t, wq, A[i:i + 1])[0] for i in range(2)])
        res = m.pose_branch(v, None, g["phi_g"], g["r_g"], g["n_g"], fi, b, joint_transforms=A)
        x_ref = ref + torch.einsum("mj,bjxy->bmxy", wq, A[:, :, :3, :3]).mul(
            res["r"].unsqueeze(-2)).sum(-1) * 0.02
    assert torch.allclose(anchor, ref, atol=1e-5)
    assert torch.allclose(res["points"], x_ref, atol=1e-5) and torch.allclose(res["body_points"], ref, atol=1e-5)
    with pytest.raises(ValueError, match="query_placement"):
        ClosetModel(ClosetConfig.small(query_placement="template"), body.rest_vertices, body.faces)


@pytest.mark.parametrize("placement", ["body", "template"])
def test_export_parity_with_a_learned_table(body, tmp_path, placement):
    """The ONNX bundle (encode/decode halves, the frozen table in place of the body's weights, a chosen subset of
    query points; with template placement, the baked nearest vertices) against the eager network on the same
    world-space poses at the same points."""
    from closet.export.build import export_bundle, query_points
    from closet.export.bundle import load_bundle
    from closet.export.graphs import ClotheGraph

    if placement == "template":
        m = _moved_template(body, normal_prior=True, normal_prior_space="posed")
    else:
        m = _learned(body, logit_scale=2.0, normal_prior=True, normal_prior_space="posed")
        with torch.no_grad():
            for p in m.network_parameters():
                p.add_(torch.randn_like(p) * 0.05)
    # a chosen subset of a larger seeded set (as closet export --reliable-queries bakes): every 3rd candidate dropped
    cfi, cb = query_points(m.template, m.faces, 900, seed=3)
    keep = torch.as_tensor([i for i in range(900) if i % 3 != 1])
    fi, b = cfi[keep], cb[keep]
    record = {"method": "reliable", "candidates": 900, "kept": 600}
    path = export_bundle(m, body, tmp_path / "b", outfit="t", num_points=50, seed=3, program=False,
                         queries=(fi, b, record))
    bundle = load_bundle(path)
    assert bundle.max_points == 600 and bundle.manifest["query"]["selection"] == record
    out = _posed(body, 2, SEED + 3)
    pts, nrm = bundle.clothe(out.vertices.numpy(), out.joint_transforms.numpy())
    with torch.no_grad():
        baked = m.garment_branch(torch.tensor([0]), fi, b)
        ref = ClotheGraph(m, body.weights, body.rest_joints[0], fi, b, baked)(out.vertices, out.joint_transforms,
                                                                             torch.arange(600))
    np.testing.assert_allclose(pts, ref[0].numpy(), atol=2e-5)
    np.testing.assert_allclose(nrm, ref[1].numpy(), atol=2e-4)
    # the graph holds the learned table, not the body's weights
    with torch.no_grad():
        body_ref = ClotheGraph(m, body.weights, body.rest_joints[0], fi, b, baked)
    assert torch.allclose(body_ref.weights, m.vertex_skin_weights()) and not torch.allclose(body_ref.weights, body.weights,
                                                                                         atol=1e-2)


@pytest.mark.parametrize("placement", ["body", "template"])
def test_a_learned_table_trains_and_resumes_exactly(tmp_path, small_body, placement):
    """The table has its own optimiser group and rate, moves away from the body's weights under the frame loss,
    is pulled back by its regulariser (logged as ``skin``), and a run stopped midway continues exactly (with
    template placement too, whose neighbours are searched again at every step)."""
    import dataclasses

    from closet.model.data.synth import offset_frames
    from closet.model.train.trainer import TrainConfig, Trainer, load_checkpoint_model

    frames = offset_frames(small_body)
    cfg = TrainConfig(out_dir=str(tmp_path / "a"), network="small", epochs=4, batch_size=2, lr=3e-3, lr_codes=3e-3,
                      lr_skin=0.05, query_points=800, scan_points=800, save_every=2, seed=0, body="anny-10pc", threads=1,
                      network_overrides={"query_skinning": "learned", "query_placement": placement})
    a = Trainer(cfg, frames=frames, body=small_body, progress=False)
    assert [g["lr"] for g in a.optim.param_groups] == [3e-3, 3e-3, 0.05]
    hist = a.fit()
    assert all(h["skin"] > 0 for h in hist)
    assert a.model.skin_logits.abs().max() > 0.05
    model, _, _ = load_checkpoint_model(tmp_path / "a" / "last.pt", body=small_body)
    assert torch.equal(model.skin_logits, a.model.skin_logits) and model.learned_skinning
    half = Trainer(dataclasses.replace(cfg, out_dir=str(tmp_path / "b")), frames=frames, body=small_body, progress=False)
    half.fit(epochs=2)
    rest = Trainer(dataclasses.replace(cfg, out_dir=str(tmp_path / "b")), frames=frames, body=small_body, progress=False)
    rest.resume(tmp_path / "b" / "last.pt")
    np.testing.assert_allclose([h["total"] for h in rest.fit()], [h["total"] for h in hist], rtol=1e-5)
