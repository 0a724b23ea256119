"""The second CPU runtime (OpenVINO, the ``openvino`` extra) and the reduced precisions of a bundle.

A bundle runs in one *runtime* (``onnxruntime``, the default, or ``openvino``) at one *precision*. The openvino
runtime compiles the decoder (:data:`OPENVINO_GRAPHS`); the per-pose graphs run on onnxruntime either way.

``fp32``
    every graph as exported.
``bf16``
    OpenVINO only: a region of the decoder (:func:`stages`: every node on a path from the record's layers and
    graph inputs to its hidden ``H x H`` layers, which hold nearly all of a frame's FLOPs) runs on bf16 dot
    products (bf16 inputs and weights, fp32 accumulation, as AMX and AVX512-BF16 compute); the decoder's output
    layers and all position arithmetic stay fp32 (:class:`OpenVINOSession` runs the
    region as a graph of its own). bf16 *everywhere* moves points by millimetres: coordinates of 1 m have a bf16
    spacing of 4-8 mm (``closet calibrate --study`` measures where the error comes from).
``int8``
    OpenVINO only: the hidden layers quantised (FakeQuantize: per-output-channel symmetric weights, per-
    tensor activation ranges calibrated on real poses by ``closet calibrate`` and kept in the manifest), run by
    OpenVINO's int8 kernels; everything else fp32.
``auto``
    the fastest precision whose accuracy record in the manifest is within :data:`ACCURACY_BOUND` and that
    this CPU has dot products for (:func:`cpu_support`); fp32 otherwise, with the reason.

The ONNX files never change: the reduced graphs are built at load, in memory. At every precision OpenVINO
keeps the decoder's per-point part (what reads only the point indices) per point set.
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
#: the graphs that the openvino runtime compiles: the decoder, which holds nearly all of a frame's FLOPs; the per-pose
#: graphs (body, encode: gathers and small layers on the body's vertices) stay on onnxruntime, which runs them faster
#: (bench/RESULTS.md, "Runtimes and precisions")
OPENVINO_GRAPHS = ("decode",)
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


#: the stages :func:`stages` cuts a graph into, in the order they run, and the constant part (in every stage)
PER_POINT, BEFORE, REGION, AFTER = range(4)
CONSTANT = -2


def stages(model, region: list[str] | None = None, cached: tuple[str, ...] = ()) -> dict[str, int]:
    """The stage of every node of ``model`` (:class:`OpenVINOSession` runs one compiled model per stage, in order):

    * :data:`PER_POINT`: the nodes that read no graph input but ``cached`` (and constants): the same for every
      pose at the same points, so computed once per point set;
    * :data:`REGION`: the bf16 region, every node on a path from one of ``region`` (MatMul layers, or graph inputs)
      to one of its MatMul layers, and the bias and activation of its last layers (:func:`_epilogue`);
    * :data:`AFTER`: the nodes downstream of the region; :data:`BEFORE`: the rest; -1: the graph inputs;
      :data:`CONSTANT`: the nodes that read no graph input (a quantised weight), copied into each stage that reads them.

    A stage reads only graph inputs and earlier stages."""
    ops_ = model.get_ordered_ops()
    names = [n.get_friendly_name() for n in ops_]
    if len(set(names)) != len(names):
        raise ValueError("the graph's node names are not unique")
    inputs = {n.get_friendly_name() for n in model.get_parameters()}
    fed = _downstream(ops_, inputs)  # the rest reads only constants: part of every stage that reads it
    per_point = set()
    if cached:
        if set(cached) - inputs:
            raise ValueError(f"the graph has no input {sorted(set(cached) - inputs)}")
        per_point = fed - _downstream(ops_, inputs - set(cached)) - inputs
    region_nodes = after = set()
    if region:
        want = set(region)
        matmuls = [n for n in ops_ if n.get_type_name() == "MatMul" and layer_name(n) in want]
        layers = {n.get_friendly_name() for n in matmuls}
        missing = sorted(want - inputs - {layer_name(n) for n in matmuls})
        if missing or not layers:
            raise ValueError(f"the graph has no MatMul layer or input {missing or sorted(want)}")
        region_nodes = (_downstream(ops_, layers | (want & inputs)) & _upstream(ops_, layers)) - inputs - per_point
        region_nodes |= _epilogue(ops_, region_nodes) - per_point
        after = _downstream(ops_, region_nodes) - region_nodes
    return {x: CONSTANT if x not in fed else -1 if x in inputs else PER_POINT if x in per_point
            else REGION if x in region_nodes else AFTER if x in after else BEFORE for x in names}


def _epilogue(ops_, region: set[str]) -> set[str]:
    """The elementwise tail of the region's last layers (their bias and activation): the nodes that a MatMul of
    the region reaches, and that reach the next MatMul, without passing another MatMul. In the region, OpenVINO
    fuses them into the layer's kernel (they stay fp32 there: the tail of a compiled graph does)."""
    mm = {n.get_friendly_name() for n in ops_ if n.get_type_name() == "MatMul"}
    fwd: set[str] = set()
    for n in ops_:
        x = n.get_friendly_name()
        if x in region or x in mm:
            continue
        if any((y in region and y in mm) or y in fwd for y in (i.get_source_output().get_node().get_friendly_name()
                                                              for i in n.inputs())):
            fwd.add(x)
    back: set[str] = set()
    for n in reversed(ops_):
        x = n.get_friendly_name()
        if x in mm:
            continue
        if any(t.get_node().get_friendly_name() in mm | back for o in n.outputs() for t in o.get_target_inputs()):
            back.add(x)
    return fwd & back


def _downstream(ops_, start: set[str]) -> set[str]:
    out = set(start)
    for n in ops_:  # topological order: a node's inputs come before it
        if any(i.get_source_output().get_node().get_friendly_name() in out for i in n.inputs()):
            out.add(n.get_friendly_name())
    return out


def _upstream(ops_, start: set[str]) -> set[str]:
    out = set(start)
    for n in reversed(ops_):
        if any(t.get_node().get_friendly_name() in out for o in n.outputs() for t in o.get_target_inputs()):
            out.add(n.get_friendly_name())
    return out


def split_stages(model, stage: dict[str, int]) -> list[tuple[int, object, list, list]]:
    """``model`` cut into one model per stage (:func:`stages`): ``(stage, model, inputs, outputs)`` each, where an
    input or output is ``(node name, port)`` of the tensor it carries in ``model`` (a graph input: ``(name, 0)``),
    or ``("result", name)`` for a graph output. Constants are copied into every stage that reads them."""
    import openvino as ov
    import openvino.opset13 as ops

    const = {x for x, k in stage.items() if k == CONSTANT}
    need: dict[tuple[str, int], set[int]] = {}
    for n in model.get_ordered_ops():
        dst = n.get_friendly_name()
        if dst in const:
            continue
        for i in n.inputs():
            src = i.get_source_output()
            name = src.get_node().get_friendly_name()
            if name not in const and stage[name] != stage[dst]:
                if stage[name] > stage[dst]:
                    raise ValueError(f"node {dst} reads {name} of a later stage")
                need.setdefault((name, src.get_index()), set()).add(stage[dst])
    out = []
    for k in sorted({v for v in stage.values() if v >= 0}):
        mk = model.clone()
        by_name = {n.get_friendly_name(): n for n in mk.get_ordered_ops()}
        params, keys_in, results, keys_out = [], [], [], []
        for key, readers in need.items():
            if k in readers:
                src = by_name[key[0]].output(key[1])
                p = ops.parameter(src.get_partial_shape(), src.get_element_type())
                for t in list(src.get_target_inputs()):
                    if stage.get(t.get_node().get_friendly_name()) == k:
                        t.replace_source_output(p.output(0))
                params.append(p)
                keys_in.append(key)
        for key in need:
            if stage[key[0]] == k:
                results.append(ops.result(by_name[key[0]].output(key[1])))
                keys_out.append(key)
        for r in mk.get_results():
            if stage[r.get_friendly_name()] == k:
                results.append(r)
                keys_out.append(("result", r.input_value(0).get_any_name()))
        if results:
            out.append((k, ov.Model(results, params, f"stage{k}"), keys_in, keys_out))
    return out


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


def folded_model(path: str | Path, model=None):
    """``path`` (or its graph ``model``, changed in place) read by OpenVINO with its constants folded and shapes
    made static (OpenVINO's offline pass, which compile_model runs too): the stages of :func:`stages` then have
    the static input shapes that the layer fusions need. Quantisation comes after it, since the folding turns a
    FakeQuantize of a weight into an fp32 constant."""
    from openvino._offline_transformations import apply_moc_transformations

    model = core().read_model(str(path)) if model is None else model
    apply_moc_transformations(model, cf=True)
    split_matmul_outputs(model)
    return model


def split_matmul_outputs(model) -> int:
    """Replace every ``VariadicSplit`` of a constant-weight MatMul's output along its last axis by one MatMul per
    part, on that part's rows of the weight (in place; returns how many splits went). The results are exact (each
    output column is the same dot product), and OpenVINO 2026.5's CPU plugin runs such a split by its reference
    kernel, a copy of the whole output: the decoder's joint input-layer GEMM (:meth:`PopDecoder.input_terms`, one
    GEMM for onnxruntime) is split this way into its first-layer and skip-layer terms. The parts keep the layer's
    name before a ``/`` (:func:`layer_name`), so that a region or int8 scope naming the layer takes all of them."""
    import openvino.opset13 as ops

    done = 0
    for sp in model.get_ordered_ops():
        if sp.get_type_name() != "VariadicSplit":
            continue
        mm = sp.input_value(0).get_node()
        if mm.get_type_name() != "MatMul" or mm.input_value(1).get_node().get_type_name() != "Constant":
            continue
        consts = [sp.input_value(i).get_node() for i in (1, 2)]
        if any(c.get_type_name() != "Constant" for c in consts):
            continue
        axis, lengths = int(consts[0].get_data()), [int(x) for x in consts[1].get_data()]
        rank = mm.get_output_partial_shape(0).rank
        if not rank.is_static or axis not in (-1, rank.get_length() - 1) or -1 in lengths:
            continue
        at = mm.get_attributes()
        W = mm.input_value(1).get_node().get_data()
        start = 0
        for k, n in enumerate(lengths):
            part = np.take(W, np.arange(start, start + n), axis=-2 if at["transpose_b"] else -1)  # its output columns
            start += n
            new = ops.matmul(mm.input_value(0), ops.constant(np.ascontiguousarray(part)), at["transpose_a"], at["transpose_b"])
            new.set_friendly_name(f"{mm.get_friendly_name()}/part{k}")
            for t in list(sp.output(k).get_target_inputs()):
                t.replace_source_output(new.output(0))
        done += 1
    if done:
        model.validate_nodes_and_infer_types()
    return done


class OpenVINOSession:
    """One graph compiled by OpenVINO with the onnxruntime session call ``run(output_names, feed) -> list``.
    Thread-safe: every calling thread has its own infer requests.

    The graph runs as one compiled model per stage (:func:`stages`), one after the other, handing tensors on
    without copies:

    * ``cached`` (default the decoder's ``point_index``, where the graph has it): the part that reads only these
      inputs runs once per distinct value and is kept (the most recent, up to :attr:`CACHE_BYTES`), since it is
      the same for every pose: the per-point constants that the decoder gathers;
    * ``bf16``: the bf16 region compiled with bf16 inference precision (bf16 inputs and weights, fp32
      accumulation, on the CPU's bf16 dot products) between fp32 stages. The cut keeps everything outside the
      region fp32 exactly: OpenVINO's per-node precision marks do not survive its layer fusions, and bf16-typed
      graph nodes run kernels that are less exact than bf16 inputs with fp32 accumulation;
    * ``int8``: the listed layers quantised (:func:`apply_int8`).

    Every input shape runs its own compile of the stages with that shape made static (OpenVINO's dynamic-shape
    kernels cost more per call), made on its first run and kept for the :attr:`MAX_SHAPES` most recent shapes; a
    shape always runs the same compile, so the results depend on the inputs alone. :meth:`Bundle.decode` cuts a
    frame's points into equal chunks, so that one point count is one shape.

    ``path``: an ONNX file, or a graph already folded by :func:`folded_model` (a study's quantised copy).
    ``closet calibrate`` measures the accuracy records with this class, as serving runs it."""

    CACHE_BYTES = 64 << 20  #: the per-point outputs kept: one 50K-point set of the default bundles
    MAX_SHAPES = 4  #: input shapes whose compiles are kept (docs/api.md: what a compile costs)

    def __init__(self, path, threads: int = 0, bf16: list[str] | None = None,
                 int8: tuple[list[str], dict] | None = None, cached: tuple[str, ...] = ("point_index",)):
        require_openvino()
        folded = not isinstance(path, (str, Path))  # an already folded graph (a quantised :func:`folded_model`)
        model = path if folded else core().read_model(str(path))
        names = {p.get_friendly_name() for p in model.get_parameters()}
        self.cached = tuple(x for x in cached if x in names)
        if not folded and (bf16 or self.cached or int8):
            folded_model(path, model)
        if int8:
            apply_int8(model, *int8)
        # one stream: compiled with two, OpenVINO 2026.5 gave wrong decoder points (by centimetres), even one
        # request at a time; concurrent requests on one stream are exact. No pinning: the cores are shared.
        self._config = {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": "1",
                        "ENABLE_CPU_PINNING": "NO"}
        if threads:
            self._config["INFERENCE_NUM_THREADS"] = str(threads)
        self._model, self._bf16 = model, bf16
        self._staged = bool(bf16 or self.cached)
        if self._staged:
            stages(model, bf16, self.cached)  # a region naming what the graph lacks fails here, not at the first run
        self._compiles: dict[tuple, tuple[list, threading.local]] = {}  # by input shapes, most recently run last
        self._compile_lock = threading.Lock()
        self._pending: dict[tuple, threading.Event] = {}  # shapes being compiled now
        self._cache: dict[bytes, dict] = {}
        self._cache_lock = threading.Lock()

    def _parts(self, model) -> list[tuple[int, object, list, list]]:
        if self._staged:  # cut after the reshape, which adds shape nodes of its own
            return split_stages(model, stages(model, self._bf16, self.cached))
        return [(BEFORE, model, [(p.get_friendly_name(), 0) for p in model.get_parameters()],
                 [("result", o.get_any_name()) for o in model.outputs])]

    def _compile(self, shapes: dict[str, tuple[int, ...]]) -> list:
        """The stages compiled with ``shapes`` (input name -> shape) made static."""
        model = self._model.clone()
        model.reshape({k: list(v) for k, v in shapes.items()})
        out = []
        for k, sub, keys_in, keys_out in self._parts(model):
            cfg = {**self._config, "INFERENCE_PRECISION_HINT": "bf16" if k == REGION else "f32"}
            out.append((k, core().compile_model(sub, "CPU", cfg), keys_in, keys_out))
        return out

    def _compiled(self, feed: dict) -> tuple[list, threading.local]:
        """The compile for ``feed``'s input shapes and its per-thread requests. A shape's first run compiles it,
        outside the session's lock (runs of compiled shapes go on meanwhile) and once (other threads wanting the
        same shape wait for it)."""
        key = tuple((k, tuple(np.shape(feed[k]))) for k in sorted(feed))
        while True:
            with self._compile_lock:
                hit = self._compiles.pop(key, None)
                if hit is not None:
                    self._compiles[key] = hit  # most recently run last
                    return hit
                pending = self._pending.get(key)
                if pending is None:
                    pending = self._pending[key] = threading.Event()
                    break
            pending.wait()  # another thread compiles this shape; then look again
        try:
            hit = (self._compile(dict(key)), threading.local())
            with self._compile_lock:
                self._compiles[key] = hit
                while len(self._compiles) > self.MAX_SHAPES:
                    self._compiles.pop(next(iter(self._compiles)))  # the least recently used
            return hit
        finally:
            with self._compile_lock:
                self._pending.pop(key).set()

    @property
    def stages(self) -> list:
        """``(stage, compiled model, inputs, outputs)`` per stage of the shape run most recently (what
        :meth:`runtime_precisions` reports); a session that has not run yet has none."""
        with self._compile_lock:
            if self._compiles:
                return self._compiles[next(reversed(self._compiles))][0]
        raise RuntimeError("the session has no compiled stages before its first run (each input shape compiles "
                           "on its first run)")

    def run(self, output_names, feed: dict) -> list[np.ndarray]:
        compiled_stages, local = self._compiled(feed)
        reqs = getattr(local, "requests", None)
        if reqs is None:
            reqs = local.requests = [c.create_infer_request() for _, c, _, _ in compiled_stages]
        values = {(k, 0): v for k, v in feed.items()}
        res = {}
        for req, (k, compiled, keys_in, keys_out) in zip(reqs, compiled_stages):
            if k == PER_POINT:
                values.update(self._per_point(req, compiled, keys_in, keys_out, values))
                continue
            # the request's outputs live until its next run, so the stages pass them on as they are
            got = req.infer([values[x] for x in keys_in], share_inputs=True, share_outputs=True)
            for key, o in zip(keys_out, compiled.outputs):
                if key[0] == "result":
                    res[key[1]] = got[o]
                else:
                    values[key] = got[o]
        names = output_names or list(res)
        return [np.array(res[x]) for x in names]  # copies: the requests reuse their tensors

    def _per_point(self, req, compiled, keys_in, keys_out, values) -> dict:
        """The per-point stage's outputs for these inputs: kept from an earlier run, else computed and kept. They
        are kept as OpenVINO tensors, which the next stages read in place (OpenVINO copies a read-only array on
        every run, and a writeable one could be changed by whoever holds it)."""
        import hashlib

        import openvino as ov

        h = hashlib.blake2b(digest_size=16)
        for x in keys_in:
            a = np.ascontiguousarray(values[x])
            h.update(f"{a.dtype}{a.shape}".encode())
            h.update(a.data)
        key = h.digest()
        with self._cache_lock:
            hit = self._cache.pop(key, None)
            if hit is not None:
                self._cache[key] = hit  # most recently used last
                return hit
        got = req.infer([values[x] for x in keys_in])
        out = {x: ov.Tensor(np.array(got[o]), shared_memory=True) for x, o in zip(keys_out, compiled.outputs)}
        with self._cache_lock:
            self._cache[key] = out
            while len(self._cache) > 1 and self.cache_bytes() > self.CACHE_BYTES:
                self._cache.pop(next(iter(self._cache)))  # the least recently used
        return out

    def cache_bytes(self) -> int:
        return sum(t.byte_size for entry in self._cache.values() for t in entry.values())

    def runtime_precisions(self) -> dict[str, int]:
        """Executed layers by runtime precision (what the CPU plugin actually chose), e.g. {'f32': 90, 'bf16': 8}."""
        out: dict[str, int] = {}
        for _, compiled, _, _ in self.stages:
            for n in compiled.get_runtime_model().get_ordered_ops():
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
