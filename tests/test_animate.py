"""Animation: motion inputs, resumable deterministic runs, sequence outputs (npz, PC2 with its base mesh,
animated GLB, USD, PLY) in the caller's axes and on the floor, temporal statistics, previews, the CLI
(killed with SIGKILL and resumed) and the Ray executor. The outputs are read back by independent readers:
struct for PC2, pygltflib/trimesh and the Khronos validator for glTF, pxr (usd-core) for USD."""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import gltf_validator
from test_service_http import service_bundle_dir

from closet.animation import (
    AnimateOptions,
    AnimationError,
    animate,
    body_vertices,
    decode_pc2,
    load_motion,
    read_state,
    render_preview,
    sequence_stats,
)
from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose
from closet.model.body.sequence import Motion, load_amass, loop_motion, save_amass
from closet.model.data.ply import read_ply_points

SEED = 7
REPO = Path(__file__).resolve().parents[1]


def _z_up(p: np.ndarray) -> np.ndarray:
    """Body (Y-up) coordinates in AMASS's Z-up world, written out independently of ops.axes: (x, -z, y)."""
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(service_bundle_dir(tmp_path_factory))


def _walk(T: int = 9, fps: float = 30.0, seed: int = SEED) -> Motion:
    """A seeded walking-like motion whose root turns and travels (Y-up)."""
    rng = np.random.default_rng(seed)
    p = SMPLXPose.zeros(T)
    t = np.arange(T) / fps
    p.body_pose[:, 0, 0] = 0.5 * np.sin(2 * np.pi * t)  # hips swing
    p.body_pose[:, 1, 0] = -0.5 * np.sin(2 * np.pi * t)
    p.body_pose[:, 3, 0] = 0.4 * (1 + np.sin(2 * np.pi * t))  # knees
    p.body_pose += rng.normal(size=p.body_pose.shape).astype(np.float32) * 0.02
    p.global_orient[:, 1] = 0.3 * t  # turning
    p.transl[:, 2] = 1.2 * t  # travelling forward
    return Motion("walk", fps, p)


def _amass(tmp_path, T: int = 9, name: str = "walk.npz") -> Path:
    return save_amass(_walk(T), tmp_path / name)


# ---- inputs ------------------------------------------------------------------------------------------
def test_amass_files_round_trip_and_resample(tmp_path):
    m = _walk(9)
    path = save_amass(m, tmp_path / "a.npz")
    with np.load(path) as z:
        assert z["poses"].shape == (9, 165) and float(z["mocap_framerate"]) == 30.0
    back = load_amass(path)  # Z-up on disk, Y-up again after loading
    for k in ("global_orient", "body_pose", "transl"):
        np.testing.assert_allclose(getattr(back.pose, k), getattr(m.pose, k), atol=1e-5)
    # AMASS turns Z-up about the body's rest pelvis: with the pelvis the round trip is exact, and the file's
    # trans differs from the origin-turned one by (I - R) j0
    j0 = np.array([0.01, 0.9, 0.02])
    about = save_amass(m, tmp_path / "p.npz", pelvis=j0)
    back_p = load_amass(about, pelvis=j0)
    np.testing.assert_allclose(back_p.pose.transl, m.pose.transl, atol=1e-5)
    with np.load(path) as a, np.load(about) as b:
        R = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # +90 degrees about x: Y-up -> Z-up
        np.testing.assert_allclose(b["trans"] - a["trans"], np.broadcast_to(R @ j0 - j0, a["trans"].shape), atol=1e-5)
    half = load_amass(path, fps=15)
    assert half.num_frames == 5 and half.fps == 15
    np.testing.assert_allclose(half.pose.transl[2], m.pose.transl[4], atol=1e-5)  # every 2nd frame exactly
    looped = loop_motion(m, 1.0)
    assert looped.num_frames == 31
    d = m.pose.transl[8] - m.pose.transl[0]
    d[1] = 0
    np.testing.assert_allclose(looped.pose.transl[8], m.pose.transl[0] + d, atol=1e-6)  # cycle 2 starts moved on


def test_load_motion_inputs_and_errors(tmp_path, bundle):
    V = bundle.body.num_vertices
    m = load_motion(_amass(tmp_path), bundle, fps=30)
    assert m.kind == "pose" and m.num_frames == 9
    verts, _ = bundle.pose_to_body(m.pose)
    np.save(tmp_path / "v.npy", verts)
    mv = load_motion(tmp_path / "v.npy", bundle, fps=30)
    assert mv.kind == "vertices" and mv.vertices.shape == (9, V, 3)
    np.savez(tmp_path / "v.npz", vertices=verts, fps=np.float32(60))
    assert load_motion(tmp_path / "v.npz", bundle, fps=30).num_frames == 5  # 60 -> 30 fps
    np.testing.assert_allclose(load_motion(tmp_path / "v.npz", bundle, fps=30).vertices[1], verts[2], atol=1e-6)
    cases = {
        "garbage.npz": (b"not a zip at all", "not a readable .npz"),
        "shape.npy": (None, re.escape(f"shape (T,{V},3)")),
        "nan.npy": (None, "frame 3 has NaN"),
        "mm.npy": (None, "the body spans"),
    }
    (tmp_path / "garbage.npz").write_bytes(cases["garbage.npz"][0])
    np.save(tmp_path / "shape.npy", np.zeros((4, V + 1, 3), np.float32))
    bad = verts.copy()
    bad[3, 10] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    np.save(tmp_path / "mm.npy", verts * 1000)  # millimetres
    for name, (_, msg) in cases.items():
        with pytest.raises(AnimationError, match=msg):
            load_motion(tmp_path / name, bundle, fps=30)
    np.savez(tmp_path / "nofps.npz", vertices=verts)
    with pytest.raises(AnimationError, match="no frame rate"):
        load_motion(tmp_path / "nofps.npz", bundle, fps=None)
    with pytest.raises(AnimationError, match="at most 5 are allowed"):
        load_motion(_amass(tmp_path), bundle, fps=30, max_frames=5)
    jaw = _walk(4)
    jaw.pose.jaw_pose[:] = 0.2
    with pytest.raises(AnimationError, match="jaw_pose"):
        load_motion(save_amass(jaw, tmp_path / "jaw.npz"), bundle)
    with pytest.raises(AnimationError, match="not a DeepMimic clip"):
        load_motion("no_such_clip", bundle)
    with pytest.raises(FileNotFoundError):
        load_motion(tmp_path / "missing.npz", bundle)
    obj = tmp_path / "pickle.npz"
    np.savez(obj, vertices=np.array([{"a": 1}], dtype=object))
    with pytest.raises(AnimationError, match="not a readable .npz"):
        load_motion(obj, bundle)


# ---- runs --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, bundle):
    tmp = tmp_path_factory.mktemp("anim")
    m = load_motion(_amass(tmp), bundle, fps=30)
    out = tmp / "run"
    st = animate(bundle, m, out, AnimateOptions(num_points=300, formats=("npz", "pc2", "glb", "ply")))
    return m, out, st


def test_run_outputs_match_the_bundle_frame_by_frame(run_dir, bundle):
    m, out, st = run_dir
    assert st.done and st.frames == 9 and set(st.outputs) == {"npz", "pc2", "glb", "ply"}
    with np.load(out / "sequence.npz") as z:
        pts, nrm, fps, up, offset = z["points"], z["normals"], float(z["fps"]), str(z["up"]), z["offset"]
    assert pts.shape == (9, 300, 3) and fps == 30.0
    assert up == "z" and not offset.any()  # an AMASS (Z-up) file comes back in its own Z-up world
    for t in (0, 4, 8):  # independent: the bundle called directly on that frame, turned Z-up by hand
        v, A = bundle.pose_to_body(m.pose[t])
        p, n = bundle.clothe(v, A, 300)
        np.testing.assert_array_equal(pts[t], _z_up(p[0]))
        np.testing.assert_array_equal(nrm[t], _z_up(n[0]))
    blob = (out / "sequence.pc2").read_bytes()  # PC2 decoded here with struct, not by the module's decoder
    sig, ver, M, start, rate, T = struct.unpack_from("<12siiffi", blob)
    assert (sig, ver, M, start, rate, T) == (b"POINTCACHE2\0", 1, 300, 0.0, 1.0, 9) and len(blob) == 32 + 9 * 300 * 12
    np.testing.assert_array_equal(np.frombuffer(blob, "<f4", offset=32).reshape(9, 300, 3), pts)
    np.testing.assert_array_equal(decode_pc2(blob), pts)
    import trimesh  # the base mesh the cache drives: frame 0, the same points in the same order

    base = trimesh.load(out / "sequence_base.ply", process=False)
    np.testing.assert_array_equal(np.asarray(base.vertices, np.float32), pts[0])
    ply_p, ply_n = read_ply_points(out / "ply" / "000004.ply")
    np.testing.assert_array_equal(ply_p, pts[4])
    meta = json.loads((out / "sequence.json").read_text())
    assert (meta["up"], meta["units"], meta["fps"], meta["frames"], meta["first_frame"]) == ("z", "metres", 30.0, 9, 0)
    assert meta["outputs"]["pc2"]["base"] == "sequence_base.ply" and "+Z up" in meta["outputs"]["pc2"]["axes"]
    assert "+Y up" in meta["outputs"]["glb"]["axes"]


def _gltf(path: Path):
    """The glTF document and a reader of its accessors (dense or sparse), by pygltflib."""
    pygltflib = pytest.importorskip("pygltflib")
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()
    sizes = {"SCALAR": 1, "VEC3": 3}

    def read(i: int) -> np.ndarray:
        a = g.accessors[i]
        k = sizes[a.type]
        if a.bufferView is None:
            x = np.zeros((a.count, k), np.float32)
        else:
            v = g.bufferViews[a.bufferView]
            x = np.frombuffer(blob, "<f4", count=a.count * k, offset=v.byteOffset + (a.byteOffset or 0)).reshape(-1, k).copy()
        if a.sparse is not None:
            iv, vv = g.bufferViews[a.sparse.indices.bufferView], g.bufferViews[a.sparse.values.bufferView]
            idx = np.frombuffer(blob, "<u4", count=a.sparse.count, offset=iv.byteOffset)
            x[idx] = np.frombuffer(blob, "<f4", count=a.sparse.count * k, offset=vv.byteOffset).reshape(-1, k)
        return x

    return g, read


def test_animated_glb_is_one_object_that_steps_through_every_frame(run_dir):
    _, out, _ = run_dir
    g, read = _gltf(out / "sequence.glb")
    with np.load(out / "sequence.npz") as z:
        pts = z["points"]
    ref = np.stack([pts[..., 0], pts[..., 2], -pts[..., 1]], -1)  # Z-up output in glTF's Y-up axes
    assert len(g.nodes) == 1 and len(g.meshes) == 1 and g.nodes[0].mesh == 0
    prim = g.meshes[0].primitives[0]
    assert prim.mode == 0 and len(prim.targets) == 8
    assert g.meshes[0].extras["targetNames"][3] == "frame000004"
    assert g.scenes[0].extras["closet_fps"] == 30.0 and g.scenes[0].extras["closet_frames"] == 9
    (anim,) = g.animations
    (ch,) = anim.channels
    s = anim.samplers[ch.sampler]
    assert (ch.target.node, ch.target.path, s.interpolation) == (0, "weights", "STEP")
    times, w = read(s.input)[:, 0], read(s.output).reshape(9, 8)
    np.testing.assert_allclose(times, np.arange(9) / 30, rtol=1e-6)
    base = read(prim.attributes.POSITION)
    np.testing.assert_array_equal(base, ref[0])
    for t in range(9):  # the frame shown at key t: the base plus the weighted morph targets
        shown = base + sum(w[t, k] * read(prim.targets[k]["POSITION"]) for k in range(8))
        np.testing.assert_allclose(shown, ref[t], atol=1e-6)
        assert w[t].sum() == (t > 0)
    import trimesh

    scene = trimesh.load(out / "sequence.glb")  # another reader sees one point cloud, frame 0
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(np.asarray(geom.vertices), ref[0], atol=1e-7)


def test_animated_glb_grows_linearly_with_frames():
    from closet.animation import encode_animated_glb

    rng = np.random.default_rng(SEED)

    def size(T):
        p = rng.normal(size=(T, 50, 3)).astype(np.float32)
        return len(encode_animated_glb(p, p / np.linalg.norm(p, axis=-1, keepdims=True), 30.0))

    s20, s40, s80 = size(20), size(40), size(80)
    per_frame_a, per_frame_b = (s40 - s20) / 20, (s80 - s40) / 40
    assert abs(per_frame_b / per_frame_a - 1) < 0.05, (s20, s40, s80)  # a T^2 term would double it


def test_glb_passes_the_khronos_validator(run_dir):
    cmd, env = gltf_validator()
    _, out, _ = run_dir
    r = subprocess.run(cmd + [str(out / "sequence.glb")], capture_output=True, text=True, env=env, timeout=120)
    report = json.loads(r.stdout)
    assert (report["errors"], report["warnings"], report["infos"]) == (0, 0, 0), report["messages"]


def test_usd_stage_holds_the_sequence(run_dir, bundle, tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    m, out, _ = run_dir
    st = animate(bundle, m, tmp_path / "usd", AnimateOptions(num_points=300, formats=("usd",)))
    assert st.outputs == {"usd": "sequence.usd"}
    with np.load(out / "sequence.npz") as z:
        pts, nrm = z["points"], z["normals"]
    stage = Usd.Stage.Open(str(tmp_path / "usd" / "sequence.usd"))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 30.0 and stage.GetFramesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 8.0)
    prims = [p for p in stage.Traverse() if p.IsA(UsdGeom.Points)]
    assert len(prims) == 1 and stage.GetDefaultPrim() == prims[0]
    g = UsdGeom.Points(prims[0])
    assert g.GetPointsAttr().GetTimeSamples() == [float(t) for t in range(9)]
    for t in (0, 5, 8):
        np.testing.assert_array_equal(np.asarray(g.GetPointsAttr().Get(t)), pts[t])
        np.testing.assert_array_equal(np.asarray(g.GetNormalsAttr().Get(t)), nrm[t])
    widths = np.asarray(g.GetWidthsAttr().Get())
    assert widths.shape == (300,) and 0 < widths[0] < 0.2 and g.GetWidthsInterpolation() == UsdGeom.Tokens.vertex
    assert list(g.GetIdsAttr().Get()) == list(range(300))
    lo, hi = np.asarray(g.GetExtentAttr().Get(5))
    assert (lo <= pts[5].min(0)).all() and (hi >= pts[5].max(0)).all()


def test_up_axis_and_floor(run_dir, bundle, tmp_path):
    """--up y gives the body's own axes; --floor puts the first frame's lowest body vertex at height 0 and
    moves every frame by the same vector (only along up)."""
    m, out, _ = run_dir
    st = animate(bundle, m, tmp_path / "yf", AnimateOptions(num_points=300, formats=("npz", "pc2"), up="y", floor=True))
    with np.load(tmp_path / "yf" / "sequence.npz") as z:
        pts, up, offset = z["points"], str(z["up"]), z["offset"]
    v0, _ = bundle.pose_to_body(m.pose[0])
    lift = -float(v0[0, :, 1].min())
    assert up == "y" and 0.5 < lift < 1.2
    np.testing.assert_allclose(offset, [0, lift, 0], atol=1e-6)
    for t in (0, 8):
        v, A = bundle.pose_to_body(m.pose[t])
        p, _ = bundle.clothe(v, A, 300)
        np.testing.assert_allclose(pts[t], p[0] + [0, lift, 0], atol=1e-6)
    assert abs(float((v0[0, :, 1] + lift).min())) < 1e-6  # the lowest body vertex on the floor
    assert st.placement["up"] == "y" and st.placement["floor"] is True
    meta = json.loads((tmp_path / "yf" / "sequence.json").read_text())
    assert meta["up"] == "y" and meta["floor"] is True and meta["offset_m"][1] == pytest.approx(lift, abs=1e-6)
    with pytest.raises(AnimationError, match="up must be one of") as e:
        animate(bundle, m, tmp_path / "bad", AnimateOptions(num_points=300, up="x"))
    assert (e.value.field, e.value.code) == ("up", "invalid_option")


def test_axes_conversion_is_exact_and_one_rotation():
    from closet.model.ops.axes import check_up, convert_up, up_rotation

    rng = np.random.default_rng(SEED)
    p = rng.normal(size=(5, 7, 3)).astype(np.float32)
    z = convert_up(p, "y", "z")
    np.testing.assert_array_equal(z, _z_up(p))
    np.testing.assert_array_equal(convert_up(z, "z", "y"), p)  # the round trip returns the same values
    np.testing.assert_allclose(p.reshape(-1, 3) @ up_rotation("y", "z").T, z.reshape(-1, 3), atol=1e-6)
    np.testing.assert_array_equal(up_rotation("z", "y") @ up_rotation("y", "z"), np.eye(3))
    assert np.linalg.det(up_rotation("y", "z")) == 1.0  # a rotation: no mirror image
    with pytest.raises(ValueError, match="up axis must be one of y, z"):
        check_up("x")


def test_runs_are_deterministic_resumable_and_refuse_other_runs(run_dir, bundle, tmp_path):
    m, out, _ = run_dir
    ref = (out / "sequence.npz").read_bytes()
    opts = AnimateOptions(num_points=300, formats=("npz", "pc2", "glb", "ply"))
    # an interrupted run: some frames missing, a stale temporary file, no sequence outputs yet
    part = tmp_path / "part"
    animate(bundle, m, part, opts)
    for t in (2, 5, 6):
        (part / "frames" / f"{t:06d}.npz").unlink()
    (part / "sequence.npz").unlink()
    (part / "frames" / ".000005.npz.123.tmp").write_bytes(b"half a frame")
    seen = []
    st = animate(bundle, m, part, opts, progress=lambda d, n: seen.append(d))
    assert st.stats["frames_this_run"] == 3 and seen[0] == 6 and seen[-1] == 9
    assert not list((part / "frames").glob(".*.tmp"))  # the killed run's temporary is cleared
    assert (part / "sequence.npz").read_bytes() == ref
    assert (part / "sequence.glb").read_bytes() == (out / "sequence.glb").read_bytes()
    # two workers give the same bytes
    two = tmp_path / "two"
    animate(bundle, m, two, AnimateOptions(num_points=300, formats=("npz",), workers=2))
    assert (two / "sequence.npz").read_bytes() == ref
    with pytest.raises(AnimationError, match="holds another run"):
        animate(bundle, m, out, AnimateOptions(num_points=301, formats=("npz",)))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("not mine")
    with pytest.raises(AnimationError, match="not an animation folder"):
        animate(bundle, m, tmp_path / "other", opts)
    with pytest.raises(AnimationError, match="num_points must be in"):
        animate(bundle, m, tmp_path / "n", AnimateOptions(num_points=10**7))
    with pytest.raises(AnimationError, match="unknown format"):
        animate(bundle, m, tmp_path / "f", AnimateOptions(formats=("mp3",)))


def test_clothing_follows_the_travelling_root(run_dir, bundle):
    """Root travel and turning are a rigid motion of the whole frame: frame 8 equals frame 8's pose with
    the root zeroed, moved rigidly (the canonical frame at work in a sequence)."""
    from scipy.spatial.transform import Rotation

    m, out, _ = run_dir
    with np.load(out / "sequence.npz") as z:
        p8 = z["points"][8]
    still = SMPLXPose(**{k: v.copy() for k, v in m.pose[8].as_dict().items()})  # [8] is a view
    go, tr = still.global_orient[0].astype(np.float64), still.transl[0].astype(np.float64)
    still.global_orient[:] = 0
    still.transl[:] = 0
    v, A = bundle.pose_to_body(still)
    p0, _ = bundle.clothe(v, A, 300)
    j0 = np.asarray(bundle.manifest["canonical"]["rest_root"])
    R = Rotation.from_rotvec(go).as_matrix()
    np.testing.assert_allclose(p8, _z_up((p0[0] - j0) @ R.T + j0 + tr), atol=1e-4)  # outputs in the file's Z-up


def test_temporal_statistics_against_a_direct_computation(run_dir, bundle):
    _, out, st = run_dir
    with np.load(out / "sequence.npz") as z:
        pts = z["points"].astype(np.float64)
    m, _, _ = run_dir
    acc = np.linalg.norm(pts[2:] - 2 * pts[1:-1] + pts[:-2], axis=-1) * 30.0**2
    assert st.stats["accel_clothed_mean"] == pytest.approx(acc.mean(), rel=1e-9)
    # quantiles come from a log-spaced histogram (bins 0.1 % wide), so they are that close, not exact
    assert st.stats["accel_clothed_p95"] == pytest.approx(np.percentile(acc, 95), rel=1e-3)
    from closet.model.body import load_body_model

    # the body from the pose by the torch body model, independently of the run's frames
    body = load_body_model("anny-10pc").forward_pose(m.pose).vertices.detach().numpy().astype(np.float64)
    acc_b = np.linalg.norm(body[2:] - 2 * body[1:-1] + body[:-2], axis=-1) * 30.0**2
    assert st.stats["accel_body_mean"] == pytest.approx(acc_b.mean(), rel=1e-6)
    assert st.stats["accel_body_p95"] == pytest.approx(np.percentile(acc_b, 95), rel=2e-3)
    assert st.stats["accel_ratio"] == pytest.approx(acc.mean() / acc_b.mean(), rel=1e-6)
    # the body is recomputed from the motion: the frame files hold the clothed points and normals only
    with np.load(out / "frames" / "000004.npz") as z:
        assert sorted(z.files) == ["normals", "points"]
    assert sequence_stats(out, 9, 30.0, lambda t: body_vertices(bundle, m, t))["accel_ratio"] == st.stats["accel_ratio"]
    assert 0 < st.stats["accel_ratio"] < 10


def test_preview_gif(run_dir, tmp_path):
    from PIL import Image

    _, out, _ = run_dir
    path = render_preview(out, tmp_path / "p.gif", size=(120, 160))
    im = Image.open(path)
    assert im.n_frames == 9 and im.size == (120, 160)
    im.seek(4)
    arr = np.asarray(im.convert("RGB"))
    assert (arr.min(-1) < 200).mean() > 0.02  # the body is drawn, not a blank frame
    with pytest.raises(AnimationError, match=".mp4 or .gif"):
        render_preview(out, tmp_path / "p.avi")


# ---- the CLI: SIGKILL mid-run, then the same command again ---------------------------------------------
def test_cli_resumes_after_sigkill_with_identical_bytes(tmp_path, bundle):
    motion = save_amass(_walk(40), tmp_path / "walk40.npz")
    cmd = [sys.executable, "-m", "closet.cli.animate", str(motion), "--bundle", str(bundle.path), "--num-points", "300",
           "--format", "npz", "--format", "pc2", "--no-progress"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    ref = tmp_path / "ref"
    subprocess.run(cmd + ["--out", str(ref)], check=True, capture_output=True, env=env, timeout=300)
    out = tmp_path / "killed"
    proc = subprocess.Popen(cmd + ["--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    t0 = time.time()
    while time.time() - t0 < 120 and len(list((out / "frames").glob("*.npz")) if (out / "frames").is_dir() else []) < 5:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    written = len(list((out / "frames").glob("*.npz")))
    assert 5 <= written < 40 and not (out / "sequence.npz").exists(), written
    r = subprocess.run(cmd + ["--out", str(out)], check=True, capture_output=True, text=True, env=env, timeout=300)
    summary = json.loads(r.stdout)
    assert summary["stats"]["frames_this_run"] == 40 - written
    for name in ("sequence.npz", "sequence.pc2"):
        assert (out / name).read_bytes() == (ref / name).read_bytes()
    assert read_state(out).done
    bad = subprocess.run([sys.executable, "-m", "closet.cli.animate", str(tmp_path / "nope.npz"), "--out",
                          str(tmp_path / "x"), "--bundle", str(bundle.path)], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "motion file not found" in bad.stderr


def test_ray_executor_matches_local(run_dir, bundle, tmp_path):
    pytest.importorskip("ray")
    m, out, _ = run_dir
    st = animate(bundle, m, tmp_path / "ray", AnimateOptions(num_points=300, formats=("npz",), workers=2, executor="ray"))
    assert st.done
    assert (tmp_path / "ray" / "sequence.npz").read_bytes() == (out / "sequence.npz").read_bytes()


def test_data_motion_writes_a_travelling_amass_walk(tmp_path):
    pytest.importorskip("pybullet")
    from typer.testing import CliRunner

    from closet.cli.main import app

    res = CliRunner().invoke(app, ["data", "motion", "walk", "--seconds", "2", "--out", str(tmp_path / "w.npz")])
    assert res.exit_code == 0, res.output
    info = json.loads(res.output)
    m = load_amass(tmp_path / "w.npz")
    assert m.num_frames == info["frames"] == 61 and m.fps == 30.0
    travel = m.pose.transl[-1] - m.pose.transl[0]
    assert 1.5 < np.linalg.norm(travel) < 2.5 and abs(travel[1]) < 0.05  # about 1 m/s over the ground (Y up)
    # real root heights, as AMASS has them: the file's trans is about 0.85 m up (Z), and the first frame's
    # lowest body vertex is on the floor (the torch body model, independently of the command)
    from closet.model.body import load_body_model

    with np.load(tmp_path / "w.npz") as z:
        assert 0.7 < float(np.median(z["trans"][:, 2])) < 1.0
    assert info["root_height_m"] == pytest.approx(float(np.median(np.load(tmp_path / "w.npz")["trans"][:, 2])), abs=1e-3)
    body = load_body_model("anny")
    pelvis = body.rest_joints[0].tolist()
    first = load_amass(tmp_path / "w.npz", pelvis=pelvis).pose[0]
    assert abs(float(body.forward_pose(first).vertices[0, :, 1].min())) < 1e-4
    assert CliRunner().invoke(app, ["data", "motion", "no_clip", "--out", str(tmp_path / "x.npz")]).exit_code != 0


def test_per_frame_poisson_meshes(run_dir, bundle, tmp_path):
    from closet.service import meshing

    if not meshing.available():
        pytest.skip("Poisson meshing (open3d) is not available here")
    import trimesh
    from scipy.spatial import cKDTree

    m, _, _ = run_dir
    short = type(m)(m.name, m.fps, pose=m.pose[0:3])
    st = animate(bundle, short, tmp_path / "mesh", AnimateOptions(num_points=2000, formats=("npz",), mesh=True))
    assert st.outputs["mesh"] == "mesh/"
    for t in range(3):
        mesh = trimesh.load(tmp_path / "mesh" / "mesh" / f"{t:06d}.ply", force="mesh")
        assert len(mesh.faces) > 100
        with np.load(tmp_path / "mesh" / "frames" / f"{t:06d}.npz") as z:  # the surface passes near the points
            d, _ = cKDTree(mesh.vertices).query(z["points"])
        assert np.median(d) < 0.02
