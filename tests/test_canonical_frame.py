"""The canonical frame: the clothing moves rigidly with the body, in eager torch, the torch.export twins, ONNX
and over HTTP, on a non-constant network and on the committed (trained) default bundle; and the frame itself against
an independent computation."""

from __future__ import annotations

import io
import json
import os
import shutil

import numpy as np
import pytest
import torch
from bundle_fixtures import SEED, random_pose
from scipy.spatial.transform import Rotation
from test_service_http import LiveServer

from closet.export.build import query_points
from closet.export.bundle import BundleError, load_bundle
from closet.model.ops.canonical import canonical_body, root_frame, to_canonical, to_world
from closet.model.ops.lbs import vertex_rotations
from closet.service.settings import Settings

DEFAULT_BUNDLE = os.path.join(os.path.dirname(__file__), "..", "export", "default", "skirt")
POINT_TOL = 1e-4  # metres (0.1 mm)
NORMAL_TOL = 1e-4


_pose = random_pose  # the session bundle trains on the same distribution of poses


def _rigid(rng: np.random.Generator, max_t: float, up=None) -> np.ndarray:
    """A random rigid motion (translation up to ``max_t`` m per axis) as float64 (4,4): about any rotation axis,
    or, with ``up`` (a bundle whose network sees gravity: it is rigid only under turns about that axis),
    about ``up``."""
    M = np.eye(4)
    if up is None:
        M[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    else:
        M[:3, :3] = Rotation.from_rotvec(np.asarray(up, np.float64) * rng.uniform(-np.pi, np.pi)).as_matrix()
    M[:3, 3] = rng.uniform(-max_t, max_t, 3)
    return M


def _move(v: np.ndarray, A: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``M`` in float64 and round once to the float32 the graphs take."""
    v2 = v.astype(np.float64) @ M[:3, :3].T + M[:3, 3]
    return v2.astype(np.float32), (M @ A.astype(np.float64)).astype(np.float32)


def _unmove(v2: np.ndarray, M: np.ndarray) -> np.ndarray:
    """The moved float32 vertices carried back exactly: the original body plus only the rounding of the move."""
    return ((v2.astype(np.float64) - M[:3, 3]) @ M[:3, :3]).astype(np.float32)


def check_rigid(clothe, v: np.ndarray, A: np.ndarray, rng: np.random.Generator, trials: int = 3, max_t: float = 10.0,
                up=None):
    """``clothe(M body) == M clothe(body)`` for random rigid ``M``: points within 0.1 mm, normals within
    1e-4. Float32 inputs metres from the origin carry ~1e-6 m of rounding, which tilts the normals of the
    smallest triangles by more than 1e-4 however exact the graph is; so the normal bound is
    ``max(1e-4, 2 x control)`` where the control feeds the *unmoved* body with the same rounding. Returns the
    worst point (m) and normal errors."""
    P, N = clothe(v, A)
    worst = [0.0, 0.0]
    for _ in range(trials):
        M = _rigid(rng, max_t, up)
        v2, A2 = _move(v, A, M)
        P2, N2 = clothe(v2, A2)
        dp = np.abs(P2 - (P.astype(np.float64) @ M[:3, :3].T + M[:3, 3])).max()
        dn = np.abs(N2 - N.astype(np.float64) @ M[:3, :3].T).max()
        _, Nc = clothe(_unmove(v2, M), A)
        control = np.abs(Nc - N).max()
        assert dp <= POINT_TOL, f"points moved {dp * 1e3:.4f} mm off the rigid motion (seed {SEED})"
        assert dn <= max(NORMAL_TOL, 2 * control), f"normals {dn:.2e} off (rounding control {control:.2e}; seed {SEED})"
        if np.linalg.norm(M[:3, 3]) <= 1.0:
            assert dn <= NORMAL_TOL, f"normals {dn:.2e} off for a motion within 1 m (seed {SEED})"
        worst = [max(worst[0], dp), max(worst[1], dn)]
    return worst


# ---- the frame itself ------------------------------------------------------------------------------
def test_canonical_body_against_an_independent_computation(small_body):
    import copy

    body = copy.deepcopy(small_body).double()
    rng = np.random.default_rng(SEED)
    p = _pose(rng, batch=3)
    out = body.forward_pose(p)
    V, A, J = out.vertices, out.joint_transforms, out.joints
    cv, cA, R, o = canonical_body(V, A, body.rest_joints[0])
    # independent: the root rotation is A_0's, the origin the posed pelvis joint of forward kinematics
    for b in range(3):
        R_ref = A[b, 0, :3, :3].numpy()
        pel = J[b, 0].numpy()
        np.testing.assert_allclose(o[b].numpy(), pel, atol=1e-9)
        np.testing.assert_allclose(cv[b].numpy(), (V[b].numpy() - pel) @ R_ref, atol=1e-9)
        G_inv = np.eye(4)
        G_inv[:3, :3], G_inv[:3, 3] = R_ref.T, -R_ref.T @ pel
        np.testing.assert_allclose(cA[b].numpy(), G_inv @ A[b].numpy(), atol=1e-9)
        # the root's canonical transform is [I | -j0]: the pelvis at the origin, no rotation
        np.testing.assert_allclose(cA[b, 0, :3, :3].numpy(), np.eye(3), atol=1e-9)
        np.testing.assert_allclose(cA[b, 0, :3, 3].numpy(), -body.rest_joints[0].numpy(), atol=1e-9)
    # local frames follow: sum_j w R_j^can = R^T sum_j w R_j
    vt, vtc = vertex_rotations(body.weights, A), vertex_rotations(body.weights, cA)
    np.testing.assert_allclose(vtc.numpy(), np.einsum("bji,bvjk->bvik", R.numpy(), vt.numpy()), atol=1e-9)
    # round trip, and invariance under a rigid motion of the whole body
    x = torch.randn(3, 7, 3, dtype=torch.float64)
    torch.testing.assert_close(to_world(to_canonical(x, R, o), R, o), x, atol=1e-12, rtol=0)
    M = torch.as_tensor(_rigid(rng, 10.0))
    cv2, cA2, R2, o2 = canonical_body(V @ M[:3, :3].T + M[:3, 3], M @ A, body.rest_joints[0])
    torch.testing.assert_close(cv2, cv, atol=1e-9, rtol=0)
    torch.testing.assert_close(cA2, cA, atol=1e-9, rtol=0)
    torch.testing.assert_close(R2, M[:3, :3] @ R, atol=1e-12, rtol=0)
    torch.testing.assert_close(root_frame(M @ A, body.rest_joints[0])[1], o @ M[:3, :3].T + M[:3, 3], atol=1e-9,
                               rtol=0)


# ---- a non-constant network in every runtime -----------------------------------------------------------
@pytest.fixture(scope="module")
def exported(shared_bundle):
    """The session's bundle (``bundle_fixtures``): a network trained towards pose-dependent outputs, its bundle
    and the eager ``ClotheGraph`` of the bundle's query points."""
    return shared_bundle.model, shared_bundle.body, shared_bundle.path, shared_bundle.eager


def _torch_runner(graph, n: int):
    def run(v, A):
        with torch.no_grad():
            p, nr = graph(torch.as_tensor(v), torch.as_tensor(A), torch.arange(n))
        return p.numpy(), nr.numpy()
    return run


def _program_halves(path):
    """The bundle's torch.export encode and decode programs (``*.pt2``) as one ``(v, A, point_index)`` function."""
    enc, dec = (torch.export.load(str(path / f"{g}.pt2")).module() for g in ("encode", "decode"))
    return lambda v, A, idx: dec(*enc(v, A), idx)


def test_the_network_is_not_constant(exported):
    """The rigid tests below mean something: the network's local displacements and normals depend on the pose."""
    model, body, _, _ = exported
    rng = np.random.default_rng(SEED + 1)
    fi, b = query_points(model.template, model.faces, 500, seed=1)
    outs = []
    for _ in range(2):
        p = _pose(rng)
        p.global_orient[:] = 0
        out = body.forward_pose(p)
        v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
        with torch.no_grad():
            outs.append(model(v, body.vertex_frames(A), torch.zeros(1, dtype=torch.long), fi, b))
    assert (outs[0]["r_p"] - outs[1]["r_p"]).abs().mean() > 0.1  # local units of 2 cm: 2 mm on average
    assert (outs[0]["n_local"] - outs[1]["n_local"]).abs().mean() > 0.1


@pytest.mark.parametrize("runtime", ["eager", "program", "onnx"])
def test_clothing_moves_rigidly_with_the_body(exported, runtime):
    model, body, path, eager = exported
    bundle = load_bundle(path)
    n = bundle.max_points
    run = {"eager": lambda: _torch_runner(eager, n), "program": lambda: _torch_runner(_program_halves(path), n),
           "onnx": lambda: (lambda v, A: bundle.clothe(v, A))}[runtime]()
    rng = np.random.default_rng(SEED + 2)
    v, A = bundle.pose_to_body(_pose(rng, batch=2))
    check_rigid(run, v, A, rng)


def test_export_matches_the_network_in_the_canonical_frame(exported):
    """The bundle equals the eager network fed the canonical body, computed independently (numpy)."""
    model, body, path, _ = exported
    bundle = load_bundle(path)
    rng = np.random.default_rng(SEED + 3)
    p = _pose(rng, batch=2)
    out = body.forward_pose(p)
    V, A, J = out.vertices.numpy().astype(np.float64), out.joint_transforms.numpy().astype(np.float64), out.joints.numpy()
    R = A[:, 0, :3, :3]
    cv = np.einsum("bvi,bij->bvj", V - J[:, None, 0], R)
    vt = np.einsum("bji,bvjk->bvik", R, body.vertex_frames(out.joint_transforms).numpy())
    fi, b = query_points(model.template, model.faces, bundle.max_points, seed=1)
    with torch.no_grad():
        ref = model(torch.as_tensor(cv, dtype=torch.float32), torch.as_tensor(vt, dtype=torch.float32),
                    torch.zeros(2, dtype=torch.long), fi, b)
    pts_ref = np.einsum("bij,bmj->bmi", R, ref["points"].numpy()) + J[:, None, 0]
    nrm_ref = np.einsum("bij,bmj->bmi", R, ref["normals"].numpy())
    v, A32 = bundle.pose_to_body(p)
    pts, nrm = bundle.clothe(v, A32)
    assert np.abs(pts - pts_ref).max() < 1e-4 and np.abs(nrm - nrm_ref).max() < 1e-3


# ---- bundles of older formats --------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["closet-bundle/1", "closet-bundle/2"])
def test_bundles_of_older_formats_are_refused_with_a_code(exported, tmp_path, fmt):
    """Formats 1 (world-space network input) and 2 (one clothe graph) no longer load: the error says so, names
    the way out (a re-export) and carries a code, before any file is read."""
    _, _, path, _ = exported
    old = tmp_path / "old"
    shutil.copytree(path, old)
    m = json.loads((old / "manifest.json").read_text())
    m["format"] = fmt
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="closet export") as info:
        load_bundle(old)
    assert info.value.code == "unsupported_bundle_format" and repr(fmt) in str(info.value)
    assert BundleError("x").code == "invalid_bundle"


# ---- the committed default bundle (trained) ---------------------------------------------------------
@pytest.fixture(scope="module")
def default_bundle():
    return load_bundle(DEFAULT_BUNDLE)


def _up(bundle):
    """The up axis of a bundle whose network sees gravity (rigid only under turns about it), else None."""
    return bundle.manifest["canonical"].get("gravity_up")


def test_default_bundle_moves_rigidly(default_bundle):
    rng = np.random.default_rng(SEED + 5)
    v, A = default_bundle.pose_to_body(_pose(rng))
    check_rigid(lambda v, A: default_bundle.clothe(v, A, 20_000), v, A, rng, trials=2, up=_up(default_bundle))


def test_default_bundle_moves_rigidly_over_http(default_bundle):
    rng = np.random.default_rng(SEED + 6)
    settings = Settings(bundles=[default_bundle.path], max_wait_ms=1)
    n = 5000
    with LiveServer(settings, bundles=[default_bundle]) as srv, srv.client() as http:
        def clothe_pose(pose: dict) -> tuple[np.ndarray, np.ndarray]:
            r = http.post(f"/v1/outfits/skirt/clothe?num_points={n}", json={"pose": pose},
                          headers={"Accept": "application/x-npz"})
            assert r.status_code == 200, r.text
            with np.load(io.BytesIO(r.content)) as z:
                return z["points"][0] if z["points"].ndim == 3 else z["points"], \
                    z["normals"][0] if z["normals"].ndim == 3 else z["normals"]

        # the pose path: turning and moving the root is a rigid motion of the whole body about the pelvis
        base = _pose(rng)
        go, tr = base.global_orient[0].astype(np.float64), base.transl[0].astype(np.float64)
        pose = {"global_orient": go.tolist(), "body_pose": base.body_pose[0].tolist(), "transl": tr.tolist()}
        P, N = clothe_pose(pose)
        pelvis = np.asarray(default_bundle.manifest["canonical"]["rest_root"]) + tr  # SMPL-X: transl moves the pelvis
        for _ in range(2):
            M = _rigid(rng, 5.0, _up(default_bundle))  # up to 8.7 m away: the service takes bodies within 10 m
            R_new = M[:3, :3] @ Rotation.from_rotvec(go).as_matrix()
            p_new = M[:3, :3] @ pelvis + M[:3, 3]  # where the pelvis goes; the root turns about it
            moved = dict(pose, global_orient=Rotation.from_matrix(R_new).as_rotvec().tolist(), transl=(tr + p_new - pelvis).tolist())
            P2, N2 = clothe_pose(moved)
            # the body graph itself rounds in float32 at up to 10 m: compare to 0.1 mm and the rounding-level normals
            assert np.abs(P2 - (P @ M[:3, :3].T + M[:3, 3])).max() <= POINT_TOL
            assert np.abs(N2 - N @ M[:3, :3].T).max() <= 1e-3
        # the vertex path: posed vertices only, joint transforms recovered by the server
        v, A = default_bundle.pose_to_body(base)

        def clothe_vertices(vv, _):
            r = http.post(f"/v1/outfits/skirt/clothe?num_points={n}", content=vv[0].astype("<f4").tobytes(),
                          headers={"Accept": "application/x-npz", "Content-Type": "application/octet-stream"})
            assert r.status_code == 200, r.text
            with np.load(io.BytesIO(r.content)) as z:
                return z["points"][None] if z["points"].ndim == 2 else z["points"], \
                    z["normals"][None] if z["normals"].ndim == 2 else z["normals"]

        check_rigid(clothe_vertices, v, A, rng, trials=2, max_t=5.0, up=_up(default_bundle))
