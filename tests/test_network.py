"""CloSET network: cached PointNet++ indices, barycentric features, ETD composition, ablations, overfit."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from closet.model.body import load_body_model
from closet.model.network.closet import ClosetConfig, ClosetModel
from closet.model.network.decoder import PopDecoder, fuse_batchnorm_
from closet.model.network.pointnet2 import (
    PointNet2,
    TemplateIndex,
    farthest_point_sampling,
    resolve_level_points,
)
from closet.model.ops.mesh import vertex_normals
from closet.model.ops.sampling import interpolate, sample_fixed, sample_random
from closet.model.train.losses import LossWeights, closet_loss


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """The tensors here are small: one intra-op thread is as fast, and does not thrash when the 2-core
    machine is shared (2 OpenMP threads on one free core made a 45 ms forward take 2 s)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny-10pc")


@pytest.fixture(scope="module")
def full_body():
    return load_body_model("anny")


def _posed(body, B=2, seed=0, scale=0.3):
    g = torch.Generator().manual_seed(seed)
    pose = (torch.rand(B, body.num_joints, 3, generator=g) - 0.5) * 2 * scale
    pose[:, 0] = 0.0
    out = body(pose)
    return out.vertices, body.vertex_frames(out.joint_transforms)


def _small_model(body, seed=0, **kw):
    torch.manual_seed(seed)
    return ClosetModel(ClosetConfig.small(**kw), body.rest_vertices, body.faces)


def _min_pairwise(p: np.ndarray) -> float:
    d, _ = cKDTree(p).query(p, k=2)
    return float(d[:, 1].min())


# ---- TemplateIndex ---------------------------------------------------------------------------------
def test_template_index_deterministic_and_in_range(body):
    a = TemplateIndex(body.rest_vertices)
    b = TemplateIndex(body.rest_vertices)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and len(sa) == 1 + 4 * a.num_levels
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k
    V = body.num_vertices
    assert a.level_points == (1229, 1024, 512, 256, 128, 64)  # clamped on the 1,229-vertex body
    n_prev = V
    rest = body.rest_vertices.double()
    for lvl in range(1, a.num_levels + 1):
        n = a.level_points[lvl - 1]
        nbr, rel = a.sa(lvl)
        fidx, fw = a.fp(lvl)
        assert nbr.shape == (n, 32) and rel.shape == (n, 32, 3)
        assert int(nbr.min()) >= 0 and int(nbr.max()) < n_prev
        assert fidx.shape == (n_prev, 3) and int(fidx.min()) >= 0 and int(fidx.max()) < n
        assert torch.all(fw >= 0) and torch.allclose(fw.sum(1), torch.ones(n_prev), atol=1e-6)
        prev_xyz = rest[a.level_vertex_ids(lvl - 1)]
        xyz = rest[a.level_vertex_ids(lvl)]
        # rel is the constant neighbour-minus-centre offset, neighbours lie inside the ball,
        # and the first neighbour is the centre itself ("nearest" order; level l is a prefix of l-1)
        torch.testing.assert_close(rel.double(), prev_xyz[nbr] - xyz[:, None], atol=1e-6, rtol=0)
        assert float(rel.norm(dim=-1).max()) <= a.radii[lvl - 1] + 1e-6
        centres = a.level_vertex_ids(1) if lvl == 1 else torch.arange(n)
        assert torch.equal(nbr[:, 0], centres)
        n_prev = n


def test_fps_spread_and_prefix(full_body):
    v = full_body.rest_vertices.double().numpy()
    idx = farthest_point_sampling(v, 2048)
    assert len(np.unique(idx)) == 2048
    rng = np.random.default_rng(0)
    rand = rng.choice(len(v), 2048, replace=False)
    assert _min_pairwise(v[idx]) > 3 * _min_pairwise(v[rand])
    # FPS on the first level reproduces its own prefix (so prefixes are the PointNet++ hierarchy)
    sub = farthest_point_sampling(v[idx], 256, start=0)
    np.testing.assert_array_equal(sub, np.arange(256))
    # and the full index on the 13,718-vertex body has the paper's level sizes
    ti = TemplateIndex(full_body.rest_vertices)
    assert ti.level_points == (2048, 1024, 512, 256, 128, 64)


def test_level_policies_and_index_order(body):
    assert resolve_level_points(13718) == (2048, 1024, 512, 256, 128, 64)
    assert resolve_level_points(1229, policy="clamp") == (1229, 1024, 512, 256, 128, 64)
    scaled = resolve_level_points(1229, policy="scale")
    assert scaled[0] == round(2048 * 1229 / 10475) and all(a >= b for a, b in zip(scaled, scaled[1:]))
    assert resolve_level_points(40, (64, 32, 16)) == (40, 32, 16)
    ti = TemplateIndex(body.rest_vertices, ball_order="index", level_policy="scale")
    nbr, rel = ti.sa(2)
    # reference ball-query order: the first K in-ball candidates by index, padded with the first hit
    rest = body.rest_vertices.double().numpy()
    cand = rest[ti.level_vertex_ids(1).numpy()]
    cent = rest[ti.level_vertex_ids(2).numpy()]
    K, r = ti.nsample[1], ti.radii[1]
    for i in range(0, len(cent), 7):
        inside = np.flatnonzero(((cand - cent[i]) ** 2).sum(1) <= r * r)[:K]
        expect = np.concatenate([inside, np.full(K - len(inside), inside[0])])
        np.testing.assert_array_equal(nbr[i].numpy(), expect)
    assert float(rel.norm(dim=-1).max()) <= r + 1e-6


def test_pointnet2_shapes_and_constant_gathers(body):
    ti = TemplateIndex(body.rest_vertices, level_points=(256, 128, 64, 32, 16, 8), nsample=8)
    enc = PointNet2(3, 64, ((16,), (16, 32), (32,), (32,), (32,), (32,)), ((32,), (32,), (32,), (32,), (32,), (32, 32)), ti)
    x = torch.randn(2, body.num_vertices, 3)
    y = enc(x)
    assert y.shape == (2, body.num_vertices, 64)
    # per-sample independence in eval mode (no data-dependent mixing across the batch)
    enc.eval()
    with torch.no_grad():
        y2 = enc(x)
        y1 = enc(x[1:])
    torch.testing.assert_close(y2[1:], y1, atol=1e-5, rtol=1e-5)
    # traceable with the indices as constants
    traced = torch.jit.trace(enc, (x,))
    torch.testing.assert_close(traced(x), y2, atol=1e-5, rtol=1e-5)


# ---- model ------------------------------------------------------------------------------------------
def test_barycentric_feature_interpolation(body):
    m = _small_model(body).eval()
    V = body.num_vertices
    F = body.faces
    g = torch.Generator().manual_seed(1)
    phi_g_v = torch.randn(1, V, m.config.garment_dim, generator=g)
    A = torch.randn(3, m.config.pose_dim, generator=g, dtype=torch.float64)
    c = torch.randn(m.config.pose_dim, generator=g, dtype=torch.float64)
    phi_p_v = (body.rest_vertices.double() @ A + c)[None].float()  # a linear field of the rest position
    # at a corner, bary (1,0,0) reproduces that vertex's feature
    fidx = torch.arange(0, F.shape[0], 7)
    for corner in range(3):
        bary = torch.zeros(len(fidx), 3)
        bary[:, corner] = 1.0
        torch.testing.assert_close(interpolate(phi_g_v, m.faces, fidx, bary)[0], phi_g_v[0, F[fidx, corner]], atol=0, rtol=0)
    # inside faces, the linear field is reproduced exactly: phi_p(p) = A^T p^t + c
    fidx, bary = sample_random(body.rest_vertices, F, 500, seed=3)
    p_t = m.rest_points(fidx, bary).double()
    phi_p = interpolate(phi_p_v, m.faces, fidx, bary)
    torch.testing.assert_close(phi_p[0].double(), p_t @ A + c, atol=1e-4, rtol=1e-5)
    # and phi_g is the explicit 3-corner blend (Eq. 2)
    direct = sum(bary[:, j : j + 1] * phi_g_v[0, F[fidx, j]] for j in range(3))
    torch.testing.assert_close(interpolate(phi_g_v, m.faces, fidx, bary)[0], direct, atol=1e-6, rtol=1e-6)


def test_forward_shapes_b2(body):
    verts, vt = _posed(body, B=2)
    m = _small_model(body, num_outfits=3)
    fidx, bary = sample_random(body.rest_vertices, body.faces, 1000, seed=0)
    out = m(verts, vt, torch.tensor([0, 2]), fidx, bary)
    for k in ("points", "normals", "r_g", "r_p", "r", "n_local", "offset", "offset_p", "template_points", "body_points"):
        assert out[k].shape == (2, 1000, 3), k
        assert torch.isfinite(out[k]).all(), k
    torch.testing.assert_close(out["normals"].norm(dim=-1), torch.ones(2, 1000), atol=1e-5, rtol=0)
    # garment template is pose independent: same outfit in two poses -> the same template points
    out2 = m.eval()(verts, vt, torch.tensor([1, 1]), fidx, bary)
    torch.testing.assert_close(out2["template_points"][0], out2["template_points"][1])
    torch.testing.assert_close(out2["r_g"][0], out2["r_g"][1])


def test_paper_config_sizes(body, full_body):
    m = ClosetModel(ClosetConfig(), body.rest_vertices, body.faces)
    s = m.parameter_summary()
    assert 11.0e6 < s["network"] < 12.5e6  # paper: 11.76M
    assert s["garment_codes"] == body.num_vertices * 64
    # POP's decoder counted from its published layout (Linear + BatchNorm per hidden layer): trunk C->256->256
    # ->256->256, skip 256+C->256, two branches 256->256->256->3
    def pop(c: int, h: int = 256) -> int:
        lin = lambda i, o: i * o + o  # noqa: E731
        hidden = [(c, h), (h, h), (h, h), (h, h), (h + c, h)] + [(h, h)] * 4
        return sum(lin(i, o) + 2 * o for i, o in hidden) + 2 * lin(h, 3)

    assert s["pose_decoder"] == pop(64 + 64 + 3) and s["garment_decoder"] == pop(64 + 3)
    assert 0.55e6 < s["pose_decoder"] < 0.62e6  # POP: about 0.6M
    verts, vt = _posed(body, B=2)
    fidx, bary = sample_fixed(body.rest_vertices, body.faces, 512)
    out = m(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)
    assert out["points"].shape == (2, 512, 3)
    mf = ClosetModel(ClosetConfig(), full_body.rest_vertices, full_body.faces)
    assert mf.index.level_points == (2048, 1024, 512, 256, 128, 64)
    assert mf.parameter_summary()["network"] == s["network"]


@pytest.mark.parametrize(
    "overrides",
    [
        dict(etd=False),
        dict(encoder="pointnet"),
        dict(encoder="pointnet", etd=False),
        dict(pose_decoder_garment=False),
        dict(pose_input_rest=True, norm="gn"),
    ],
)
def test_ablations_run(body, overrides):
    verts, vt = _posed(body, B=2)
    m = _small_model(body, **overrides)
    fidx, bary = sample_random(body.rest_vertices, body.faces, 600, seed=1)
    out = m(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)
    assert out["points"].shape == (2, 600, 3) and torch.isfinite(out["points"]).all()
    if not m.config.etd:
        assert m.garment_decoder is None and m.parameter_summary()["garment_decoder"] == 0
        assert torch.count_nonzero(out["r_g"]) == 0
        torch.testing.assert_close(out["r"], out["r_p"])
    out["points"].sum().backward()
    assert m.pose_encoder.parameters().__next__().grad is not None


def test_gradients_reach_codes_encoders_decoders(body):
    verts, vt = _posed(body, B=2)
    m = _small_model(body, num_outfits=3)
    fidx, bary = sample_random(body.rest_vertices, body.faces, 800, seed=2)
    out = m(verts, vt, torch.tensor([0, 2]), fidx, bary)
    gt = out["points"].detach() + 0.01 * torch.randn_like(out["points"])
    gtn = torch.nn.functional.normalize(torch.randn_like(gt), dim=-1)
    loss, _ = closet_loss(out, gt, gtn, m.garment_code(torch.tensor([0, 2])), use_normal=True)
    loss.backward()
    g = m.garment_codes.grad
    assert g is not None and torch.isfinite(g).all()
    assert g[0].abs().sum() > 0 and g[2].abs().sum() > 0 and g[1].abs().sum() == 0  # only the batch's outfits
    for name in ("pose_encoder", "garment_encoder", "garment_decoder", "pose_decoder"):
        grads = [p.grad for p in getattr(m, name).parameters()]
        assert all(x is not None and torch.isfinite(x).all() for x in grads), name
        assert sum(float(x.abs().sum()) for x in grads) > 0, name


def test_zero_decoder_gives_body_surface(body):
    verts, vt = _posed(body, B=2, seed=4)
    m = _small_model(body).zero_decoders_()
    fidx, bary = sample_random(body.rest_vertices, body.faces, 700, seed=4)
    out = m(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)
    torch.testing.assert_close(out["points"], interpolate(verts, body.faces, fidx, bary), atol=1e-6, rtol=0)
    torch.testing.assert_close(out["template_points"][0], m.rest_points(fidx, bary), atol=1e-7, rtol=0)
    assert torch.count_nonzero(out["offset"]) == 0


def _constant_decoders(m, r_g, r_p, n_g, n_p):
    """Make both decoders output constants (zero output weights, chosen biases)."""
    with torch.no_grad():
        for dec, r, n in ((m.garment_decoder, r_g, n_g), (m.pose_decoder, r_p, n_p)):
            dec.out_r.weight.zero_()
            dec.out_n.weight.zero_()
            dec.out_r.bias.copy_(torch.tensor(r))
            dec.out_n.bias.copy_(torch.tensor(n))


def test_local_frame_composition(body):
    verts, vt = _posed(body, B=2, seed=5)
    m = _small_model(body).eval()
    _constant_decoders(m, [0.3, -0.2, 0.5], [0.4, 0.1, -0.6], [0.0, 0.2, 1.0], [0.5, 0.0, 0.1])
    fidx, bary = sample_random(body.rest_vertices, body.faces, 500, seed=5)
    o = torch.zeros(2, dtype=torch.long)
    with torch.no_grad():
        out = m(verts, vt, o, fidx, bary)
    # direct evaluation: x = p_u + 0.02 * (sum_j b_j vtransf[f_j]) (r_g + r_p)
    F = body.faces[fidx]
    T = sum(bary[None, :, j, None, None] * vt[:, F[:, j]] for j in range(3))
    p_u = sum(bary[None, :, j, None] * verts[:, F[:, j]] for j in range(3))
    r = torch.tensor([0.7, -0.1, -0.1])
    x = p_u + 0.02 * (T @ r)
    n = torch.nn.functional.normalize(T @ torch.tensor([0.5, 0.2, 1.1]), dim=-1)
    torch.testing.assert_close(out["points"], x, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out["normals"], n, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out["offset_p"], 0.02 * (T @ torch.tensor([0.4, 0.1, -0.6])), atol=1e-7, rtol=1e-6)
    # (rigid motions of the whole body are removed before the network: tests/test_canonical_frame.py)


def test_branches_compose_and_fuse(body):
    verts, vt = _posed(body, B=2, seed=6)
    m = _small_model(body, num_outfits=2)
    fidx, bary = sample_random(body.rest_vertices, body.faces, 400, seed=6)
    o = torch.tensor([1, 1])
    # a few training-mode steps to give BatchNorm non-trivial running statistics
    with torch.no_grad():
        for _ in range(3):
            m(verts, vt, o, fidx, bary)
    m.eval()
    with torch.no_grad():
        full = m(verts, vt, o, fidx, bary)
        g = m.garment_branch(torch.tensor([1]), fidx, bary)  # batch 1, broadcast over poses
        part = m.pose_branch(verts, vt, g["phi_g"], g["r_g"], g["n_g"], fidx, bary)
        for k in full:
            torch.testing.assert_close(part[k], full[k], atol=1e-6, rtol=1e-5)
        fused = copy.deepcopy(m).fuse_batchnorm_()
        assert not any(isinstance(x, torch.nn.BatchNorm1d) for x in fused.modules())
        out_f = fused(verts, vt, o, fidx, bary)
    torch.testing.assert_close(out_f["points"], full["points"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_f["normals"], full["normals"], atol=1e-4, rtol=1e-4)
    with pytest.raises(RuntimeError):
        fuse_batchnorm_(PopDecoder(10).train())
    # eval-mode decoder chunking changes nothing, and is bypassed while tracing (no baked point count)
    m.decode_chunk = 96
    with torch.no_grad():
        chunked = m(verts, vt, o, fidx, bary)
    for k in full:
        torch.testing.assert_close(chunked[k], full[k], atol=1e-6, rtol=1e-5)

    class Points(torch.nn.Module):
        def __init__(self, model):
            super().__init__()
            self.model = model

        def forward(self, v, t, i, f, b):
            return self.model(v, t, i, f, b)["points"]

    traced = torch.jit.trace(Points(m), (verts, vt, o, fidx, bary), check_trace=False)
    f2, b2 = sample_random(body.rest_vertices, body.faces, 250, seed=7)
    with torch.no_grad():
        torch.testing.assert_close(traced(verts, vt, o, f2, b2), m(verts, vt, o, f2, b2)["points"], atol=1e-6, rtol=1e-5)


def test_config_roundtrip():
    c = ClosetConfig.small(num_outfits=4, etd=False)
    d = c.to_dict()
    c2 = ClosetConfig.from_dict(d)
    assert c2 == c
    with pytest.raises(ValueError):
        ClosetConfig.from_dict({"nope": 1})


def test_tiny_overfit(body):
    """One synthetic target: the body surface pushed out 2 cm along its normals, plus a 4 cm bump."""
    m = _small_model(body, level_points=(256, 128, 64, 32, 16, 8), nsample=8, decoder_hidden=64)
    rest = body.rest_vertices
    fidx, bary = sample_fixed(rest, body.faces, 2000)
    p = interpolate(rest, body.faces, fidx, bary)
    n = torch.nn.functional.normalize(interpolate(vertex_normals(rest, body.faces), body.faces, fidx, bary), dim=-1)
    centre = p[int(torch.argmax(p[:, 1]))]  # top of the head
    bump = 0.04 * torch.exp(-((p - centre) ** 2).sum(-1) / (2 * 0.05**2))
    gt = (p + (0.02 + bump)[:, None] * n)[None]
    verts = rest[None]
    vt = torch.eye(3).expand(1, body.num_vertices, 3, 3)  # rest pose: identity frames
    o = torch.zeros(1, dtype=torch.long)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)  # the paper's 3e-4 is for 400 epochs, not 60 steps
    w = LossWeights()
    first = None
    for _step in range(60):
        out = m(verts, vt, o, fidx, bary)
        loss, terms = closet_loss(out, gt, None, m.garment_code(o), w)
        if first is None:
            first = terms
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():  # training mode: BatchNorm's running averages lag this fast a fit
        out = m(verts, vt, o, fidx, bary)
        _, last = closet_loss(out, gt, None, m.garment_code(o), w)
    assert float(first["chamfer"]) / float(last["chamfer"]) > 10, (first, last)
    assert float(first["total"]) / float(last["total"]) > 3, (first, last)


def test_normal_prior_starts_at_posed_body_normal(body):
    """``normal_prior``: at initialisation the predicted normals are the skinned rest normals, which for a
    posed body agree with the posed body's own normals (independent computation on the posed mesh)."""
    verts, vt = _posed(body, B=2, seed=6, scale=0.25)
    m = _small_model(body, normal_prior=True)
    fidx, bary = sample_random(body.rest_vertices, body.faces, 600, seed=6)
    out = m(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)
    rest_n = interpolate(vertex_normals(body.rest_vertices, body.faces), body.faces, fidx, bary)
    torch.testing.assert_close(out["n_local"][0], rest_n, atol=1e-6, rtol=0)  # heads start at zero
    posed_n = torch.nn.functional.normalize(interpolate(vertex_normals(verts, body.faces), body.faces, fidx, bary), dim=-1)
    cos = (out["normals"] * posed_n).sum(-1)
    cos = cos.detach()
    assert float(cos.median()) > 0.995 and float((cos > 0.9).float().mean()) > 0.97, cos.quantile(torch.tensor([0.01, 0.5]))
    # without the prior a random start is nowhere near the body normal
    m0 = _small_model(body)
    cos0 = (m0(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)["normals"] * posed_n).sum(-1)
    assert float(cos0.detach().median()) < 0.9
    # the prior is a buffer derived from the template, not state: old checkpoints load into either config
    assert "template_normals" not in m.state_dict()
    m.load_state_dict(m0.state_dict())
    # and the normal heads still learn (zero-initialised output layers receive gradient)
    gt = out["points"].detach()
    gtn = torch.nn.functional.normalize(torch.randn_like(gt), dim=-1)
    out = m(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)
    loss, _ = closet_loss(out, gt, gtn, m.garment_code(torch.zeros(2, dtype=torch.long)), use_normal=True)
    loss.backward()
    assert m.pose_decoder.out_n.weight.grad.abs().sum() > 0
    assert m.garment_decoder.out_n.weight.grad.abs().sum() > 0


def test_garment_branch_repeated_outfits_computed_once_exactly(body):
    """A batch repeating outfits runs the garment branch once per distinct outfit; outputs, BatchNorm
    running statistics and gradients equal the plain per-item computation."""
    for oid, expect in (([1, 0, 0, 1], 2), ([1, 1, 1], 1), ([1, 0, 1, 1], 4)):  # uneven repeats: per item
        _check_garment_dedup(body, torch.tensor(oid), expect)


def _check_garment_dedup(body, oid, expect_rows):
    fidx, bary = sample_random(body.rest_vertices, body.faces, 500, seed=8)
    # float64: BatchNorm divides by the std of tiny code features, which magnifies float32 summation-order
    # differences; the identity itself is exact
    ref = _small_model(body, num_outfits=2, seed=3).double().train()
    dedup = copy.deepcopy(ref)
    fidx, bary = fidx, bary.double()

    def plain(m):  # the same computation without de-duplication: the code tensor passed per item
        phi = interpolate(m.encode_garment(code=m.garment_code(oid)), m.faces, fidx, bary)
        r, n = m.decode_garment(phi, m.rest_points(fidx, bary))
        return {"phi_g": phi, "r_g": r, "n_g": n}

    calls = []
    hook = dedup.garment_encoder.register_forward_hook(lambda mod, inp, out: calls.append(inp[0].shape[0]))
    a, b = plain(ref), dedup.garment_branch(oid, fidx, bary)
    hook.remove()
    assert calls == [expect_rows]
    for k in a:
        torch.testing.assert_close(b[k], a[k], atol=1e-9, rtol=1e-9)
    for (na, ba), (_, bb) in zip(ref.named_buffers(), dedup.named_buffers()):
        if "running_mean" in na:  # (running_var has the unbiased n/(n-1), which sees the row count)
            torch.testing.assert_close(bb, ba, atol=1e-9, rtol=1e-9)
    w = torch.randn_like(a["r_g"])
    (a["r_g"] * w).sum().backward()
    (b["r_g"] * w).sum().backward()
    torch.testing.assert_close(dedup.garment_codes.grad, ref.garment_codes.grad, atol=1e-7, rtol=1e-5)


def test_normal_prior_posed_space_starts_at_the_posed_mesh_normal(body):
    """``normal_prior_space="posed"``: at initialisation the normals are exactly the posed mesh's own smooth
    normals at the query points (independent: scatter-based vertex normals of the posed vertices)."""
    verts, vt = _posed(body, B=2, seed=7, scale=0.4)
    m = _small_model(body, normal_prior=True, normal_prior_space="posed")
    fidx, bary = sample_random(body.rest_vertices, body.faces, 500, seed=7)
    out = m(verts, vt, torch.zeros(2, dtype=torch.long), fidx, bary)
    expect = torch.nn.functional.normalize(interpolate(vertex_normals(verts, body.faces), body.faces, fidx, bary), dim=-1)
    torch.testing.assert_close(out["normals"].detach(), expect, atol=2e-5, rtol=0)
    assert torch.count_nonzero(out["n_local"]) == 0  # nothing in the local frame: the prior is added in world axes
    g = m.garment_branch(torch.zeros(1, dtype=torch.long), fidx, bary)  # the template's normals: the rest normal
    rest_n = torch.nn.functional.normalize(interpolate(vertex_normals(body.rest_vertices, body.faces), body.faces, fidx, bary), dim=-1)
    torch.testing.assert_close(m.garment_template_normals(g["n_g"], fidx, bary)[0].detach(), rest_n, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="normal_prior_space"):
        _small_model(body, normal_prior=True, normal_prior_space="world")


@pytest.mark.parametrize("training", [True, False])
def test_decoder_input_terms_equal_the_concatenated_skip(training):
    """POP's decoder written as the sum of input terms equals it written with the concatenation ``[h, x]``
    through the modules' own layers (BatchNorm in batch and in running-statistics mode), and the input
    terms of any column partition sum to the full ones."""
    torch.manual_seed(5)
    dec = PopDecoder(19, hidden=32, act="silu")
    for m in dec.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.normal_(0, 0.3)
            m.running_var.uniform_(0.5, 2.0)
    dec.train(training)
    x = torch.randn(2, 50, 19)

    def reference(x):
        x = x.reshape(-1, 19)
        h = x
        for block in dec.trunk:
            h = block.act(block.norm(block.linear(h)))
        s = dec.skip
        h = s.act(s.norm(s.linear(torch.cat([h, x], -1))))
        return dec.out_r(dec.branch_r(h)), dec.out_n(dec.branch_n(h))

    with torch.no_grad():
        r, n = dec(x)
        rr, nr = reference(x)
    assert torch.allclose(r.reshape(-1, 3), rr, atol=1e-5) and torch.allclose(n.reshape(-1, 3), nr, atol=1e-5)
    flat = x.reshape(-1, 19)
    with torch.no_grad():
        full = dec.input_terms(flat, slice(0, 19), bias=True)
        parts = [dec.input_terms(flat[:, c], c, bias=(c.start == 0)) for c in (slice(0, 4), slice(4, 16), slice(16, 19))]
    for k in range(2):
        assert torch.allclose(sum(p[k] for p in parts), full[k], atol=1e-5)


def test_pose_input_columns_follow_the_configuration(body):
    for kw, expect in [({}, {"phi_g": (0, 64), "phi_p": (64, 128), "p_t": (128, 131)}),
                       ({"pose_decoder_garment": False}, {"phi_p": (0, 64), "p_t": (64, 67)}),
                       ({"etd": False, "pose_decoder_garment": False}, {"phi_g": (0, 64), "phi_p": (64, 128), "p_t": (128, 131)})]:
        m = ClosetModel(ClosetConfig.small(**kw), body.rest_vertices, body.faces)
        cols = m.pose_input_columns()
        assert {k: (v.start, v.stop) for k, v in cols.items()} == expect
        assert max(v.stop for v in cols.values()) == m.pose_decoder.in_channels
