"""Synthetic data: garments, quasi-static cloth, scans, the packed format and the pipeline.

All on the decimated Anny body (1,229 vertices) with ~600-vertex garments and a few frames, seeded.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from closet.model.body import load_body_model
from closet.model.body.pose import SMPLXPose
from closet.model.data.cloth import ClothConfig, ClothSolver, frame_stats, inside_fraction, stretch_stats
from closet.model.data.garments import Garment, MeshProximity, boundary_loops, build_garment
from closet.model.data.packed import PackedDataset, dataset_info, list_outfits, read_frame, scan_names, write_frame
from closet.model.data.scan import ScanPart, covered, make_scan
from closet.model.data.synth import ClipJob, SynthConfig, frame_name, run_synth

NV = 600


@pytest.fixture(scope="module")
def body():
    torch.set_num_threads(1)
    return load_body_model("anny-10pc")


@pytest.fixture(scope="module")
def garments(body):
    return {name: build_garment(name, body, NV) for name in ("skirt", "tshirt", "trousers")}


def stepping_poses(T: int = 5) -> SMPLXPose:
    """Zero pose -> a long step (left leg forward, right leg back, knees bent, arms down) in T frames."""
    p = SMPLXPose.zeros(T)
    w = np.linspace(0.0, 1.0, T, dtype=np.float32)
    bp = p.body_pose  # (T,21,3): 0 l_hip, 1 r_hip, 3 l_knee, 4 r_knee, 15 l_shoulder, 16 r_shoulder
    bp[:, 0, 0] = -0.7 * w
    bp[:, 1, 0] = 0.45 * w
    bp[:, 3, 0] = 0.5 * w
    bp[:, 4, 0] = 0.3 * w
    bp[:, 15, 2] = -1.2 * w
    bp[:, 16, 2] = 1.2 * w
    return p


def rest_output(body):
    return body.forward(torch.eye(3).expand(1, body.num_joints, 3, 3).contiguous())


# ----------------------------------------------------------------------------------------------------------
# garments
# ----------------------------------------------------------------------------------------------------------
def test_garments_build_deterministically_with_sane_sizes(body, garments):
    prox = MeshProximity(body.rest_vertices.numpy(), body.faces.numpy())
    loops = {"skirt": 2, "tshirt": 4, "trousers": 3}
    for name, g in garments.items():
        again = build_garment(name, body, NV)
        assert np.array_equal(g.vertices, again.vertices) and np.array_equal(g.faces, again.faces)
        assert np.array_equal(g.weights, again.weights)
        assert 0.8 * NV <= g.num_vertices <= 1.3 * NV, (name, g.num_vertices)
        assert g.vertices.dtype == np.float32 and g.faces.min() >= 0 and g.faces.max() < g.num_vertices
        assert len(boundary_loops(g.faces)) == loops[name], name
        assert len(g.pin_indices) >= 8 and np.all(np.abs(g.pin_bary.sum(1) - 1) < 1e-5)
        assert np.allclose(g.weights.sum(1), 1.0, atol=1e-5) and g.weights.shape == (g.num_vertices, body.num_joints)
        _, _, _, sd = prox.query(g.vertices)
        assert (sd > 0).all(), f"{name}: rest garment inside the body"
        assert np.median(sd) > 0.01, name  # loose: > 1 cm off the skin on average
    skirt = garments["skirt"]
    hem = skirt.vertices[skirt.vertices[:, 1] < skirt.vertices[:, 1].min() + 0.01]
    hips = body.rest_vertices.numpy()
    hips = hips[(np.abs(hips[:, 1]) < 0.05) & (np.abs(hips[:, 0]) < 0.3)]  # hands hang at x > 0.4
    assert np.ptp(hem[:, 0]) > np.ptp(hips[:, 0]) + 0.1  # the hem is wider than the hips
    assert 0.5 < np.ptp(skirt.vertices[:, 1]) < 0.6


def test_garment_save_load_round_trip(tmp_path, garments):
    g = garments["tshirt"]
    h = Garment.load(g.save(tmp_path / "g.npz"))
    for k in ("vertices", "faces", "pin_indices", "pin_face", "pin_bary", "pin_offset", "weights"):
        assert np.array_equal(getattr(g, k), getattr(h, k)), k
    assert h.params == g.params and h.pin_stiffness == g.pin_stiffness


# ----------------------------------------------------------------------------------------------------------
# cloth
# ----------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stepping(body):
    with torch.no_grad():
        return body.forward_pose(stepping_poses())


@pytest.fixture(scope="module")
def skirt_solve(body, garments, stepping):
    solver = ClothSolver(garments["skirt"], body.faces, ClothConfig())
    X, info = solver.solve_sequence(stepping.vertices, stepping.joint_transforms)
    return solver, X, info


def test_cloth_stretch_small_and_outside_the_body(body, garments, stepping, skirt_solve):
    for name in ("skirt", "tshirt", "trousers"):
        if name == "skirt":
            solver, X, _ = skirt_solve
        else:
            solver = ClothSolver(garments[name], body.faces, ClothConfig())
            X, _ = solver.solve_sequence(stepping.vertices, stepping.joint_transforms)
        assert torch.isfinite(X).all()
        x = X[-1]
        st = stretch_stats(x.numpy(), garments[name])
        assert st["stretch_mean"] < 0.05, (name, st)
        inside = inside_fraction(x.numpy(), stepping.vertices[-1].numpy(), body.faces.numpy())
        assert inside < 0.01, (name, inside)
        if solver.hard_pins:  # pinned vertices sit exactly at their attachments
            assert torch.allclose(x[solver.pins], solver.pin_targets(_posed(stepping, body, -1)), atol=1e-5)


def _posed(out, body, t):
    from closet.model.data.cloth import PosedBody

    return PosedBody(out.vertices[t], body.faces)


def test_cloth_is_deterministic(body, garments, stepping, skirt_solve):
    _, X, _ = skirt_solve
    Y, _ = ClothSolver(garments["skirt"], body.faces, ClothConfig()).solve_sequence(stepping.vertices, stepping.joint_transforms)
    assert torch.equal(X, Y)


def test_cloth_is_pose_dependent(body, garments, stepping, skirt_solve):
    g = garments["skirt"]
    solver, X, _ = skirt_solve
    rest = rest_output(body)
    xr, _ = solver.solve_sequence(rest.vertices, rest.joint_transforms)
    st_rest = frame_stats(xr[0], solver.skinned(rest.joint_transforms[0]), g, rest.vertices[0], body.faces)
    st_step = frame_stats(X[-1], solver.skinned(stepping.joint_transforms[-1]), g, stepping.vertices[-1], body.faces)
    # between stepping legs the solved skirt is centimetres away from the simply skinned one
    assert st_step["dist_p95"] > 0.04, st_step
    assert st_step["dist_p95"] > 2.0 * st_rest["dist_p95"], (st_rest, st_step)
    assert st_step["dist_mean"] > 1.5 * st_rest["dist_mean"], (st_rest, st_step)


def test_cloth_hem_falls_within_a_few_frames(body, garments):
    """A skirt left sticking out behind a standing body (as after getting up from the floor) hangs again
    within a few frames with the equilibrium test (``settle_tol``: up to ``max_substeps`` substeps, about 4 cm
    of fall, per frame); with the fixed two substeps its hem falls at most ``2 g h^2`` (5 mm) per frame, so the
    shape depends on the motion's history for seconds. Without friction, which isolates the equilibrium test;
    with the default friction the skirt drapes on the buttocks on its way down and still falls, more slowly."""
    from scipy.spatial.transform import Rotation

    g = garments["skirt"]
    T = 12
    with torch.no_grad():
        so = body.forward_pose(SMPLXPose.zeros(T))
    v, A = so.vertices, so.joint_transforms
    settled = ClothSolver(g, body.faces, ClothConfig(friction=0.0)).solve_sequence(v[:1], A[:1])[0][0]
    top = settled[:, 1].max()
    pivot = settled[settled[:, 1] > top - 0.02].mean(0)  # the waistband
    R = torch.as_tensor(Rotation.from_rotvec([-1.3, 0.0, 0.0]).as_matrix(), dtype=settled.dtype)  # swung back
    swung = (settled - pivot) @ R.T + pivot
    hem = {}
    tol = ClothConfig().settle_tol
    for key, cfg in (("fixed", ClothConfig(settle_tol=0.0, friction=0.0)), ("settle", ClothConfig(friction=0.0)),
                     ("friction", ClothConfig())):
        x, info = ClothSolver(g, body.faces, cfg).solve_sequence(v, A, init=(swung, A[0]))
        hem[key] = ([round(float(f[:, 1].min()), 3) for f in x], [i["substeps"] for i in info])
    low = float(settled[:, 1].min())
    (fixed, n_fixed), (settle, n_settle), (rubbed, _) = hem["fixed"], hem["settle"], hem["friction"]
    assert tol > 0 and set(n_fixed) == {ClothConfig().substeps} and max(n_settle) > ClothConfig().substeps
    assert settle[-1] - low < 0.03, (hem, low)  # hanging: within 3 cm of the settled hem
    assert fixed[-1] - low > 0.1, (hem, low)  # still sticking out
    assert rubbed[0] - rubbed[-1] > 0.1 and rubbed[-2] > rubbed[-1], (hem, low)  # falls by over 10 cm, still falling
    assert rubbed[-1] > settle[-1] + 0.005, (hem, low)  # more slowly than without friction (9 mm higher at the end)


def test_friction_keeps_a_trouser_leg_on_a_raised_leg(body, garments):
    """Lying on the back with the legs raised and the knees bent, gravity runs along the thighs towards the
    waist: without friction the trouser legs slide down them frame after frame and the hem rides up the shins
    (what took the legs out of the trousers on getup_faceup); with the default friction they stay."""
    from closet.model.data.check import posed_joints

    T = 12
    p = SMPLXPose.zeros(T)
    w = np.minimum(np.arange(T) / 4, 1).astype(np.float32)
    p.global_orient[:, 0] = -np.pi / 2 * w  # onto the back
    p.body_pose[:, 0, 0] = p.body_pose[:, 1, 0] = -1.9 * w  # hips flexed: thighs up
    p.body_pose[:, 3, 0] = p.body_pose[:, 4, 0] = 1.6 * w  # knees bent
    with torch.no_grad():
        out = body.forward_pose(p)
    names = list(body.joint_names)
    hip, knee, ankle = (names.index(f"mixamorig:Left{j}") for j in ("UpLeg", "Leg", "Foot"))
    g = garments["trousers"]
    leg = np.isin(g.weights.argmax(1), [hip, knee])  # the left trouser leg

    def reach(x, t):
        """How far down the shin the trouser leg goes: 0 at the knee, 1 at the ankle."""
        j = posed_joints(out.joint_transforms[t].double().numpy(), body.rest_joints.double().numpy())
        shin = j[ankle] - j[knee]
        return float(((x[leg].double().numpy() - j[knee]) @ shin).max() / (shin @ shin))

    got, stretch = {}, {}
    for key, cfg in (("none", ClothConfig(friction=0.0)), ("held", ClothConfig(friction=0.5, friction_release=0.0)),
                     ("released", ClothConfig(friction=0.5, friction_release=1.5))):
        X, _ = ClothSolver(g, body.faces, cfg).solve_sequence(out.vertices, out.joint_transforms)
        got[key] = [reach(X[t], t) for t in range(T)]
        stretch[key] = stretch_stats(X[-1].numpy(), g)["stretch_p99"]
    slid, held = got["none"], got["held"]
    assert held[-1] - slid[-1] > 0.08, got  # about 5 cm of shin on this small body
    assert slid[4] - slid[-1] > 0.02, got  # still sliding after the pose is reached (frame 4)
    assert abs(held[4] - held[-1]) < 0.015, got  # at rest
    # friction holds vertices wherever they lie, also where the tube's edges are pulled to 1.7x their length
    # (stretch p99 0.72 against 0.27 without friction); releasing the taut ones keeps the hold (the hem
    # reaches as far down the shin) and takes the stretch back to 0.39
    assert abs(got["released"][-1] - held[-1]) < 0.01, got
    assert stretch["held"] > 0.6 and stretch["released"] < 0.5 and stretch["none"] < 0.35, stretch


def test_reskin_warm_start_is_exact_for_rigid_motion(body, garments):
    solver = ClothSolver(garments["trousers"], body.faces)
    p = SMPLXPose.zeros(2)
    p.body_pose[1, 0, 0] = -0.5
    with torch.no_grad():
        out = body.forward_pose(p)
        x0 = solver.skinned(out.joint_transforms[0])
        x1 = solver.reskin(x0, out.joint_transforms[0], out.joint_transforms[1])
    assert torch.allclose(x1, solver.skinned(out.joint_transforms[1]), atol=1e-5)


# ----------------------------------------------------------------------------------------------------------
# scans
# ----------------------------------------------------------------------------------------------------------
def test_scan_points_normals_labels_and_covered_skin(body, garments, stepping, skirt_solve):
    g = garments["skirt"]
    _, X, _ = skirt_solve
    bv, bf = stepping.vertices[-1].numpy(), body.faces.numpy()
    part = ScanPart(X[-1].numpy(), g.faces, g.label, g.cover_distance)
    sc = make_scan(bv, bf, [part], num_points=6000, seed=3)
    assert sc.points.shape == (6000, 3) and sc.normals.shape == (6000, 3) and sc.labels.shape == (6000,)
    assert sc.points.dtype == np.float32
    assert np.allclose(np.linalg.norm(sc.normals, axis=1), 1.0, atol=1e-5)
    assert set(np.unique(sc.labels).tolist()) == {0, g.label}
    assert sc.info["body_covered"] > 0
    skin = sc.labels == 0
    assert not covered(sc.points[skin], sc.normals[skin], [part]).any()  # no kept skin point lies under the skirt
    # garment normals point away from the body
    prox = MeshProximity(bv, bf)
    _, _, q, _ = prox.query(sc.points[~skin])
    assert ((sc.points[~skin] - q) * sc.normals[~skin]).sum(1).mean() > 0
    again = make_scan(bv, bf, [part], num_points=6000, seed=3)
    assert np.array_equal(sc.points, again.points) and np.array_equal(sc.labels, again.labels)
    other = make_scan(bv, bf, [part], num_points=6000, seed=4)
    assert not np.array_equal(sc.points, other.points)


# ----------------------------------------------------------------------------------------------------------
# packed format
# ----------------------------------------------------------------------------------------------------------
def _random_frame(V: int, M: int, seed: int = 0) -> dict:
    r = np.random.default_rng(seed)
    n = r.normal(size=(M, 3)).astype(np.float32)
    return {
        "body_verts": r.normal(size=(V, 3)).astype(np.float32),
        "vtransf": r.normal(size=(V, 3, 3)).astype(np.float32),
        "scan_pc": r.normal(size=(M, 3)).astype(np.float32),
        "scan_n": n / np.linalg.norm(n, axis=1, keepdims=True),
    }


def test_packed_round_trip_is_exact(tmp_path, body):
    fr = _random_frame(body.num_vertices, 500)
    labels = np.random.default_rng(1).integers(0, 2, 500).astype(np.int16)
    gv = np.random.default_rng(2).normal(size=(77, 3)).astype(np.float32)
    pose = {k: getattr(SMPLXPose.zeros(1), k)[0] + 0.1 for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "transl")}
    path = write_frame(tmp_path / "skirt" / "train" / "walk_0000.npz", **fr, scan_name="walk_0000", scan_labels=labels,
                       garment_verts=gv, body_model="anny-10pc", pose=pose, pelvis=np.ones(3))
    assert not list(path.parent.glob(".*tmp"))  # the temporary file is gone
    back = read_frame(path)
    for k, v in fr.items():
        assert back[k].dtype == np.float32 and np.array_equal(back[k], v), k
    assert np.array_equal(back["scan_labels"], labels) and np.array_equal(back["garment_verts"], gv)
    assert back["scan_name"] == "walk_0000" and back["body_model"] == "anny-10pc"
    for k, v in pose.items():
        assert np.array_equal(back[k], v.astype(np.float32)), k
    ds = PackedDataset(tmp_path, "skirt", "train", body_model=body)
    assert len(ds) == 1 and ds.scan_names() == ["walk_0000"]
    item = ds[0]
    assert torch.equal(item["body_verts"], torch.from_numpy(fr["body_verts"]))
    assert torch.equal(item["vtransf"], torch.from_numpy(fr["vtransf"]))
    assert torch.equal(item["scan_pc"], torch.from_numpy(fr["scan_pc"])) and item["scan_name"] == "walk_0000"
    sub = PackedDataset(tmp_path, "skirt", "train", num_scan_points=200, seed=0)[0]
    assert sub["scan_pc"].shape == (200, 3) and sub["scan_labels"].shape == (200,)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=1)))
    assert batch["body_verts"].shape == (1, body.num_vertices, 3)
    assert list_outfits(tmp_path) == ["skirt"] and scan_names(tmp_path, "skirt", "train") == ["walk_0000"]
    assert dataset_info(tmp_path)["skirt"]["train"] == 1


def test_reader_accepts_real_resynth_files_and_refuses_a_vertex_count_mismatch(tmp_path, body):
    """A ReSynth-like folder: SMPL-X bodies (10,475 vertices), only POP's keys (plus a UV posmap we ignore)."""
    d = tmp_path / "rp_felice_posed_004" / "test"
    d.mkdir(parents=True)
    for i in range(2):
        fr = _random_frame(10475, 300, seed=i)
        np.savez(d / f"felice_{i:03d}.npz", **fr, scan_name=np.array(f"felice_{i:03d}"),
                 posmap256=np.zeros((256, 256, 3), np.float32))
    ds = PackedDataset(tmp_path, "rp_felice_posed_004", "test")
    assert len(ds) == 2
    item = ds[1]
    assert item["body_verts"].shape == (10475, 3) and item["vtransf"].shape == (10475, 3, 3)
    assert item["scan_name"] == "felice_001" and "posmap256" not in item and "scan_labels" not in item
    with pytest.raises(ValueError) as exc:
        PackedDataset(tmp_path, "rp_felice_posed_004", "test", body_model=body)
    msg = str(exc.value)
    assert "felice_000.npz" in msg and "10475" in msg and str(body.num_vertices) in msg
    with pytest.raises(FileNotFoundError, match="rp_felice_posed_004"):
        PackedDataset(tmp_path, "nope", "test")


# ----------------------------------------------------------------------------------------------------------
# pipeline
# ----------------------------------------------------------------------------------------------------------
def _tiny_cfg(out) -> SynthConfig:
    return SynthConfig(outfit="skirt", out=str(out), body="anny-10pc", points=1500, garment_verts=500, seed=0,
                       transition_frames=3, inside_every=2)


def test_pipeline_writes_canonical_frames_and_is_resumable(tmp_path, body):
    poses = stepping_poses(4)
    poses.global_orient[:, 1] = np.linspace(0, 0.8, 4)  # turning: global orientation to remove
    poses.transl[:, 2] = np.linspace(0, 0.3, 4)
    jobs = [ClipJob("step", "train", poses), ClipJob("walker/step_back", "test", stepping_poses(3))]
    cfg = _tiny_cfg(tmp_path)
    meta = run_synth(cfg, jobs=jobs, progress=False)
    assert meta["last_run"]["written"] == 7
    assert meta["frames"] == {"train": 4, "test": 3} and meta["splits"]["test"] == ["walker/step_back"]
    root = tmp_path / "skirt"
    assert sorted(p.name for p in (root / "test").iterdir()) == [f"walker-step_back_{t:04d}.npz" for t in range(3)]
    pd = meta["pose_dependence"]
    assert pd["stretch_mean"] < 0.05 and pd["inside"] < 0.01 and pd["dist_p95"] > 0.01
    on_disk = json.loads((root / "meta.json").read_text())
    assert on_disk["garment"]["vertices"] == meta["garment"]["vertices"]

    # canonical frame: pelvis at the origin, global orientation removed -> same as posing without it
    fr = read_frame(root / "train" / f"{frame_name('step', 3)}.npz")
    p0 = stepping_poses(4)[3]
    with torch.no_grad():
        ref = body.forward_pose(p0)
    expect = ref.vertices[0] - ref.joints[0, 0]
    assert np.allclose(fr["body_verts"], expect.numpy(), atol=1e-5)
    assert np.allclose(fr["vtransf"], body.vertex_frames(ref.joint_transforms)[0].numpy(), atol=1e-5)
    assert fr["scan_pc"].shape == (1500, 3) and fr["scan_labels"].shape == (1500,)
    assert np.allclose(fr["global_orient"], poses.global_orient[3]) and fr["body_model"] == "anny-10pc"
    g = Garment.load(root / "garment.npz")
    assert fr["garment_verts"].shape == (g.num_vertices, 3)

    # resumable: a second run writes nothing; a deleted last frame is regenerated from its predecessor
    before = {p.name: p.stat().st_mtime_ns for p in (root / "train").iterdir()}
    again = run_synth(cfg, jobs=jobs, progress=False)
    assert again["last_run"]["written"] == 0 and again["last_run"]["already_present"] == 7
    assert {p.name: p.stat().st_mtime_ns for p in (root / "train").iterdir()} == before
    last = root / "train" / f"{frame_name('step', 3)}.npz"
    old = read_frame(last)
    last.unlink()
    third = run_synth(cfg, jobs=jobs, progress=False)
    assert third["last_run"]["written"] == 1
    new = read_frame(last)
    # the uninterrupted solve carries each frame's garment as the file stores it (float32, canonical), so the
    # resumed solve starts from the same state: the regenerated frame is identical, not merely close
    for k in ("garment_verts", "scan_pc", "scan_n", "scan_labels"):
        assert np.array_equal(new[k], old[k]), (k, np.abs(new[k].astype(float) - old[k]).max())
    assert np.array_equal(new["body_verts"], old["body_verts"])

    # other cloth settings would mix two solves in one clip: refused, nothing written
    other = SynthConfig.from_dict({**cfg.to_dict(), "cloth": {**cfg.cloth.to_dict(), "friction": 0.0}})
    last.unlink()
    with pytest.raises(ValueError, match=r"other cloth settings: friction 0.5 \(on disk\) vs 0.0"):
        run_synth(other, jobs=jobs, progress=False)
    assert not last.exists()


def test_each_outfit_is_solved_with_its_own_friction_release():
    from closet.model.data.garments import FRICTION_RELEASE

    assert FRICTION_RELEASE["skirt"] == 0.0 and FRICTION_RELEASE["trousers"] > 1.0
    for outfit in ("skirt", "tshirt", "trousers"):
        cfg = SynthConfig(outfit=outfit)
        assert cfg.cloth.friction_release == FRICTION_RELEASE[outfit] and cfg.cloth.friction == ClothConfig().friction
        assert SynthConfig.from_dict(cfg.to_dict()) == cfg
    assert SynthConfig(outfit="trousers", cloth=ClothConfig()).cloth.friction_release == 0.0  # given settings rule
    # a dataset's meta.json from before the release records none: its solve had none
    old = SynthConfig(outfit="trousers").to_dict()
    del old["cloth"]["friction_release"]
    assert SynthConfig.from_dict(old).cloth.friction_release == 0.0


def test_pipeline_with_motion_clips_and_cli(tmp_path):
    motions = pytest.importorskip("closet.model.data.motions")
    try:
        motions.load_deepmimic("walk", fps=30.0)
    except (FileNotFoundError, ImportError, ValueError) as exc:  # pragma: no cover - pybullet missing
        pytest.skip(f"DeepMimic clips unavailable: {exc}")
    from typer.testing import CliRunner

    from closet.cli.data import app

    runner = CliRunner()
    res = runner.invoke(app, ["synth", "--outfit", "tshirt", "--out", str(tmp_path), "--body", "anny-10pc", "--clips",
                              "walk,spinkick", "--max-frames-per-clip", "2", "--points", "1200", "--garment-verts", "500",
                              "--friction", "0", "--friction-release", "2", "--no-progress"])
    assert res.exit_code == 0, res.output
    cloth = json.loads((tmp_path / "tshirt" / "meta.json").read_text())["config"]["cloth"]
    assert cloth["friction"] == 0.0 and cloth["friction_release"] == 2.0
    bad = runner.invoke(app, ["synth", "--out", str(tmp_path), "--friction", "-1"])
    assert bad.exit_code != 0 and "friction" in bad.output
    bad = runner.invoke(app, ["synth", "--out", str(tmp_path), "--friction-release", "0.8"])
    assert bad.exit_code != 0 and "frees every vertex" in bad.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["written"] == 4 and summary["frames"] == {"train": 2, "test": 2}  # spinkick is a test motion
    assert scan_names(tmp_path, "tshirt", "test") == ["spinkick_0000", "spinkick_0001"]
    png = tmp_path / "preview.png"
    res = runner.invoke(app, ["render", "--root", str(tmp_path), "--outfit", "tshirt", "--split", "train", "--frames", "2",
                              "--size", "128", "--out", str(png)])
    assert res.exit_code == 0, res.output
    from PIL import Image

    im = Image.open(png)
    assert im.size[0] == 4 * 96 and im.size[1] == 128
    assert np.asarray(im).std() > 10  # not blank
