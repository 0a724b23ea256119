"""Rotations, surface sampling and interpolation, joint-transform recovery."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from closet.model.ops import rotation as rot
from closet.model.ops.frames import FitResidual, lbs_residual, recover_joint_transforms
from closet.model.ops.lbs import skin
from closet.model.ops.mesh import face_areas, vertex_face_incidence, vertex_normals
from closet.model.ops.sampling import interpolate, interpolate_matrices, sample_fixed, sample_random, surface_points


def test_rotations_against_scipy():
    rv = np.random.default_rng(0).normal(size=(500, 3))
    rv[0] = 0.0
    rv[1] = [1e-9, 0, 0]
    rv[2] = [np.pi - 1e-4, 0, 0]
    R = rot.axis_angle_to_matrix(torch.as_tensor(rv))
    assert np.abs(R.numpy() - Rotation.from_rotvec(rv).as_matrix()).max() < 1e-12
    back = rot.matrix_to_axis_angle(R)
    assert np.abs(rot.axis_angle_to_matrix(back).numpy() - R.numpy()).max() < 1e-9
    q = rot.matrix_to_quaternion(R).numpy()
    ref = Rotation.from_matrix(R.numpy()).as_quat()[:, [3, 0, 1, 2]]
    ref *= np.sign(ref[:, :1] + 1e-300)
    assert np.abs(np.abs(q) - np.abs(ref)).max() < 1e-9
    assert np.abs(rot.quaternion_to_matrix(torch.as_tensor(q)).numpy() - R.numpy()).max() < 1e-9
    a, b = torch.tensor([[0.3, -1.0, 0.2]], dtype=torch.float64), torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    Rab = rot.rotation_between(a, b)
    assert torch.allclose(Rab @ (a / a.norm())[..., None], b[..., None], atol=1e-12)


def test_numpy_rotations_against_scipy_and_their_torch_twins():
    """The numpy half of ``ops.rotation``: the same conventions as the torch half ((w, x, y, z) quaternions,
    matrices on column vectors), checked against scipy's Rotation and against the torch functions."""
    rng = np.random.default_rng(5)
    rv = rng.normal(size=(400, 3))
    rv *= rng.choice([1e-14, 1e-5, 0.5, 1.0, 3.0], size=(400, 1)) / np.linalg.norm(rv, axis=1, keepdims=True)
    rv[0] = 0.0  # angles 0 to 3 rad: below pi, where w >= 0
    ref = Rotation.from_rotvec(rv)
    R = rot.axis_angle_to_matrix_np(rv)
    assert R.shape == (400, 3, 3) and np.abs(R - ref.as_matrix()).max() < 1e-15
    assert np.abs(R - rot.axis_angle_to_matrix(torch.as_tensor(rv)).numpy()).max() < 1e-15
    assert rot.axis_angle_to_matrix_np(rv.reshape(20, 20, 3)).shape == (20, 20, 3, 3)
    q = rot.axis_angle_to_quaternion_np(rv)  # (w, x, y, z) with w >= 0: the torch function's quaternion
    assert np.abs(q - rot.matrix_to_quaternion(torch.as_tensor(ref.as_matrix())).numpy()).max() < 1e-12
    qm = rot.matrix_to_quaternion_np(ref.as_matrix())
    assert np.abs(np.abs((qm * q).sum(-1)) - 1).max() < 1e-12  # the same rotation, either sign
    assert np.abs(rot.quaternion_to_matrix(torch.as_tensor(qm)).numpy() - ref.as_matrix()).max() < 1e-12
    assert np.abs(rot.quaternion_to_axis_angle_np(-q) - ref.as_rotvec()).max() < 1e-12  # either sign, one vector
    other = Rotation.from_rotvec(rng.normal(size=(400, 3)))
    qq = rot.quaternion_multiply_np(q, rot.axis_angle_to_quaternion_np(other.as_rotvec()))
    assert np.abs(rot.quaternion_to_axis_angle_np(qq) - (ref * other).as_rotvec()).max() < 1e-12
    # slerp: halfway along the shorter arc is the rotation by half the relative angle, from either sign of q1
    half = (ref * Rotation.from_rotvec((ref.inv() * other).as_rotvec() / 2)).as_rotvec()
    q1 = rot.axis_angle_to_quaternion_np(other.as_rotvec())
    for b in (q1, -q1):
        mid = rot.quaternion_slerp_np(q, b, np.full((400, 1), 0.5))
        assert np.abs(rot.quaternion_to_axis_angle_np(mid) - half).max() < 1e-9
    assert np.array_equal(rot.quaternion_slerp_np(q, q1, np.zeros((400, 1))), q / np.linalg.norm(q, axis=-1, keepdims=True))


def test_rotation_module_imports_no_torch():
    """The numpy half serves without torch: importing the module does not import it."""
    import subprocess
    import sys

    code = ("import sys; import closet.model.ops.rotation as r; r.quaternion_to_axis_angle_np(r.axis_angle_to_quaternion_np"
            "([[0.1, 0.2, 0.3]])); assert 'torch' not in sys.modules; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_gradient_finite_at_zero_rotation():
    x = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    rot.axis_angle_to_matrix(x).sum().backward()
    assert torch.isfinite(x.grad).all()


def _two_triangles():
    v = torch.tensor([[0, 0, 0], [1, 0, 0], [0, 1, 0], [3, 0, 0], [0, 3, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 3, 4]])  # areas 0.5 and 4.5 (overlapping, fine for sampling)
    return v, f


def test_random_sampling_is_area_uniform_and_seeded():
    v, f = _two_triangles()
    fi, b = sample_random(v, f, 200_000, seed=3)
    frac = (fi == 1).double().mean().item()
    assert abs(frac - 0.9) < 0.005
    assert torch.all(b >= 0) and torch.allclose(b.sum(-1), torch.ones(len(b)), atol=1e-6)
    fi2, b2 = sample_random(v, f, 200_000, seed=3)
    assert torch.equal(fi, fi2) and torch.equal(b, b2)
    fi3, _ = sample_random(v, f, 200_000, seed=4)
    assert not torch.equal(fi, fi3)
    # uniform inside a face: mean of the barycentric coordinates is (1/3, 1/3, 1/3)
    assert torch.allclose(b.double().mean(0), torch.full((3,), 1 / 3, dtype=torch.float64), atol=3e-3)


def test_fixed_sampling_deterministic_and_even():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    v, f = torch.as_tensor(sphere.vertices), torch.as_tensor(sphere.faces)
    fi, b = sample_fixed(v, f, 5000)
    fi2, b2 = sample_fixed(v, f, 5000)
    assert torch.equal(fi, fi2) and torch.equal(b, b2)
    counts = torch.bincount(fi, minlength=len(f)).double()
    expected = face_areas(v, f) / face_areas(v, f).sum() * 5000
    assert (counts - expected).abs().max() <= 1.0 + 1e-9, "stratified: every face within one point of its share"


def test_interpolation_against_direct_evaluation():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v, f = torch.as_tensor(sphere.vertices), torch.as_tensor(sphere.faces)
    fi, b = sample_random(v, f, 1000, seed=0)
    # a linear field is reproduced exactly by barycentric interpolation of its vertex values
    A = torch.tensor([[1.0, 2.0], [-0.5, 0.3], [0.25, 4.0]], dtype=torch.float64)
    vals = v @ A + 0.7  # (V, 2)
    pts = interpolate(v, f, fi, b)
    assert torch.allclose(interpolate(vals, f, fi, b), pts @ A + 0.7, atol=1e-6)
    # batch dims and corner coordinates
    corner = torch.tensor([[1.0, 0.0, 0.0]]).expand(len(f), 3)
    allf = torch.arange(len(f))
    assert torch.allclose(interpolate(vals[None].expand(3, -1, -1), f, allf, corner)[1], vals[f[:, 0]])
    mats = torch.randn(len(v), 3, 3, dtype=torch.float64)
    m = interpolate_matrices(mats, f, fi, b)
    direct = sum(b[:, k, None, None].double() * mats[f[fi, k]] for k in range(3))
    assert torch.allclose(m, direct, atol=1e-6)
    p, n = surface_points(v, f, fi, b)
    radial = p / p.norm(dim=-1, keepdim=True)
    assert ((n * radial).sum(-1) > 0.99).all(), "sphere normals point outwards"
    vn = vertex_normals(v, f)
    assert ((vn * v).sum(-1) > 0.99).all()


@pytest.mark.parametrize("spec", ["anny-10pc", "anny"])
def test_recovered_transforms_reproduce_lbs_vertices(spec):
    from closet.model.body import load_body_model

    body = load_body_model(spec).double()
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(2, body.num_joints, 3, dtype=torch.float64, generator=g) * 0.5
    out = body(pose, transl=torch.randn(2, 3, dtype=torch.float64, generator=g))
    A = recover_joint_transforms(out.vertices.float().numpy(), body.rest_vertices.numpy(), body.weights.numpy(), body.parents)
    A = torch.as_tensor(A)
    assert (skin(body.rest_vertices, body.weights, A) - out.vertices).abs().max() < 1e-5
    # the same local frames as from pose parameters (POP vtransf)
    assert (body.vertex_frames(A) - body.vertex_frames(out.joint_transforms)).abs().max() < 1e-4
    R = A[..., :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), atol=1e-9)


def _loop_skin(rest: np.ndarray, weights: np.ndarray, A: np.ndarray) -> np.ndarray:
    """LBS one vertex at a time: ``sum_j w_vj A_j [r_v; 1]`` (float64, no shared code)."""
    out = np.zeros_like(rest)
    for v in range(len(rest)):
        T = sum(weights[v, j] * A[j] for j in range(A.shape[0]))
        out[v] = (T @ np.append(rest[v], 1.0))[:3]
    return out


def test_lbs_residual_against_numpy_loop():
    rng = np.random.default_rng(5)
    V, J, B = 40, 6, 3
    rest = rng.normal(size=(V, 3))
    w = rng.random((V, J)) ** 3
    w /= w.sum(1, keepdims=True)
    A = np.tile(np.eye(4), (B, J, 1, 1))
    A[..., :3, :3] = Rotation.from_rotvec(rng.normal(size=(B * J, 3))).as_matrix().reshape(B, J, 3, 3)
    A[..., :3, 3] = rng.normal(size=(B, J, 3))
    offsets = rng.normal(size=(B, V, 3)) * np.array([1e-3, 1e-2, 0.0])[:, None, None]  # pose 2: exact
    posed = np.stack([_loop_skin(rest, w, A[b]) for b in range(B)]) + offsets
    res = lbs_residual(posed, rest, w, A)
    assert isinstance(res, FitResidual) and res.rms.shape == (B,) and res.max.shape == (B,)
    d = np.linalg.norm(posed - np.stack([_loop_skin(rest, w, A[b]) for b in range(B)]), axis=-1)
    np.testing.assert_allclose(res.rms[:2], np.sqrt((d[:2] ** 2).mean(1)), rtol=1e-9)
    np.testing.assert_allclose(res.max[:2], d[:2].max(1), rtol=1e-9)
    assert res.rms[2] < 1e-14 and res.max[2] < 1e-14
    one = lbs_residual(posed[1], rest, w, A[1])  # unbatched: 0-d
    assert one.rms.shape == () and np.isclose(one.rms, res.rms[1]) and np.isclose(one.max, res.max[1])
    # float32 transforms of huge values must not pass as a fit: infinite, never NaN
    bad = A.copy()
    bad[0, :, :3, 3] = np.nan
    assert np.isinf(lbs_residual(posed, rest, w, bad).rms[0])
    with pytest.raises(ValueError, match="do not fit together"):
        lbs_residual(posed, rest, w, A[:2])


def test_recovered_transforms_report_their_residual():
    """The residual recovery reports is the LBS error of the transforms it returns (checked with torch's
    ``skin``): ~1e-7 m for an LBS posing, the noise level for a noisy one, metres for shuffled vertices."""
    from closet.model.body import load_body_model

    body = load_body_model("anny-10pc").double()  # its own copy: .double() converts in place
    rest, w = body.rest_vertices.double().numpy(), body.weights.double().numpy()
    g = torch.Generator().manual_seed(1)
    out = body.double()(torch.randn(2, body.num_joints, 3, dtype=torch.float64, generator=g) * 0.4,
                        transl=torch.randn(2, 3, dtype=torch.float64, generator=g) * 0.1)
    posed = out.vertices.float().numpy()
    plain = recover_joint_transforms(posed, rest, w, body.parents)
    assert isinstance(plain, np.ndarray) and plain.shape == (2, body.num_joints, 4, 4)  # default: unchanged
    rng = np.random.default_rng(2)
    noisy = posed + rng.normal(size=posed.shape) * 1e-3
    shuffled = posed[:, rng.permutation(posed.shape[1])]
    for x, lo, hi in ((posed, 0.0, 1e-6), (noisy, 1e-3, 2.5e-3), (shuffled, 0.5, np.inf)):
        A, res = recover_joint_transforms(x, rest, w, body.parents, return_residual=True)
        np.testing.assert_array_equal(A, recover_joint_transforms(x, rest, w, body.parents))
        d = (skin(body.rest_vertices.double(), body.weights.double(), torch.as_tensor(A)) - torch.as_tensor(x).double())
        d = d.norm(dim=-1).numpy()
        np.testing.assert_allclose(res.rms, np.sqrt((d ** 2).mean(1)), rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(res.max, d.max(1), rtol=1e-6, atol=1e-12)
        assert (lo <= res.rms).all() and (res.rms < hi).all(), (lo, res.rms)
    A1, r1 = recover_joint_transforms(posed[0], rest, w, body.parents, return_residual=True)
    assert A1.shape == (body.num_joints, 4, 4) and r1.rms.shape == () and r1.rms < 1e-6


def test_recover_rejects_wrong_vertex_count(small_body):
    with pytest.raises(ValueError, match="posed vertices must be"):
        recover_joint_transforms(np.zeros((10, 3)), small_body.rest_vertices.numpy(), small_body.weights.numpy(),
                                 small_body.parents)


def test_vertex_normals_gathered_by_incidence_equal_scattered(small_body):
    """The gather-only spelling (for ONNX) is the same area-weighted sum as the scatter and as a plain numpy
    reference."""
    faces = small_body.faces
    V = small_body.num_vertices
    inc = vertex_face_incidence(faces, V)
    F = faces.shape[0]
    used = inc[inc < F]
    assert torch.equal(torch.bincount(used, minlength=F), torch.full((F,), 3))  # every face at its 3 corners
    for v in range(0, V, 97):  # the table lists exactly the faces around the vertex
        listed = sorted(int(f) for f in inc[v] if f < F)
        assert listed == sorted(torch.nonzero((faces == v).any(1)).reshape(-1).tolist())
    g = torch.Generator().manual_seed(3)
    verts = small_body.rest_vertices.double()[None] + 0.005 * torch.randn(2, V, 3, generator=g, dtype=torch.float64)
    a = vertex_normals(verts, faces, inc)
    b = vertex_normals(verts, faces)
    assert (a - b).abs().max() < 1e-12
    # independent numpy reference: every face's cross product (2 x area x unit normal) added at its corners
    x, f = verts[0].numpy(), faces.numpy()
    fn = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    ref = np.zeros_like(x)
    for k in range(3):
        np.add.at(ref, f[:, k], fn)
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    assert np.abs(a[0].numpy() - ref).max() < 1e-10
