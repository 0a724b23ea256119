"""Service building blocks without a server: codecs, validation, batcher, auth, settings, metrics, meshing."""

from __future__ import annotations

import asyncio
import hashlib
import io
import json
import pickle
import struct
import time

import numpy as np
import pytest

from closet.export.bundle import BodyInfo
from closet.model.body.pose import parse_pose
from closet.service import codecs, meshing
from closet.service.auth import KeyStore
from closet.service.batcher import DeadlineExceeded, Draining, MicroBatcher, Overloaded
from closet.service.errors import ApiError
from closet.service.metrics import Metrics
from closet.service.settings import ApiKey, Settings, load_settings, parse_api_key, resolve_bundle_dirs
from closet.service.validation import ClotheInput, Limits, check_num_points, check_vertices, parse_clothe_body

BODY = BodyInfo("test-body", 4, 2, 21, 0, "0" * 64)
LIM = Limits(max_request_batch=3, max_abs_coordinate=10.0)


def _status(fn, *a, **k) -> int:
    with pytest.raises(ApiError) as ei:
        fn(*a, **k)
    return ei.value.status


# ---- codecs ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("accept,expected", [
    (None, "npz"), ("", "npz"), ("*/*", "npz"), ("application/x-ply", "ply"), ("model/gltf-binary", "glb"),
    ("application/json", "json"), ("application/json;q=0.2, application/x-ply;q=0.9", "ply"),
    ("model/*", "glb"), ("text/html, */*;q=0.1", "npz"), ("application/ply", "ply"),
    ("application/octet-stream", "npz"),
])
def test_negotiate(accept, expected):
    assert codecs.negotiate(accept, None, ["npz", "ply", "glb", "json"], "npz") == expected


def test_negotiate_refusals():
    assert _status(codecs.negotiate, "text/html", None, ["npz", "ply"], "npz") == 406
    assert _status(codecs.negotiate, "application/json;q=0", None, ["npz", "json"], "npz") == 406
    assert _status(codecs.negotiate, None, "obj", ["npz", "ply"], "npz") == 406
    assert codecs.negotiate("text/html", "ply", ["npz", "ply"], "npz") == "ply"  # ?format= wins


def test_decode_json_strict():
    assert codecs.decode_json(b'{"a": [1, 2.5]}') == {"a": [1, 2.5]}
    assert _status(codecs.decode_json, b'{"a": NaN}') == 422
    assert _status(codecs.decode_json, b'{"a": -Infinity}') == 422
    assert _status(codecs.decode_json, b"{") == 400
    assert _status(codecs.decode_json, b"") == 400
    assert _status(codecs.decode_json, b"\xff\xfe") == 400
    assert _status(codecs.decode_json, b"[" * 100_000) == 400


def _npy(arr, **kw) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, **kw)
    return buf.getvalue()


def test_decode_npy():
    a = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.testing.assert_array_equal(codecs.decode_npy(_npy(a)), a)
    np.testing.assert_array_equal(codecs.decode_npy(_npy(np.asfortranarray(a.astype(">f8")))), a)
    assert _status(codecs.decode_npy, _npy(np.array([{"x": 1}], dtype=object), allow_pickle=True)) == 422
    assert _status(codecs.decode_npy, _npy(a.astype(np.int32))) == 422
    assert _status(codecs.decode_npy, _npy(a)[:-4]) == 400  # truncated data
    assert _status(codecs.decode_npy, _npy(a) + b"1234") == 400  # trailing data
    assert _status(codecs.decode_npy, pickle.dumps(a)) == 400
    assert _status(codecs.decode_npy, b"") == 400


def test_decode_raw():
    a = np.arange(12, dtype="<f4").reshape(4, 3)
    np.testing.assert_array_equal(codecs.decode_raw_float32(a.tobytes(), (4, 3)), a)
    assert _status(codecs.decode_raw_float32, a.tobytes()[:-1], (4, 3)) == 400
    assert _status(codecs.decode_raw_float32, a.tobytes() + b"\0" * 4, (4, 3)) == 400


def _glb_json(blob: bytes) -> dict:
    magic, version, total = struct.unpack_from("<4sII", blob)
    assert (magic, version, total) == (b"glTF", 2, len(blob))
    n, kind = struct.unpack_from("<I4s", blob, 12)
    assert kind == b"JSON"
    return json.loads(blob[20:20 + n])


def test_glb_points_and_mesh_roundtrip():
    import trimesh

    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3)).astype(np.float32)
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    blob = codecs.encode_glb([{"positions": p, "normals": n}, {"positions": p + 1, "normals": n}])
    g = _glb_json(blob)
    assert len(g["meshes"]) == 2 and g["meshes"][0]["primitives"][0]["mode"] == 0
    assert set(g["meshes"][0]["primitives"][0]["attributes"]) == {"POSITION", "NORMAL"}
    scene = trimesh.load(io.BytesIO(blob), file_type="glb")
    clouds = list(scene.geometry.values())
    assert len(clouds) == 2 and sum(len(c.vertices) for c in clouds) == 100
    box = trimesh.creation.box()
    mblob = codecs.encode_mesh("glb", box.vertices, box.faces, box.vertex_normals)
    assert _glb_json(mblob)["meshes"][0]["primitives"][0]["mode"] == 4
    m = trimesh.load(io.BytesIO(mblob), file_type="glb", force="mesh")
    assert len(m.faces) == 12
    ply = trimesh.load(io.BytesIO(codecs.encode_mesh("ply", box.vertices, box.faces, box.vertex_normals)), file_type="ply")
    assert len(ply.faces) == 12
    obj = codecs.encode_mesh("obj", box.vertices, box.faces, box.vertex_normals).decode()
    assert obj.count("\nf ") + obj.startswith("f ") == 12 and "vn " in obj


def test_ply_points_have_normals():
    p = np.ones((5, 3), np.float32)
    blob = codecs.encode_ply_points(p, -p)
    head, data = blob.split(b"end_header\n")
    assert b"property float nz" in head
    np.testing.assert_array_equal(np.frombuffer(data, "<f4").reshape(5, 6)[:, 3:], -p)


# ---- validation ------------------------------------------------------------------------------------


def test_check_vertices():
    v = np.zeros((4, 3))
    out, batched = check_vertices(v, BODY, LIM)
    assert out.shape == (1, 4, 3) and out.dtype == np.float32 and not batched
    out, batched = check_vertices(np.zeros((2, 4, 3)), BODY, LIM)
    assert out.shape == (2, 4, 3) and batched
    for bad in (np.zeros((3, 3)), np.zeros((4, 4)), np.zeros((3, 4)), np.zeros((1, 1, 4, 3)), np.zeros(12)):
        assert _status(check_vertices, bad, BODY, LIM) == 422
    assert _status(check_vertices, np.zeros((4, 4, 3)), BODY, LIM) == 422  # batch > max_request_batch
    assert _status(check_vertices, np.zeros((0, 4, 3)), BODY, LIM) == 422
    for value in (np.nan, np.inf, 1e39, 11.0):
        v = np.zeros((4, 3))
        v[2, 1] = value
        assert _status(check_vertices, v, BODY, LIM) == 422, value
    assert _status(check_vertices, [[0, 0, 0]] * 3 + [[0, 0]], BODY, LIM) == 422  # ragged
    assert _status(check_vertices, [["a", "b", "c"]] * 4, BODY, LIM) == 422
    assert _status(check_vertices, [[10 ** 400, 0, 0]] * 4, BODY, LIM) == 422


def test_parse_clothe_body_kinds():
    v = np.zeros((2, 4, 3), np.float32)
    assert parse_clothe_body("application/octet-stream", v[0].tobytes(), BODY, LIM).batch == 1
    assert parse_clothe_body("application/octet-stream", v.tobytes(), BODY, LIM, batch=2).batch == 2
    assert parse_clothe_body("application/octet-stream", v.tobytes(), BODY, LIM, shape_header="2,4,3").batched
    assert _status(parse_clothe_body, "application/octet-stream", v.tobytes(), BODY, LIM) == 400
    assert _status(parse_clothe_body, "application/octet-stream", v.tobytes(), BODY, LIM, shape_header="2,5,3") == 422
    assert _status(parse_clothe_body, "application/octet-stream", v.tobytes(), BODY, LIM, shape_header="a,b") == 400
    assert parse_clothe_body("application/x-npy", _npy(v), BODY, LIM).batch == 2
    assert parse_clothe_body("application/json", b'{"pose": {}}', BODY, LIM).kind == "pose"
    inp = parse_clothe_body("application/json", b'{"poses": [{}, {"transl": [0, 1, 0]}]}', BODY, LIM)
    assert inp.batch == 2 and inp.batched and inp.pose.transl[1, 1] == 1
    assert _status(parse_clothe_body, None, b"{}", BODY, LIM) == 415
    assert _status(parse_clothe_body, "text/plain", b"{}", BODY, LIM) == 415
    assert _status(parse_clothe_body, "application/json", b'{"pose": {}, "vertices": []}', BODY, LIM) == 422
    assert _status(parse_clothe_body, "application/json", b'{"extra": 1}', BODY, LIM) == 422
    assert _status(parse_clothe_body, "application/json", b'[1, 2]', BODY, LIM) == 422
    assert _status(parse_clothe_body, "application/json", b'{"pose": {"body_pose": [1e39, 0]}}', BODY, LIM) == 422
    assert _status(parse_clothe_body, "application/json", b'{"pose": {"betas": [0.1]}}', BODY, LIM) == 422
    assert _status(parse_clothe_body, "application/json", b'{"pose": {"expression": [0.1]}}', BODY, LIM) == 422
    assert _status(parse_clothe_body, "application/json", b'{"poses": [{}, {}, {}, {}]}', BODY, LIM) == 422
    with pytest.raises(ApiError) as ei:
        parse_clothe_body("application/json", b'{"pose": {"left_hand_pose": [1, 2, 3]}}', BODY, LIM)
    assert ei.value.field == "pose.left_hand_pose"
    assert check_num_points(None, 100) == 100
    assert _status(check_num_points, 101, 100) == 422


def _error(fn, *a, **k) -> ApiError:
    with pytest.raises(ApiError) as ei:
        fn(*a, **k)
    return ei.value


def test_raw_bodies_are_checked_against_their_declared_shape_once():
    """A raw float32 body: the declared shape (X-Shape, ?batch= or one pose) is checked before the bytes are
    decoded into it; the decoded values then get the finiteness and range checks, all named ``body``."""
    raw = "application/octet-stream"
    v = np.zeros((3, 4, 3), np.float32)
    e = _error(parse_clothe_body, raw, b"", BODY, LIM, shape_header="4,4,3")  # too many poses, before the bytes
    assert (e.status, e.field) == (422, "body") and "at most 3 poses" in e.message
    e = _error(parse_clothe_body, raw, b"", BODY, LIM, batch=2)
    assert (e.status, e.field) == (400, "body")
    e = _error(parse_clothe_body, raw, v.tobytes(), BODY, LIM, batch=3, shape_header="2,4,3")
    assert (e.status, e.field) == (422, "batch")
    e = _error(parse_clothe_body, raw, v.tobytes(), BODY, LIM, shape_header="3,5,3")
    assert (e.status, e.field) == (422, "x-shape")
    for value in (np.nan, 11.0):
        bad = v.copy()
        bad[2, 1, 0] = value
        e = _error(parse_clothe_body, raw, bad.tobytes(), BODY, LIM, batch=3)
        assert (e.status, e.field) == (422, "body"), value
    inp = parse_clothe_body(raw, (v + 0.5).tobytes(), BODY, LIM, shape_header="3,4,3")
    assert inp.kind == "vertices" and inp.batch == 3 and inp.batched and inp.field == "body"
    assert inp.vertices.dtype == np.float32 and inp.vertices.flags.c_contiguous and (inp.vertices == 0.5).all()
    one = parse_clothe_body(raw, v[0].tobytes(), BODY, LIM)
    assert one.vertices.shape == (1, 4, 3) and not one.batched


def test_inputs_name_their_fields_and_chunks_keep_them():
    """The parser records the request field of each input; a chunk of a request names the request's poses."""
    from closet.service.work import ClotheRequest

    assert parse_clothe_body("application/json", b'{"vertices": [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]}',
                             BODY, LIM).field == "vertices"
    assert parse_clothe_body("application/x-npy", _npy(np.zeros((4, 3), np.float32)), BODY, LIM).field == "body"
    assert parse_clothe_body("application/json", b'{"pose": {}}', BODY, LIM).field == "pose"
    inp = parse_clothe_body("application/json", b'{"poses": [{}, {"transl": [0, 1, 0]}, {"transl": [0, 2, 0]}]}',
                            BODY, LIM)
    assert inp.field == "poses" and inp.batch == 3
    req = ClotheRequest(inp, 10, recovery_points=5)
    assert req.work_points == 3 * 15 and req.pose_field(2, "transl") == "poses.2.transl" and req.where(1) == "pose 1 of 3: "
    part = req.chunk(1, 3)
    assert part.batch == 2 and part.input.field == "poses" and part.recovery_points == 5 and part.num_points == 10
    assert part.pose_field(1, "transl") == "poses.2.transl" and part.where(1) == "pose 2 of 3: "
    assert part.input.pose.transl[:, 1].tolist() == [1.0, 2.0]
    v = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3) / 100
    t = np.tile(np.eye(4, dtype=np.float32), (2, 2, 1, 1))
    vin = ClotheInput.of_vertices(v, True, "inputs.body_vertices", joint_transforms=t,
                                  transforms_field="inputs.joint_transforms")
    last = ClotheRequest(vin, 4).chunk(1, 2)
    assert np.array_equal(last.input.vertices, v[1:]) and last.input.joint_transforms.shape == (1, 2, 4, 4)
    assert last.input.transforms_field == "inputs.joint_transforms" and last.where(0) == "pose 1 of 2: "
    assert ClotheRequest(ClotheInput.of_pose(parse_pose({}), False), 4).where(0) == ""


def test_pose_suspects_name_the_implausible_fields():
    from closet.model.body.pose import parse_pose_batch
    from closet.service.outfit import pose_suspects

    pose = parse_pose_batch([{"transl": [12.0, 0, 0], "body_pose": [0.1] * 63},
                             {"global_orient": [20.0, 0, 0], "betas": [30.0], "transl": [1.0, 0, 0]},
                             {"transl": [0, 9.0, 0], "left_hand_pose": [1.0] * 45}, {}])
    assert pose_suspects(pose, 0, 10.0) == [("transl", 12.0)]
    assert pose_suspects(pose, 1, 10.0) == [("betas", 30.0), ("global_orient", 20.0)]  # by how far beyond
    assert pose_suspects(pose, 2, 10.0) == [("transl", 9.0)]  # none implausible: the closest to its bound
    assert pose_suspects(pose, 3, 10.0) == []


# ---- batcher ---------------------------------------------------------------------------------------


def _batcher(calls, delay=0.0, **kw):
    def run(payloads):
        calls.append(list(payloads))
        time.sleep(delay)
        return [p * 10 if p >= 0 else ValueError("negative") for p in payloads]

    return MicroBatcher(run, **kw)


def test_batcher_collects_concurrent_jobs():
    async def main():
        calls = []
        b = _batcher(calls, delay=0.05, max_batch=4, max_wait_s=0.05, queue_size=16)
        await b.start()
        loop = asyncio.get_running_loop()
        arrivals = [b.arrival() for _ in range(10)]
        results = await asyncio.gather(*(b.submit(i, 1, loop.time() + 5, arrivals[i]) for i in range(10)))
        await b.close()
        return calls, results

    calls, results = asyncio.run(main())
    assert [it.result for it in results] == [i * 10 for i in range(10)]
    assert max(len(c) for c in calls) == 4 and sum(len(c) for c in calls) == 10 and len(calls) <= 4
    assert all(it.batch_size >= 1 and it.t_end >= it.t_start >= it.t_enqueue for it in results)


def test_batcher_lone_request_does_not_wait(monkeypatch):
    """With no announced arrivals the worker never waits for more jobs (it does not sit out ``max_wait_s``, here
    an hour); with one announced, it does: counted by the worker's waits for the queue, not by the clock."""
    from closet.service import batcher

    waits: list[float] = []
    real_wait_for = asyncio.wait_for

    def counting_wait_for(aw, timeout):
        if getattr(aw, "__qualname__", "") == "Queue.get":  # the worker waiting for more jobs (not a deadline)
            waits.append(timeout)
        return real_wait_for(aw, timeout)

    monkeypatch.setattr(batcher.asyncio, "wait_for", counting_wait_for)

    async def main():
        b = _batcher([], max_batch=8, max_wait_s=3600.0, queue_size=4)
        await b.start()
        loop = asyncio.get_running_loop()
        result = (await b.submit(1, 1, loop.time() + 30)).result  # were it to wait, this would be DeadlineExceeded
        lone = list(waits)
        arriving = b.arrival()  # a second request announced: the worker waits for it (and it comes)
        first = asyncio.create_task(b.submit(2, 1, loop.time() + 7200))
        while not waits:
            await asyncio.sleep(0)
        second = await b.submit(3, 1, loop.time() + 7200, arriving)
        await b.close()
        return result, lone, [(await first).result, second.result]

    result, lone, batched = asyncio.run(main())
    assert result == 10 and lone == []
    assert batched == [20, 30] and waits and all(0 < w <= 3600.0 for w in waits)


def test_batcher_overload_deadline_errors_and_drain():
    async def main():
        calls = []
        b = _batcher(calls, delay=0.2, max_batch=1, max_wait_s=0.0, queue_size=2)
        await b.start()
        loop = asyncio.get_running_loop()
        tasks = [asyncio.create_task(b.submit(i, 1, loop.time() + 5)) for i in range(6)]
        out = await asyncio.gather(*tasks, return_exceptions=True)
        overloaded = [o for o in out if isinstance(o, Overloaded)]
        assert overloaded and all(o.retry_after >= 1 for o in overloaded)
        assert sum(not isinstance(o, Exception) for o in out) >= 2
        with pytest.raises(ValueError):  # per-job errors go to that job only
            await b.submit(-1, 1, loop.time() + 5)
        with pytest.raises(DeadlineExceeded):  # deadline passes during the computation
            await b.submit(1, 1, loop.time() + 0.05)
        # deadline passes while queued: dropped without being computed
        first = asyncio.create_task(b.submit(7, 1, loop.time() + 5))
        await asyncio.sleep(0.01)
        n_before = len(calls)
        with pytest.raises(DeadlineExceeded):
            await b.submit(8, 1, loop.time() + 0.05)
        await first
        await asyncio.sleep(0.3)
        assert [8] not in calls[n_before:]
        # close finishes queued work, then refuses new work
        pending = [asyncio.create_task(b.submit(i, 1, loop.time() + 5)) for i in range(2)]
        await asyncio.sleep(0)
        await b.close()
        assert [it.result for it in await asyncio.gather(*pending)] == [0, 10]
        with pytest.raises(Draining):
            await b.submit(1, 1, loop.time() + 5)

    asyncio.run(main())


def test_batcher_respects_max_batch_with_multi_pose_jobs():
    async def main():
        calls = []
        b = MicroBatcher(lambda ps: calls.append(ps) or ps, max_batch=4, max_wait_s=0.05, queue_size=16)
        await b.start()
        loop = asyncio.get_running_loop()
        arr = [b.arrival() for _ in range(4)]
        await asyncio.gather(*(b.submit(s, s, loop.time() + 5, a) for s, a in zip([3, 3, 1, 6], arr)))
        await b.close()
        return calls

    calls = asyncio.run(main())
    assert all(sum(c) <= 4 or len(c) == 1 for c in calls)  # an oversize job runs alone


def test_batcher_work_cap_max_batch_points():
    """Jobs of many points are not batched together beyond ``max_batch_points``; small ones still are, and
    a job larger than the cap runs alone."""
    async def main(points):
        calls = []
        b = MicroBatcher(lambda ps: calls.append(ps) or ps, max_batch=8, max_wait_s=0.2, queue_size=16,
                         max_batch_points=10_000)
        await b.start()
        loop = asyncio.get_running_loop()
        arr = [b.arrival() for _ in points]
        res = await asyncio.gather(*(b.submit(i, 1, loop.time() + 5, a, points=p)
                                     for i, (p, a) in enumerate(zip(points, arr))))
        await b.close()
        return calls, [it.result for it in res]

    calls, res = asyncio.run(main([2_000] * 8))  # 8 x 2K: batches of at most 5 jobs (10K points)
    assert res == list(range(8)) and max(len(c) for c in calls) == 5 and sum(len(c) for c in calls) == 8
    calls, res = asyncio.run(main([50_000] * 3))  # each over the cap: one per call
    assert res == [0, 1, 2] and [len(c) for c in calls] == [1, 1, 1]
    calls, res = asyncio.run(main([100] * 8))  # small: one batch of max_batch
    assert res == list(range(8)) and [len(c) for c in calls] == [8]


# ---- auth, settings, metrics -------------------------------------------------------------------------


def test_keystore_and_settings():
    k1 = ApiKey(name="a", key="secret-one", scopes=["infer"])
    k2 = ApiKey(name="b", key_sha256=hashlib.sha256(b"secret-two").hexdigest(), scopes=["read"])
    store = KeyStore([k1, k2])
    assert store.enabled and store.match("secret-one").name == "a" and store.match("secret-two").name == "b"
    assert store.match("secret-three") is None and store.match("") is None
    assert not KeyStore([]).enabled
    with pytest.raises(ValueError):
        ApiKey(key="short")
    with pytest.raises(ValueError):
        ApiKey(key="long-enough", scopes=["root"])
    assert parse_api_key("abcdefgh:infer+read") == {"name": "key0", "key": "abcdefgh", "scopes": ["infer", "read"]}
    s = load_settings(env={"CLOSET_MAX_BATCH": "3", "CLOSET_BUNDLES": "/a:/b", "CLOSET_API_KEYS": "abcdefgh:infer",
                           "CLOSET_MAX_BODY_BYTES": '{"clothe": 1000}'}, port=9)
    assert s.max_batch == 3 and [str(p) for p in s.bundles] == ["/a", "/b"] and s.port == 9
    assert s.api_keys[0].scopes == ["infer"] and s.body_limit("clothe") == 1000 and s.body_limit("v2_infer") > 1000
    assert "abcdefgh" not in repr(s)  # secrets are not printed
    assert Settings().max_fit_residual_m == 0.003
    assert load_settings(env={"CLOSET_MAX_FIT_RESIDUAL_M": "0.01"}).max_fit_residual_m == 0.01
    for bad in (0, -1e-3):
        with pytest.raises(ValueError):
            Settings(max_fit_residual_m=bad)
    with pytest.raises(ValueError):
        Settings(poisson_depth=11)
    with pytest.raises(ValueError):
        Settings(max_body_bytes={"nope": 1})


def test_settings_toml_and_bundle_dirs(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('max_wait_ms = 2.5\n[[api_keys]]\nkey = "abcdefghij"\nscopes = ["admin"]\n')
    s = load_settings(cfg, env={})
    assert s.max_wait_ms == 2.5 and s.api_keys[0].scopes == ["admin"]
    (tmp_path / "root" / "a").mkdir(parents=True)
    (tmp_path / "root" / "a" / "manifest.json").write_text("{}")
    assert resolve_bundle_dirs([tmp_path / "root"]) == [tmp_path / "root" / "a"]
    with pytest.raises(FileNotFoundError):
        resolve_bundle_dirs([tmp_path / "missing"])


def test_metrics_render():
    from prometheus_client.parser import text_string_to_metric_families

    m = Metrics(8)
    m.observer("x")(3, 0.1, [0.01, 0.02])
    names = {f.name for f in text_string_to_metric_families(m.render()[0].decode())}
    assert {"closet_batch_size", "closet_inference_seconds", "closet_queue_wait_seconds"} <= names


def test_blas_limit_applies_and_restores():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from closet.service.runtime import BlasLimit

    def blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]

    before = blas_threads()
    lim = BlasLimit(1)
    lim.apply()
    assert all(n == 1 for n in blas_threads())
    lim.restore()
    assert blas_threads() == before
    BlasLimit(0).apply()  # 0: leave alone
    assert blas_threads() == before


# ---- meshing ---------------------------------------------------------------------------------------


@pytest.mark.skipif(not meshing.available(), reason="open3d (mesh extra) not installed")
def test_poisson_sphere_largest_component():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(3000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pts = 0.3 * n
    v, f, vn = meshing.reconstruct(pts, n, depth=6)
    r = np.linalg.norm(v, axis=1)
    assert len(f) > 500 and abs(np.median(r) - 0.3) < 0.01
    np.testing.assert_allclose(np.linalg.norm(vn, axis=1), 1, atol=1e-4)
    assert (np.sum(vn * v, axis=1) > 0).mean() > 0.95  # outward, like the input normals
    v2, f2, _ = meshing.reconstruct(pts, n, depth=6, trim_quantile=0.05)
    assert len(f2) < len(f)
