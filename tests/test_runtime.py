"""Runtimes and precisions (issue 33): the choice and its refusals, OpenVINO parity with onnxruntime fp32 for
every precision this machine supports, the accuracy records of ``closet calibrate`` and what the service reports.
OpenVINO tests skip where the openvino extra is not installed; none of them is timed."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from closet.export.bundle import BundleError, load_bundle
from closet.export.runtime_openvino import (
    ACCURACY_BOUND,
    RuntimeUnavailable,
    check_record,
    cpu_flags,
    cpu_support,
    openvino_version,
    resolve_precision,
)

HAS_OV = openvino_version() is not None
needs_ov = pytest.mark.skipif(not HAS_OV, reason="the openvino extra is not installed")
GOOD = {"max_mm": 0.5, "mean_mm": 0.02}
BAD = {"max_mm": 8.1, "mean_mm": 0.5}
BF16_CPU, INT8_CPU, PLAIN_CPU = {"avx2", "avx512_bf16"}, {"avx2", "avx512_vnni"}, {"avx2", "fma"}


def manifest(**recs) -> dict:
    return {"accuracy": {"records": {f"openvino/{k}": v for k, v in recs.items()}}}


def test_cpu_flags_and_support(tmp_path):
    f = tmp_path / "cpuinfo"
    f.write_text("processor : 0\nflags\t\t: fpu avx2 fma amx_bf16 amx_int8\n")
    flags = cpu_flags(f)
    assert {"avx2", "amx_bf16", "amx_int8"} <= flags
    assert cpu_support("bf16", flags) is None and cpu_support("int8", flags) is None
    assert "no bf16 dot products" in cpu_support("bf16", PLAIN_CPU)
    assert cpu_support("fp32", set()) is None
    assert cpu_flags(tmp_path / "missing") == set()


def test_onnxruntime_runs_fp32_only():
    assert resolve_precision({}, "onnxruntime", "fp32") == ("onnxruntime", "fp32", None)
    rt, prec, why = resolve_precision(manifest(bf16=GOOD), "onnxruntime", "auto", BF16_CPU)
    assert (rt, prec) == ("onnxruntime", "fp32") and "fp32 only" in why
    with pytest.raises(ValueError, match="needs --runtime openvino"):
        resolve_precision({}, "onnxruntime", "bf16")
    with pytest.raises(ValueError, match="unknown precision"):
        resolve_precision({}, "onnxruntime", "fp8")


def test_auto_picks_the_fastest_allowed_precision():
    m = manifest(bf16=GOOD, int8=GOOD)
    assert resolve_precision(m, "openvino", "auto", BF16_CPU | INT8_CPU, True)[:2] == ("openvino", "bf16")
    rt, prec, why = resolve_precision(m, "openvino", "auto", INT8_CPU, True)
    assert prec == "int8" and "not bf16: this CPU has no bf16" in why
    rt, prec, why = resolve_precision(manifest(bf16=BAD, int8=GOOD), "openvino", "auto", BF16_CPU | INT8_CPU, True)
    assert prec == "int8" and "exceeds the bound" in why
    rt, prec, why = resolve_precision(m, "openvino", "auto", PLAIN_CPU, True)
    assert prec == "fp32" and why.startswith("auto stays fp32") and "no int8 dot products" in why
    rt, prec, why = resolve_precision({}, "openvino", "auto", BF16_CPU | INT8_CPU, True)
    assert prec == "fp32" and "no accuracy record" in why


def test_explicit_precision_is_refused_over_the_bound_or_without_the_cpu():
    with pytest.raises(ValueError, match="exceeds the bound"):
        resolve_precision(manifest(bf16=BAD), "openvino", "bf16", BF16_CPU, True)
    with pytest.raises(ValueError, match="no accuracy record"):
        resolve_precision({}, "openvino", "int8", INT8_CPU, True)
    with pytest.raises(ValueError, match="no bf16 dot products"):
        resolve_precision(manifest(bf16=GOOD), "openvino", "bf16", PLAIN_CPU, True)
    # int8 without VNNI runs (OpenVINO's AVX2 kernels), and says so
    rt, prec, why = resolve_precision(manifest(int8=GOOD), "openvino", "int8", PLAIN_CPU, True)
    assert prec == "int8" and "no int8 dot products" in why
    with pytest.raises(RuntimeUnavailable, match="openvino extra"):
        resolve_precision({}, "openvino", "fp32", PLAIN_CPU, False)
    assert check_record(GOOD) is None and check_record({"max_mm": 1.0, "mean_mm": 0.1}) is None
    assert ACCURACY_BOUND == {"max_mm": 1.0, "mean_mm": 0.1}


def test_settings_fields():
    from closet.service.settings import Settings, load_settings

    s = Settings()
    assert (s.runtime, s.precision) == ("onnxruntime", "fp32")
    s = load_settings(env={"CLOSET_RUNTIME": "openvino", "CLOSET_PRECISION": "auto"})
    assert (s.runtime, s.precision) == ("openvino", "auto")
    with pytest.raises(ValueError):
        Settings(precision="fp16")


def test_the_default_bundle_refuses_a_precision_over_its_record(tmp_path):
    """A manifest whose bf16 record exceeds the bound: serving at bf16 is refused at load, fp32 serves."""
    from closet.service.settings import default_bundle_root

    src = default_bundle_root() / "skirt"
    dst = tmp_path / "skirt"
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m["accuracy"] = manifest(bf16=BAD, int8=BAD)["accuracy"]
    (dst / "manifest.json").write_text(json.dumps(m))
    with pytest.raises((BundleError, RuntimeUnavailable)):
        load_bundle(dst, runtime="openvino", precision="int8")
    b = load_bundle(dst, precision="auto")
    assert (b.runtime, b.precision) == ("onnxruntime", "fp32") and b.runtime_info()["reason"]


@pytest.fixture(scope="module")
def calibrated(shared_bundle, tmp_path_factory):
    """A copy of the session's test bundle with its accuracy records measured (one frame per test clip)."""
    if not HAS_OV:
        pytest.skip("the openvino extra is not installed")
    from closet.export.calibrate import calibrate

    dst = tmp_path_factory.mktemp("calibrated") / "bundle"
    shutil.copytree(shared_bundle.path, dst)
    acc = calibrate(dst, frames_per_clip=1, log=lambda m: None)
    return dst, acc


@needs_ov
def test_calibrate_writes_the_records_and_leaves_the_graphs(calibrated, shared_bundle):
    dst, acc = calibrated
    m = json.loads((dst / "manifest.json").read_text())
    assert m["accuracy"] == acc
    recs = acc["records"]
    assert set(recs) >= {"onnxruntime/fp32", "openvino/fp32", "openvino/bf16", "openvino/int8"}
    for r in recs.values():
        assert {"max_mm", "mean_mm", "normal_max_deg", "normal_mean_deg"} <= set(r)
    assert recs["openvino/fp32"]["max_mm"] < 0.01
    assert acc["poses"]["count"] >= 4 and acc["bound"] == ACCURACY_BOUND
    for f in ("body.onnx", "encode.onnx", "decode.onnx"):
        assert (dst / f).read_bytes() == (shared_bundle.path / f).read_bytes()
    load_bundle(dst)  # every file's sha256 still matches


def _deviation_mm(a, b) -> float:
    return float(np.linalg.norm(a - b, axis=-1).max()) * 1e3


@needs_ov
@pytest.mark.parametrize("precision", ["fp32", "int8", "bf16"])
def test_openvino_parity(calibrated, precision):
    """Every precision this CPU runs stays within its record (plus a margin for other poses) of onnxruntime fp32."""
    from closet.model.body.pose import preset_poses

    dst, acc = calibrated
    if precision == "bf16" and cpu_support("bf16"):
        pytest.skip(cpu_support("bf16"))
    rec = acc["records"][f"openvino/{precision}"]
    if check_record(rec):
        with pytest.raises(BundleError, match="exceeds the bound"):
            load_bundle(dst, runtime="openvino", precision=precision)
        pytest.skip(f"openvino/{precision} is over the bound on this test bundle: refused ({rec['max_mm']:.3g} mm)")
    ref = load_bundle(dst)
    ov = load_bundle(dst, runtime="openvino", precision=precision)
    assert (ov.runtime, ov.precision) == ("openvino", precision)
    pose = preset_poses()["walk"]
    v, A = ref.pose_to_body(pose)
    v2, A2 = ov.pose_to_body(pose)
    assert _deviation_mm(v, v2) < 1e-3  # the body graph is fp32 at every precision
    p0, n0 = ref.clothe(v, A)
    p1, n1 = ov.clothe(v, A)
    bound = 1e-2 if precision == "fp32" else 3 * ACCURACY_BOUND["max_mm"]
    assert _deviation_mm(p0, p1) < bound
    assert np.isfinite(n1).all()
    assert ov.runtime_info()["accuracy"]["max_mm"] == rec["max_mm"]


@needs_ov
def test_the_service_reports_the_runtime(calibrated):
    from closet.service.metrics import Metrics
    from closet.service.outfit import Outfit
    from closet.service.settings import Settings

    dst, acc = calibrated
    settings = Settings(runtime="openvino", precision="auto", warmup=False, jobs_enabled=False)
    metrics = Metrics()
    o = Outfit(load_bundle(dst), settings, metrics)
    info = o.detail()["runtime"]
    assert info["runtime"] == "openvino" and info["requested"] == {"runtime": "openvino", "precision": "auto"}
    assert info["graphs"]["decode"] == "openvino" and info["graphs"]["encode"] == "onnxruntime"
    assert info["precision"] in ("fp32", "bf16", "int8") and info["reason"]
    text = metrics.render()[0].decode()
    assert f'closet_outfit_runtime{{outfit="{o.name}",precision="{info["precision"]}",runtime="openvino"}} 1.0' in text
    o.warm_up()


def test_commands_that_need_openvino_say_so_first(monkeypatch, tmp_path):
    from typer.testing import CliRunner

    import closet.export.runtime_openvino as rov
    from closet.cli.main import app

    monkeypatch.setattr(rov, "openvino_version", lambda: None)
    r = CliRunner().invoke(app, ["calibrate", str(tmp_path)])
    assert r.exit_code == 2 and "openvino extra" in r.output
    r = CliRunner().invoke(app, ["serve", "--runtime", "openvino", "--bundle", str(tmp_path)])
    assert r.exit_code == 2 and "openvino extra" in r.output
    r = CliRunner().invoke(app, ["animate", "walk", "--out", str(tmp_path / "o"), "--runtime", "openvino"])
    assert r.exit_code == 2 and "openvino extra" in r.output


# ---- the staged OpenVINO graph: the cut, the per-point cache, the bf16 region ------------------------------
def _decode_feed(bundle, n: int, pose: str = "walk") -> dict:
    from closet.model.body.pose import preset_poses

    v, A = bundle.pose_to_body(preset_poses()[pose])
    f, root = bundle.encode(v, A)
    return {"vertex_features": f, "root": root, "point_index": np.arange(n, dtype=np.int64)}


def _hidden(bundle) -> list[str]:
    from closet.export.runtime_openvino import bf16_layers

    return bf16_layers(bundle.path / "decode.onnx", int(bundle.manifest["network"]["config"].get("decoder_hidden", 256)))


@needs_ov
def test_stages_cut_the_decoder_without_changing_it(shared_bundle):
    """The decoder cut into its per-point, before, bf16-region and after stages, all compiled fp32, gives
    onnxruntime's points; every stage reads only graph inputs and earlier stages."""
    from closet.export.runtime_openvino import (
        AFTER,
        BEFORE,
        CONSTANT,
        PER_POINT,
        REGION,
        OpenVINOSession,
        core,
        split_stages,
        stages,
    )

    ref = load_bundle(shared_bundle.path)
    feed = _decode_feed(ref, ref.max_points)
    p0, n0 = ref.session("decode").run(["points", "normals"], feed)
    model = core().read_model(str(ref.path / "decode.onnx"))
    hidden = _hidden(ref)
    stage = stages(model, hidden + ["vertex_features"], ("point_index",))
    assert {stage[x] for x in ("vertex_features", "root", "point_index")} == {-1}
    assert set(stage.values()) == {-1, CONSTANT, PER_POINT, BEFORE, REGION, AFTER}
    by_name = {n.get_friendly_name(): n for n in model.get_ordered_ops()}
    for name, k in stage.items():  # no node reads a later stage (constants are copied where read)
        for i in by_name[name].inputs():
            src = stage[i.get_source_output().get_node().get_friendly_name()]
            assert src == CONSTANT or src <= k
    parts = split_stages(model, stage)
    assert [k for k, *_ in parts] == [PER_POINT, BEFORE, REGION, AFTER]
    with pytest.raises(ValueError, match="no MatMul layer or input"):
        stages(model, ["no_such_layer"])

    s = OpenVINOSession(ref.path / "decode.onnx")  # fp32, the per-point part cached
    with pytest.raises(RuntimeError, match="before its first run"):
        _ = s.stages
    p1, n1 = s.run(["points", "normals"], feed)
    assert [k for k, *_ in s.stages] == [PER_POINT, BEFORE]
    assert _deviation_mm(p0, p1) < 1e-2 and float(np.abs(n0 - n1).max()) < 1e-4


@needs_ov
def test_split_matmul_outputs_gives_each_part_its_own_matmul():
    """A constant-weight MatMul whose output is split along its last axis becomes one MatMul per part, with
    the same results (numpy), and no split is left; the parts keep the layer's name."""
    import openvino as ov
    import openvino.opset13 as ops

    from closet.export.runtime_openvino import core, layer_name, split_matmul_outputs

    rng = np.random.default_rng(0)
    x, W = rng.standard_normal((7, 5)).astype(np.float32), rng.standard_normal((6, 5)).astype(np.float32)
    p = ops.parameter([7, 5], np.float32)
    mm = ops.matmul(p, ops.constant(W), False, True)
    mm.set_friendly_name("node_linear_9/WithoutBiases")
    parts = ops.variadic_split(mm, ops.constant(np.array(-1, np.int64)), ops.constant(np.array([2, 4], np.int64)))
    model = ov.Model([ops.result(ops.relu(parts.output(0))), ops.result(parts.output(1))], [p])
    assert split_matmul_outputs(model) == 1
    kinds = [n.get_type_name() for n in model.get_ordered_ops()]
    assert "VariadicSplit" not in kinds and kinds.count("MatMul") == 2
    assert {layer_name(n) for n in model.get_ordered_ops() if n.get_type_name() == "MatMul"} == {"node_linear_9"}
    got = core().compile_model(model, "CPU", {"INFERENCE_PRECISION_HINT": "f32"})([x])
    y = x @ W.T
    np.testing.assert_allclose(got[0], np.maximum(y[:, :2], 0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got[1], y[:, 2:], rtol=1e-5, atol=1e-6)


@needs_ov
def test_openvino_compiles_the_decoder_and_onnxruntime_runs_the_per_pose_graphs(shared_bundle):
    """The openvino runtime compiles only the decoder (the per-pose graphs are faster on onnxruntime), and says
    so; the folded decoder has its joint input-layer GEMM split (no split of a MatMul's output left)."""
    import onnxruntime as ort

    from closet.export.runtime_openvino import OpenVINOSession, folded_model

    b = load_bundle(shared_bundle.path, runtime="openvino", precision="fp32")
    assert isinstance(b.session("body"), ort.InferenceSession) and isinstance(b.session("encode"), ort.InferenceSession)
    assert isinstance(b.session("decode"), OpenVINOSession)
    assert b.runtime_info()["graphs"] == {"body": "onnxruntime", "encode": "onnxruntime", "decode": "openvino"}
    assert load_bundle(shared_bundle.path).runtime_info()["graphs"] == dict.fromkeys(("body", "encode", "decode"), "onnxruntime")
    m = folded_model(shared_bundle.path / "decode.onnx")
    ops_ = m.get_ordered_ops()
    assert not [n for n in ops_ if n.get_type_name() == "VariadicSplit" and n.input_value(0).get_node().get_type_name() == "MatMul"]
    assert any(n.get_friendly_name().endswith("/part1") for n in ops_ if n.get_type_name() == "MatMul")


@needs_ov
def test_the_per_point_stage_runs_once_per_point_set(shared_bundle):
    from closet.export.runtime_openvino import OpenVINOSession

    ref = load_bundle(shared_bundle.path)
    s = OpenVINOSession(ref.path / "decode.onnx")
    a = _decode_feed(ref, 500)
    b = {**_decode_feed(ref, 500, "squat"), "point_index": np.arange(500, 1000, dtype=np.int64)}
    first = s.run(["points"], a)[0]
    assert len(s._cache) == 1
    assert np.array_equal(s.run(["points"], a)[0], first) and len(s._cache) == 1  # kept, not recomputed
    got = s.run(["points"], b)[0]
    assert len(s._cache) == 2
    assert _deviation_mm(got, ref.session("decode").run(["points"], b)[0]) < 1e-2  # another pose, other points
    s.CACHE_BYTES = 1  # over the limit: only the latest point set is kept
    c = {**a, "point_index": np.arange(1000, 1200, dtype=np.int64)}
    s.run(["points"], c)
    assert len(s._cache) == 1
    assert np.array_equal(s.run(["points"], a)[0], first) and len(s._cache) == 1  # computed again


@needs_ov
def test_each_input_shape_runs_its_own_static_compile(shared_bundle):
    """A shape is compiled once with static shapes and reused; at most MAX_SHAPES compiles are kept, the least
    recently used going first; a shape compiled again gives the same points."""
    from closet.export.runtime_openvino import OpenVINOSession

    ref = load_bundle(shared_bundle.path)
    s = OpenVINOSession(ref.path / "decode.onnx")
    s.MAX_SHAPES = 2
    feeds = {n: _decode_feed(ref, n) for n in (100, 120, 140)}
    first = s.run(["points"], feeds[100])[0]
    compiled = s._compiles[next(iter(s._compiles))][0]
    assert all(c.input(i).get_partial_shape().is_static for _, c, _, _ in compiled for i in range(len(c.inputs)))
    assert np.array_equal(s.run(["points"], feeds[100])[0], first) and len(s._compiles) == 1  # reused
    for n in (120, 140):
        got = s.run(["points"], feeds[n])[0]
        assert got.shape == (1, n, 3)
        assert _deviation_mm(got, ref.session("decode").run(["points"], feeds[n])[0]) < 1e-2
    shapes = [dict(k)["point_index"] for k in s._compiles]
    assert shapes == [(120,), (140,)]  # the first went
    assert np.array_equal(s.run(["points"], feeds[100])[0], first)


@needs_ov
def test_a_new_shape_compiles_once_while_compiled_shapes_run(shared_bundle):
    """Threads asking for a shape that is being compiled wait for that one compile; a thread running a compiled
    shape meanwhile does not wait for it."""
    import threading
    import time

    from closet.export.runtime_openvino import OpenVINOSession

    ref = load_bundle(shared_bundle.path)
    s = OpenVINOSession(ref.path / "decode.onnx")
    small, big = _decode_feed(ref, 64), _decode_feed(ref, 96)
    s.run(["points"], small)
    calls, started, release = [], threading.Event(), threading.Event()
    compile_ = s._compile

    def slow_compile(shapes):
        calls.append(shapes["point_index"])
        started.set()
        release.wait(30)
        return compile_(shapes)

    s._compile = slow_compile
    out = {}
    threads = [threading.Thread(target=lambda i=i: out.__setitem__(i, s.run(["points"], big)[0])) for i in range(3)]
    for t in threads:
        t.start()
    assert started.wait(30)
    t0 = time.perf_counter()
    s.run(["points"], small)  # compiled already: runs while the new shape compiles
    assert time.perf_counter() - t0 < 10 and not release.is_set()
    release.set()
    for t in threads:
        t.join(60)
    assert calls == [(96,)] and len(out) == 3
    assert all(np.array_equal(out[i], out[0]) for i in out)


@needs_ov
def test_openvino_decodes_equal_chunks(shared_bundle):
    """Bundle.decode hands OpenVINO chunks of one length, a multiple of OPENVINO_CHUNK_QUANTUM points (the last
    padded with its last point), so that nearby point counts share a compile; the points are onnxruntime's, in
    order, none of the padding returned."""
    from closet.export.bundle import OPENVINO_CHUNK_QUANTUM as Q
    from closet.model.body.pose import preset_poses

    ref = load_bundle(shared_bundle.path)
    b = load_bundle(shared_bundle.path, runtime="openvino", precision="fp32")
    v, A = ref.pose_to_body(preset_poses()["squat"])
    for n in (min(ref.max_points, Q + 145), min(ref.max_points, Q + 44)):  # two chunks each, the second padded
        want = ref.clothe(v, A, n, chunk=100)
        got = b.clothe(v, A, n, chunk=Q)
        assert got[0].shape == (1, n, 3) and _deviation_mm(got[0], want[0]) < 1e-2
        assert float(np.abs(got[1] - want[1]).max()) < 1e-4
    assert [dict(k)["point_index"] for k in b.session("decode")._compiles] == [(Q,)]  # one compile for both


@needs_ov
def test_bf16_runs_its_region_on_bf16_kernels_and_the_rest_fp32(shared_bundle):
    """Where the CPU has bf16 dot products, the region's layers run bf16 and no layer outside it does; the
    points stay within the accuracy bound of onnxruntime fp32 on the test bundle."""
    from closet.export.runtime_openvino import REGION, OpenVINOSession

    if cpu_support("bf16"):
        pytest.skip(cpu_support("bf16"))
    ref = load_bundle(shared_bundle.path)
    feed = _decode_feed(ref, ref.max_points)
    s = OpenVINOSession(ref.path / "decode.onnx", bf16=_hidden(ref) + ["vertex_features"])
    got = s.run(["points"], feed)[0]
    for k, compiled, _, _ in s.stages:
        kinds = {(n.get_rt_info()["layerType"].astype(str), n.get_rt_info()["runtimePrecision"].astype(str))
                 for n in compiled.get_runtime_model().get_ordered_ops()}
        if k == REGION:
            assert ("FullyConnected", "bf16") in kinds
        else:
            assert not any(p == "bf16" for _, p in kinds), k
    ref_p = ref.session("decode").run(["points"], feed)[0]
    d = np.linalg.norm(got - ref_p, axis=-1) * 1e3
    assert 0 < d.max() < ACCURACY_BOUND["max_mm"] and d.mean() < ACCURACY_BOUND["mean_mm"]


@needs_ov
def test_int8_layers_keep_their_int8_kernels_when_the_graph_is_cut(calibrated):
    """The int8 layers run on int8 kernels (u8 activations) in the staged graph too: the constant folding that
    the cut needs runs before the FakeQuantize nodes are inserted."""
    from closet.export.runtime_openvino import OpenVINOSession

    dst, acc = calibrated
    rec = acc["records"]["openvino/int8"]
    s = OpenVINOSession(dst / "decode.onnx", int8=(rec["layers"], rec["activation_ranges"]))
    s.run(["points"], _decode_feed(load_bundle(dst), 64))
    assert len(s.stages) > 1 and s.runtime_precisions().get("u8", 0) >= len(rec["layers"])


@needs_ov
def test_calibrate_records_the_widest_bf16_region_within_the_bound(calibrated):
    from closet.export.calibrate import BF16_REGIONS

    dst, acc = calibrated
    rec = acc["records"]["openvino/bf16"]
    if cpu_support("bf16"):
        assert rec["method"].startswith("emulated") and "bf16_regions" not in acc
        return
    rows = acc["bf16_regions"]
    assert [r["region"] for r in rows] == [what for what, _ in BF16_REGIONS]
    within = [r for r in rows if check_record(r) is None]
    pick = within[0] if within else rows[-1]
    assert (rec["max_mm"], rec["mean_mm"]) == (pick["max_mm"], pick["mean_mm"]) and pick["region"] in rec["method"]
    assert all(r["runtime_precisions"].get("bf16", 0) > 0 for r in rows)


@needs_ov
@pytest.mark.parametrize("outfit", ["skirt", "tshirt", "trousers"])
def test_auto_serves_the_default_bundles_within_the_bound(outfit):
    """``--precision auto`` on the committed bundles: bf16 where the CPU has its dot products (the records
    allow it), else fp32 with the reason; the points it serves stay within the bound of onnxruntime fp32."""
    from closet.model.body.pose import preset_poses
    from closet.service.settings import default_bundle_root

    path = default_bundle_root() / outfit
    b = load_bundle(path, runtime="openvino", precision="auto")
    assert (b.precision == "bf16") == (cpu_support("bf16") is None), b.precision_reason
    assert b.precision_reason and b.runtime_info()["accuracy"] is not None
    ref = load_bundle(path)
    v, A = ref.pose_to_body(preset_poses()["squat"])
    p0, _ = ref.clothe(v, A, 10_000)
    p1, n1 = b.clothe(v, A, 10_000)
    d = np.linalg.norm(p1 - p0, axis=-1) * 1e3
    assert d.max() <= ACCURACY_BOUND["max_mm"] and d.mean() <= ACCURACY_BOUND["mean_mm"]
    assert np.isfinite(n1).all()
