"""Motion sources: DeepMimic retarget (checked on the posed Anny body), AMASS reading, pose sampler, splits."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("pybullet_data", reason="the DeepMimic clips ship with the PyPI package 'pybullet'")

from closet.model.body import load_body_model  # noqa: E402
from closet.model.data import motions  # noqa: E402
from closet.model.data.motions import (  # noqa: E402
    DEEPMIMIC_CLIPS,
    DEFAULT_TEST_CLIPS,
    POSE_LIMITS,
    SUPINE_CLIPS,
    deepmimic_skeleton,
    list_clips,
    load_amass,
    load_deepmimic,
    mirror_pose,
    resample,
    retarget_deepmimic,
    sample_poses,
    split_clips,
    supine,
)

# native frame counts and rates of the clips in pybullet 3.2.7
NATIVE = {"walk": (39, 30.0), "backflip": (29, 16.0), "spin": (107, 24.0), "dance_a": (98, 60.0),
          "walker/turn_left0": (38, 30.0)}


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny-10pc")


def _j(body, name: str) -> int:
    return body.joint_names.index(f"mixamorig:{name}")


def _dm_frame(values: dict[int, float] | None = None) -> np.ndarray:
    """One DeepMimic frame in the zero pose (identity quaternions), standing at the rest root height."""
    f = np.zeros(44)
    f[0] = 1 / 30
    f[2] = deepmimic_skeleton().standing_root_height
    for i in (4, 8, 12, 16, 21, 25, 30, 35, 39):
        f[i] = 1.0
    for k, v in (values or {}).items():
        f[k] = v
    return f


# ---- DeepMimic clips ---------------------------------------------------------------------------
def test_list_clips_has_all_20_and_the_supine_ones():
    names = list_clips()
    assert len(names) == 22 and names == list(DEEPMIMIC_CLIPS) + list(SUPINE_CLIPS)
    assert {"walk", "run", "dance_a", "cartwheel", "getup_faceup"} <= set(names)
    assert sum(n.startswith("walker/") for n in names) == 5


def test_all_clips_load_finite_and_plausible():
    total_native = 0
    for name in DEEPMIMIC_CLIPS:
        m = load_deepmimic(name)  # 30 fps
        p = m.pose
        T = p.batch_size
        assert m.name == name and m.fps == 30.0
        assert 20 <= T <= 150, (name, T)
        assert p.body_pose.shape == (T, 21, 3) and p.global_orient.shape == (T, 3) and p.transl.shape == (T, 3)
        assert p.left_hand_pose.shape == (T, 15, 3) and p.betas.shape == (T, 0)
        for k, v in p.as_dict().items():
            assert v.dtype == np.float32 and np.isfinite(v).all(), (name, k)
        assert np.abs(p.transl[0, [0, 2]]).max() < 1e-6  # starts at the origin horizontally
        assert np.abs(p.transl).max() < 4.0
        assert 0.7 < m.duration < 4.5
        native = load_deepmimic(name, fps=None)
        total_native += native.num_frames
        if name in NATIVE:
            assert (native.num_frames, native.fps) == NATIVE[name]
        assert abs(native.duration - m.duration) < 1.0 / 30 + 1e-6
    assert total_native == 1810


def test_supine_clips_lie_face_up_with_the_mocap_joint_angles():
    for name, src_name in SUPINE_CLIPS.items():
        m, src = load_deepmimic(name), load_deepmimic(src_name)
        T = m.num_frames
        assert m.name == name and 30 <= T <= src.num_frames and not m.loop
        R = Rotation.from_rotvec(m.pose.global_orient.astype(np.float64)).as_matrix()
        Rs = Rotation.from_rotvec(src.pose.global_orient[:T].astype(np.float64)).as_matrix()
        assert (Rs[:, 1, 2] < -0.7).all() and (R[:, 1, 2] > 0.7).all()  # source face down, derived face up
        # one rigid turn for the whole clip: 180 degrees about a horizontal axis through the first root
        flip = R @ np.swapaxes(Rs, 1, 2)
        np.testing.assert_allclose(flip, np.broadcast_to(flip[0], flip.shape), atol=1e-5)
        assert abs(np.trace(flip[0]) + 1.0) < 1e-5 and abs(flip[0][1, 1] + 1.0) < 1e-5
        np.testing.assert_allclose(m.pose.transl - m.pose.transl[0],
                                   (src.pose.transl[:T] - src.pose.transl[0]) @ flip[0].T, atol=1e-5)
        np.testing.assert_array_equal(m.pose.body_pose, src.pose.body_pose[:T])
    with pytest.raises(ValueError, match="face down"):
        supine(load_deepmimic("walk").pose)


def test_skeleton_from_urdf():
    sk = deepmimic_skeleton()
    assert 0.85 < sk.standing_root_height < 0.92  # pelvis height of the 0.25-scaled humanoid
    assert 0.8 < sk.leg_length < 0.86
    for a in sk.hinge_axes.values():
        np.testing.assert_allclose(a, [0, 0, 1])


def test_walk_on_anny(body):
    m = load_deepmimic("walk")
    out = body.forward_pose(m.pose)
    J, V = out.joints.numpy(), out.vertices.numpy()
    hips, head = J[:, _j(body, "Hips")], J[:, _j(body, "Head")]
    assert (head[:, 1] - hips[:, 1]).min() > 0.4  # upright all along
    # feet alternate: left ankle z - right ankle z changes sign, with a real stride
    d = J[:, _j(body, "LeftFoot"), 2] - J[:, _j(body, "RightFoot"), 2]
    assert d.max() > 0.3 and d.min() < -0.3
    assert np.count_nonzero(np.diff(np.sign(d))) >= 2
    # arms swing against the legs, forearms hang in front of the elbows
    h = J[:, _j(body, "LeftHand"), 2] - J[:, _j(body, "RightHand"), 2]
    assert np.corrcoef(d, h)[0, 1] < -0.8 and h.max() > 0.15
    for side in ("Left", "Right"):
        assert (J[:, _j(body, f"{side}Hand"), 2] - J[:, _j(body, f"{side}ForeArm"), 2]).min() > 0.0
    # feet on the ground: the body's lowest point stays near the rest sole height
    rest_sole = float(body.rest_vertices[:, 1].min())
    low = V[..., 1].min(1)
    assert np.all(np.abs(low - rest_sole) < 0.05), (low.min(), low.max(), rest_sole)
    # walks forward along +Z, facing +Z, without drifting sideways
    disp = hips[-1] - hips[0]
    assert disp[2] > 1.0 and abs(disp[0]) < 0.1
    front = Rotation.from_rotvec(m.pose.global_orient.astype(np.float64)).apply([0.0, 0.0, 1.0])
    assert front[:, 2].min() > 0.9
    # the standing pelvis height maps to transl.y ~ 0 (knees slightly bent while walking)
    assert -0.08 < m.pose.transl[:, 1].mean() < 0.0


def test_zero_frame_basis_change(body):
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    frames = np.stack([
        _dm_frame(),                                              # zero pose: standing, arms down
        _dm_frame({29: 1.5, 43: 1.5, 20: -1.5, 34: -1.5}),        # both elbows and knees flexed
        _dm_frame({25: c, 28: s, 39: c, 42: s}),                  # shoulders +90 deg about DM z (right)
        _dm_frame({1: 0.5, 3: 0.25, 4: c, 6: s}),                 # root moved forward/right, turned +90 about DM y
    ])
    p = retarget_deepmimic(frames)
    np.testing.assert_allclose(p.global_orient[:3], 0, atol=1e-6)
    np.testing.assert_allclose(p.transl[0], 0, atol=1e-6)
    J = body.forward_pose(p).joints.numpy()
    j = {n: _j(body, n) for n in ("Hips", "Head", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm", "LeftHand",
                                  "RightHand", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot")}
    z = J[0]
    for side in ("Left", "Right"):
        assert z[j[f"{side}Hand"], 1] < z[j[f"{side}Arm"], 1] - 0.35  # arms hang down
        assert abs(z[j[f"{side}Hand"], 0] - z[j[f"{side}Arm"], 0]) < 0.1
    assert z[j["Head"], 1] > z[j["Hips"], 1] + 0.4
    assert z[j["LeftFoot"], 0] > 0.1 and z[j["RightFoot"], 0] < -0.1  # DeepMimic z (right) -> SMPL-X -X
    f = J[1]
    for side in ("Left", "Right"):
        assert f[j[f"{side}Hand"], 2] > f[j[f"{side}ForeArm"], 2] + 0.15  # forearm bends forward
        assert f[j[f"{side}Foot"], 2] < f[j[f"{side}Leg"], 2] - 0.25  # shin bends backward
    r = J[2]
    for side in ("Left", "Right"):
        assert r[j[f"{side}Hand"], 2] > r[j[f"{side}Arm"], 2] + 0.35  # arm raised to the front
        assert abs(r[j[f"{side}Hand"], 1] - r[j[f"{side}Arm"], 1]) < 0.1
    # root: DeepMimic +x -> +Z, +z -> -X; a +90 deg turn about y makes the character face DM -z = SMPL-X +X
    np.testing.assert_allclose(p.transl[3], [-0.25, 0.0, 0.5], atol=1e-6)
    front = Rotation.from_rotvec(p.global_orient[3].astype(np.float64)).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(front, [1.0, 0.0, 0.0], atol=1e-6)


def test_mirror_and_heading(body):
    m = load_deepmimic("walker/turn_left0")
    assert m.pose.transl[-1, 0] > 0.2  # turning left goes toward +X (the character's left)
    mm = mirror_pose(m.pose)
    assert mm.transl[-1, 0] < -0.2
    back = mirror_pose(mm)
    for k, v in m.pose.as_dict().items():
        np.testing.assert_allclose(getattr(back, k), v, atol=1e-6)
    J, Jm = body.forward_pose(m.pose).joints.numpy(), body.forward_pose(mm).joints.numpy()
    lf, rf = _j(body, "LeftFoot"), _j(body, "RightFoot")
    np.testing.assert_allclose(Jm[:, lf, 2], J[:, rf, 2], atol=0.02)
    a = load_deepmimic("kick", align_heading=True)
    front = Rotation.from_rotvec(a.pose.global_orient[0].astype(np.float64)).apply([0.0, 0.0, 1.0])
    assert front[2] > 0.9 and abs(front[0]) < 1e-3  # heading +Z (the root may pitch)


def test_resample():
    m = load_deepmimic("walk", fps=None)
    m60 = load_deepmimic("walk", fps=60)
    assert m60.fps == 60 and m60.num_frames == 2 * m.num_frames - 1
    np.testing.assert_allclose(m60.pose.body_pose[::2], m.pose.body_pose, atol=1e-5)
    np.testing.assert_allclose(m60.pose.transl[1], 0.5 * (m.pose.transl[0] + m.pose.transl[1]), atol=1e-6)
    # a midpoint of two rotations about one axis is the mean angle (slerp, not component lerp)
    p = motions.SMPLXPose.zeros(2)
    p.global_orient[0] = [0, 0.2, 0]
    p.global_orient[1] = [0, 1.0, 0]
    np.testing.assert_allclose(resample(p, 1, 2).global_orient[1], [0, 0.6, 0], atol=1e-6)
    with pytest.raises(ValueError):
        resample(p, 0, 30)


# ---- errors --------------------------------------------------------------------------------------
def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="walker/turn_left0") as e:
        load_deepmimic("moonwalk")
    assert "dance_a" in str(e.value)
    with pytest.raises(ValueError, match=r"\(T,44\)"):
        retarget_deepmimic(np.zeros((5, 40)))
    bad = tmp_path / "bad.txt"
    bad.write_text(json.dumps({"Loop": "none", "Frames": [[0.1] * 20, [0.1] * 20]}))
    with pytest.raises(ValueError, match="44"):
        load_deepmimic(bad)
    bad.write_text("not json")
    with pytest.raises(ValueError, match="JSON"):
        load_deepmimic(bad)
    nan = _dm_frame()
    nan[5] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        retarget_deepmimic(nan[None])
    with pytest.raises(ValueError, match="fps"):
        load_deepmimic("walk", fps=-1)
    good = tmp_path / "humanoid3d_mine.txt"
    good.write_text(json.dumps({"Loop": "wrap", "Frames": [_dm_frame().tolist()] * 3}))
    m = load_deepmimic(str(good), fps=None)
    assert m.name == "mine" and m.loop and m.num_frames == 3 and m.fps == 30.0


# ---- AMASS ---------------------------------------------------------------------------------------
def test_load_amass_layouts(tmp_path):
    rng = np.random.default_rng(0)
    T = 12
    poses = (0.2 * rng.standard_normal((T, 165))).astype(np.float32)
    poses[:, :3] = 0  # root identity (Z-up world)
    trans = np.zeros((T, 3), np.float32)
    trans[:, 2] = 1.0 - 0.5 * 9.81 * (np.arange(T) / 60.0) ** 2  # falls along -Z (gravity in a Z-up world)
    f1 = tmp_path / "seq_poses.npz"
    np.savez(f1, poses=poses, trans=trans, mocap_frame_rate=np.array(60.0), betas=np.ones(16), gender=np.array("neutral"))
    a = load_amass(f1)
    assert a.fps == 60.0 and a.num_frames == T and a.name == "seq_poses" and a.pose.betas.shape == (T, 0)
    v = np.diff(a.pose.transl, axis=0)
    assert (v[:, 1] < 0).all() and np.abs(v[:, [0, 2]]).max() < 1e-6  # gravity now along -Y
    np.testing.assert_allclose(a.pose.global_orient, np.tile([-math.pi / 2, 0, 0], (T, 1)), atol=1e-6)
    np.testing.assert_allclose(a.pose.body_pose.reshape(T, 63), poses[:, 3:66], atol=1e-6)
    np.testing.assert_allclose(a.pose.right_hand_pose.reshape(T, 45), poses[:, 120:165], atol=1e-6)
    raw = load_amass(f1, z_up=False, with_betas=True)
    np.testing.assert_allclose(raw.pose.transl, trans)
    assert raw.pose.betas.shape == (T, 16)
    # named keys, SMPL-H 'mocap_framerate', resampled to 30
    f2 = tmp_path / "seq_named.npz"
    np.savez(f2, global_orient=poses[:, :3], body_pose=poses[:, 3:66].reshape(T, 21, 3), transl=trans,
             mocap_framerate=np.array(60.0))
    b = load_amass(f2, fps=30)
    assert b.fps == 30.0 and b.num_frames == (T - 1) // 2 + 1
    np.testing.assert_allclose(b.pose.body_pose, a.pose.body_pose[::2], atol=1e-5)
    np.testing.assert_allclose(b.pose.transl, a.pose.transl[::2], atol=1e-6)
    f3 = tmp_path / "smplh.npz"
    np.savez(f3, poses=poses[:, :156], trans=trans)
    with pytest.raises(ValueError, match="fps"):
        load_amass(f3)
    assert load_amass(f3, fps=120).fps == 120.0
    # exact rotation about a known pelvis: a pelvis at the origin of a Z-up world stays put
    c = load_amass(f1, pelvis=[0.0, 0.0, 0.0])
    np.testing.assert_allclose(c.pose.transl, a.pose.transl, atol=1e-6)


def test_load_amass_bad_shapes(tmp_path):
    f = tmp_path / "bad.npz"
    np.savez(f, poses=np.zeros((4, 100)), trans=np.zeros((4, 3)), mocap_frame_rate=np.array(30.0))
    with pytest.raises(ValueError, match="165"):
        load_amass(f)
    np.savez(f, global_orient=np.zeros((4, 3)), body_pose=np.zeros((4, 20, 3)), mocap_frame_rate=np.array(30.0))
    with pytest.raises(ValueError, match="body_pose"):
        load_amass(f)
    np.savez(f, global_orient=np.zeros((4, 3)), transl=np.zeros((5, 3)), mocap_frame_rate=np.array(30.0))
    with pytest.raises(ValueError, match="batch size"):
        load_amass(f)
    np.savez(f, gender=np.array("male"))
    with pytest.raises(ValueError, match="no pose fields"):
        load_amass(f)
    with pytest.raises(FileNotFoundError):
        load_amass(tmp_path / "missing.npz")


# ---- sampler ------------------------------------------------------------------------------------
def test_sample_poses_deterministic_and_within_limits(body):
    a, b = sample_poses(64, seed=3), sample_poses(64, seed=3)
    np.testing.assert_array_equal(a.body_pose, b.body_pose)
    assert not np.allclose(a.body_pose, sample_poses(64, seed=4).body_pose)
    assert a.body_pose.shape == (64, 21, 3) and a.body_pose.dtype == np.float32
    np.testing.assert_array_equal(a.global_orient, 0)
    names = sorted(motions._BP, key=motions._BP.get)
    euler = Rotation.from_rotvec(a.body_pose.reshape(-1, 3).astype(np.float64)).as_euler("XYZ").reshape(64, 21, 3)
    for k, name in enumerate(names):
        if name.endswith("elbow"):  # flexion beyond pi/2 has a second Euler solution; checked below
            continue
        lim = POSE_LIMITS[name]
        assert (euler[:, k] >= lim[:, 0] - 1e-4).all() and (euler[:, k] <= lim[:, 1] + 1e-4).all(), name
        wide = lim[:, 1] - lim[:, 0] > 0.2
        assert (euler[:, k, wide].std(0) > 0.05).all(), name  # actually spread over the range
    knees = a.body_pose[:, [motions._BP["left_knee"], motions._BP["right_knee"]]]
    assert (knees[..., 0] >= 0).all() and (knees[..., 0] <= 2.3 + 1e-5).all()
    np.testing.assert_allclose(knees[..., 1:], 0, atol=1e-6)  # flexion only
    le, re = a.body_pose[:, motions._BP["left_elbow"]], a.body_pose[:, motions._BP["right_elbow"]]
    assert (le[:, 1] <= 1e-6).all() and (re[:, 1] >= -1e-6).all()
    np.testing.assert_allclose(le[:, [0, 2]], 0, atol=1e-6)
    np.testing.assert_array_equal(sample_poses(3, seed=0, scale=0.0).body_pose, 0)
    small = sample_poses(64, seed=3, scale=0.5)
    assert np.linalg.norm(small.body_pose, axis=-1).max() < np.linalg.norm(a.body_pose, axis=-1).max()
    # the samples are valid input to the body model
    J = body.forward_pose(sample_poses(16, seed=1)).joints.numpy()
    assert np.isfinite(J).all()
    with pytest.raises(ValueError):
        sample_poses(0)
    with pytest.raises(ValueError):
        sample_poses(4, scale=2.0)


# ---- splits -------------------------------------------------------------------------------------
def test_split_by_motion():
    names = list_clips()
    train, test = split_clips(names)
    assert set(test) == set(DEFAULT_TEST_CLIPS) and len(DEFAULT_TEST_CLIPS) == 4
    assert not set(train) & set(test) and sorted(train + test) == sorted(names)
    assert any(n.startswith("walker/") for n in test) and any("dance" in n for n in test)
    assert any("kick" in n for n in test) and any("getup" in n for n in test)
    tr, te = split_clips(["walk", "run", "walk"], test=["run"])
    assert tr == ["walk"] and te == ["run"]
    with pytest.raises(ValueError, match="moonwalk"):
        split_clips(names, test=["moonwalk"])


def test_motion_errors_carry_field_and_code_to_the_jobs_api(tmp_path):
    """load_amass's errors say what is at fault (field, code) and the jobs API answers with them, whatever the
    wording: no frame rate -> 422 on fps; not a readable file -> 400 unreadable_motion."""
    import numpy as np
    import pytest

    from closet.animation import AnimationError
    from closet.model.body.sequence import MotionError, load_amass
    from closet.service.jobs_upload import _motion_error

    no_rate = tmp_path / "clip.npz"
    np.savez(no_rate, poses=np.zeros((3, 165), np.float32), trans=np.zeros((3, 3), np.float32))
    with pytest.raises(MotionError) as ei:
        load_amass(no_rate)
    assert ei.value.field == "fps" and ei.value.code == "invalid_motion"
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(MotionError) as eb:
        load_amass(broken)
    assert eb.value.code == "unreadable_motion"
    for exc, status, field, code in ((ei.value, 422, "fps", "invalid_motion"), (eb.value, 400, "body", "unreadable_motion")):
        api = _motion_error(AnimationError(str(exc), field=exc.field, code=exc.code), "clip.npz")
        assert (api.status, api.field, api.code) == (status, field, code)
