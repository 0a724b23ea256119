"""``closet eval`` of exported bundles: the ONNX graphs, driven from posed vertices as the service drives them,
score what the eager network they came from scores; bad requests are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from bundle_fixtures import NUM_POINTS, OUTFIT, SEED, random_pose
from typer.testing import CliRunner

from closet.export.bundle import load_bundle
from closet.model.ops.canonical import canonical_body
from closet.model.ops.sampling import sample_random, surface_points
from closet.model.train.evaluate import BundlePoints, NetworkPoints, evaluate


def canonical_frames(body, n: int = 3, offset: float = 0.02) -> dict:
    """Frames of random poses in the canonical frame the data is packed in, with 'scans' that are the body
    pushed out along its normals (the network is not trained on them; they only have to be the same for both)."""
    rng = np.random.default_rng(SEED)
    out = body.forward_pose(random_pose(rng, batch=n))
    v, A, _, _ = canonical_body(out.vertices, out.joint_transforms, body.rest_joints[0])
    g = torch.Generator().manual_seed(SEED)
    fi, b = sample_random(body.rest_vertices, body.faces, 3000, g)
    p, nrm = surface_points(v, body.faces, fi, b)
    return {"verts": v.float(), "vtransf": body.vertex_frames(A).float(), "scan": p + offset * nrm, "scan_n": nrm,
            "outfit": torch.zeros(n, dtype=torch.long), "names": [f"{OUTFIT}/clip_{i:04d}" for i in range(n)]}


@pytest.fixture(scope="module")
def frames(shared_bundle):
    with torch.no_grad():
        return canonical_frames(shared_bundle.body)


def test_bundle_scores_what_its_network_scores(shared_bundle, frames):
    body = shared_bundle.body
    net = evaluate(shared_bundle.model, body, frames, [OUTFIT], n_points=NUM_POINTS)
    points = BundlePoints({OUTFIT: load_bundle(shared_bundle.path)}, [OUTFIT], NUM_POINTS)
    onnx = evaluate(points, body, frames, [OUTFIT], n_points=NUM_POINTS)
    for key in ("chamfer", "normal_l1", "outliers"):
        a = np.array([r[key] for r in net["methods"]["closet"]["per_frame"]])
        b = np.array([r[key] for r in onnx["methods"]["closet"]["per_frame"]])
        # the same query set (the bundle's is a permutation of the network's fixed queries) and the same network:
        # only the joint transforms (recovered from the vertices) and float32 rounding differ
        assert np.allclose(a, b, rtol=2e-3, atol=1e-9), (key, a, b)
    assert net["methods"]["body"] == onnx["methods"]["body"]  # the baseline samples the same rest body
    # and the networks do differ from the body: the comparison is not trivially equal
    assert net["methods"]["closet"]["summary"]["mean"]["chamfer"] != net["methods"]["body"]["summary"]["mean"]["chamfer"]


def test_bundle_points_refuse_bad_requests(shared_bundle, frames):
    b = load_bundle(shared_bundle.path)
    with pytest.raises(ValueError, match="serves at most 2000 points"):
        BundlePoints({OUTFIT: b}, [OUTFIT], NUM_POINTS + 1)
    with pytest.raises(ValueError, match="not among"):
        BundlePoints({"skirt": b}, [OUTFIT], 100)
    points = BundlePoints({OUTFIT: b}, [OUTFIT, "other"], 100)
    other = dict(frames, outfit=torch.ones(len(frames["outfit"]), dtype=torch.long))
    with pytest.raises(ValueError, match="outfit 'other', which has no bundle"):
        points(other, 0)


def test_a_gravity_input_bundle_scores_what_its_network_scores(shared_bundle, tmp_path):
    """Canonical packed frames have no root rotation: a bundle that takes the gravity direction sees each frame posed
    in the world with the frame's recorded root rotation, and its points come back to the canonical frame, so it
    scores what its network, fed the same down direction, scores; frames that do not record the rotation are refused."""
    from scipy.spatial.transform import Rotation

    from closet.export.build import export_bundle
    from closet.model.network.closet import ClosetConfig, ClosetModel
    from closet.model.ops.canonical import gravity_direction

    body = shared_bundle.body
    torch.manual_seed(SEED)
    model = ClosetModel(ClosetConfig.small(gravity_input=True, decoder_activation="silu"), body.rest_vertices,
                        body.faces).eval()
    g = torch.Generator().manual_seed(SEED)
    with torch.no_grad():  # random output heads and norms (zero or identity at init), so the input reaches every point
        for name, t in model.state_dict().items():
            if t.dtype.is_floating_point and ("running_var" in name or "weight" in name or "bias" in name):
                t.add_(torch.randn(t.shape, generator=g) * 0.1)
                if "running_var" in name:
                    t.abs_().add_(0.5)
    path = export_bundle(model, body, tmp_path / "gravity", outfit=OUTFIT, num_points=400, program=False)
    with torch.no_grad():
        frames = canonical_frames(body)
    n = len(frames["outfit"])
    tilts = Rotation.from_rotvec([[0.0, 0.4, 0.0], [-1.5, 0.2, 0.0], [0.3, -2.0, 1.0]][:n]).as_matrix()  # upright to lying
    frames["root_rotation"] = torch.as_tensor(tilts, dtype=torch.float32)
    frames["gravity"] = gravity_direction(frames["root_rotation"].double()).float()
    net = evaluate(model, body, frames, [OUTFIT], n_points=400)
    onnx = evaluate(BundlePoints({OUTFIT: load_bundle(path)}, [OUTFIT], 400), body, frames, [OUTFIT], n_points=400)
    a = np.array([r["chamfer"] for r in net["methods"]["closet"]["per_frame"]])
    b = np.array([r["chamfer"] for r in onnx["methods"]["closet"]["per_frame"]])
    np.testing.assert_allclose(b, a, rtol=5e-3)
    # point for point (the bundle's queries are the network's in another order): the lying frame's points match the
    # network's with its own down direction, and not those with the upright frame's
    from scipy.spatial import cKDTree

    points = NetworkPoints(model, 400)
    lying = BundlePoints({OUTFIT: load_bundle(path)}, [OUTFIT], 400)(frames, 1)[0]
    assert cKDTree(points(frames, 1)[0]).query(lying)[0].max() < 2e-5
    assert cKDTree(points(dict(frames, gravity=frames["gravity"][[0, 0, 0]]), 1)[0]).query(lying)[0].mean() > 2e-4
    bare = {k: v for k, v in frames.items() if k not in ("root_rotation", "gravity")}
    with pytest.raises(ValueError, match="do not record their root rotation"):
        BundlePoints({OUTFIT: load_bundle(path)}, [OUTFIT], 400)(bare, 0)


def test_eval_cli_takes_bundles(shared_bundle, tmp_path):
    from closet.cli.main import app

    runner = CliRunner()
    r = runner.invoke(app, ["eval", "--bundle", str(shared_bundle.path)])
    assert r.exit_code != 0 and "--bundle needs --out" in r.output
    r = runner.invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--checkpoint", str(tmp_path / "x.pt"),
                            "--out", str(tmp_path)])
    assert r.exit_code != 0 and "either --checkpoint or --bundle" in r.output
    r = runner.invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--bundle", str(shared_bundle.path),
                            "--out", str(tmp_path)])
    assert r.exit_code != 0 and "two bundles for outfit" in r.output
    r = runner.invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--data", str(tmp_path / "none"),
                            "--out", str(tmp_path / "eval"), "--points", "1000"])
    assert r.exit_code != 0 and "no packed folder" in r.output
    r = runner.invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--out", str(tmp_path / "eval")])
    assert r.exit_code != 0 and "serves at most 2000 points, asked for 50000" in r.output
    assert not (tmp_path / "eval").exists()


def test_eval_cli_scores_a_bundle_on_packed_frames(shared_bundle, frames, tmp_path):
    from closet.cli.main import app
    from closet.model.data.packed import write_frame

    root = tmp_path / "data"
    for i, name in enumerate(frames["names"]):
        clip = name.split("/")[1]
        write_frame(root / OUTFIT / "test" / f"{clip}.npz", body_verts=frames["verts"][i], vtransf=frames["vtransf"][i],
                    scan_pc=frames["scan"][i], scan_n=frames["scan_n"][i], scan_name=clip)
    r = CliRunner().invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--data", str(root), "--out",
                                 str(tmp_path / "eval"), "--points", "1000", "--renders", "1"])
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert res["frames"] == frames["names"] and res["n_points"] == 1000
    want = evaluate(BundlePoints({OUTFIT: load_bundle(shared_bundle.path)}, [OUTFIT], 1000), shared_bundle.body, frames,
                    [OUTFIT], n_points=1000)
    got = [f["chamfer"] for f in res["methods"]["closet"]["per_frame"]]
    assert np.allclose(got, [f["chamfer"] for f in want["methods"]["closet"]["per_frame"]], rtol=1e-5)
    assert (tmp_path / "eval" / "predictions.png").stat().st_size > 10_000
    assert res["split"] == "test" and "unseen-motion frames" in (tmp_path / "eval" / "eval.md").read_text()

    # --split train scores the training frames instead: the same frames stored there score the same
    for i, name in enumerate(frames["names"]):
        clip = name.split("/")[1]
        write_frame(root / OUTFIT / "train" / f"seen_{clip}.npz", body_verts=frames["verts"][i],
                    vtransf=frames["vtransf"][i], scan_pc=frames["scan"][i], scan_n=frames["scan_n"][i],
                    scan_name=f"seen_{clip}")
    r = CliRunner().invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--data", str(root), "--out",
                                 str(tmp_path / "eval_train"), "--points", "1000", "--renders", "0", "--split", "train"])
    assert r.exit_code == 0, r.output
    tr = json.loads((tmp_path / "eval_train" / "eval.json").read_text())
    assert tr["split"] == "train" and all(n.split("/")[1].startswith("seen_") for n in tr["frames"])
    assert np.allclose([f["chamfer"] for f in tr["methods"]["closet"]["per_frame"]], got, rtol=1e-5)
    assert "training-motion frames" in (tmp_path / "eval_train" / "eval.md").read_text()
    r = CliRunner().invoke(app, ["eval", "--bundle", str(shared_bundle.path), "--data", str(root), "--out",
                                 str(tmp_path / "eval_bad"), "--split", "val"])
    assert r.exit_code == 2 and "one of test | train, not 'val'" in r.output, r.output
    assert not (tmp_path / "eval_bad").exists()

    # --record writes the bundle's own results into a copy's manifest; its graphs (hashed there) stay as they were
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(shared_bundle.path, copy)
    before = json.loads((copy / "manifest.json").read_text())
    r = CliRunner().invoke(app, ["eval", "--bundle", str(copy), "--data", str(root), "--out", str(tmp_path / "eval_rec"),
                                 "--points", "1000", "--renders", "0", "--record"])
    assert r.exit_code == 0, r.output
    after = json.loads((copy / "manifest.json").read_text())
    rec = json.loads((tmp_path / "eval_rec" / "eval.json").read_text())
    assert after["metrics"]["closet"] == rec["methods"]["closet"]["summary"]
    assert np.isclose(after["metrics"]["closet"]["mean"]["chamfer"], 1e4 * np.mean(got), rtol=1e-5)  # 1e-4 m^2
    assert after["evaluation"]["split"] == "test" and after["evaluation"]["frames"] == len(frames["names"])
    assert {k: v for k, v in after.items() if k not in ("metrics", "evaluation")} == \
        {k: v for k, v in before.items() if k not in ("metrics", "evaluation")}
    assert list(after)[:len(before)] == list(before)  # key order kept
    load_bundle(copy)  # verifies the graphs against the manifest's hashes
    r = CliRunner().invoke(app, ["eval", "--checkpoint", str(tmp_path / "x.pt"), "--record"])
    assert r.exit_code == 2 and "--record" in r.output, r.output
