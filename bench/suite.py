"""The whole performance table in one command, measured side by side in one run.

    python -m bench [--bundle export/default/skirt] [--before DIR] [--points 50000] [--threads 2] [--no-write]

Rows: the machine (CPU model and the ISA flags that matter: AVX-512, VNNI, bf16, AMX); the GEMM floor of
the bundle's network (its FLOPs per frame over this machine's measured fp32 matmul rate); seconds per
frame for every runtime (onnxruntime in point chunks and in one call, TorchScript, eager; ``--before``
adds another bundle, e.g. the previous format, in the same run); every runtime and precision the bundle's
manifest records (``runtimes``: onnxruntime and OpenVINO fp32, bf16, int8, interleaved frame by frame,
``bench_precision.py``); int8 (onnxruntime static quantisation of the decoder's hidden layers) with its time
and largest point deviation on the bundle's trained weights;
the batching gain; HTTP end to end against the bare bundle; animation frames per second; Poisson
reconstruction per frame; a training step of the default recipe; peak memory of each group.

Each group runs in a child process of its own, one after the other, so that its peak resident memory is
its own and no group runs beside another. onnxruntime runs with the service's options (no spinning worker
threads: with several sessions in one process, idle spinning pools take the cores from the busy one). The torch runtimes use the bundle's network configuration with
random weights (time does not depend on the weights; a bundle carries no checkpoint); everything else
runs the bundle itself. The table is printed and written into ``bench/RESULTS.md`` between the
``bench:begin``/``bench:end`` markers (``--no-write`` only prints).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import multiprocessing as mp
import re
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # the bench_* scripts beside this file

from bench_export import timeit as timed  # noqa: E402  (median seconds of repeated calls after warm-up)
from machine import ISA, cpu_info  # noqa: E402

END = "<!-- bench:end -->"


def markers(only: list[str] | None) -> tuple[str, str, str]:
    """Begin marker, end marker and heading of the RESULTS.md block a run replaces: the whole table, or one
    block per ``--only`` selection (so timing one group never erases the others' numbers)."""
    if not only:
        return "<!-- bench:begin (python -m bench) -->", END, "## The whole table (`python -m bench`)"
    key = " ".join(only)
    return f"<!-- bench:begin (python -m bench --only {key}) -->", f"<!-- bench:end ({key}) -->", \
        f"## `python -m bench --only {key}`"


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _poses(bundle, n: int):
    from closet.model.body.pose import preset_poses

    presets = preset_poses()
    names = [k for k in ("walk", "squat", "arms_down", "stride", "sit") if k in presets][:n]
    return [bundle.pose_to_body(presets[k]) for k in names]


# ---- groups (each runs in a child process) ---------------------------------------------------------------
def group_onnxruntime(a: dict) -> dict:
    """onnxruntime fp32 (chunked and in one call), batching, int8 on the trained weights."""
    from closet.export.bundle import load_bundle

    b = load_bundle(a["bundle"], threads=a["threads"], spinning=False)  # the service's options
    n, rep = min(a["points"], b.max_points), a["repeat"]
    bodies = _poses(b, 3)
    v, A = bodies[0]
    out = {"points": n, "graphs": list(b.graphs)}
    out["ort_chunked"] = timed(lambda: b.clothe(v, A, n), rep)
    out["ort_one_call"] = timed(lambda: b.clothe(v, A, n, chunk=n), rep) if b.graphs != ("clothe",) else None
    # batching: 8 different poses in one call against 8 calls of one
    V = np.concatenate([bodies[i % len(bodies)][0] for i in range(8)])
    T = np.concatenate([bodies[i % len(bodies)][1] for i in range(8)])
    out["batch1_per_pose"] = timed(lambda: [b.clothe(V[i : i + 1], T[i : i + 1], n) for i in range(8)], 3) / 8
    out["batch8_per_pose"] = timed(lambda: b.clothe(V, T, n), 3) / 8
    out["peak_mb_fp32"] = peak_mb()  # serving memory: before the other bundle and the int8 copy
    if a.get("before"):
        old = load_bundle(a["before"], threads=a["threads"], spinning=False)
        out["before"] = {"format": old.format, "s": timed(lambda: old.clothe(v, A, n), rep)}
    out["gemm_rate"] = _ort_gemm_rate(b, n, a["threads"], rep)
    if b.graphs == ("encode", "decode"):
        out["int8"] = _int8(b, bodies, n, rep)
    out["peak_mb"] = peak_mb()
    return out


def _ort_gemm_rate(b, n: int, threads: int, rep: int) -> float:
    """onnxruntime's fp32 rate (FLOP/s) on the decoder's own layer shape: 8 chained ``H x H`` Gemms (no
    activation) over ``n`` rows, run as the bundle runs its decoder (chunks side by side, one thread each)."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    H = int(b.manifest["network"]["config"].get("decoder_hidden", 256))
    rng = np.random.default_rng(0)
    nodes, inits, x = [], [], "x"
    for k in range(8):
        inits += [numpy_helper.from_array((rng.standard_normal((H, H)) / np.sqrt(H)).astype(np.float32), f"w{k}"),
                  numpy_helper.from_array(np.zeros(H, np.float32), f"b{k}")]
        nodes.append(helper.make_node("Gemm", [x, f"w{k}", f"b{k}"], [f"y{k}"]))
        x = f"y{k}"
    g = helper.make_graph(nodes, "gemms", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", H])],
                          [helper.make_tensor_value_info(x, TensorProto.FLOAT, ["n", H])], inits)
    model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    xs = np.array_split(rng.standard_normal((n, H)).astype(np.float32), max(1, threads))
    with cf.ThreadPoolExecutor(len(xs)) as ex:
        t = timed(lambda: list(ex.map(lambda c: sess.run(None, {"x": c}), xs)), rep)
    return 2 * 8 * n * H * H / t


def _int8(b, bodies, n: int, rep: int) -> dict:
    """Static int8 of the decoder's hidden layers (QLinear operators, per-channel weights, activations
    calibrated on the bodies), quantised from the constant-folded graph. The input-term, skip and output
    layers stay fp32 (they see positions and produce the output). onnxruntime's dynamic quantisation takes
    MatMul only, not the decoder's Gemm layers, so it is not a variant here. Time of the decoder and
    largest point deviation from fp32 over the bodies."""
    import onnx
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    tmpdir = tempfile.TemporaryDirectory()
    src = Path(tmpdir.name) / "folded.onnx"  # the constants folded first, so that the weights are initializers
    fold = ort.SessionOptions()
    fold.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    fold.optimized_model_filepath = str(src)
    ort.InferenceSession(str(b.path / "decode.onnx"), fold, providers=["CPUExecutionProvider"])
    names = [nd.name for nd in onnx.load(str(src), load_external_data=False).graph.node
             if nd.op_type in ("Gemm", "MatMul") and re.match(r"/(trunk\.[1-9]|branch_[rn])/", nd.name)]  # pose decoder
    feeds = []
    for v, A in bodies:
        f, root = b.encode(v, A)
        feeds += [{"vertex_features": f, "root": root, "point_index": np.arange(i, min(n, i + 4096), dtype=np.int64)}
                  for i in range(0, n, n // 3 + 1)]

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(feeds)

        def get_next(self):
            return next(self.it, None)

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1  # as the bundle's own decode session: the chunks run side by side
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sessions = {}
    with tmpdir as tmp:
        q = Path(tmp) / "static.onnx"
        quantize_static(str(src), str(q), Reader(), quant_format=QuantFormat.QOperator, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, per_channel=True, nodes_to_quantize=names)
        sessions["static"] = ort.InferenceSession(str(q), opts, providers=["CPUExecutionProvider"])
    fp32 = b.session("decode")

    def run(s, f, root):
        return b.decode(f, root, np.arange(n, dtype=np.int64), session=s)[0]

    encoded = [b.encode(v, A) for v, A in bodies]
    refs = [run(fp32, f, root) for f, root in encoded]
    f, root = encoded[0]
    out = {"layers": len(names), "decode_fp32": timed(lambda: run(fp32, f, root), rep),
           "encode": timed(lambda: b.encode(*bodies[0]), rep), "variants": {}}
    for name, sess in sessions.items():
        d = [np.linalg.norm(run(sess, f_, r_) - ref, axis=-1) for (f_, r_), ref in zip(encoded, refs)]
        out["variants"][name] = {"decode": timed(lambda sess=sess: run(sess, f, root), rep),
                                 "max_mm": max(float(x.max()) for x in d) * 1e3,
                                 "mean_mm": float(np.mean([x.mean() for x in d])) * 1e3}
    return out


def group_runtimes(a: dict) -> dict:
    """Every runtime and precision this machine can run (issue 33), side by side in one process
    (``bench_precision.measure``: the configurations interleaved frame by frame over ``repeat`` rounds, medians):
    seconds per frame and the point deviation from onnxruntime fp32 over the bench poses. A reduced precision
    runs as its manifest record says (``closet calibrate``), even where serving would refuse it (noted)."""
    from bench_precision import load_line, measure

    start = load_line()
    res = measure(Path(a["bundle"]), a["points"], max(5, a["repeat"]), a["threads"])
    return {"rows": res["rows"], "load": f"{start} at the start, {load_line()} at the end"}


def group_torch(a: dict) -> dict:
    """GEMM floor (FLOPs and the measured matmul rate), eager and TorchScript per frame."""
    import copy

    import torch
    from bench_export import count_flops, matmul_rate

    from closet.export.build import query_points, trace_torchscript
    from closet.export.bundle import load_bundle
    from closet.export.graphs import DecodeGraph, EncodeGraph, graph_activations_
    from closet.model.body import load_body_model
    from closet.model.network.closet import ClosetConfig, ClosetModel

    torch.set_num_threads(a["threads"])
    b = load_bundle(a["bundle"])
    body = load_body_model(str(b.path / "body.npz"))  # the bundle's own body, frozen
    cfg = ClosetConfig.from_dict(b.manifest["network"]["config"])
    torch.manual_seed(0)
    model = ClosetModel(cfg, body.rest_vertices, body.faces).eval()
    model = graph_activations_(copy.deepcopy(model).fuse_batchnorm_())
    n = min(a["points"], b.max_points)
    fi, bary = query_points(model.template, model.faces, n)
    enc = EncodeGraph(model, body.weights, body.rest_joints[0]).eval()
    dec = DecodeGraph(model, fi, bary, 0).eval()
    v, A = (torch.as_tensor(x) for x in _poses(b, 1)[0])
    idx = torch.arange(n)

    def eager():
        with torch.no_grad():
            return dec(*enc(v, A), idx)

    flops = count_flops(lambda *args: eager(), ())
    rate = matmul_rate()
    with torch.no_grad():
        ts_enc = trace_torchscript(enc, (v, A))
        ts_dec = trace_torchscript(dec, (*enc(v, A), idx[:257]))

    def scripted():
        with torch.no_grad():
            return ts_dec(*ts_enc(v, A), idx)

    # the TorchScript profiling executor optimises the graph over its first calls: three warm-up calls
    return {"flops": flops, "rate": rate, "eager": timed(eager, a["repeat"]), "torchscript": timed(scripted, a["repeat"], 3),
            "peak_mb": peak_mb()}


def group_http(a: dict) -> dict:
    """One pose request (JSON in, npz out) through `closet serve` against the bare bundle for the same pose."""
    import httpx
    from bench_service import Server, pose_dict

    from closet.export.bundle import load_bundle
    from closet.model.body.pose import parse_pose

    b = load_bundle(a["bundle"], threads=a["threads"], spinning=False)
    bodies = [json.dumps({"pose": pose_dict(i)}) for i in range(a["repeat"] + 1)]
    poses = [parse_pose(pose_dict(i)) for i in range(a["repeat"] + 1)]
    http, bare = [], []
    with Server(Path(a["bundle"]), "--onnx-threads", str(a["threads"])) as s, httpx.Client(base_url=s.url, timeout=120) as c:
        url = f"/v1/outfits/{b.name}/clothe"
        c.post(url, content=bodies[0], headers={"content-type": "application/json"}).raise_for_status()
        b.clothe(*b.pose_to_body(poses[0]))
        for body, pose in zip(bodies[1:], poses[1:]):
            t = time.perf_counter()
            b.clothe(*b.pose_to_body(pose))
            bare.append(time.perf_counter() - t)
            t = time.perf_counter()
            c.post(url, content=body, headers={"content-type": "application/json"}).raise_for_status()
            http.append(time.perf_counter() - t)
    return {"http": statistics.median(http), "bare": statistics.median(bare),
            "ratio": statistics.median(h / x for h, x in zip(http, bare))}


def group_animation(a: dict) -> dict:
    """`closet animate` of a looped walk, npz out, one worker."""
    from bench_animate import timed_run

    from closet.animation import AnimateOptions, MotionInput
    from closet.model.body.sequence import loop_motion
    from closet.model.data.motions import load_deepmimic

    frames = a["anim_frames"]
    m = loop_motion(load_deepmimic("walk", fps=30), (frames - 1) / 30.0)
    s = timed_run(a["bundle"], MotionInput(m.name, m.fps, pose=m.pose), AnimateOptions(num_points=a["anim_points"]),
                  threads=a["threads"])
    return {"frames": frames, "points": a["anim_points"], "seconds": s, "peak_mb": peak_mb()}


def group_poisson(a: dict) -> dict:
    """Screened Poisson reconstruction (the service's mesh output) of one clothed frame."""
    from closet.export.bundle import load_bundle
    from closet.service import meshing

    if not meshing.available():
        return {"skipped": meshing.unavailable_reason()}
    b = load_bundle(a["bundle"], threads=a["threads"], spinning=False)
    v, A = _poses(b, 1)[0]
    p, nrm = b.clothe(v, A, min(a["points"], b.max_points))
    t = timed(lambda: meshing.reconstruct(p[0], nrm[0]), 3)
    verts, faces = meshing.reconstruct(p[0], nrm[0])[:2]
    return {"seconds": t, "points": p.shape[1], "faces": int(len(faces)), "peak_mb": peak_mb()}


def group_training(a: dict) -> dict:
    """One optimiser step of the default outfit recipe (``configs/default_skirt.json``) on the full body:
    frames without a cloth solve (the time of a step does not depend on the garment)."""
    import torch

    from closet.model.body import load_body_model
    from closet.model.data.synth import offset_frames
    from closet.model.train.trainer import TrainConfig, Trainer

    cfg = json.loads((HERE.parent / "configs" / "default_skirt.json").read_text())
    with tempfile.TemporaryDirectory() as tmp:
        cfg.update(out_dir=tmp, threads=a["threads"])
        cfg = TrainConfig.from_dict(cfg)
        body = load_body_model(cfg.body)
        frames = offset_frames(body, n_frames=8, points=40_000)
        tr = Trainer(cfg, frames=frames, body=body, progress=False)
        tr.model.train()
        g = torch.Generator().manual_seed(0)
        steps = [torch.randperm(8, generator=g)[: cfg.batch_size] for _ in range(a["train_steps"] + 2)]
        it = iter(steps)
        s = timed(lambda: tr.step(next(it), use_normal=True), a["train_steps"], warmup=2)
    return {"seconds": s, "batch": cfg.batch_size, "query_points": cfg.query_points, "peak_mb": peak_mb()}


def group_backbones(a: dict) -> dict:
    """POP (UV UNet) against CloSET (PointNet++ surface features) at the paper's sizes, eager torch, the same
    point count and the same decoders, on the full body: per frame, the per-pose part with each one's
    garment branch computed once beforehand (both are constant for a fixed outfit). POP reads its features
    at its valid UV pixels (up to the point count), CloSET at stratified surface points."""
    import torch

    from closet.model.body import load_body_model
    from closet.model.network.closet import ClosetConfig, ClosetModel

    torch.set_num_threads(a["threads"])
    body = load_body_model("anny")
    v, A = body.rest_vertices.float()[None], torch.eye(4).expand(1, body.num_joints, 4, 4)
    vt = body.vertex_frames(A)
    out = {}
    for name, cfg in (("pop", ClosetConfig(encoder="uv", etd=True)), ("closet", ClosetConfig())):
        torch.manual_seed(0)
        m = ClosetModel(cfg, body.rest_vertices, body.faces, body.uv, body.uv_faces).eval()
        m.fuse_batchnorm_()
        fi, b = m.fixed_queries(a["points"])
        with torch.no_grad():
            g = m.garment_branch(torch.tensor([0]), fi, b)

        def frame(m=m, g=g, fi=fi, b=b):
            with torch.no_grad():
                return m.pose_branch(v, vt, g["phi_g"], g["r_g"], g["n_g"], fi, b)

        out[name] = {"seconds": timed(frame, max(2, a["repeat"] // 2)), "points": int(fi.shape[0]),
                     "parameters": m.parameter_summary()["network"]}
    out["peak_mb"] = peak_mb()
    return out


GROUPS = {"onnxruntime": group_onnxruntime, "runtimes": group_runtimes, "torch": group_torch, "http": group_http, "animation": group_animation,
          "poisson": group_poisson, "training": group_training, "backbones": group_backbones}


def run_group(name: str, args: dict) -> dict:
    """``GROUPS[name](args)`` in a fresh child process (spawned: no state shared with this one)."""
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        return ex.submit(GROUPS[name], args).result()


# ---- the table ---------------------------------------------------------------------------------------------
def table(res: dict, args: dict) -> str:
    model, flags = cpu_info()
    ort_, tor = res.get("onnxruntime", {}), res.get("torch", {})
    rows = []
    floor = tor["flops"] / tor["rate"] if tor else None

    def frame_row(name: str, s: float | None, note: str = "") -> None:
        if s is not None:
            rows.append((name, f"{s * 1e3:.1f} ms", f"{s / floor:.2f}x floor" if floor else "", note))

    if tor:
        rows.append(("GEMM floor", f"{floor * 1e3:.1f} ms", "1.00x floor",
                     f"{tor['flops'] / 1e9:.1f} GFLOP per frame at {tor['rate'] / 1e9:.0f} GFLOP/s (fp32 2048^3 matmul)"))
    if ort_ and tor and ort_.get("gemm_rate"):
        rows.append(("onnxruntime GEMM rate at the decoder's shape", f"{ort_['gemm_rate'] / 1e9:.0f} GFLOP/s",
                     f"{tor['rate'] / ort_['gemm_rate']:.2f}x floor",
                     "8 chained H x H Gemms, no activation, as the decoder runs: the best a frame of these layers "
                     "can do in onnxruntime fp32"))
    if ort_:
        frame_row("onnxruntime fp32, point chunks", ort_["ort_chunked"], f"format {'+'.join(ort_['graphs'])}; target <= 1.5x floor")
        frame_row("onnxruntime fp32, one call", ort_.get("ort_one_call"), "all points in one decode call")
        if ort_.get("before"):
            frame_row(f"onnxruntime fp32, --before ({ort_['before']['format']})", ort_["before"]["s"], args["before"])
    if tor:
        frame_row("TorchScript", tor["torchscript"], "random weights, same network")
        frame_row("eager PyTorch", tor["eager"], "random weights, same network")
    rt = res.get("runtimes")
    if rt:
        t0 = rt["rows"]["onnxruntime/fp32"]["s"]
        for key, r in rt["rows"].items():
            if "s" not in r:
                rows.append((f"runtime {key}", "n/a", "", r["skipped"]))
                continue
            note = (f"max deviation {r['max_mm']:.3f} mm, mean {r['mean_mm']:.4f} mm from onnxruntime fp32; "
                    f"{len(r['times'])} interleaved frames, {min(r['times']) * 1e3:.0f}-{max(r['times']) * 1e3:.0f} ms")
            if r.get("note"):
                note += f"; {r['note']}"
            if r.get("precisions"):
                note += f"; decoder layers by precision: {r['precisions']}"
            rows.append((f"runtime {key}", f"{r['s'] * 1e3:.1f} ms",
                         f"{r['s'] / t0:.2f}x fp32 onnxruntime" + (f", {r['s'] / floor:.2f}x floor" if floor else ""), note))
        rows.append(("runtimes: load while timed", "", "", rt["load"]))
    q = ort_.get("int8")
    if q:
        tot32 = q["decode_fp32"] + q["encode"]
        for name, r in q["variants"].items():
            tot8 = r["decode"] + q["encode"]
            rows.append((f"frame with int8 decoder ({name})", f"{tot8 * 1e3:.1f} ms", f"{tot8 / tot32:.2f}x fp32",
                         f"{q['layers']} hidden layers int8, decoder {r['decode'] * 1e3:.1f} vs {q['decode_fp32'] * 1e3:.1f} ms "
                         f"fp32; max deviation {r['max_mm']:.2f} mm, mean {r['mean_mm']:.3f} mm (bound 0.5 mm; target 0.7x)"))
    if ort_:
        rows.append(("batching, 8 poses in one call", f"{ort_['batch8_per_pose'] * 1e3:.1f} ms / pose",
                     f"{ort_['batch1_per_pose'] / ort_['batch8_per_pose']:.2f}x gain",
                     f"against {ort_['batch1_per_pose'] * 1e3:.1f} ms / pose one at a time"))
    h = res.get("http")
    if h:
        rows.append(("HTTP end to end (pose JSON -> npz)", f"{h['http'] * 1e3:.1f} ms", f"{h['ratio']:.2f}x bare",
                     f"bare bundle {h['bare'] * 1e3:.1f} ms, same options"))
    an = res.get("animation")
    if an:
        rows.append(("animation (closet animate, 1 worker)", f"{an['frames'] / an['seconds']:.2f} frames/s", "",
                     f"{an['frames']} frames of a looped walk, {an['points']} points, npz out"))
    po = res.get("poisson")
    if po and "skipped" not in po:
        rows.append(("Poisson mesh per frame", f"{po['seconds'] * 1e3:.0f} ms", "", f"{po['points']} points -> {po['faces']} faces"))
    elif po:
        rows.append(("Poisson mesh per frame", "n/a", "", po["skipped"]))
    tr = res.get("training")
    if tr:
        rows.append(("training step (default recipe)", f"{tr['seconds'] * 1e3:.0f} ms", "",
                     f"batch {tr['batch']}, {tr['query_points']} query points, full body, forward + backward + Adam"))
    bb = res.get("backbones")
    if bb:
        pop, clo = bb["pop"], bb["closet"]
        rows.append(("POP (UV UNet) per frame, eager", f"{pop['seconds'] * 1e3:.0f} ms", f"{pop['seconds'] / clo['seconds']:.2f}x CloSET",
                     f"{pop['parameters'] / 1e6:.2f}M network parameters, {pop['points']} valid UV pixels as queries"))
        rows.append(("CloSET (PointNet++ surface features) per frame, eager", f"{clo['seconds'] * 1e3:.0f} ms", "1.00x CloSET",
                     f"{clo['parameters'] / 1e6:.2f}M network parameters, {clo['points']} points; both: paper sizes, "
                     "garment branch computed once (paper, GPU: POP 44 ms, CloSET 47 ms)"))
    mem = [f"{k} {v['peak_mb']:.0f}" for k, v in res.items() if isinstance(v, dict) and "peak_mb" in v]
    if ort_.get("peak_mb_fp32"):
        mem.insert(0, f"onnxruntime fp32 serving {ort_['peak_mb_fp32']:.0f}")
    rows.append(("peak resident memory (MB)", "", "", "; ".join(mem)))
    head = (f"{time.strftime('%Y-%m-%d')}, {model}; ISA: {', '.join(flags) or 'none of ' + ', '.join(ISA)}; "
            f"{args['threads']} threads; bundle `{args['bundle']}` ({ort_.get('points', args['points'])} points, batch 1 "
            "unless said).\n\n```bash\n" + args["command"] + "\n```\n\n")
    body = "| measurement | value | ratio | note |\n|---|---|---|---|\n" + "".join(f"| {' | '.join(r)} |\n" for r in rows)
    return head + body


def write_results(text: str, path: Path, only: list[str] | None = None) -> None:
    """Replace the block of ``path`` that this selection of groups writes (or insert it after the first
    paragraph)."""
    begin, end, heading = markers(only)
    old = path.read_text() if path.exists() else "# Benchmark results\n\n"
    block = f"{begin}\n{heading}\n\n{text}{end}"
    if begin in old and end in old[old.find(begin):]:
        start = old.index(begin)
        stop = old.index(end, start) + len(end)
        new = old[:start] + block + old[stop:]
    else:
        cut = old.find("\n\n", old.find("\n\n") + 2)
        cut = len(old) if cut < 0 else cut + 2
        new = old[:cut] + block + "\n\n" + old[cut:]
    path.write_text(new)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--bundle", default="export/default/skirt")
    ap.add_argument("--before", default=None, help="another bundle timed in the same run (e.g. the previous format)")
    ap.add_argument("--points", type=int, default=50_000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--anim-frames", type=int, default=60)
    ap.add_argument("--anim-points", type=int, default=10_000)
    ap.add_argument("--train-steps", type=int, default=5)
    ap.add_argument("--only", nargs="*", choices=list(GROUPS), default=None, help="run only these groups")
    ap.add_argument("--no-write", action="store_true", help="print the table, leave bench/RESULTS.md alone")
    a = ap.parse_args(argv)
    args = {k: v for k, v in vars(a).items() if k not in ("only", "no_write")}
    args["command"] = "python -m bench " + " ".join(sys.argv[1:] if argv is None else argv)
    from tqdm.auto import tqdm

    res = {}
    bar = tqdm(a.only or list(GROUPS), desc="bench", leave=False)
    for name in bar:
        bar.set_postfix_str(name)
        res[name] = run_group(name, args)
    text = table(res, args)
    print(text)
    if not a.no_write:
        write_results(text, HERE / "RESULTS.md", a.only)
        print(f"written to {HERE / 'RESULTS.md'}")


if __name__ == "__main__":
    main()
