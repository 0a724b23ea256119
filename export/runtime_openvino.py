"""The second CPU runtime (OpenVINO, the ``openvino`` extra) and the reduced precisions of a bundle.

A bundle runs in one *runtime* (``onnxruntime``, the default, or ``openvino``) at one *precision*:

``fp32``
    every graph as exported.
``bf16``
    OpenVINO only: the decoder's hidden layers (its square ``H x H`` MatMuls, which hold nearly all of a
    frame's FLOPs) take bf16 inputs and weights (fp32 accumulation, as AMX and AVX512-BF16 dot products do),
    typed so in the OpenVINO graph; the body and encode graphs, the decoder's input, skip and output
    layers and all position arithmetic stay fp32 (:func:`bf16_layers`). bf16 *everywhere* moves points by
    millimetres: coordinates of 1 m have a bf16 spacing of 4-8 mm (``closet calibrate`` measures the study).
``int8``
    OpenVINO only: the same hidden layers quantised (FakeQuantize: per-output-channel symmetric weights, per-
    tensor activation ranges calibrated on real poses by ``closet calibrate`` and kept in the manifest), run by
    OpenVINO's int8 kernels; everything else fp32.
``auto``
    the fastest precision whose accuracy record in the manifest is within :data:`ACCURACY_BOUND` and that
    this CPU has dot products for (:func:`cpu_support`); fp32 otherwise, with the reason.

The ONNX files never change: the reduced graphs are built at load, in memory.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

RUNTIMES = ("onnxruntime", "openvino")
PRECISIONS = ("fp32", "bf16", "int8")
PRECISION_CHOICES = (*PRECISIONS, "auto")
#: the accuracy a reduced precision must keep against onnxruntime fp32, over the calibration poses: a thirtieth
#: of the model's own error against the truth (issue 33)
ACCURACY_BOUND = {"max_mm": 1.0, "mean_mm": 0.1}
#: fastest first (auto tries them in this order): what each gains over fp32 on a CPU with its dot products
SPEED_ORDER = (("openvino", "bf16"), ("openvino", "int8"), ("openvino", "fp32"), ("onnxruntime", "fp32"))
#: the /proc/cpuinfo flags that give each reduced precision its dot products
CPU_FLAGS = {"bf16": ("avx512_bf16", "amx_bf16"), "int8": ("avx512_vnni", "amx_int8", "avx_vnni")}
#: the ISA flags worth reporting (vector width, int8 and bf16 dot products, AMX tiles)
ISA = ("avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx_vnni", "avx512_bf16", "avx512_fp16",
       "amx_tile", "amx_int8", "amx_bf16")
INSTALL_HINT = "pip install -e '.[openvino]'"  #: as closet.model.extras.install_hint words it


class RuntimeUnavailable(RuntimeError):
    """A runtime or precision that cannot run here (extra not installed, CPU without the dot products)."""


def cpu_flags(path: str | Path = "/proc/cpuinfo") -> set[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo cannot be read)."""
    try:
        for line in Path(path).read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def isa_flags(flags: set[str] | None = None) -> list[str]:
    """The flags of :data:`ISA` this CPU has."""
    flags = cpu_flags() if flags is None else flags
    return [f for f in ISA if f in flags]


def cpu_support(precision: str, flags: set[str] | None = None) -> str | None:
    """None when this CPU has dot products for ``precision``, else why not."""
    if precision == "fp32":
        return None
    flags = cpu_flags() if flags is None else flags
    need = CPU_FLAGS[precision]
    if any(f in flags for f in need):
        return None
    return f"this CPU has no {precision} dot products (none of the flags {', '.join(need)} in /proc/cpuinfo)"


def openvino_version() -> str | None:
    """The installed OpenVINO's version, None where the extra is not installed."""
    try:
        import openvino
    except ImportError:
        return None
    return openvino.__version__.split("-")[0]


def require_openvino(what: str = "--runtime openvino") -> None:
    """Raise :class:`RuntimeUnavailable` (with the install line) where OpenVINO is not installed."""
    if openvino_version() is None:
        raise RuntimeUnavailable(f"{what} needs the openvino extra, which is not installed: {INSTALL_HINT}")


_CORE = None
_CORE_LOCK = threading.Lock()


def core():
    global _CORE
    with _CORE_LOCK:
        if _CORE is None:
            import openvino as ov

            _CORE = ov.Core()
        return _CORE


def layer_name(node) -> str:
    """The ONNX node name an OpenVINO node came from (the ONNX frontend names a Gemm's MatMul
    ``<node>/WithoutBiases``)."""
    return node.get_friendly_name().split("/")[0]


def bf16_layers(onnx_path: str | Path, hidden: int) -> list[str]:
    """The decoder's hidden layers: the MatMul/Gemm nodes of ``onnx_path`` whose weight is ``hidden x hidden``
    (read through OpenVINO's ONNX frontend, so that the names are the ones its graph uses)."""
    model = core().read_model(str(onnx_path))
    out = []
    for n in model.get_ordered_ops():
        if n.get_type_name() != "MatMul":
            continue
        w = n.get_input_partial_shape(1)
        if w.is_static and list(w.to_shape()) == [hidden, hidden] and n.get_input_partial_shape(0).rank.get_length() == 2:
            out.append(layer_name(n))
    return out


def constant_weight_layers(onnx_path: str | Path, layers: list[str]) -> list[str]:
    """The layers among ``layers`` whose weight is a constant in OpenVINO's graph (int8 quantises those; a skip
    layer's weight sliced out of a larger one is not)."""
    model = core().read_model(str(onnx_path))
    return [layer_name(mm) for mm in _matmuls(model, layers) if mm.input_value(1).get_node().get_type_name() == "Constant"]


def _matmuls(model, layers: list[str]):
    want = set(layers)
    found = {}
    for n in model.get_ordered_ops():
        if n.get_type_name() == "MatMul" and layer_name(n) in want:
            found[layer_name(n)] = n
    missing = sorted(want - set(found))
    if missing:
        raise ValueError(f"the graph has no MatMul layer(s) {missing}")
    return [found[k] for k in layers]


def apply_bf16(model, layers: list[str]):
    """Type the inputs of ``layers`` bf16 in the OpenVINO graph (the MatMul then runs on bf16 dot products with
    fp32 accumulation where the CPU has them) and convert its output back to fp32; the rest stays fp32."""
    import openvino as ov
    import openvino.opset13 as ops

    for mm in _matmuls(model, layers):
        for i in range(2):
            src = mm.input_value(i)
            mm.input(i).replace_source_output(ops.convert(src, ov.Type.bf16).output(0))
        mm.validate_and_infer_types()
        targets = list(mm.output(0).get_target_inputs())
        back = ops.convert(mm.output(0), ov.Type.f32)
        for t in targets:
            t.replace_source_output(back.output(0))
    model.validate_nodes_and_infer_types()
    return model


def apply_int8(model, layers: list[str], ranges: dict[str, list[float]]):
    """FakeQuantize the inputs of ``layers``: the activation per tensor over its calibrated ``[low, high]``
    (256 levels), the weight per output channel, symmetric (255 levels), so that OpenVINO's low-precision
    transformations run each layer on int8 kernels; the rest stays fp32."""
    import openvino.opset13 as ops

    for mm in _matmuls(model, layers):
        lo, hi = (float(x) for x in ranges[layer_name(mm)])
        lo, hi = min(lo, 0.0), max(hi, lo + 1e-6, 0.0)
        a = mm.input_value(0)
        c = [ops.constant(np.array(v, np.float32)) for v in (lo, hi, lo, hi)]
        mm.input(0).replace_source_output(ops.fake_quantize(a, *c, 256).output(0))
        w = mm.input_value(1)
        wt = w.get_node()
        if wt.get_type_name() != "Constant":
            raise ValueError(f"layer {layer_name(mm)}: its weight is not a constant")
        W = wt.get_data().astype(np.float32)
        tb = mm.get_attributes()["transpose_b"]
        axis = 1 if tb else 0  # reduce over the input dimension: one scale per output channel
        s = np.maximum(np.abs(W).max(axis=axis, keepdims=True), 1e-12).astype(np.float32)
        c = [ops.constant(x) for x in (-s, s, -s, s)]
        mm.input(1).replace_source_output(ops.fake_quantize(w, *c, 255).output(0))
    model.validate_nodes_and_infer_types()
    return model


class OpenVINOSession:
    """One graph compiled by OpenVINO with the onnxruntime session call ``run(output_names, feed) -> list``.
    Thread-safe: every calling thread has its own infer request."""

    def __init__(self, path: str | Path, threads: int = 0, streams: int = 1, bf16: list[str] | None = None,
                 int8: tuple[list[str], dict] | None = None):
        require_openvino()
        model = core().read_model(str(path))
        if bf16:
            apply_bf16(model, bf16)
        if int8:
            apply_int8(model, *int8)
        config = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": str(max(1, streams)),
                  "ENABLE_CPU_PINNING": "NO"}  # shared cores: no pinning
        if threads:
            config["INFERENCE_NUM_THREADS"] = str(threads)
        self.compiled = core().compile_model(model, "CPU", config)
        self._outputs = {o.get_any_name(): o for o in self.compiled.outputs}
        self._local = threading.local()

    def run(self, output_names, feed: dict) -> list[np.ndarray]:
        req = getattr(self._local, "request", None)
        if req is None:
            req = self._local.request = self.compiled.create_infer_request()
        res = req.infer(feed)
        names = output_names or list(self._outputs)
        return [np.array(res[self._outputs[k]]) for k in names]  # copies: the request reuses its tensors

    def runtime_precisions(self) -> dict[str, int]:
        """Executed layers by runtime precision (what the CPU plugin actually chose), e.g. {'f32': 90, 'bf16': 8}."""
        out: dict[str, int] = {}
        for n in self.compiled.get_runtime_model().get_ordered_ops():
            ri = n.get_rt_info()
            if ri["layerType"].astype(str) in ("Input", "Output", "Const"):
                continue
            p = ri["runtimePrecision"].astype(str)
            out[p] = out.get(p, 0) + 1
        return out


def record_key(runtime: str, precision: str) -> str:
    return f"{runtime}/{precision}"


def check_record(record: dict | None, bound: dict | None = None) -> str | None:
    """None when an accuracy record is within the bound, else why not."""
    bound = bound or ACCURACY_BOUND
    if not record:
        return "the bundle's manifest has no accuracy record for it (run `closet calibrate`)"
    if "max_mm" not in record or "mean_mm" not in record:
        return "its accuracy record holds no max_mm/mean_mm"
    if not (record["max_mm"] <= bound["max_mm"] and record["mean_mm"] <= bound["mean_mm"]):
        return (f"its accuracy record ({record['max_mm']:.3g} mm max, {record['mean_mm']:.3g} mm mean point deviation "
                f"from onnxruntime fp32) exceeds the bound ({bound['max_mm']:g} mm max, {bound['mean_mm']:g} mm mean)")
    return None


def valid_name(text: str, choices: tuple[str, ...], what: str) -> str:
    t = str(text).strip().lower()
    if t not in choices:
        raise ValueError(f"unknown {what} {text!r}; choose from {', '.join(choices)}")
    return t


def records(manifest: dict) -> dict:
    return (manifest.get("accuracy") or {}).get("records") or {}


def resolve_precision(manifest: dict, runtime: str, precision: str, flags: set[str] | None = None,
                      has_openvino: bool | None = None) -> tuple[str, str, str | None]:
    """``(runtime, precision, reason)`` that a bundle with ``manifest`` runs at when asked for ``runtime`` and
    ``precision``. ``auto`` takes the fastest precision of the runtime that this CPU has dot products for and
    whose accuracy record is within :data:`ACCURACY_BOUND`; ``reason`` says why it took it (and why not the
    faster ones). An explicit reduced precision is refused (``ValueError``) when the runtime cannot run it,
    the CPU has no dot products for it, or its record is missing or over the bound.
    Raises :class:`RuntimeUnavailable` for ``openvino`` without the extra."""
    runtime = valid_name(runtime, RUNTIMES, "runtime")
    precision = valid_name(precision, PRECISION_CHOICES, "precision")
    if runtime == "openvino":
        if has_openvino is None:
            require_openvino()
        elif not has_openvino:
            raise RuntimeUnavailable(f"--runtime openvino needs the openvino extra, which is not installed: {INSTALL_HINT}")
    flags = cpu_flags() if flags is None else flags
    recs = records(manifest)
    if runtime == "onnxruntime":
        if precision in ("bf16", "int8"):
            raise ValueError(f"onnxruntime runs fp32 only (its CPU provider has no bf16 MatMul, and its static int8 "
                             f"moved points by 14.6 mm); --precision {precision} needs --runtime openvino")
        why = ("onnxruntime runs fp32 only: --runtime openvino for bf16 or int8" if precision == "auto" else None)
        return runtime, "fp32", why
    if precision == "fp32":
        return runtime, "fp32", None
    if precision != "auto":
        bad = cpu_support(precision, flags)
        if bad and precision == "bf16":  # OpenVINO would silently run fp32
            raise ValueError(f"--precision bf16: {bad}; OpenVINO would run it in fp32")
        bad_rec = check_record(recs.get(record_key(runtime, precision)))
        if bad_rec:
            raise ValueError(f"--precision {precision} is refused: {bad_rec}")
        return runtime, precision, (f"{bad}: int8 runs on this CPU's slower int8 kernels" if bad else None)
    skipped = []
    for rt, prec in SPEED_ORDER:
        if rt != runtime or prec == "fp32":
            continue
        bad = cpu_support(prec, flags) or check_record(recs.get(record_key(rt, prec)))
        if bad is None:
            return runtime, prec, f"auto: {prec} is the fastest precision this CPU has dot products for whose accuracy " \
                                  "record is within the bound" + (f" ({'; '.join(skipped)})" if skipped else "")
        skipped.append(f"not {prec}: {bad}")
    return runtime, "fp32", "auto stays fp32: " + "; ".join(skipped)
