"""The viewer (``GET /viewer``) in a real headless browser: Debian's ``chromium`` driven by Playwright (the system
browser through ``executable_path``; Playwright never downloads one). Skipped when either is missing.

One served default skirt (``closet serve`` in a subprocess), one page, in order: the page loads with no console
errors; a clothe over the socket is drawn (canvas pixels not blank, and different between two poses); dragging a
joint slider updates the body through the socket (the rate is measured and printed); the frames after the first
come without labels and the drawing keeps garment and body apart, with the frame header's timings in the stats;
with drawing off, frames still arrive and nothing is drawn; a motion uploaded from the page becomes a job that
plays at least two frames. Screenshots go to the test's tmp folder (printed) and the rates
to ``viewer_rates.json`` beside them.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from server_process import start, stop

pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install -e '.[dev]')")


def _chromium() -> str | None:
    for p in ("/usr/lib/chromium/chromium", shutil.which("chromium") or "", shutil.which("chromium-browser") or ""):
        if p and os.path.isfile(p) and os.access(p, os.X_OK):
            return p
    return None


CHROMIUM = _chromium()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no system chromium (apt-get install chromium)")
SKIRT = Path(__file__).resolve().parents[1] / "export" / "default" / "skirt"
#: software WebGL (SwiftShader) in a headless browser without a GPU
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--disable-dev-shm-usage"]


@pytest.fixture(scope="module")
def out_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("viewer")
    print(f"\nviewer screenshots and rates: {d}")
    return d


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    jobs = tmp_path_factory.mktemp("viewer-jobs")
    # a shared machine under load starts it slowly
    proc, url = start(SKIRT, "--jobs-dir", str(jobs), timeout=900)
    try:
        yield url
    finally:
        stop(proc)


@pytest.fixture(scope="module")
def page(server):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        ctx = browser.new_context(viewport={"width": 1200, "height": 800})
        pg = ctx.new_page()
        pg.console_errors = []  # every console error and uncaught exception of the page
        pg.on("console", lambda m: pg.console_errors.append(f"console: {m.text}") if m.type == "error" else None)
        pg.on("pageerror", lambda e: pg.console_errors.append(f"pageerror: {e}"))
        pg.goto(server + "/viewer")
        yield pg
        ctx.close()
        browser.close()


def stats(pg) -> dict:
    return pg.evaluate("() => ({...window.viewer.stats})")


def wait_for(pg, expr: str, timeout_s: float = 120.0) -> None:
    pg.wait_for_function(expr, timeout=timeout_s * 1000)


def canvas_pixels(pg, path: Path) -> np.ndarray:
    from PIL import Image

    png = pg.locator("#canvas").screenshot(path=str(path))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def wait_frame_after(pg, seq: int, timeout_s: float = 120.0) -> None:
    """Until the frame of a pose sent after ``seq`` is drawn (and one render has passed)."""
    wait_for(pg, f"() => window.viewer.stats.lastSeq > {seq} && window.viewer.state.inFlight === 0 && "
                 "!window.viewer.state.dirty", timeout_s)
    pg.wait_for_timeout(150)


def record(out_dir: Path, **kv) -> None:
    f = out_dir / "viewer_rates.json"
    d = json.loads(f.read_text()) if f.exists() else {}
    d.update(kv)
    f.write_text(json.dumps(d, indent=1))
    print(f"viewer: {kv}")


def test_page_loads_and_draws_two_poses(page, out_dir):
    wait_for(page, "() => window.viewer.stats.drawn > 0 && window.viewer.presets !== undefined")
    bg = np.array([0x15, 0x17, 0x1C])
    page.click("button[data-preset=arms_down]")
    wait_frame_after(page, stats(page)["lastSeq"])
    a = canvas_pixels(page, out_dir / "pose_arms_down.png")
    page.click("button[data-preset=squat]")
    wait_frame_after(page, stats(page)["lastSeq"])
    b = canvas_pixels(page, out_dir / "pose_squat.png")
    page.screenshot(path=str(out_dir / "page_squat.png"))
    for img in (a, b):  # not blank: many pixels are neither the background nor the floor grid's greys
        lit = (np.abs(img - bg).sum(-1) > 60).mean()
        assert lit > 0.01, f"only {lit:.3%} of the canvas is drawn"
        assert img.std() > 5
    changed = (np.abs(a - b).sum(-1) > 30).mean()
    assert changed > 0.005, f"the two poses differ on only {changed:.3%} of the canvas"
    s = stats(page)
    assert s["connected"] and s["framesReceived"] >= 2
    assert page.console_errors == [], page.console_errors
    record(out_dir, pixels_lit_arms_down=float((np.abs(a - bg).sum(-1) > 60).mean()), pixels_changed=float(changed))


def test_slider_drag_streams_frames(page, out_dir):
    # the page has loaded its presets and drawn (run alone, this test must not drag sliders the page then resets)
    wait_for(page, "() => window.viewer.stats.drawn > 0 && window.viewer.presets !== undefined")
    page.select_option("#joint", "15")  # left shoulder
    box = page.locator("#rz").bounding_box()
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + 4, y)
    page.mouse.down()
    s0, t0 = stats(page), time.perf_counter()
    steps = 120
    for k in range(steps + 1):  # back and forth across the slider for about 4 s
        f = k / steps
        x = box["x"] + 4 + (box["width"] - 8) * (2 * f if f < 0.5 else 2 - 2 * f)
        page.mouse.move(x, y)
        page.wait_for_timeout(30)
    page.mouse.up()
    s1, dt = stats(page), time.perf_counter() - t0
    frames = s1["framesReceived"] - s0["framesReceived"]
    rate = frames / dt
    page.screenshot(path=str(out_dir / "page_slider.png"))
    record(out_dir, slider_seconds=round(dt, 2), slider_frames=frames, slider_frames_per_s=round(rate, 1),
           slider_poses_sent=s1["sent"] - s0["sent"], page_stream_fps=round(s1["streamFps"], 1),
           page_render_fps=round(s1["renderFps"], 1), server_dropped=s1["dropped"], latency_ms=round(s1["latencyMs"], 1))
    assert frames >= 3, f"{frames} frames in {dt:.1f} s of slider drag"
    assert abs(float(page.input_value("#rz")) - (-3.14)) < 0.2  # the drag ended where it began
    assert page.console_errors == [], page.console_errors


def tints(img: np.ndarray) -> tuple[float, float]:
    """Shares of the canvas in the garment's blue and in the body's skin tint (the point shader's two colours)."""
    r, b = img[..., 0], img[..., 2]
    return float((b > r + 40).mean()), float((r > b + 40).mean())


def test_labels_once_and_header_timings(page, out_dir):
    wait_for(page, "() => window.viewer.stats.drawn > 0 && window.viewer.presets !== undefined")
    # the pose messages the page sends from here on, recorded on their way into the (already open) socket
    page.evaluate("""() => { const send = WebSocket.prototype.send; window.sentMessages = [];
      WebSocket.prototype.send = function (d) { window.sentMessages.push(d); return send.call(this, d); }; }""")
    t0 = dict(stats(page)["timing"])
    for preset in ("walk", "arms_down", "squat"):
        page.click(f"button[data-preset={preset}]")
        wait_frame_after(page, stats(page)["lastSeq"])
    s = stats(page)
    sent = [json.loads(m) for m in page.evaluate("() => window.sentMessages")]
    assert len(sent) >= 3 and [m["labels"] for m in sent] == [False] * len(sent), sent
    assert page.evaluate("() => window.viewer.state.labelsFor") == int(page.input_value("#points"))
    garment, body = tints(canvas_pixels(page, out_dir / "pose_squat_labels.png"))
    assert garment > 0.002 and body > 0.002, (garment, body)  # both still told apart without labels in the frames
    frames = s["timing"]["frames"] - t0["frames"]
    assert frames >= 3
    server = (s["timing"]["serverMs"] - t0["serverMs"]) / frames
    compute = (s["timing"]["computeMs"] - t0["computeMs"]) / frames
    latency = (s["timing"]["latencyMs"] - t0["latencyMs"]) / frames
    assert 0 < compute <= server <= latency, (compute, server, latency)
    assert s["timing"]["renders"] > t0["renders"] and s["timing"]["frameJsMs"] > t0["frameJsMs"]
    record(out_dir, garment_share=round(garment, 4), body_share=round(body, 4), server_ms=round(server, 1),
           compute_ms=round(compute, 1), latency_ms=round(latency, 1))
    assert page.console_errors == [], page.console_errors


def test_frames_arrive_undrawn_with_drawing_off(page):
    wait_for(page, "() => window.viewer.stats.drawn > 0")
    page.evaluate("() => { window.viewer.options.draw = false; }")
    try:
        s0 = stats(page)
        page.click("button[data-preset=walk]")
        wait_frame_after(page, s0["lastSeq"])
        s1 = stats(page)
        assert s1["framesReceived"] > s0["framesReceived"] and s1["drawn"] == s0["drawn"]
    finally:
        page.evaluate("() => { window.viewer.options.draw = true; }")
    page.click("button[data-preset=squat]")
    wait_frame_after(page, s1["lastSeq"])
    assert stats(page)["drawn"] > s1["drawn"]
    assert page.console_errors == [], page.console_errors


def test_uploaded_motion_plays_as_a_job(page, out_dir, tmp_path):
    T = 6
    poses = np.zeros((T, 165), np.float32)
    poses[:, 3 * 16 + 2] = np.linspace(-1.2, 0.0, T)  # left shoulder (SMPL-X joint 16) swings
    poses[:, 3 * 17 + 2] = np.linspace(1.2, 0.0, T)
    motion = tmp_path / "swing.npz"
    np.savez(motion, poses=poses, trans=np.zeros((T, 3), np.float32), mocap_framerate=np.float32(30))
    page.select_option("#points", "2000")
    page.set_input_files("#file", str(motion))
    wait_for(page, "() => window.viewer.stats.mode === 'anim' && window.viewer.state.playing", 300)
    played0 = stats(page)["playedFrames"]
    page.fill("#fps", "10")
    page.dispatch_event("#fps", "change")
    t0 = time.perf_counter()
    wait_for(page, f"() => window.viewer.stats.playedFrames >= {played0 + 3}", 60)
    dt = time.perf_counter() - t0
    page.screenshot(path=str(out_dir / "page_job_playing.png"))
    s = stats(page)
    record(out_dir, job_frames=int(page.evaluate("() => window.viewer.state.anim.frames")),
           job_frames_played=s["playedFrames"] - played0, job_play_seconds=round(dt, 2))
    assert page.evaluate("() => window.viewer.state.anim.frames") == T
    page.click("#play")  # pause, then scrub to the last frame
    page.fill("#scrub", str(T - 1))
    page.dispatch_event("#scrub", "input")
    assert stats(page)["playFrame"] == T - 1
    assert page.console_errors == [], page.console_errors
