"""Per-point labels, garment or body (closet.model.ops.labels, Bundle.point_labels, ``closet animate --labels``):
the distance rule against a closed-form distance to a box, the bundle's labels against the rule on its own
template, and every labelled output read back by an independent reader (numpy, trimesh, pygltflib and the
Khronos validator, pxr); without labels the outputs are what they were."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import gltf_validator
from test_animate import _amass, _gltf
from test_service_http import service_bundle_dir

from closet.animation import AnimateOptions, animate, encode_animated_glb, load_motion, run_fingerprint
from closet.export.bundle import load_bundle
from closet.model.data.ply import read_ply_labels, read_ply_points, write_ply_points
from closet.model.ops.labels import GARMENT_THRESHOLD_M, point_labels, surface_distance

SEED = 11
REPO = Path(__file__).resolve().parents[1]
N = 300


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    return load_bundle(service_bundle_dir(tmp_path_factory))


def _box_distance(p: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The distance from points to the surface of the axis-aligned box [-half, half], in closed form."""
    q = np.abs(p) - half
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    inside = -np.minimum(q.max(1), 0)
    return np.where((q > 0).any(1), outside, inside)


def test_point_labels_against_the_distance_to_a_box():
    import trimesh

    half = np.array([0.2, 0.5, 0.1])
    box = trimesh.creation.box(extents=2 * half)
    rng = np.random.default_rng(SEED)
    p = rng.uniform(-1.3, 1.3, size=(400, 3)) * half  # inside, near and outside every face, edge and corner
    np.testing.assert_allclose(surface_distance(p, box.vertices, box.faces), _box_distance(p, half), atol=1e-9)
    # points at known heights above the top face: garment exactly beyond the threshold
    h = np.array([0.0, 0.001, 0.004, 0.0049, 0.0051, 0.006, 0.02])
    top = np.stack([np.full_like(h, 0.05), half[1] + h, np.full_like(h, -0.03)], 1)
    lab = point_labels(top, box.vertices, box.faces)
    assert lab.dtype == np.uint8 and GARMENT_THRESHOLD_M == 0.005
    assert lab.tolist() == [0, 0, 0, 0, 1, 1, 1]
    assert point_labels(top, box.vertices, box.faces, threshold=0.0015).tolist() == [0, 0, 1, 1, 1, 1, 1]


def _brute_distance(points: np.ndarray, bundle) -> np.ndarray:
    """Point-to-mesh distance by another route than the rtree query: each point's 16 nearest vertices (scipy),
    then the closest point of every face around them (trimesh's per-triangle formula)."""
    import trimesh
    from scipy.spatial import cKDTree

    v, f = bundle.rest_vertices, bundle.faces
    _, near = cKDTree(v).query(points, k=16)
    vf = [[] for _ in range(len(v))]
    for i, tri in enumerate(f):
        for k in tri:
            vf[k].append(i)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        cand = np.unique([t for k in near[i] for t in vf[k]])
        c = trimesh.triangles.closest_point(v[f[cand]], np.repeat(p[None], len(cand), 0))
        out[i] = np.linalg.norm(c - p, axis=1).min()
    return out


def test_bundle_labels_follow_its_template_in_point_order(bundle):
    tp, _ = bundle.template()
    assert len(tp) == bundle.max_points
    ref = (_brute_distance(tp, bundle) > GARMENT_THRESHOLD_M).astype(np.uint8)
    fresh = load_bundle(bundle.path)
    first = fresh.point_labels(N)  # a prefix first, then the rest: the same labels as all at once
    np.testing.assert_array_equal(first, ref[:N])
    np.testing.assert_array_equal(fresh.point_labels(), ref)
    np.testing.assert_array_equal(bundle.point_labels(N), ref[:N])


@pytest.fixture(scope="module")
def runs(tmp_path_factory, bundle):
    """The same motion without and with labels (npz, glb, usd where pxr is there, ply)."""
    tmp = tmp_path_factory.mktemp("labels")
    m = load_motion(_amass(tmp), bundle, fps=30)
    fmts = ("npz", "glb", "ply") + (("usd",) if _has_pxr() else ())
    plain = animate(bundle, m, tmp / "plain", AnimateOptions(num_points=N, formats=fmts))
    lab = animate(bundle, m, tmp / "lab", AnimateOptions(num_points=N, formats=fmts, labels=True))
    return m, tmp, plain, lab


def _has_pxr() -> bool:
    try:
        import pxr  # noqa: F401
    except ImportError:
        return False
    return True


def test_labelled_outputs_read_back(runs, bundle):
    _, tmp, _, _ = runs
    out, want = tmp / "lab", bundle.point_labels(N)
    assert 0 < want.sum() < N  # both labels occur
    with np.load(out / "sequence.npz") as z:
        assert z["labels"].dtype == np.uint8
        np.testing.assert_array_equal(z["labels"], want)
        pts = z["points"]
    import trimesh  # per-frame PLY: a uchar 'label' vertex property, positions unchanged

    ply = trimesh.load(out / "ply" / "000003.ply", process=False)
    raw = ply.metadata["_ply_raw"]["vertex"]["data"]
    assert raw.dtype["label"] == np.uint8
    np.testing.assert_array_equal(raw["label"], want)
    np.testing.assert_array_equal(np.asarray(ply.vertices, np.float32), pts[3])
    np.testing.assert_array_equal(read_ply_labels(out / "ply" / "000003.ply"), want)
    np.testing.assert_array_equal(read_ply_points(out / "ply" / "000003.ply")[0], pts[3])
    g, _ = _gltf(out / "sequence.glb")  # GLB: _LABEL, unsigned bytes on the base geometry
    prim = g.meshes[0].primitives[0]
    acc = g.accessors[prim.attributes._LABEL]
    view = g.bufferViews[acc.bufferView]
    assert (acc.componentType, acc.type, acc.count, view.byteStride, view.target) == (5121, "SCALAR", N, 4, 34962)
    blob = g.binary_blob()
    got = np.frombuffer(blob, np.uint8, count=view.byteLength, offset=view.byteOffset + (acc.byteOffset or 0))[::4]
    np.testing.assert_array_equal(got, want)
    assert all("_LABEL" not in t for t in prim.targets)
    meta = json.loads((out / "sequence.json").read_text())
    assert meta["labels"]["values"] == {"0": "body", "1": "garment"}
    assert meta["labels"]["counts"] == {"body": int((want == 0).sum()), "garment": int((want == 1).sum())}
    assert meta["labels"]["threshold_m"] == GARMENT_THRESHOLD_M
    assert {"labels"} <= set(meta["outputs"]["glb"]) and "labels" in meta["outputs"]["npz"]["arrays"]


def test_labelled_usd_primvar(runs, bundle):
    pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    _, tmp, _, _ = runs
    stage = Usd.Stage.Open(str(tmp / "lab" / "sequence.usd"))
    g = UsdGeom.Points(stage.GetDefaultPrim())
    pv = UsdGeom.PrimvarsAPI(g).GetPrimvar("label")
    assert pv and pv.GetInterpolation() == UsdGeom.Tokens.vertex and not pv.GetAttr().GetTimeSamples()
    np.testing.assert_array_equal(np.asarray(pv.Get()), bundle.point_labels(N))
    assert not UsdGeom.PrimvarsAPI(UsdGeom.Points(Usd.Stage.Open(str(tmp / "plain" / "sequence.usd"))
                                                  .GetDefaultPrim())).GetPrimvar("label")


def test_labels_off_leave_the_outputs_unchanged(runs, bundle):
    m, tmp, plain, lab = runs
    plain_dir, lab_dir = tmp / "plain", tmp / "lab"
    with np.load(plain_dir / "sequence.npz") as a, np.load(lab_dir / "sequence.npz") as b:
        assert "labels" not in a.files and set(b.files) - set(a.files) == {"labels"}
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])
        pts, nrm = a["points"], a["normals"]
    # the per-frame PLY is the format it was (x y z nx ny nz float32), byte for byte
    assert (plain_dir / "ply" / "000005.ply").read_bytes() == write_ply_points(None, pts[5], nrm[5])
    assert read_ply_labels(plain_dir / "ply" / "000005.ply") is None
    g, _ = _gltf(plain_dir / "sequence.glb")
    assert getattr(g.meshes[0].primitives[0].attributes, "_LABEL", None) is None
    assert "labels" not in json.loads((plain_dir / "sequence.json").read_text())
    # a run without labels keeps its fingerprint (no 'labels' key); with them it is another run
    assert "labels" not in AnimateOptions().fingerprint_fields()
    assert plain.fingerprint == run_fingerprint(bundle, m, AnimateOptions(num_points=N, formats=plain.formats))
    assert lab.fingerprint != plain.fingerprint


def test_labelled_glb_passes_the_khronos_validator(runs, tmp_path):
    cmd, env = gltf_validator()
    rng = np.random.default_rng(SEED)
    p = rng.normal(size=(4, 37, 3)).astype(np.float32)  # 37 points: labels whose count is not a multiple of 4
    path = tmp_path / "l.glb"
    path.write_bytes(encode_animated_glb(p, p / np.linalg.norm(p, axis=-1, keepdims=True), 30.0,
                                         labels=(rng.random(37) > 0.5).astype(np.uint8)))
    for f in (path, runs[1] / "lab" / "sequence.glb"):
        r = subprocess.run(cmd + [str(f)], capture_output=True, text=True, env=env, timeout=120)
        report = json.loads(r.stdout)
        assert (report["errors"], report["warnings"], report["infos"], report["hints"]) == (0, 0, 0, 0), \
            (f, report["messages"])
