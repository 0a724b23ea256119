"""The faster ``Bundle.clothe`` path (IOBinding into the result, the caller decoding beside the pool, a cached
point index, spinning stopped at the end of each run) gives the same points as the path it replaced, bit for bit,
and the same as the graphs run plainly one after the other."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from closet.export.bundle import load_bundle
from closet.model.body.pose import SMPLXPose, concat_poses, preset_poses

SKIRT = Path(__file__).resolve().parents[1] / "export" / "default" / "skirt"


def previous_clothe(b, v, A, n, chunk=16384, pool=None):
    """``Bundle.clothe`` as it was (format 3): a pool thread per chunk, outputs copied out of ``run``."""
    idx = np.arange(n, dtype=np.int64)
    feats, root = b.session("encode").run(["vertex_features", "root"], {"body_vertices": v, "joint_transforms": A})
    B = feats.shape[0]
    pts, nrm = np.empty((B, n, 3), np.float32), np.empty((B, n, 3), np.float32)
    sess = b.session("decode")
    workers = b.decode_workers
    rounds = -(-n * B // (workers * chunk))
    step = max(1, -(-n // (workers * rounds)))

    def run(i):
        feed = {"vertex_features": feats, "root": root, "point_index": idx[i : i + step]}
        pts[:, i : i + step], nrm[:, i : i + step] = sess.run(["points", "normals"], feed)

    starts = range(0, n, step)
    if workers == 1 or len(starts) == 1:
        for i in starts:
            run(i)
    else:
        for f in [pool.submit(run, i) for i in starts]:
            f.result()
    return pts, nrm


@pytest.fixture(scope="module", params=[0, 1, 3], ids=["threads-default", "threads-1", "threads-3"])
def bundle(request):
    return load_bundle(SKIRT, threads=request.param, spinning=None if request.param == 3 else False)


def _poses(k: int) -> SMPLXPose:
    pres = preset_poses()
    return concat_poses([pres[n] for n in ("walk", "squat", "arms_down", "zero")[:k]])


@pytest.mark.parametrize("n,batch,chunk", [(2000, 1, 16384), (10000, 1, 16384), (50000, 1, 16384), (10000, 1, 777),
                                           (3001, 2, 16384), (5000, 3, 2048), (1, 1, 16384)])
def test_same_points_as_the_previous_path(bundle, n, batch, chunk):
    v, A = bundle.pose_to_body(_poses(batch) if batch > 1 else preset_poses()["walk"])
    with ThreadPoolExecutor(bundle.decode_workers) as pool:
        old = previous_clothe(bundle, v, A, n, chunk, pool)
    new = bundle.clothe(v, A, n, chunk=chunk)
    assert new[0].shape == (batch, n, 3)
    np.testing.assert_array_equal(new[0], old[0])
    np.testing.assert_array_equal(new[1], old[1])


def test_same_as_the_graphs_run_plainly(bundle):
    """Body, encoder and one decode call for all points, nothing else: what the bundle computes."""
    pose = preset_poses()["squat"]
    feed = {k: np.ascontiguousarray(getattr(pose, k), np.float32) for k in bundle.body.pose_inputs}
    v, A = bundle.session("body").run(["vertices", "joint_transforms"], feed)
    feats, root = bundle.session("encode").run(None, {"body_vertices": v, "joint_transforms": A})
    ref = bundle.session("decode").run(["points", "normals"], {"vertex_features": feats, "root": root,
                                                              "point_index": np.arange(10000, dtype=np.int64)})
    v2, A2 = bundle.pose_to_body(pose)
    np.testing.assert_array_equal(v2, v)
    got = bundle.clothe(v2, A2, 10000)
    for g, r in zip(got, ref):
        np.testing.assert_allclose(g, r, rtol=0, atol=2e-6)  # one call against chunks: the same to float32 rounding


def test_results_are_fresh_arrays_and_index_is_read_only(bundle):
    v, A = bundle.pose_to_body(preset_poses()["walk"])
    a = bundle.clothe(v, A, 3000)
    keep = a[0].copy()
    b = bundle.clothe(*bundle.pose_to_body(preset_poses()["squat"]), 3000)
    np.testing.assert_array_equal(a[0], keep)  # a later call does not write into an earlier result
    assert not np.shares_memory(a[0], b[0])
    idx = bundle.point_index(10)
    assert idx.tolist() == list(range(10)) and not idx.flags.writeable


def test_concurrent_callers_get_their_own_results(bundle):
    poses = [preset_poses()[k] for k in ("walk", "squat", "arms_down", "zero")]
    bodies = [bundle.pose_to_body(p) for p in poses]
    ref = [bundle.clothe(v, A, 4000)[0] for v, A in bodies]
    with ThreadPoolExecutor(4) as ex:
        got = list(ex.map(lambda k: bundle.clothe(*bodies[k % 4], 4000)[0], range(16)))
    for k, g in enumerate(got):
        np.testing.assert_array_equal(g, ref[k % 4])
