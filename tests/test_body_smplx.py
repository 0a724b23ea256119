"""SMPL-family loader and forward against an independent slow reference (loops, numpy, float64)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_smplx_npz
from scipy.spatial.transform import Rotation

from closet.model.body import SMPLFamilyBody, load_body_model


def slow_smplx(path, full_pose, betas, expr, transl, num_betas, num_expr):
    """Per-joint and per-vertex loops, written from the published equations, no shared code."""
    d = dict(np.load(path))
    V = d["v_template"].shape[0]
    J = d["weights"].shape[1]
    sd = d["shapedirs"]
    v = d["v_template"].copy()
    for k in range(num_betas):
        v = v + sd[:, :, k] * betas[k]
    for k in range(num_expr):
        v = v + sd[:, :, 300 + k] * expr[k]
    joints = d["J_regressor"] @ v
    parents = d["kintree_table"][0].astype(np.int64)
    mats = [Rotation.from_rotvec(full_pose[j]).as_matrix() for j in range(J)]
    feat = np.concatenate([(mats[j] - np.eye(3)).reshape(-1) for j in range(1, J)])
    pd = d["posedirs"]
    v_posed = v + np.einsum("vcp,p->vc", pd, feat)
    G = [None] * J
    for j in range(J):
        local = np.eye(4)
        local[:3, :3] = mats[j]
        local[:3, 3] = joints[j] - (joints[parents[j]] if j > 0 else 0)
        G[j] = local if j == 0 else G[parents[j]] @ local
    A = []
    for j in range(J):
        rest = np.eye(4)
        rest[:3, 3] = -joints[j]
        A.append(G[j] @ rest)
    out = np.zeros((V, 3))
    for i in range(V):
        T = sum(d["weights"][i, j] * A[j] for j in range(J))
        out[i] = (T @ np.append(v_posed[i], 1.0))[:3] + transl
    return out


def test_smplx_forward_matches_slow_reference(smplx_file):
    body = SMPLFamilyBody(smplx_file, num_betas=10, num_expression=10, dtype=torch.float64)
    rng = np.random.default_rng(1)
    go, bp = rng.normal(size=3) * 0.5, rng.normal(size=(21, 3)) * 0.4
    lh, rh = rng.normal(size=(15, 3)) * 0.3, rng.normal(size=(15, 3)) * 0.3
    jaw, le, re_ = rng.normal(size=3) * 0.2, rng.normal(size=3) * 0.1, rng.normal(size=3) * 0.1
    betas, expr, transl = rng.normal(size=10), rng.normal(size=10), rng.normal(size=3)
    t = lambda x: torch.as_tensor(np.asarray(x)[None], dtype=torch.float64)  # noqa: E731
    out = body.forward_smplx(t(go), t(bp), t(lh), t(rh), t(transl), t(betas), t(expr), t(jaw), t(le), t(re_))
    hm = np.concatenate([np.load(smplx_file)["hands_meanl"], np.load(smplx_file)["hands_meanr"]]).reshape(30, 3)
    full = np.concatenate([go[None], bp, jaw[None], le[None], re_[None], np.concatenate([lh, rh]) + hm])
    ref = slow_smplx(smplx_file, full, betas, expr, transl, 10, 10)
    assert np.abs(out.vertices[0].numpy() - ref).max() < 1e-6


def test_smplx_joint_transforms_reproduce_vertices_without_correctives(smplx_file):
    body = SMPLFamilyBody(smplx_file, dtype=torch.float64)
    pose = torch.randn(2, 55, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.3
    out = body(pose)
    # independent: the correctives from the file's posedirs (SMPL-X: sum over joints 1.. of (R_j - I)), then
    # per-vertex blend skinning with the returned transforms, all in numpy
    from scipy.spatial.transform import Rotation

    with np.load(smplx_file) as z:
        v_template, posedirs, W = z["v_template"], z["posedirs"], z["weights"]
    A = out.joint_transforms.numpy()
    for b in range(2):
        R = Rotation.from_rotvec(pose[b].numpy()).as_matrix()  # (55,3,3)
        feat = (R[1:] - np.eye(3)).reshape(-1)  # (9*54,)
        v_rest = v_template + np.einsum("vck,k->vc", posedirs, feat)
        T = np.einsum("vj,jab->vab", W, A[b])  # (V,4,4) blended transforms
        ref = np.einsum("vab,vb->va", T[:, :3, :3], v_rest) + T[:, :3, 3]
        np.testing.assert_allclose(out.vertices[b].numpy(), ref, atol=1e-10)


def test_smplx_loader_paths_and_errors(tmp_path, smplx_file, monkeypatch):
    monkeypatch.setenv("CLOSET_SMPLX_MODEL", smplx_file)
    assert load_body_model("smplx").num_vertices == 200
    assert load_body_model(f"smplx:{smplx_file}").kind == "smplx"
    d = tmp_path / "models" / "smplx"
    d.mkdir(parents=True)
    make_smplx_npz(d / "SMPLX_NEUTRAL.npz", V=50)
    assert load_body_model(str(tmp_path / "models")).num_vertices == 50
    monkeypatch.delenv("CLOSET_SMPLX_MODEL")
    with pytest.raises(FileNotFoundError, match="CLOSET_SMPLX_MODEL"):
        load_body_model("smplx")
    bad = tmp_path / "bad.npz"
    np.savez(bad, v_template=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="missing keys"):
        load_body_model(str(bad))
    with pytest.raises(FileNotFoundError, match="unknown body model"):
        load_body_model("nonexistent-model")


def test_smpl_24_joints(tmp_path):
    path = make_smplx_npz(tmp_path / "SMPL.npz", V=80, n_shape=10, joints=24)
    body = load_body_model(str(path))
    assert body.kind == "smpl" and body.num_joints == 24
    from closet.model.body.pose import parse_pose

    p = parse_pose({"body_pose": np.zeros(69)}, body_joints=23)
    assert body.forward_pose(p).vertices.shape == (1, 80, 3)


def test_betas_rejected_by_default_body(small_body):
    from closet.model.body.pose import parse_pose

    with pytest.raises(ValueError, match="no shape parameters"):
        small_body.forward_pose(parse_pose({"betas": [0.1, 0.2]}))
