"""POP-style metrics and the CloSET loss against brute-force references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from closet.model.train.losses import (
    LossWeights,
    chamfer_loss,
    closet_loss,
    nn_indices,
    normal_loss,
    regularization,
    smoothness_loss,
    subsample_scan,
    template_loss,
)
from closet.model.train.metrics import (
    CHAMFER_SCALE,
    NORMAL_SCALE,
    chamfer_pop,
    evaluate_frames,
    garment_thickness,
    mesh_distance,
    nearest,
    summarize,
    template_coverage,
)


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _clouds(seed, m=300, k=250):
    rng = np.random.default_rng(seed)
    pred = rng.normal(size=(m, 3)) * 0.3
    gt = rng.normal(size=(k, 3)) * 0.3
    return pred, _unit(rng.normal(size=(m, 3))), gt, _unit(rng.normal(size=(k, 3)))


def _brute(pred, pred_n, gt, gt_n):
    D = ((gt[:, None, :] - pred[None, :, :]) ** 2).sum(-1)  # (K, M)
    s2m = D.min(1).mean()
    j = D.argmin(0)  # nearest scan point of each prediction
    e = gt[j] - pred
    m2s = (((e * gt_n[j]).sum(1)) ** 2).mean()
    nl1 = np.mean([np.abs(pred_n[i] - gt_n[j[i]]).sum() / 3 for i in range(len(pred))])
    return {"s2m": s2m, "m2s": m2s, "chamfer": s2m + m2s, "normal_l1": nl1, "m2s_p2p": (e**2).sum(1).mean()}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chamfer_pop_matches_brute_force(seed):
    pred, pn, gt, gn = _clouds(seed)
    got = chamfer_pop(pred, pn, gt, gn)
    ref = _brute(pred, pn, gt, gn)
    for k, v in ref.items():
        assert abs(got[k] - v) <= 1e-12 * max(1.0, abs(v)), (k, got[k], v)
    # float32 inputs are promoted; results stay close to the float64 ones
    got32 = chamfer_pop(pred.astype(np.float32), pn.astype(np.float32), gt.astype(np.float32), gn.astype(np.float32))
    assert abs(got32["chamfer"] - ref["chamfer"]) < 1e-6 * ref["chamfer"]


def test_chamfer_pop_definitions():
    # identical clouds -> zero everything
    pred, pn, _, _ = _clouds(3)
    z = chamfer_pop(pred, pn, pred, pn)
    assert z["chamfer"] == 0.0 and z["normal_l1"] == 0.0
    # one scan point on a plane z=0 with normal +z, predictions offset in-plane and off-plane
    gt = np.array([[0.0, 0.0, 0.0]])
    gn = np.array([[0.0, 0.0, 1.0]])
    pred = np.array([[0.3, 0.0, 0.0], [0.0, 0.0, 0.2]])
    pn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    r = chamfer_pop(pred, pn, gt, gn)
    assert math.isclose(r["s2m"], 0.04)  # nearest prediction is the 0.2 one
    assert math.isclose(r["m2s"], (0.0 + 0.04) / 2)  # point-to-plane: in-plane offset costs nothing
    assert math.isclose(r["m2s_p2p"], (0.09 + 0.04) / 2)
    assert math.isclose(r["chamfer"], 0.04 + 0.02)
    # normal L1 is averaged over the 3 components: |(1,0,-1)| / 3 for the first, 0 for the second
    assert math.isclose(r["normal_l1"], (2 / 3) / 2)
    assert math.isnan(chamfer_pop(pred, None, gt, gn)["normal_l1"])
    with pytest.raises(ValueError):
        chamfer_pop(pred, pn, gt, gn[:, :2])
    with pytest.raises(ValueError):
        chamfer_pop(np.full((2, 3), np.nan), None, gt, gn)


def test_summarize_units_and_max():
    frames = [
        {"s2m": 1e-4, "m2s": 2e-4, "chamfer": 3e-4, "normal_l1": 0.1, "m2s_p2p": 2e-4},
        {"s2m": 3e-4, "m2s": 4e-4, "chamfer": 7e-4, "normal_l1": 0.3, "m2s_p2p": 5e-4},
    ]
    s = summarize(frames)
    assert s["n_frames"] == 2
    assert math.isclose(s["mean"]["chamfer"], 5e-4 * CHAMFER_SCALE) and math.isclose(s["mean"]["chamfer"], 5.0)
    assert math.isclose(s["max"]["chamfer"], 7.0) and math.isclose(s["max"]["s2m"], 3.0)
    assert math.isclose(s["mean"]["normal_l1"], 0.2 * NORMAL_SCALE) and math.isclose(s["max"]["normal_l1"], 3.0)
    assert s["units"]["chamfer"] == "1e-4 m^2" and s["units"]["normal_l1"] == "1e-1"
    raw = summarize(frames, scaled=False)
    assert math.isclose(raw["mean"]["chamfer"], 5e-4) and raw["units"]["chamfer"] == "m^2"
    with pytest.raises(ValueError):
        summarize([])


def test_evaluate_frames_and_nearest():
    a = [_clouds(s) for s in range(3)]
    res = evaluate_frames([x[0] for x in a], [x[1] for x in a], [x[2] for x in a], [x[3] for x in a])
    assert len(res) == 3 and all(math.isclose(r["chamfer"], _brute(*x)["chamfer"], rel_tol=1e-12) for r, x in zip(res, a))
    pred, _, gt, _ = a[0]
    d, i = nearest(pred, gt)
    D = ((pred[:, None] - gt[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(i, D.argmin(1))
    np.testing.assert_allclose(d**2, D.min(1), rtol=1e-12, atol=0)


def test_chamfer_pop_at_evaluation_size():
    """50K predicted against 40K scan points (the evaluation's sizes) runs and is finite; the time is measured
    in bench/, not asserted here."""
    rng = np.random.default_rng(0)
    p = rng.random((50000, 3)).astype(np.float32)
    g = rng.random((40000, 3)).astype(np.float32)
    n = _unit(rng.normal(size=(40000, 3))).astype(np.float32)
    r = chamfer_pop(p, _unit(rng.normal(size=(50000, 3))), g, n)
    assert all(np.isfinite(v) and v > 0 for v in (r["chamfer"], r["s2m"], r["m2s"]))


# ---- losses -------------------------------------------------------------------------------------------
def _brute_chamfer_torch(pred, gt):
    D = ((pred[:, :, None, :] - gt[:, None, :, :]) ** 2).sum(-1)  # (B, M, K)
    return (D.min(2).values.mean(1) + D.min(1).values.mean(1)).mean()


def test_chamfer_loss_value_and_gradient_match_brute_force():
    g = torch.Generator().manual_seed(0)
    pred = (torch.randn(2, 200, 3, generator=g, dtype=torch.float64) * 0.3).requires_grad_(True)
    gt = (torch.randn(2, 150, 3, generator=g, dtype=torch.float64) * 0.3).requires_grad_(True)
    loss, i_p2g, i_g2p = chamfer_loss(pred, gt)
    ref = _brute_chamfer_torch(pred, gt)
    assert abs(float(loss) - float(ref)) < 1e-12
    D = ((pred[:, :, None] - gt[:, None]) ** 2).sum(-1)
    assert torch.equal(i_p2g, D.argmin(2)) and torch.equal(i_g2p, D.argmin(1))
    ga, gb = torch.autograd.grad(loss, (pred, gt))
    ra, rb = torch.autograd.grad(ref, (pred, gt))
    torch.testing.assert_close(ga, ra, atol=1e-12, rtol=0)
    torch.testing.assert_close(gb, rb, atol=1e-12, rtol=0)
    assert torch.equal(nn_indices(pred, gt), i_p2g)


def test_normal_and_regularization_terms():
    g = torch.Generator().manual_seed(1)
    pn = torch.nn.functional.normalize(torch.randn(2, 50, 3, generator=g), dim=-1).requires_grad_(True)
    gn = torch.nn.functional.normalize(torch.randn(2, 40, 3, generator=g), dim=-1)
    idx = torch.randint(0, 40, (2, 50), generator=g)
    ln = normal_loss(pn, gn, idx)
    ref = torch.stack([(pn[b] - gn[b, idx[b]]).abs().mean() for b in range(2)]).mean()
    torch.testing.assert_close(ln, ref)
    (gp,) = torch.autograd.grad(ln, pn)
    assert torch.isfinite(gp).all() and gp.abs().sum() > 0
    r = torch.randn(2, 30, 3, generator=g)
    rp = torch.randn(2, 30, 3, generator=g)
    code = torch.randn(2, 100, 64, generator=g)
    val = regularization(r, rp, code, lambda_pd=1.0, lambda_gc=5e-4)
    expect = (r**2).mean() + (rp**2).mean() + 5e-4 * (code**2).mean()  # POP: means over every element
    torch.testing.assert_close(val, expect)
    torch.testing.assert_close(regularization(r, None, None), (r**2).mean())


def test_closet_loss_weights_schedule_and_finite_grads():
    w = LossWeights()
    assert (w.lambda_p, w.lambda_n, w.lambda_rgl, w.lambda_pd, w.lambda_gc) == (2e4, 0.1, 2e3, 1.0, 5e-4)
    g = torch.Generator().manual_seed(2)
    pts = (torch.randn(2, 300, 3, generator=g) * 0.3).requires_grad_(True)
    nrm = torch.nn.functional.normalize(torch.randn(2, 300, 3, generator=g), dim=-1).requires_grad_(True)
    off = (torch.randn(2, 300, 3, generator=g) * 0.02).requires_grad_(True)
    offp = (torch.randn(2, 300, 3, generator=g) * 0.01).requires_grad_(True)
    code = (torch.randn(2, 64, 64, generator=g) * 0.01).requires_grad_(True)
    gt = torch.randn(2, 250, 3, generator=g) * 0.3
    gtn = torch.nn.functional.normalize(torch.randn(2, 250, 3, generator=g), dim=-1)
    out = {"points": pts, "normals": nrm, "offset": off, "offset_p": offp}
    total, t = closet_loss(out, gt, gtn, code, w, use_normal=True)
    lp, idx, _ = chamfer_loss(pts, gt)
    expect = 2e4 * lp + 0.1 * normal_loss(nrm, gtn, idx) + 2e3 * regularization(off, offp, code, 1.0, 5e-4)
    torch.testing.assert_close(total, expect)
    total.backward()
    for x in (pts, nrm, off, offp, code):
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    # normal off -> no normal term; pose_reg off -> no r_p term
    t_off, terms = closet_loss(out, gt, None, code, w, use_normal=False, pose_reg=False)
    assert float(terms["normal"]) == 0.0
    torch.testing.assert_close(t_off.detach(), (2e4 * lp + 2e3 * regularization(off, None, code, 1.0, 5e-4)).detach())
    with pytest.raises(ValueError):
        closet_loss(out, gt, None, code, w, use_normal=True)


def _mean_sq_loops(x) -> float:
    """Mean of the squares of every element of ``x``, by explicit loops over the elements."""
    vals = np.asarray(x.detach(), np.float64).ravel().tolist()
    return math.fsum(v * v for v in vals) / len(vals)


def _brute_closet_terms(pts, nrm, off, offp, code, gt, gtn, w, use_normal, pose_reg):
    """The loss of the module docstring, written out with numpy brute-force nearest neighbours and loops."""
    P, N, G, GN = (np.asarray(t.detach(), np.float64) for t in (pts, nrm, gt, gtn))
    lp, ln = [], []
    for b in range(len(P)):
        D = ((P[b][:, None] - G[b][None]) ** 2).sum(-1)  # (M, K) squared distances
        lp.append(D.min(1).mean() + D.min(0).mean())
        ln.append(np.abs(N[b] - GN[b][D.argmin(1)]).mean())
    lp, ln = float(np.mean(lp)), (float(np.mean(ln)) if use_normal else 0.0)
    rgl = _mean_sq_loops(off)
    if pose_reg:
        rgl += w.lambda_pd * _mean_sq_loops(offp)
    if code is not None:
        rgl += w.lambda_gc * _mean_sq_loops(code)
    total = w.lambda_p * lp + w.lambda_n * ln + w.lambda_rgl * rgl
    return {"chamfer": lp, "normal": ln, "rgl": rgl, "total": total}


@pytest.mark.parametrize("seed", [0, 1])
def test_regularization_is_pops_mean_over_every_element(seed):
    """``L_rgl`` averages over every element, as POP's ``torch.mean(r**2)`` and ``torch.mean(code**2)`` do (not
    the per-point squared norm, which would be 3x stronger for the residuals and C x for the codes), so that
    ``lambda_rgl = 2e3`` and ``lambda_rgl lambda_gc = 1`` (POP's ``w_rgl`` and ``w_latent_rgl``) mean what they
    mean there. Checked against explicit loops, alone and inside :func:`closet_loss` (total and ``terms``)."""
    g = torch.Generator().manual_seed(10 + seed)
    B, M, K, V, C = 2, 40, 35, 20, 64
    r = torch.randn(B, M, 3, generator=g, dtype=torch.float64) * 0.02
    rp = torch.randn(B, M, 3, generator=g, dtype=torch.float64) * 0.01
    code = torch.randn(B, V, C, generator=g, dtype=torch.float64) * 0.1
    for lpd, lgc in ((1.0, 5e-4), (0.3, 2.0)):
        ref = _mean_sq_loops(r) + lpd * _mean_sq_loops(rp) + lgc * _mean_sq_loops(code)
        assert abs(float(regularization(r, rp, code, lpd, lgc)) - ref) <= 1e-12 * ref
    assert abs(float(regularization(r, None, None)) - _mean_sq_loops(r)) <= 1e-12 * _mean_sq_loops(r)

    pts = torch.randn(B, M, 3, generator=g, dtype=torch.float64) * 0.3
    nrm = torch.nn.functional.normalize(torch.randn(B, M, 3, generator=g, dtype=torch.float64), dim=-1)
    gt = torch.randn(B, K, 3, generator=g, dtype=torch.float64) * 0.3
    gtn = torch.nn.functional.normalize(torch.randn(B, K, 3, generator=g, dtype=torch.float64), dim=-1)
    out = {"points": pts, "normals": nrm, "offset": r, "offset_p": rp}
    w = LossWeights()
    assert w.lambda_rgl * w.lambda_gc == pytest.approx(1.0)  # POP's w_latent_rgl
    for use_normal, pose_reg, c in ((True, True, code), (False, False, code), (True, True, None)):
        total, terms = closet_loss(out, gt, gtn, c, w, use_normal=use_normal, pose_reg=pose_reg)
        ref = _brute_closet_terms(pts, nrm, r, rp, c, gt, gtn, w, use_normal, pose_reg)
        assert set(terms) == set(ref)
        for k, v in ref.items():
            assert abs(float(terms[k]) - v) <= 1e-10 * max(abs(v), 1e-12), (k, float(terms[k]), v)
        assert abs(float(total) - ref["total"]) <= 1e-10 * ref["total"]
    # the codes' gradient is POP's: d(lambda_rgl lambda_gc mean(code^2)) / d code = 2 code / code.numel()
    c = code.clone().requires_grad_(True)
    total, _ = closet_loss(out, gt, gtn, c, w)
    (gc,) = torch.autograd.grad(total, c)
    torch.testing.assert_close(gc, 2 * code / code.numel(), rtol=1e-10, atol=0)


def test_subsample_scan():
    pts = torch.arange(30.0).reshape(1, 10, 3)
    nrm = -pts
    p, n = subsample_scan(pts, nrm, 4, torch.Generator().manual_seed(0))
    assert p.shape == (1, 4, 3) and torch.equal(n, -p)
    assert len({tuple(x) for x in p[0].tolist()}) == 4
    p2, _ = subsample_scan(pts, nrm, 20)
    assert p2 is pts


def test_outlier_fractions_split_by_the_nearest_scan_points_label():
    """A grid scan in the z=0 plane, half skin (x < 0) and half garment; predictions on the grid except
    known points lifted 2.9 cm (inliers) or 3.1 cm (outliers): the fractions are counted exactly."""
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-1, 1, 41)), -1).reshape(-1, 2)
    gt = np.c_[g, np.zeros(len(g))]
    gtn = np.tile([0.0, 0.0, 1.0], (len(gt), 1))
    labels = (gt[:, 0] > 0).astype(np.int16) * 2  # garment label 2, skin 0 (x = 0 is skin)
    pred = gt.copy()
    rng = np.random.default_rng(0)
    skin, garment = np.flatnonzero(labels == 0), np.flatnonzero(labels > 0)
    far_skin, far_garment = rng.choice(skin, 7, replace=False), rng.choice(garment, 30, replace=False)
    near = rng.choice(np.setdiff1d(np.arange(len(gt)), np.r_[far_skin, far_garment]), 50, replace=False)
    pred[np.r_[far_skin, far_garment], 2] = 0.031
    pred[near, 2] = 0.029
    m = chamfer_pop(pred, gtn, gt, gtn, labels)
    assert m["outliers"] == pytest.approx(37 / len(gt))
    assert m["outliers_garment"] == pytest.approx(30 / len(garment))
    assert m["outliers_skin"] == pytest.approx(7 / len(skin))
    assert "outliers_garment" not in chamfer_pop(pred, gtn, gt, gtn)
    only_skin = chamfer_pop(pred, gtn, gt, gtn, np.zeros(len(gt)))
    assert math.isnan(only_skin["outliers_garment"]) and only_skin["outliers_skin"] == pytest.approx(37 / len(gt))
    s = summarize([only_skin, m])  # a frame without garment points does not count for the garment fraction
    assert s["mean"]["outliers_garment"] == pytest.approx(30 / len(garment))
    with pytest.raises(ValueError, match="one label per scan point"):
        chamfer_pop(pred, gtn, gt, gtn, labels[:-1])


def _grid(n: int = 41, z: float = 0.0) -> np.ndarray:
    g = np.stack(np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n)), -1).reshape(-1, 2)
    return np.c_[g, np.full(len(g), z)]


def test_template_coverage_counts_the_garment_the_template_misses():
    """A reference whose garment is the x > 0.5 half of a grid; a template that holds the garment only where
    y < 0.3 (and all the skin): the shares farther than 1 and 2 cm, and the Chamfer, from brute-force distances."""
    ref = _grid(51)
    labels = (ref[:, 0] > 0.5).astype(np.int16)
    held = (labels == 0) | (ref[:, 1] < 0.3)
    template = ref[held] + np.array([0.0, 0.0, 0.015])  # 1.5 cm above what it holds
    m = template_coverage(template, ref, labels)
    d_r2t = np.sqrt(((ref[:, None] - template[None]) ** 2).sum(-1)).min(1)
    d_t2r = np.sqrt(((template[:, None] - ref[None]) ** 2).sum(-1)).min(1)
    g = labels > 0
    assert m["far_1cm"] == pytest.approx((d_r2t[g] > 0.01).mean())
    assert m["far_2cm"] == pytest.approx((d_r2t[g] > 0.02).mean())
    assert m["chamfer"] == pytest.approx((d_r2t**2).mean() + (d_t2r**2).mean())
    assert m["far_1cm"] == pytest.approx(1.0)  # every garment point is at least 1.5 cm from the template
    assert 0.5 < m["far_2cm"] < 0.8  # the garment beyond y = 0.3, less the first row within 2 cm
    assert m["far_2cm_skin"] == 0.0
    with pytest.raises(ValueError, match="no garment points"):
        template_coverage(template, ref, np.zeros(len(ref)))


def test_garment_thickness_is_the_distance_to_the_true_surface_not_to_its_samples():
    """The true garment is the unit square (two triangles) sampled coarsely; predicted points at known heights
    above it (garment) and elsewhere (nearest to skin): p50/p90 of |z| over the garment ones, exactly, although
    the nearest samples are up to 5 cm away."""
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    gt = np.r_[_grid(11), _grid(11) + [2.0, 0, 0]]  # 10 cm spacing; the second grid is skin far away
    labels = np.r_[np.ones(121), np.zeros(121)].astype(np.int16)
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.05, 0.95, (400, 2))
    z = rng.uniform(-0.02, 0.02, 400)
    pred = np.r_[np.c_[xy, z], np.c_[xy + [2.0, 0], z]]
    m = garment_thickness(pred, gt, labels, verts, faces)
    assert m["thickness_p50"] == pytest.approx(np.percentile(np.abs(z), 50), abs=1e-9)
    assert m["thickness_p90"] == pytest.approx(np.percentile(np.abs(z), 90), abs=1e-9)
    skin_only = garment_thickness(pred[400:], gt, labels, verts, faces)
    assert math.isnan(skin_only["thickness_p90"])


def test_mesh_distance_of_a_square_to_points_above_it():
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    h, spacing = 0.004, 0.01
    ref = _grid(101, z=h)  # 1 cm grid, 4 mm above the square
    d = mesh_distance(verts, faces, ref, samples=20_000, seed=1)
    assert h <= d <= np.hypot(h, spacing / np.sqrt(2)) + 1e-9
    assert mesh_distance(verts, faces, ref, samples=20_000, seed=1) == d  # seeded
    assert math.isnan(mesh_distance(verts, np.zeros((0, 3), int), ref))


def test_smoothness_loss_against_brute_force_neighbours():
    """Zero for an offset every query shares; otherwise the mean squared difference to the nearest other query's
    offset on the rest body, found here by a full distance matrix."""
    g = torch.Generator().manual_seed(3)
    rest = torch.rand(300, 3, generator=g, dtype=torch.float64)
    const = torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64).expand(2, 300, 3)
    assert float(smoothness_loss(const, rest)) == 0.0
    off = torch.randn(2, 300, 3, generator=g, dtype=torch.float64) * 0.01
    d = torch.cdist(rest, rest)
    d.fill_diagonal_(float("inf"))
    nn = d.argmin(1)
    want = ((off - off[:, nn]) ** 2).sum(-1).mean()
    assert float(smoothness_loss(off, rest)) == pytest.approx(float(want), rel=1e-12)


def test_template_loss_is_the_frame_chamfer_in_rest_space():
    g = torch.Generator().manual_seed(4)
    tpl, ref = torch.rand(1, 200, 3, generator=g), torch.rand(1, 300, 3, generator=g)
    tn = torch.nn.functional.normalize(torch.randn(1, 200, 3, generator=g), dim=-1)
    rn = torch.nn.functional.normalize(torch.randn(1, 300, 3, generator=g), dim=-1)
    lp, ln = template_loss(tpl, tn, ref, rn)
    want_lp, idx, _ = chamfer_loss(tpl, ref)
    assert float(lp) == pytest.approx(float(want_lp)) and float(ln) == pytest.approx(float(normal_loss(tn, rn, idx)))
