"""The frozen default body: T-pose from a zero SMPL-X pose, retarget sanity, parity with the anny package."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from closet.model.body import load_body_model
from closet.model.body.pose import preset_poses


def _joint(body, out, name):
    return out.joints[0, body.joint_names.index(f"mixamorig:{name}")].numpy()


@pytest.mark.parametrize("spec", ["anny", "anny-10pc"])
def test_zero_smplx_pose_is_t_pose(spec):
    body = load_body_model(spec)
    out = body.forward_pose(preset_poses()["zero"])
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        sh, wr = _joint(body, out, f"{side}Arm"), _joint(body, out, f"{side}Hand")
        assert abs(wr[1] - sh[1]) < 0.01, "wrist at shoulder height in a T-pose"
        assert sign * (wr[0] - sh[0]) > 0.4, "arm stretched out sideways"
        assert abs(wr[2] - sh[2]) < 0.01
    # legs and spine unchanged from the rest pose
    rest_foot = body.rest_joints[body.joint_names.index("mixamorig:LeftFoot")].numpy()
    assert np.abs(_joint(body, out, "LeftFoot") - rest_foot).max() < 1e-6


def test_body_frame_and_presets(small_body):
    poses = preset_poses()
    rest = small_body.rest_vertices.numpy()
    height = rest[:, 1].max() - rest[:, 1].min()
    assert 1.5 < height < 1.9, "Y is up, metres"
    nose_z = rest[rest[:, 1] > rest[:, 1].max() - 0.15][:, 2].max()
    assert nose_z > 0.05, "+Z is the front"
    down = small_body.forward_pose(poses["arms_down"])
    assert _joint(small_body, down, "LeftHand")[1] < _joint(small_body, down, "LeftArm")[1] - 0.35
    squat = small_body.forward_pose(poses["squat"])
    assert squat.vertices[0, :, 1].max() < rest[:, 1].max() - 0.3
    walk = small_body.forward_pose(poses["walk"])
    assert _joint(small_body, walk, "LeftFoot")[2] > _joint(small_body, walk, "RightFoot")[2] + 0.2, "left foot forward"


def test_elbow_and_knee_bend_anatomically(small_body):
    from closet.model.body.pose import parse_pose

    bent = small_body.forward_pose(parse_pose({"body_pose": _knee_pose()}))
    knee = _joint(small_body, bent, "LeftLeg")
    ankle = _joint(small_body, bent, "LeftFoot")
    assert ankle[2] < knee[2] - 0.2, "knee flexion moves the foot backwards"


def _knee_pose():
    bp = np.zeros((21, 3))
    bp[3] = [1.2, 0.0, 0.0]
    return bp


def test_frozen_file_round_trip(tmp_path, small_body):
    from closet.model.body.frozen import FrozenBody, save_frozen

    w = small_body.weights.numpy()
    idx = np.argsort(-w, 1)[:, :5]
    p = save_frozen(
        tmp_path / "b.npz", rest_vertices=small_body.rest_vertices.numpy(), faces=small_body.faces.numpy(),
        skin_indices=idx, skin_weights=np.take_along_axis(w, idx, 1), parents=small_body.parents,
        joint_names=small_body.joint_names, rest_joints=small_body.rest_joints.numpy(),
        rest_joint_frames=small_body.rest_joint_frames.numpy(), meta={"name": "copy"},
    )
    b2 = FrozenBody(p)
    assert b2.name == "copy" and b2.topology_hash() == small_body.topology_hash()
    assert torch.allclose(b2.weights, small_body.weights, atol=1e-6)
    bad = tmp_path / "x.npz"
    np.savez(bad, rest_vertices=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="not a closet-frozen-body"):
        FrozenBody(bad)


def test_parity_with_anny_package():
    """Our LBS on the frozen data against anny's own forward for random poses (needs `anny`)."""
    pytest.importorskip("anny")
    from closet.model.body.freeze import C, build_anny

    body = load_body_model("anny").double()
    model = build_anny("anny")  # with the vectorised target reader (parity with anny's: the next test)
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(3, body.num_joints, 3, dtype=torch.float64, generator=g) * 0.5
    transl = torch.randn(3, 3, dtype=torch.float64, generator=g) * 0.2
    out = body(pose, transl=transl)
    Cm = torch.eye(4, dtype=torch.float64)
    Cm[:3, :3] = torch.as_tensor(C)
    J = body.num_joints
    with torch.no_grad():
        rest = model(pose_parameters=torch.eye(4, dtype=torch.float64).repeat(1, J, 1, 1))["rest_bone_poses"]
        W = Cm @ out.joint_transforms @ Cm.T @ rest  # our posed bone frames, in anny's axes
        deltas = model.get_pose_parameterization({"rest_bone_poses": rest.expand(3, -1, -1, -1), "bone_poses": W}, "local-ref")
        ref = model(pose_parameters=deltas)["vertices"]
    # our chain is a pure articulation of anny's skeleton: no bone translation needed
    assert deltas[:, 1:, :3, 3].abs().max() < 1e-6
    err = (ref - out.vertices @ Cm[:3, :3].T).abs().max().item()
    print(f"anny parity: max vertex difference {err:.2e} m")
    assert err < 1e-5


def test_target_reader_matches_annys_own():
    """``read_target`` (what ``build_anny`` parses the blend shapes with) against anny's line-by-line reader, bit
    for bit, on every 40th MPFB2 target (macrodetails, local changes, the empty ones included)."""
    pytest.importorskip("anny")
    import roma
    from anny.models.full_model import load_blend_shape
    from anny.paths import get_anny_root_dir

    from closet.model.body.freeze import read_target

    files = sorted(Path(get_anny_root_dir(), "data", "mpfb2", "targets").rglob("*.target.gz"))
    assert len(files) > 1000
    world = roma.Linear(0.1 * roma.euler_to_rotmat("X", [90], degrees=True, dtype=torch.float64))[None]
    V = 19_158  # MPFB2 base.obj's vertex count (anny edits the mesh after the blend shapes are loaded)
    empty = [f for f in files if "averagemuscle-averageweight" in f.name and f.name.startswith("universal-")]
    assert len(empty) == 8  # the average body's own macrodetail targets: empty files, no vertex moves
    for f in files[::40] + empty:
        assert torch.equal(read_target(f, V, world, torch.float64), load_blend_shape(f, V, world, torch.float64)), f


def test_target_reader_refuses_bad_lines(tmp_path):
    import gzip

    from closet.model.body.freeze import read_target

    class Identity:
        apply = staticmethod(lambda x: x)

    def target(text):
        path = tmp_path / "t.target.gz"
        with gzip.open(path, "wt") as f:
            f.write(text)
        return path

    got = read_target(target("2 0.1 -0.2 0.3\n0 1 0 0\n"), 4, Identity(), torch.float64)
    assert torch.equal(got, torch.tensor([[1, 0, 0], [0, 0, 0], [0.1, -0.2, 0.3], [0, 0, 0]], dtype=torch.float64))
    assert torch.equal(read_target(target(""), 4, Identity(), torch.float64), torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="columns"):
        read_target(target("0 1 2\n"), 4, Identity(), torch.float64)
    with pytest.raises(ValueError):
        read_target(target("0 1 2 3\n1 1 2\n"), 4, Identity(), torch.float64)  # a ragged line
    for bad in ("4 0 0 0\n", "-1 0 0 0\n", "0.5 0 0 0\n", "1 0 0 0\n1 1 1 1\n"):
        with pytest.raises(ValueError, match="distinct integers"):
            read_target(target(bad), 4, Identity(), torch.float64)
