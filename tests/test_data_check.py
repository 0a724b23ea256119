"""Ground-truth sanity check: segment/triangle crossings and limbs through the garment (``closet data check``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from closet.model.data.check import after_first_failure, check_outfit, clip_of, flag_frames, limb_bones, limbs_through_garment
from closet.model.data.packed import write_frame
from closet.model.ops.mesh import segment_crossings


def _brute_crossings(p0, p1, V, F):
    """Independent count: the segment's point on each triangle's plane, then barycentric coordinates by a
    least-squares solve (no Moller-Trumbore)."""
    out = np.zeros(len(p0), int)
    for s in range(len(p0)):
        d = p1[s] - p0[s]
        for f in F:
            a, b, c = V[f]
            n = np.cross(b - a, c - a)
            den = n @ d
            if abs(den) < 1e-12:
                continue
            t = n @ (a - p0[s]) / den
            if not 0 <= t <= 1:
                continue
            q = p0[s] + t * d
            uv = np.linalg.lstsq(np.stack([b - a, c - a], 1), q - a, rcond=None)[0]
            out[s] += int(uv[0] >= 0 and uv[1] >= 0 and uv.sum() <= 1)
    return out


def test_segment_crossings_match_a_brute_force_count():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(60, 3))
    F = rng.integers(0, 60, size=(80, 3))
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    p0, p1 = rng.normal(size=(25, 3)) * 1.5, rng.normal(size=(25, 3)) * 1.5
    got = segment_crossings(*(torch.as_tensor(x) for x in (p0, p1, V)), torch.as_tensor(F), chunk=17).numpy()
    ref = _brute_crossings(p0, p1, V, F)
    assert ref.sum() > 10  # the fixture does cross
    np.testing.assert_array_equal(got, ref)


def _tube(radius: float, z0: float, z1: float, centre=(0.0, 0.0), n: int = 24, rings: int = 6):
    """An open cylinder about the z axis (a trouser leg): ``(n * rings, 3)`` vertices, triangles."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    V = np.array([[centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), z]
                  for z in np.linspace(z0, z1, rings) for a in ang])
    F = []
    for r in range(rings - 1):
        for i in range(n):
            a, b, c, d = r * n + i, r * n + (i + 1) % n, (r + 1) * n + i, (r + 1) * n + (i + 1) % n
            F += [(a, b, d), (a, d, c)]
    return V, np.array(F)


def test_a_limb_inside_its_tube_is_not_through_it_a_limb_out_of_it_is():
    joints = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])  # one bone along the tube's axis
    bones = np.array([[0, 1]])
    V, F = _tube(0.08, -0.1, 1.1)
    assert not limbs_through_garment(V, F, joints, bones).any()
    out = joints + np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])  # the lower end has left through the wall
    assert limbs_through_garment(V, F, out, bones).all()
    # fabric across the bone near a joint (within its end 20%) does not count, across its middle it does
    patch = lambda z: (np.array([[-0.1, -0.07, z], [0.1, -0.13, z], [0.1, 0.1, z], [-0.1, 0.1, z]]),  # noqa: E731
                       np.array([[0, 1, 2], [0, 2, 3]]))
    V2, F2 = patch(0.95)
    whole = segment_crossings(*(torch.as_tensor(x) for x in (joints[:1], joints[1:], V2)), torch.as_tensor(F2))
    assert whole.item() == 1 and not limbs_through_garment(V2, F2, joints, bones).any()
    assert limbs_through_garment(*patch(0.5), joints, bones).all()


def test_limb_bones_know_mixamo_and_smplx_and_refuse_others(small_body):
    b = limb_bones(list(small_body.joint_names))
    assert b.shape == (8, 2)
    assert [small_body.joint_names[j] for j in b[0]] == ["mixamorig:LeftUpLeg", "mixamorig:LeftLeg"]
    smplx = ["pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
             "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist"]
    assert limb_bones(smplx).shape == (8, 2)
    with pytest.raises(ValueError, match="no limb bones"):
        limb_bones(["root", "a", "b"])


def _leg_dataset(root, body):
    """A synthetic outfit on the rest body: a wide tube about the left thigh (three frames), the second test
    frame's tube sheared sideways (30 cm at the knee) so that the thigh leaves it through the wall."""
    names = list(body.joint_names)
    hip, knee = (body.rest_joints[names.index(f"mixamorig:Left{j}")].double().numpy() for j in ("UpLeg", "Leg"))
    axis = (knee - hip) / np.linalg.norm(knee - hip)
    V0, F = _tube(0.12, -0.05, np.linalg.norm(knee - hip) + 0.05)
    # the tube's z axis onto the thigh: a rotation taking +z to `axis`, then the hip as origin
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    R = np.eye(3) + K + K @ K / (1 + z @ axis)
    tube = V0 @ R.T + hip
    out = root / "legs"
    out.mkdir(parents=True)
    np.savez(out / "garment.npz", vertices=tube.astype(np.float32), faces=F,
             weights=np.eye(body.num_joints, dtype=np.float32)[np.zeros(len(tube), int)],  # on the root
             cover_distance=0.1)
    verts = body.rest_vertices.numpy()
    frames = np.repeat(np.eye(3)[None], len(verts), 0)
    side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    along = ((tube - hip) @ axis)[:, None] / np.linalg.norm(knee - hip)  # 0 at the hip, 1 at the knee
    # the test clip: clean, the thigh through the tube, clean again (the tube back round the thigh)
    for split, k, shear in (("train", 0, 0.0), ("test", 0, 0.0), ("test", 1, 0.3), ("test", 2, 0.0)):
        write_frame(out / split / f"stand_{k:04d}.npz", body_verts=verts, vtransf=frames, scan_pc=verts[:10],
                    scan_n=verts[:10], scan_name=f"stand_{k:04d}", garment_verts=tube + shear * along * side)
    return out


def test_check_outfit_and_cli_flag_the_pierced_frame(tmp_path, small_body):
    from typer.testing import CliRunner

    from closet.cli.data import app

    _leg_dataset(tmp_path, small_body)
    res = check_outfit(tmp_path, "legs", small_body)
    assert res["checked"] == 4 and res["pierced"] == 1 and res["after_first"] == 2
    assert res["frames"] == {"test/stand_0001": ["mixamorig:LeftUpLeg-mixamorig:LeftLeg"]}
    assert res["clips"] == {"train/stand": {"frames": 1, "pierced": 0, "after_first": 0},
                            "test/stand": {"frames": 3, "pierced": 1, "after_first": 2}}
    out = CliRunner().invoke(app, ["check", "--root", str(tmp_path), "--body", "anny-10pc", "--no-progress"])
    assert out.exit_code == 0, out.output
    assert "legs: 1 of 4 frames with a limb through the garment, 2 from a clip's first one on" in out.output
    assert "test/stand" in out.output and "      1        2 /    3" in out.output
    assert json.loads((tmp_path / "legs" / "stats" / "limbs_through_garment.json").read_text())["pierced"] == 1
    bad = CliRunner().invoke(app, ["check", "--root", str(tmp_path), "--outfit", "skirt", "--body", "anny-10pc"])
    assert bad.exit_code != 0 and "no outfit 'skirt'" in bad.output and "legs" in bad.output
    eye = np.repeat(np.eye(4)[None, None], 2, 0).repeat(small_body.num_joints, 1)  # the rest pose, (2, J, 4, 4)
    assert flag_frames(tmp_path, ["legs/stand_0000", "legs/stand_0001"], small_body, eye) == [False, True]
    three = ["legs/stand_0000", "legs/stand_0001", "legs/stand_0002"]
    assert flag_frames(tmp_path, three, small_body, np.concatenate([eye, eye[:1]])) == [False, True, False]

    class Renamed:  # the same body under a skeleton naming the check does not know: nothing to check
        def __getattr__(self, k):
            return [f"j{i}" for i in range(small_body.num_joints)] if k == "joint_names" else getattr(small_body, k)

    assert flag_frames(tmp_path, ["legs/stand_0000"], Renamed(), eye[:1]) is None
    (tmp_path / "legs" / "garment.npz").unlink()
    assert flag_frames(tmp_path, ["legs/stand_0000"], small_body, eye[:1]) is None  # nothing to check against
    with pytest.raises(ValueError, match="no garment.npz"):
        check_outfit(tmp_path, "legs", small_body)


def test_after_first_failure_flags_the_rest_of_each_clip():
    names = ["skirt/walk_0004", "skirt/walk_0000", "skirt/walk_0008", "skirt/roll_0000", "skirt/roll_0004",
             "tshirt/walk_0000", "tshirt/walk_0004"]
    flagged = [True, False, False, False, False, False, True]
    # walk: frame 4 fails, so 8 follows it and 0 (listed after it) does not; roll is clean; another outfit's
    # walk is its own clip
    assert after_first_failure(names, flagged) == [True, False, True, False, False, False, True]
    assert clip_of("skirt/walker_step_back_0012") == ("skirt/walker_step_back", 12)
    with pytest.raises(ValueError, match="flagged has 2 entries for 7 frames"):
        after_first_failure(names, [True, False])
    with pytest.raises(ValueError, match="is not <clip>_<frame index>"):
        clip_of("skirt/walk")


def test_eval_leaves_out_the_rest_of_a_clip_after_its_first_crossing(tmp_path, small_body):
    from typer.testing import CliRunner

    from closet.cli.main import app
    from closet.model.train.trainer import TrainConfig, Trainer

    _leg_dataset(tmp_path / "data", small_body)
    cfg = TrainConfig(data_root=str(tmp_path / "data"), outfits=["legs"], body="anny-10pc", out_dir=str(tmp_path / "run"),
                      network="small", epochs=1, batch_size=2, query_points=300, scan_points=10, threads=1)
    Trainer(cfg, body=small_body, progress=False).fit()
    ck = tmp_path / "run" / "last.pt"
    for history, valid in ((True, 1), (False, 2)):
        out = tmp_path / f"eval_{history}"
        r = CliRunner().invoke(app, ["eval", "--checkpoint", str(ck), "--data", str(tmp_path / "data"), "--out", str(out),
                                     "--points", "300", "--renders", "0", "--clip-history" if history else "--no-clip-history"])
        assert r.exit_code == 0, r.output
        res = json.loads((out / "eval.json").read_text())
        assert res["valid"]["frames"] == valid, res["valid"]
        md = (out / "eval.md").read_text()
        assert ("or follows such a frame in its clip" in md) == history
