"""``WS /v1/outfits/{name}/stream``: the binary frame, newest-pose-wins with dropped counts, errors that leave the
socket usable, API keys, per-connection limits, and a client that stops reading (a real server in a subprocess)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from server_process import start, stop
from starlette.websockets import WebSocketDisconnect

from closet.export.bundle import load_bundle
from closet.model.body.pose import parse_pose
from closet.service.app import create_app
from closet.service.routes_stream import HEADER_BYTES, MAGIC, encode_frame, parse_frame
from closet.service.settings import load_settings

SKIRT = Path(__file__).resolve().parents[1] / "export" / "default" / "skirt"
URL = "/v1/outfits/skirt/stream"
POSE = {"global_orient": [0.0, 0.4, 0.0], "body_pose": [[0.0, 0.0, 0.0]] * 15 + [[0.0, 0.0, -1.3], [0.0, 0.0, 1.3]]
        + [[0.0, 0.0, 0.0]] * 4, "transl": [0.0, 0.1, 0.0]}


@pytest.fixture(scope="module")
def skirt():
    return load_bundle(SKIRT)


def make_client(skirt, **kw) -> TestClient:
    settings = load_settings(warmup=False, jobs_enabled=False, **kw)
    return TestClient(create_app(settings, bundles=[skirt]))


@pytest.fixture(scope="module")
def client(skirt):
    with make_client(skirt) as c:
        yield c


def hello(ws) -> dict:
    m = json.loads(ws.receive_text())
    assert m["type"] == "hello", m
    return m


def test_frame_layout_and_values(client, skirt):
    with client.websocket_connect(URL) as ws:
        h = hello(ws)
        assert h["frame"] == {"magic": "CLS1", "header_bytes": HEADER_BYTES, "flags": {"labels": 1}}
        assert h["num_points"] == 10000 and h["max_points"] == skirt.max_points
        ws.send_text(json.dumps({"seq": 41, "num_points": 1500, "labels": True, "pose": POSE}))
        raw = ws.receive_bytes()
    assert raw[:4] == MAGIC and len(raw) == HEADER_BYTES + 1500 * 25
    f = parse_frame(raw)
    assert (f["seq"], f["num_points"], f["flags"], f["dropped"], f["received"]) == (41, 1500, 1, 0, 1)
    assert f["compute_ms"] > 0 and f["server_ms"] >= f["compute_ms"] * 0.5
    v, A = skirt.pose_to_body(parse_pose(POSE, body_joints=21))
    pts, nrm = skirt.clothe(v, A, 1500)
    np.testing.assert_array_equal(f["points"], pts[0])  # the same points as the clothe route's path
    np.testing.assert_array_equal(f["normals"], nrm[0])
    np.testing.assert_array_equal(f["labels"], skirt.point_labels(1500))
    # without labels: no label bytes, flag 0; the count persists from the previous message
    again = parse_frame(encode_frame(7, pts[0], nrm[0], None, 3, 9, 1.5, 2.5))
    assert again["labels"] is None and again["flags"] == 0 and again["dropped"] == 3 and again["received"] == 9


def test_seq_defaults_and_num_points_persist(client):
    with client.websocket_connect(URL) as ws:
        hello(ws)
        ws.send_text(json.dumps({"pose": {}, "num_points": 700}))
        a = parse_frame(ws.receive_bytes())
        ws.send_text(json.dumps({"pose": POSE}))
        b = parse_frame(ws.receive_bytes())
    assert (a["seq"], a["num_points"]) == (1, 700)
    assert (b["seq"], b["num_points"], b["labels"]) == (2, 700, None)


@pytest.mark.parametrize("send,code,field", [
    ("{not json", "invalid_json", "message"),
    (b"\x00\x01binary", "bad_message", "message"),
    ("[1, 2]", "invalid_input", "message"),
    (json.dumps({"pose": {}, "nope": 1}), "invalid_input", "nope"),
    (json.dumps({"num_points": 10}), "invalid_input", "pose"),
    (json.dumps({"pose": {}, "num_points": 0}), "invalid_input", "num_points"),
    (json.dumps({"pose": {}, "num_points": 10**9}), "invalid_input", "num_points"),
    (json.dumps({"pose": {}, "num_points": "many"}), "invalid_input", "num_points"),
    (json.dumps({"pose": {}, "seq": -1}), "invalid_input", "seq"),
    (json.dumps({"pose": {}, "labels": "yes"}), "invalid_input", "labels"),
    (json.dumps({"pose": {"body_pose": [1.0]}}), "invalid_input", "pose.body_pose"),
    (json.dumps({"pose": {"global_orient": [float("nan")] * 3}}).replace("NaN", "1e999"), "invalid_input",
     "pose.global_orient"),
    (json.dumps({"pose": {"jaw_pose": [0.1, 0, 0]}}), "invalid_input", "pose.jaw_pose"),
    (json.dumps({"pose": {"transl": [1e30, 0, 0]}}), "pose_out_of_range", "pose.transl"),
    (json.dumps({"pose": {}, "pad": "x" * 70000}), "message_too_large", "message"),
])
def test_bad_messages_get_an_error_and_the_socket_stays_usable(client, send, code, field):
    with client.websocket_connect(URL) as ws:
        hello(ws)
        ws.send_bytes(send) if isinstance(send, bytes) else ws.send_text(send)
        err = json.loads(ws.receive_text())
        assert err["type"] == "error" and err["error"]["code"] == code and err["error"]["field"] == field, err
        assert isinstance(err["status"], int) and err["error"]["message"]
        ws.send_text(json.dumps({"seq": 5, "pose": POSE, "num_points": 300}))
        f = parse_frame(ws.receive_bytes())
        assert f["seq"] == 5 and f["num_points"] == 300


def test_newest_pose_wins_and_drops_are_counted(client):
    with client.websocket_connect(URL) as ws:
        hello(ws)
        k = 12
        for i in range(1, k + 1):
            p = dict(POSE, transl=[0.0, 0.01 * i, 0.0])
            ws.send_text(json.dumps({"seq": i, "pose": p, "num_points": 20000}))
        frames = []
        while not frames or frames[-1]["seq"] != k:
            frames.append(parse_frame(ws.receive_bytes()))
    seqs = [f["seq"] for f in frames]
    assert seqs == sorted(seqs) and seqs[-1] == k
    assert frames[-1]["received"] == k
    assert frames[-1]["dropped"] == k - len(frames)  # every pose was either clothed or dropped, and counted
    assert len(frames) < k  # the server clothes slower than 12 poses arrive at once: stale ones were dropped


def test_metrics_count_frames_drops_and_errors(client):
    text = client.get("/metrics").text
    assert 'closet_stream_frames_total{outfit="skirt"}' in text
    assert 'closet_stream_dropped_total{outfit="skirt"}' in text
    assert 'closet_stream_errors_total{code="invalid_json"}' in text
    assert "closet_stream_connections 0.0" in text


def test_unknown_outfit(client):
    with client.websocket_connect("/v1/outfits/nope/stream") as ws:
        err = json.loads(ws.receive_text())
        assert err["status"] == 404 and err["error"]["field"] == "name"
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.receive_text()
    assert exc.value.code == 4404


def test_api_keys(skirt):
    keys = [{"key": "secret-infer", "scopes": ["infer"]}, {"key": "secret-read", "scopes": ["read"]}]
    with make_client(skirt, api_keys=keys) as c:
        with c.websocket_connect(URL, headers={"Authorization": "Bearer secret-infer"}) as ws:  # header
            hello(ws)
            ws.send_text(json.dumps({"pose": {}, "num_points": 100}))
            assert parse_frame(ws.receive_bytes())["num_points"] == 100
        with c.websocket_connect(URL) as ws:  # browsers: the first message
            ws.send_text(json.dumps({"api_key": "secret-infer"}))
            hello(ws)
        for first, status in ((json.dumps({"pose": {}}), 401), (json.dumps({"api_key": "wrong-key-123"}), 401),
                              (json.dumps({"api_key": "secret-read"}), 403)):
            with c.websocket_connect(URL) as ws:
                ws.send_text(first)
                err = json.loads(ws.receive_text())
                assert err["status"] == status and err["error"]["field"] == "authorization", err
                with pytest.raises(WebSocketDisconnect) as exc:
                    ws.receive_text()
                assert exc.value.code == 4000 + status
        with c.websocket_connect(URL, headers={"Authorization": "Bearer nope-nope-nope"}) as ws:
            assert json.loads(ws.receive_text())["status"] == 401


def test_connection_limit_and_rate_limit(skirt):
    with make_client(skirt, stream_max_connections=1, stream_max_messages_per_s=5) as c:
        with c.websocket_connect(URL) as ws:
            hello(ws)
            with c.websocket_connect(URL) as ws2:
                err = json.loads(ws2.receive_text())
                assert err["status"] == 429 and err["error"]["code"] == "too_many_streams"
                with pytest.raises(WebSocketDisconnect) as exc:
                    ws2.receive_text()
                assert exc.value.code == 4429
            for i in range(1, 31):  # 30 messages at once, 5 per second allowed
                ws.send_text(json.dumps({"seq": i, "pose": {}, "num_points": 50}))
            got_rate_error, last = False, None
            deadline = time.time() + 60
            while time.time() < deadline:
                m = ws.receive()
                if m.get("text"):
                    e = json.loads(m["text"])
                    got_rate_error |= e["error"]["code"] == "rate_limited"
                    continue
                last = parse_frame(m["bytes"])
                if last["received"] + last["dropped"] >= 30 and got_rate_error:
                    break
            assert got_rate_error and last is not None
            assert last["received"] <= 6 < last["dropped"]  # the bucket holds 5; the excess dropped unread
        with c.websocket_connect(URL) as ws:  # the first socket closed: room again
            hello(ws)


# ---- a real server: a client that stops reading -------------------------------------------------------------
def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the server's RSS from /proc")
def test_a_client_that_stops_reading_does_not_grow_the_server():
    websockets = pytest.importorskip("websockets.sync.client")
    import httpx

    env = {"CLOSET_STREAM_SEND_TIMEOUT_S": "4", "CLOSET_STREAM_MAX_MESSAGES_PER_S": "10000"}
    proc, url = start(SKIRT, "--no-jobs", "--no-warmup", env=env, timeout=300)
    try:
        ws_url = url.replace("http://", "ws://") + URL
        with websockets.connect(ws_url, max_size=None) as ws:  # warm: a few frames of 50,000 points
            # the client offers permessage-deflate (its default); the server declines it: frames go uncompressed
            assert ws.response.headers.get("Sec-WebSocket-Extensions") is None, ws.response.headers
            json.loads(ws.recv())
            for _ in range(3):
                ws.send(json.dumps({"pose": POSE, "num_points": 50000}))
                ws.recv()
        rss0 = _rss_mb(proc.pid)
        # max_queue=1: the client library stops reading the socket once one message waits, like a stalled client
        with websockets.connect(ws_url, max_size=None, max_queue=1) as ws:
            json.loads(ws.recv())
            sent, peak, ended = _stall(proc, url, ws, rss0)
        assert ended, "the server did not close the socket of a client that stopped reading"
        t2 = time.time()  # and it is gone from the server
        while "closet_stream_connections 0.0" not in httpx.get(url + "/metrics").text:
            assert time.time() - t2 < 30, "the stalled socket was not closed"
            time.sleep(0.5)
        assert sent > 200, sent  # the server kept reading poses while the client did not read frames
        # unbounded, the frames not read would take sent x 1.2 MB; here at most a few frames
        assert peak - rss0 < 150, f"server RSS {rss0:.0f} -> {peak:.0f} MB with {sent} poses sent"
        metrics = httpx.get(url + "/metrics").text
        dropped = [float(x.split()[-1]) for x in metrics.splitlines() if x.startswith("closet_stream_dropped_total")]
        assert dropped and dropped[0] > sent / 2
        print(f"stalled client: {sent} poses sent, server RSS {rss0:.0f} -> peak {peak:.0f} MB, "
              f"{dropped[0]:.0f} dropped")
    finally:
        stop(proc)


def _stall(proc, url, ws, rss0):
    """Send poses without reading frames until the server drops the socket (or 30 s): poses sent, the server's
    RSS peak meanwhile (/healthz answered throughout), whether the server ended the socket."""
    import httpx

    stop = threading.Event()
    sent, ended = 0, False

    def flood():
        nonlocal sent, ended
        msg = json.dumps({"pose": POSE, "num_points": 50000})  # 1.2 MB frames
        try:
            while not stop.is_set():
                ws.send(msg)
                sent += 1
                time.sleep(0.002)
        except Exception:  # the server closed the stalled socket
            ended = True

    th = threading.Thread(target=flood, daemon=True)
    th.start()
    peak = rss0
    t1 = time.time()
    while time.time() - t1 < 30 and th.is_alive():
        peak = max(peak, _rss_mb(proc.pid))
        assert httpx.get(url + "/healthz", timeout=10).status_code == 200  # the server keeps answering
        time.sleep(0.25)
    stop.set()
    th.join(10)
    assert not th.is_alive()
    return sent, peak, ended
