"""Export: eager vs ONNX vs the torch twins (torch.export programs, TorchScript) parity, dynamic batch and point count, bundle verification."""

from __future__ import annotations

import json
import os
import shutil
import warnings

import numpy as np
import pytest
import torch
from bundle_fixtures import NUM_POINTS

from closet.export.build import OPSET, export_bundle, query_points
from closet.export.bundle import BundleError, InputError, load_bundle
from closet.model.body import load_body_model
from closet.model.body.pose import SMPLXPose, parse_pose
from closet.model.data.ply import read_ply_points
from closet.model.network.closet import ClosetConfig, ClosetModel

# fixed, so that runs are reproducible; set CLOSET_TEST_SEED to try others (printed in every failure message)
SEED = int(os.environ.get("CLOSET_TEST_SEED", "4242"))


@pytest.fixture(scope="module")
def exported(shared_bundle):
    """The session's bundle (``bundle_fixtures``: exported once, with the ``.pt2`` and TorchScript twins) and
    its network, trained towards pose-dependent outputs so that the parity checks mean something."""
    return shared_bundle.model, shared_bundle.body, shared_bundle.path


def _eager_world(model, body, out, fi, b) -> dict:
    """The eager network on a posed body ``out``, in the canonical frame (root rotation R and pelvis p
    removed) written out here in full, and its points and normals moved back to the world."""
    R, pel = out.joint_transforms[:, 0, :3, :3], out.joints[:, 0]
    cv = torch.einsum("bvi,bij->bvj", out.vertices - pel[:, None], R)
    vt = torch.einsum("bji,bvjk->bvik", R, body.vertex_frames(out.joint_transforms))
    can = model(cv, vt, torch.zeros(len(cv), dtype=torch.long), fi, b)
    return {"points": torch.einsum("bij,bmj->bmi", R, can["points"]) + pel[:, None],
            "normals": torch.einsum("bij,bmj->bmi", R, can["normals"])}


def _random_pose(body, batch, seed):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 3, generator=g) * 0.4, torch.randn(batch, 21, 3, generator=g) * 0.4,
            torch.randn(batch, 15, 3, generator=g) * 0.3, torch.randn(batch, 15, 3, generator=g) * 0.3,
            torch.randn(batch, 3, generator=g) * 0.2)


@pytest.mark.parametrize("batch", [1, 3])
def test_eager_onnx_twins_parity(exported, batch):
    model, body, path = exported
    bundle = load_bundle(path)
    M = bundle.max_points
    args = _random_pose(body, batch, SEED + batch)
    with torch.no_grad():
        out = body.forward_smplx(*args)
        fi, b = query_points(model.template, model.faces, M, seed=bundle.manifest["query"]["seed"])
        eager = _eager_world(model, body, out, fi, b)
    pose = parse_pose({k: a.numpy() for k, a in zip(
        ["global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "transl"], args)})
    v, A = bundle.pose_to_body(pose)
    assert np.abs(v - out.vertices.numpy()).max() < 1e-5, f"seed {SEED}"
    pts, nrm = bundle.clothe(v, A)
    assert pts.shape == (batch, M, 3)
    assert np.abs(pts - eager["points"].numpy()).max() <= 1e-4, f"seed {SEED}"
    assert np.abs(nrm - eager["normals"].numpy()).max() <= 1e-3, f"seed {SEED}"
    programs = [torch.export.load(str(path / f"{g}.pt2")).module() for g in ("body", "encode", "decode")]
    with warnings.catch_warnings():  # torch.jit.load is deprecated upstream; the twins are kept for libtorch
        warnings.simplefilter("ignore", DeprecationWarning)
        scripted = [torch.jit.load(str(path / f"{g}.pt")) for g in ("body", "encode", "decode")]
    for twin_body, enc, dec in (programs, scripted):
        with torch.no_grad():
            tp, tn = dec(*enc(torch.as_tensor(v), torch.as_tensor(A)), torch.arange(M))
            tv, _ = twin_body(*args)
        assert np.abs(tp.numpy() - pts).max() <= 1e-4 and np.abs(tn.numpy() - nrm).max() <= 1e-3, f"seed {SEED}"
        assert np.abs(tv.numpy() - v).max() < 1e-5


def test_point_subset_is_a_prefix_and_even(exported):
    model, body, path = exported
    bundle = load_bundle(path)
    v, A = bundle.pose_to_body(SMPLXPose.zeros(2))
    full, _ = bundle.clothe(v, A)
    part, _ = bundle.clothe(v, A, num_points=500)
    assert part.shape == (2, 500, 3) and np.abs(part - full[:, :500]).max() < 1e-6
    for chunk in (1, 7, 499, 10_000):  # the per-point half in chunks: the same points whatever the chunk
        p, n = bundle.clothe(v, A, num_points=500, chunk=chunk)
        assert np.array_equal(p, part) if chunk >= 500 else np.abs(p - part).max() < 1e-6
    one, three = load_bundle(path, threads=1), load_bundle(path, threads=3)  # chunks in turn / side by side
    assert three.decode_workers == 3
    for b_ in (one, three):
        assert np.array_equal(b_.clothe(v, A, num_points=500, chunk=64)[0], bundle.clothe(v, A, num_points=500, chunk=64)[0])
    with pytest.raises(ValueError, match="chunk must be at least 1"):
        bundle.clothe(v, A, chunk=0)
    for kw, field in (({"num_points": bundle.max_points + 1}, "num_points"), ({}, "vertices")):
        with pytest.raises(InputError) as err:  # refused with the input's field, whatever the wording
            bundle.clothe(v[:, :10] if field == "vertices" else v, A, **kw)
        assert err.value.field == field and err.value.code == "invalid_input"


def test_template_and_manifest(exported):
    model, body, path = exported
    bundle = load_bundle(path)
    pts, nrm = read_ply_points(path / "template.ply")
    M = NUM_POINTS
    assert pts.shape == (M, 3) and np.allclose(np.linalg.norm(nrm, axis=1), 1, atol=1e-5)
    m = bundle.manifest
    assert m["body"]["topology_sha256"] == body.topology_hash() and m["query"]["max_points"] == M == bundle.max_points
    assert set(m["files"]) >= {"body.onnx", "encode.onnx", "decode.onnx", "body.pt2", "encode.pt2", "decode.pt2",
                               "body.pt", "encode.pt", "decode.pt", "body.npz", "template.ply"}
    assert m["graphs"]["decode"]["program"] == "decode.pt2" and m["graphs"]["decode"]["opset"] == OPSET
    import onnx

    for g in ("body", "encode", "decode"):  # no build-machine metadata (stack traces, paths) in the files
        proto = onnx.load(str(path / f"{g}.onnx"))
        assert not any(n.metadata_props for n in proto.graph.node)
        assert max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")) == OPSET
    assert m["format"] == "closet-bundle/3" and bundle.graphs == ("encode", "decode")
    assert m["versions"]["torch"] == torch.__version__
    # the baked template's coverage of the rest garment, recomputed from template.ply as a reader sees it
    from bundle_fixtures import rest_reference

    from closet.model.train.metrics import template_coverage

    ref_pts, ref_labels = rest_reference(body)
    want = template_coverage(pts, ref_pts, ref_labels)
    assert {k: m["template"][k] for k in want} == pytest.approx(want)
    assert m["template"]["reference"].endswith("4000 points") and 0 <= m["template"]["far_2cm"] <= 1


def test_corrupt_or_mismatched_bundles_are_refused(exported, tmp_path):
    _, _, path = exported
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    blob = bytearray((bad / "decode.onnx").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (bad / "decode.onnx").write_bytes(bytes(blob))
    with pytest.raises(BundleError, match="decode.onnx: sha256 mismatch"):
        load_bundle(bad)
    shutil.rmtree(bad)
    shutil.copytree(path, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["body"]["topology_sha256"] = "0" * 64
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="topology does not match"):
        load_bundle(bad)
    (bad / "template.ply").unlink()
    with pytest.raises(BundleError, match="missing file template.ply"):
        load_bundle(bad)
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(bad)
    with pytest.raises(BundleError, match="no manifest.json"):
        load_bundle(tmp_path)


def test_mismatched_body_refused_at_export(exported, tmp_path):
    model, _, _ = exported
    with pytest.raises(ValueError, match="vertices"):
        export_bundle(model, load_body_model("anny"), tmp_path / "x", outfit="x", num_points=10)


# ---- jaw and eyes: driven where the body has them, refused where it has not -----------------------------
def test_smplx_body_graph_drives_jaw_and_eyes(smplx_file, tmp_path):
    import onnxruntime as ort

    from closet.export.build import body_example, export_body_graph
    from closet.export.graphs import body_inputs

    body = load_body_model(f"smplx:{smplx_file}")
    assert body.face_joints and {"jaw_pose", "leye_pose", "reye_pose"} <= set(body_inputs(body))
    names, _ = export_body_graph(body, tmp_path, program=False)
    sess = ort.InferenceSession(str(tmp_path / "body.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == names
    ex = dict(zip(names, body_example(body, batch=2, seed=SEED)))
    for k in ("jaw_pose", "leye_pose", "reye_pose"):
        ex[k] = torch.randn(2, 3, generator=torch.Generator().manual_seed(SEED)) * 0.5
    v, _ = sess.run(None, {k: t.numpy() for k, t in ex.items()})
    with torch.no_grad():  # the eager body with the same face poses, and without them
        ref = body.forward_smplx(ex["global_orient"], ex["body_pose"], ex["left_hand_pose"], ex["right_hand_pose"],
                                 ex["transl"], ex["betas"], None, ex["jaw_pose"], ex["leye_pose"], ex["reye_pose"])
        flat = body.forward_smplx(ex["global_orient"], ex["body_pose"], ex["left_hand_pose"], ex["right_hand_pose"],
                                  ex["transl"], ex["betas"])
    np.testing.assert_allclose(v, ref.vertices.numpy(), atol=1e-5)
    assert np.abs(v - flat.vertices.numpy()).max() > 1e-3  # the face joints move vertices


def test_face_poses_are_refused_on_bodies_without_face_joints(exported):
    from closet.model.body.pose import PoseError, check_pose_fields

    _, body, path = exported
    bundle = load_bundle(path)
    assert not body.face_joints and "jaw_pose" not in bundle.body.pose_inputs
    for name in ("jaw_pose", "leye_pose", "reye_pose"):
        p = SMPLXPose.zeros(1)
        getattr(p, name)[:] = 0.2
        with pytest.raises(PoseError, match=f"{name}: body .* has no jaw or eye joints"):
            bundle.pose_to_body(p)
        with pytest.raises(PoseError, match=name):
            body.forward_pose(p)
    # zeros do nothing and are accepted (full SMPL-X parameter sets with a neutral face)
    v, _ = bundle.pose_to_body(parse_pose({"jaw_pose": [0, 0, 0], "leye_pose": [0, 0, 0]}))
    assert v.shape == (1, body.num_vertices, 3)
    with pytest.raises(PoseError, match="betas: 2 given; body 'b' takes at most 1"):
        check_pose_fields(parse_pose({"betas": [1, 2]}), ("global_orient",), "b", 1)
    with pytest.raises(PoseError, match="expression"):
        check_pose_fields(parse_pose({"expression": [1]}), ("global_orient",), "b", 0)


@pytest.mark.parametrize("act", ["relu", "leaky_relu", "silu"])
def test_decoder_activations_export_with_parity(act, small_body, tmp_path):
    """Each decoder activation through the dynamo exporter, against the eager network. The activations run in
    the per-point graph only (the pose decoder; the garment decoder's outputs are baked into it), so that is
    the graph exported here, as ``export_bundle`` writes it; onnxruntime runs it on the eager per-pose half's
    outputs (the whole bundle, with the default Softplus, is checked by ``test_eager_onnx_twins_parity``)."""
    import onnxruntime as ort

    from closet.export.build import export_copy, write_decode_onnx
    from closet.export.graphs import DecodeGraph, EncodeGraph
    from closet.model.network.decoder import make_activation

    body = small_body
    torch.manual_seed(SEED)
    model = ClosetModel(ClosetConfig.small(decoder_activation=act), body.rest_vertices, body.faces).eval()
    acts = {type(m) for m in model.pose_decoder.modules()}
    assert type(make_activation(act)) in acts and torch.nn.Softplus not in acts
    with torch.no_grad():  # non-trivial decoder outputs, so the parity check means something
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    n = 400
    fi, b = query_points(model.template, model.faces, n, seed=1)
    graph = export_copy(model)
    encode = EncodeGraph(graph, body.weights, body.rest_joints[0]).eval()
    with torch.no_grad():
        out = body.forward_smplx(*_random_pose(body, 2, SEED + 11))
        feats, root = encode(out.vertices, out.joint_transforms)
        eager = _eager_world(model, body, out, fi, b)
    write_decode_onnx(DecodeGraph(graph, fi, b, 0, fold_at_load=True).eval(), (feats, root, torch.arange(257)),
                      tmp_path / "decode.onnx")
    sess = ort.InferenceSession(str(tmp_path / "decode.onnx"), providers=["CPUExecutionProvider"])
    for batch in (1, 2):  # batch and point count differ from the traced example's
        pts, nrm = sess.run(None, {"vertex_features": feats[:batch].numpy(), "root": root[:batch].numpy(),
                                   "point_index": np.arange(n)})
        assert pts.shape == nrm.shape == (batch, n, 3)
        assert np.abs(pts - eager["points"][:batch].numpy()).max() <= 1e-4, f"{act}, seed {SEED}"
        assert np.abs(nrm - eager["normals"][:batch].numpy()).max() <= 1e-3, f"{act}, seed {SEED}"
    with pytest.raises(ValueError, match="unknown activation"):
        ClosetModel(ClosetConfig.small(decoder_activation="tanh"), body.rest_vertices, body.faces)


@pytest.mark.parametrize("overrides", [
    {"normal_prior": True, "normal_prior_space": "posed", "decoder_activation": "silu"},
    {"normal_prior": True, "normal_prior_space": "rest"},
    {"etd": False},
    {"pose_decoder_garment": False},
])
def test_encode_decode_halves_equal_the_whole_network(overrides):
    """The two exported halves (baked input terms, one gather, chunks) against the network's own pose branch
    on the concatenated decoder input (``ClotheGraph``), for every decoder input layout."""
    import copy

    from closet.export.graphs import ClotheGraph, DecodeGraph, EncodeGraph, graph_activations_

    torch.manual_seed(SEED)
    body = load_body_model("anny-10pc")
    model = ClosetModel(ClosetConfig.small(**overrides), body.rest_vertices, body.faces).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    model = graph_activations_(copy.deepcopy(model).fuse_batchnorm_())
    fi, b = query_points(model.template, model.faces, 700, seed=2)
    with torch.no_grad():
        baked = model.garment_branch(torch.tensor([0]), fi, b)
        out = body.forward_smplx(*_random_pose(body, 2, SEED + 7))
        ref = ClotheGraph(model, body.weights, body.rest_joints[0], fi, b, baked)(out.vertices, out.joint_transforms,
                                                                                   torch.arange(700))
        feats, root = EncodeGraph(model, body.weights, body.rest_joints[0])(out.vertices, out.joint_transforms)
        for fold in (False, True):
            dec = DecodeGraph(model, fi, b, 0, fold_at_load=fold)
            idx = torch.randperm(700)[:300]
            p, n = dec(feats, root, idx)
            assert torch.allclose(p, ref[0][:, idx], atol=2e-6) and torch.allclose(n, ref[1][:, idx], atol=2e-5)
