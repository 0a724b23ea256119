"""``closet calibrate``: the accuracy record of every runtime and precision of a bundle, written into its manifest.

Each record is measured against onnxruntime fp32 (the reference) over real test poses: frames of the held-out
DeepMimic clips (:data:`closet.model.data.motions.DEFAULT_TEST_CLIPS`, where pybullet is installed) or else
the preset poses; at the bundle's full point count. ``max_mm``/``mean_mm``: the largest and the mean point
deviation over all poses and points; ``normal_max_deg``/``normal_mean_deg``: the angle between the normals.

* ``openvino/fp32`` and ``openvino/int8`` are measured by running them.
* ``openvino/bf16`` is measured by running it where the CPU has bf16 dot products: each region of
  :data:`BF16_REGIONS`, widest first, and the widest within the bound is the record (``bf16_regions`` keeps
  every region's row). Elsewhere (OpenVINO then runs fp32) the hidden layers are emulated in onnxruntime:
  their inputs rounded to bf16 (round to nearest even) with fp32 accumulation, as AVX512-BF16 and AMX
  compute, and their outputs rounded to bf16 too (a conservative bound). ``method`` says which.
* ``bf16_study`` (``--study``): where bf16 error comes from, by emulation: each graph with every tensor in
  bf16, then the decoder's layer groups and each hidden layer alone; ``int8_study``: each int8 layer alone,
  measured.

The ONNX files do not change; the manifest is rewritten atomically, its other keys untouched.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bundle import DECODE_CHUNK, Bundle, load_bundle, update_manifest
from .runtime_openvino import ACCURACY_BOUND, cpu_flags, cpu_support, isa_flags, openvino_version, record_key

#: calibration frames per test clip (evenly spread over the clip)
FRAMES_PER_CLIP = 3


@dataclass
class Poses:
    source: str
    names: list[str]
    bodies: list[tuple[np.ndarray, np.ndarray]]  #: (vertices (1,V,3), joint transforms (1,J,4,4)) per pose
    poses: list = None  #: the SMPL-X poses the bodies were posed from


def calibration_poses(bundle: Bundle, frames_per_clip: int = FRAMES_PER_CLIP, max_poses: int | None = None) -> Poses:
    """Posed bodies of the held-out test clips (pybullet installed), else of the preset poses."""
    names, poses = [], []
    source = None
    try:
        import pybullet_data  # noqa: F401  (the clips ship inside pybullet)

        from ..model.data.motions import DEFAULT_TEST_CLIPS, load_deepmimic

        for clip in DEFAULT_TEST_CLIPS:
            m = load_deepmimic(clip, fps=30)
            T = m.pose.batch_size
            for t in np.linspace(0, T - 1, frames_per_clip + 2)[1:-1].round().astype(int):
                names.append(f"{clip}@{t}")
                poses.append(m.pose[int(t) : int(t) + 1])
        source = f"DeepMimic test clips {', '.join(DEFAULT_TEST_CLIPS)}, {frames_per_clip} frames each"
    except ImportError:
        from ..model.body.pose import preset_poses

        for k, p in preset_poses().items():
            names.append(k)
            poses.append(p)
        source = "preset poses (pybullet not installed)"
    if max_poses:
        names, poses = names[:max_poses], poses[:max_poses]
    poses = [p for p in poses if p.body_pose.shape[1] == bundle.body.body_joints]
    return Poses(source, names[: len(poses)], [bundle.pose_to_body(p) for p in poses], poses)


def deviation(ref: list[tuple[np.ndarray, np.ndarray]], out: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Point deviation (mm) and normal deviation (degrees), max and mean over every pose and point."""
    d, a = [], []
    for (p0, n0), (p1, n1) in zip(ref, out):
        d.append(np.linalg.norm(p1.astype(np.float64) - p0, axis=-1).ravel())
        c = np.sum(n0.astype(np.float64) * n1, axis=-1) / np.maximum(
            np.linalg.norm(n0, axis=-1) * np.linalg.norm(n1, axis=-1), 1e-12)
        a.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))).ravel())
    d, a = np.concatenate(d) * 1e3, np.concatenate(a)
    return {"max_mm": round(float(d.max()), 5), "mean_mm": round(float(d.mean()), 6),
            "normal_max_deg": round(float(a.max()), 4), "normal_mean_deg": round(float(a.mean()), 5)}


def clothe_all(b: Bundle, poses: Poses, n: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    return [b.clothe(v, A, n) for v, A in poses.bodies]


# ---- bf16 emulation (onnxruntime, graph rewriting with Cast nodes) ------------------------------------------
def emulate_bf16(onnx_path: str | Path, nodes: set[str] | None = None) -> bytes:
    """``onnx_path`` with bf16 rounding: ``nodes=None`` every float tensor that a node outputs (bf16 everywhere);
    else the float inputs 0 and 1 (activation, weight) and the outputs of the named nodes (a bf16 MatMul)."""
    import onnx
    from onnx import TensorProto, helper

    m = onnx.load(str(onnx_path))
    m = onnx.shape_inference.infer_shapes(m)
    g = m.graph
    types = {vi.name: vi.type.tensor_type.elem_type for vi in [*g.value_info, *g.input, *g.output]}
    types.update({i.name: i.data_type for i in g.initializer})
    for nd in g.node:
        if nd.op_type == "Constant":
            for at in nd.attribute:
                if at.name == "value":
                    types[nd.output[0]] = at.t.data_type
    F = TensorProto.FLOAT
    new, k = [], [0]

    def rounded(src: str, dst: str) -> list:
        k[0] += 1
        mid = f"{dst}__bf16_{k[0]}"
        return [helper.make_node("Cast", [src], [mid], to=TensorProto.BFLOAT16, name=f"bf16_round_{k[0]}a"),
                helper.make_node("Cast", [mid], [dst], to=F, name=f"bf16_round_{k[0]}b")]

    for nd in g.node:
        sel = nodes is None or nd.name in nodes
        if sel and nodes is not None:
            for i in range(min(2, len(nd.input))):
                x = nd.input[i]
                if types.get(x) == F:
                    r = f"{x}__in_{nd.name}_{i}"
                    new += rounded(x, r)
                    nd.input[i] = r
        post = []
        if sel and nd.op_type != "Cast":
            for i, o in enumerate(nd.output):
                if types.get(o) == F:
                    pre = f"{o}__f32"
                    nd.output[i] = pre
                    post += rounded(pre, o)
        new.append(nd)
        new += post
    del g.node[:]
    g.node.extend(new)
    return m.SerializeToString()


def emulated_bundle(path: Path, graphs: dict[str, set[str] | None], threads: int = 0) -> Bundle:
    """A bundle whose listed graphs run bf16-emulated in onnxruntime (the others as exported)."""
    import onnxruntime as ort

    b = load_bundle(path, verify=False, threads=threads, spinning=False, runtime="onnxruntime", precision="fp32")
    for graph, nodes in graphs.items():
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1 if graph == "decode" else threads
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        b._sessions[graph] = ort.InferenceSession(emulate_bf16(path / f"{graph}.onnx", nodes), opts,
                                                  providers=["CPUExecutionProvider"])
    return b


def decoder_feeds(b: Bundle, poses: Poses, chunk: int = DECODE_CHUNK):
    """The decoder's real inputs: each pose encoded by ``b``, its points in chunks of ``chunk`` rows, as
    :meth:`~closet.export.bundle.Bundle.decode` feeds them (what int8 is calibrated on)."""
    for v, A in poses.bodies:
        f, root = b.encode(v, A)
        for i in range(0, b.max_points, chunk):
            yield {"vertex_features": f, "root": root,
                   "point_index": np.arange(i, min(b.max_points, i + chunk), dtype=np.int64)}


# ---- int8 activation ranges --------------------------------------------------------------------------------
def activation_ranges(path: Path, layers: list[str], b: Bundle, poses: Poses) -> dict[str, list[float]]:
    """``[min, max]`` of the activation input of each of ``layers`` (ONNX node names) over the poses' decoder
    runs at every point."""
    import onnx
    import onnxruntime as ort

    m = onnx.load(str(path / "decode.onnx"))
    by_name = {nd.name: nd for nd in m.graph.node}
    tensors = {layer: by_name[layer].input[0] for layer in layers}
    have = {o.name for o in m.graph.output}
    for t in dict.fromkeys(tensors.values()):
        if t not in have:
            m.graph.output.append(onnx.helper.make_tensor_value_info(t, onnx.TensorProto.FLOAT, None))
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    names = list(dict.fromkeys(tensors.values()))
    lo = {t: np.inf for t in names}
    hi = {t: -np.inf for t in names}
    for feed in decoder_feeds(b, poses):
        for t, x in zip(names, sess.run(names, feed)):
            lo[t], hi[t] = min(lo[t], float(x.min())), max(hi[t], float(x.max()))
    return {layer: [round(lo[t], 6), round(hi[t], 6)] for layer, t in tensors.items()}


# ---- the command ---------------------------------------------------------------------------------------------
def calibrate(path: str | Path, study: bool = False, write: bool = True, threads: int = 0,
              frames_per_clip: int = FRAMES_PER_CLIP, log=print) -> dict:
    """Measure the accuracy records of ``path`` and write them into its manifest (``write``); returns the
    manifest's new ``accuracy`` section."""
    path = Path(path)
    ref_b = load_bundle(path, threads=threads, spinning=False)
    poses = calibration_poses(ref_b, frames_per_clip)
    log(f"{ref_b.name}: {len(poses.bodies)} poses ({poses.source}), {ref_b.max_points} points")
    t0 = time.perf_counter()
    ref = clothe_all(ref_b, poses)
    hidden = int(ref_b.manifest["network"]["config"].get("decoder_hidden", 256))
    flags = cpu_flags()
    recs: dict[str, dict] = {record_key("onnxruntime", "fp32"): {"max_mm": 0.0, "mean_mm": 0.0, "normal_max_deg": 0.0,
                                                                 "normal_mean_deg": 0.0, "method": "the reference"}}
    out = {"bound": dict(ACCURACY_BOUND), "reference": "onnxruntime fp32",
           "poses": {"source": poses.source, "count": len(poses.bodies), "points": ref_b.max_points},
           "measured": {"date": time.strftime("%Y-%m-%d"), "cpu": _cpu_model(), "isa": isa_flags(flags),
                        "onnxruntime": _version("onnxruntime"), "openvino": openvino_version(),
                        "machine": platform.machine()},
           "records": recs}
    if openvino_version() is None:
        log("  openvino is not installed: only the onnxruntime fp32 reference is recorded "
            "(pip install 'closet-cloth[openvino]')")
    else:
        from .runtime_openvino import bf16_layers

        layers = bf16_layers(path / "decode.onnx", hidden)
        ov = load_bundle(path, verify=False, threads=threads, runtime="openvino", precision="fp32")
        recs["openvino/fp32"] = {**deviation(ref, clothe_all(ov, poses)), "method": "measured"}
        log(f"  openvino/fp32 {_fmt(recs['openvino/fp32'])}")
        # bf16: the widest region of the decoder whose real bf16 kernels keep the bound (or, on a CPU without them,
        # the hidden layers emulated)
        if cpu_support("bf16", flags) is None:
            recs["openvino/bf16"], out["bf16_regions"] = bf16_record(path, ov, ref, poses, layers, log)
        else:
            em = emulated_bundle(path, {"decode": set(layers)}, threads)
            method = ("emulated in onnxruntime (this CPU has no bf16 dot products): inputs and outputs of the hidden "
                      "layers rounded to bf16, fp32 accumulation")
            recs["openvino/bf16"] = {**deviation(ref, clothe_all(em, poses)), "method": method, "layers": layers}
            log(f"  openvino/bf16 {_fmt(recs['openvino/bf16'])} ({len(layers)} hidden decoder layers; emulated)")
        # int8: the same layers, activations calibrated on these poses
        from .runtime_openvino import constant_weight_layers

        q_layers = constant_weight_layers(path / "decode.onnx", layers)
        ranges = activation_ranges(path, q_layers, ref_b, poses)
        ov.manifest = {**ov.manifest, "accuracy": {"records": {"openvino/int8": {"layers": q_layers, "activation_ranges": ranges}}}}
        ov.run_as_recorded("int8")
        why = cpu_support("int8", flags)
        recs["openvino/int8"] = {**deviation(ref, clothe_all(ov, poses)), "layers": q_layers, "activation_ranges": ranges,
                                 "method": "measured (OpenVINO int8: per-channel symmetric weights, per-tensor "
                                           "activation ranges over the calibration poses)" +
                                           (f"; {why}: int8 kernels without VNNI" if why else "")}
        log(f"  openvino/int8 {_fmt(recs['openvino/int8'])}")
        if study:
            out["int8_study"] = int8_study(ov, ref, poses, q_layers, ranges, log)
            out["bf16_study"] = bf16_study(path, ref, poses, layers, threads, log)
    log(f"  ({time.perf_counter() - t0:.0f} s)")
    if write:
        update_manifest(path, {"accuracy": out})
    return out


#: the bf16 regions ``closet calibrate`` tries, widest first: what runs bf16 besides the decoder's hidden layers
#: (a region of the input and hidden layers without the interpolation measures the same as the feature path: OpenVINO
#: runs the interpolation's gathers and products fp32 inside a bf16 region too)
BF16_REGIONS = (("the decoder's feature path: the vertex features' interpolation, the input and hidden layers",
                 ("vertex_features",)),
                ("the decoder's hidden layers", ()))


def bf16_record(path: Path, ov: Bundle, ref, poses: Poses, hidden: list[str], log=print) -> tuple[dict, list[dict]]:
    """The ``openvino/bf16`` record: each region of :data:`BF16_REGIONS` measured with OpenVINO's bf16 kernels
    (:class:`~closet.export.runtime_openvino.OpenVINOSession`: the region compiled bf16 between fp32 stages),
    the first (widest) within the bound recorded, else the narrowest (which serving then refuses). Returns the
    record and every region's row."""
    from .runtime_openvino import check_record

    rows = []
    for what, inputs in BF16_REGIONS:
        region = [*hidden, *inputs]
        ov.manifest = {**ov.manifest, "accuracy": {"records": {"openvino/bf16": {"layers": region}}}}
        ov.run_as_recorded("bf16")
        dev = deviation(ref, clothe_all(ov, poses))
        rows.append({"region": what, "layers": region, **dev,
                     "runtime_precisions": ov.session("decode").runtime_precisions()})
        log(f"  openvino/bf16, {what}: {_fmt(dev)}")
    pick = next((r for r in rows if check_record(r) is None), rows[-1])
    rec = {k: pick[k] for k in ("max_mm", "mean_mm", "normal_max_deg", "normal_mean_deg")}
    rec.update(method=f"measured (OpenVINO bf16 kernels, bf16 inputs and weights with fp32 accumulation) in {pick['region']}; "
                      "everything else fp32", layers=pick["layers"])
    return rec, [{k: v for k, v in r.items() if k != "layers"} for r in rows]


def int8_study(ov: Bundle, ref, poses: Poses, layers: list[str], ranges: dict, log=print) -> list[dict]:
    """Where int8 error comes from (measured, OpenVINO's int8 kernels): each quantised layer alone."""
    rows = []
    for layer in layers:
        ov.manifest = {**ov.manifest, "accuracy": {"records": {"openvino/int8": {"layers": [layer],
                                                                                 "activation_ranges": ranges}}}}
        ov.run_as_recorded("int8")
        dev = deviation(ref, clothe_all(ov, poses))
        rows.append({"int8": f"{layer} alone", **dev})
        log(f"    int8 {layer} alone: {_fmt(dev)}")
    return rows


def bf16_study(path: Path, ref, poses: Poses, hidden: list[str], threads: int, log=print) -> list[dict]:
    """Where bf16 error comes from (emulated): every tensor of each graph in bf16, then the decoder's layer
    groups (input, hidden, output layers; the root transform), then each hidden layer alone."""
    import onnx

    m = onnx.load(str(path / "decode.onnx"), load_external_data=False)
    mm = [nd.name for nd in m.graph.node if nd.op_type in ("MatMul", "Gemm")]
    gemm = [nd.name for nd in m.graph.node if nd.op_type == "Gemm"]
    first = [x for x in gemm if x not in hidden and gemm.index(x) < gemm.index(hidden[0])]
    last = [x for x in gemm if x not in hidden and x not in first]
    root = [x for x in mm if x not in gemm and mm.index(x) > mm.index(gemm[-1])]
    garment = [x for x in mm if x not in gemm and x not in root]
    rows = [("body graph, every tensor", {"body": None}), ("encode graph, every tensor", {"encode": None}),
            ("decode graph, every tensor", {"decode": None}),
            ("decode: every MatMul/Gemm", {"decode": set(mm)}),
            ("decode: garment-branch MatMuls", {"decode": set(garment)}),
            (f"decode: input layers ({', '.join(first)})", {"decode": set(first)}),
            (f"decode: output layers ({', '.join(last)})", {"decode": set(last)}),
            ("decode: root transform of points and normals", {"decode": set(root)}),
            (f"decode: the {len(hidden)} hidden layers", {"decode": set(hidden)})]
    rows += [(f"decode: {x} alone", {"decode": {x}}) for x in hidden]
    out = []
    for what, graphs in rows:
        em = emulated_bundle(path, graphs, threads)
        if "body" in graphs:  # the bodies posed again through the bf16 body graph
            got = [em.clothe(*em.pose_to_body(p)) for p in poses.poses]
        else:
            got = clothe_all(em, poses)
        dev = deviation(ref, got)
        out.append({"bf16": what, **dev})
        log(f"    bf16 {what}: {_fmt(dev)}")
    return out


def _fmt(r: dict) -> str:
    return (f"max {r['max_mm']:.4f} mm, mean {r['mean_mm']:.5f} mm, normals max {r['normal_max_deg']:.3f} deg, "
            f"mean {r['normal_mean_deg']:.4f} deg")


def _version(dist: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(dist)
    except Exception:
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()
