"""Loading an exported outfit bundle for inference: onnxruntime + numpy only (no torch import).

A bundle is one folder per outfit::

    manifest.json      format, outfit, body model id + topology hash, counts, units, metrics, versions,
                       and the sha256 of every other file
    body.onnx          SMPL-X parameters -> posed body vertices (B,V,3), joint transforms (B,J,4,4)
    encode.onnx        posed vertices (B,V,3), joint transforms (B,J,4,4) -> vertex_features (B,V,F),
                       root (B,3,4): the per-pose half (pose encoder, canonical frame), run once per pose
    decode.onnx        vertex_features, root, point_index (n,) int64 -> clothed points (B,n,3), unit
                       normals (B,n,3): the per-point half [garment branch baked in], run over chunks of points
    *.pt2              the same graphs as torch.export programs (torch.export.load; not required)
    *.pt               the same graphs as TorchScript, where exported with --torchscript (not required)
    body.npz           the body in the frozen format (rest mesh, skinning weights, joint tree), for
                       recovering joint transforms from posed vertices
    template.ply       the garment template point cloud in rest space, with normals

Only format ``closet-bundle/3`` loads: a bundle of an older format (1: one world-space ``clothe.onnx``; 2: one
``clothe.onnx`` in the canonical frame) is refused with :class:`BundleError` code ``unsupported_bundle_format``;
re-export it from its checkpoint with ``closet export``.

The baked query points are stored in a seeded random order, so the first ``n`` of them are an evenly
spread subset: ``num_points=n`` asks for ``point_index = arange(n)``.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..model.body.frozen_format import read_frozen, topology_sha256
from ..model.body.pose import BODY_FIELDS, PoseError, SMPLXPose, check_pose_fields
from ..model.data.ply import PlyError, read_ply_points
from ..model.ops.frames import FitResidual, JointRecovery, lbs_residual
from .runtime_openvino import OPENVINO_GRAPHS

BUNDLE_FORMAT = "closet-bundle/3"
#: the network graphs of each format this loader runs (``body`` comes with every format)
FORMAT_GRAPHS = {BUNDLE_FORMAT: ("encode", "decode")}
#: the frame of every input and output array
FRAME_NOTE = ("metres; the body model's axes (SMPL-X: Y up, +Z front); inputs and outputs in the caller's world "
              "frame, the network inside in the body's canonical frame (manifest 'canonical')")
REQUIRED_FILES = ("body.onnx", "body.npz", "template.ply")  #: plus the format's FORMAT_GRAPHS
#: rows (poses x points) per decode call: a chunk's activations stay in its core's caches (``python -m bench``)
DECODE_CHUNK = 16384
#: OpenVINO's decode chunks are a multiple of this many points: the point counts of one multiple share a compile
#: (:class:`closet.export.runtime_openvino.OpenVINOSession`), at a cost of under 256 padded points per chunk
OPENVINO_CHUNK_QUANTUM = 256
BODY_INPUTS = BODY_FIELDS  #: the body graph's inputs for every body (plus FACE_FIELDS and betas where it has them)


class BundleError(ValueError):
    """A bundle that must not be served: the message says which file and what is wrong, ``code`` what kind of
    problem it is (``unsupported_bundle_format`` for a bundle of another format, else ``invalid_bundle``)."""

    def __init__(self, message: str, code: str = "invalid_bundle"):
        super().__init__(message)
        self.code = code


class InputError(ValueError):
    """An input a bundle cannot run: the message says what is wrong, ``field`` which input it concerns
    (``num_points``, the vertex field), ``code`` is ``invalid_input``. Callers read the attributes, never the
    wording."""

    code = "invalid_input"

    def __init__(self, message: str, field: str):
        super().__init__(message)
        self.field = field


def check_num_points(n: int, max_points: int, outfit: str | None = None) -> int:
    """``n`` as an int when it is a point count the bundle bakes (1 to ``max_points``), else
    :class:`InputError` on ``num_points``: the one range check of the bundle, the service and the animation
    runs (``outfit`` names the outfit in the message)."""
    if not 1 <= n <= max_points:
        where = "this outfit" if outfit is None else f"outfit {outfit!r}"
        raise InputError(f"num_points must be in [1, {max_points}] for {where}, got {n}", "num_points")
    return int(n)


def package_version() -> str:
    """The installed distribution's version (:data:`closet.model.extras.DISTRIBUTION`; "unknown" when run from a bare
    source tree)."""
    try:
        from importlib.metadata import version

        from ..model.extras import DISTRIBUTION

        return version(DISTRIBUTION)
    except Exception:  # pragma: no cover - not installed
        return "unknown"


def update_manifest(path: str | Path, updates: dict) -> dict:
    """Replace top-level keys of a bundle's ``manifest.json`` (``closet calibrate``'s accuracy records,
    ``closet eval --record``'s metrics), written atomically with its other keys and their order kept; the graph
    files, which the manifest's hashes cover, do not change. Returns the new manifest."""
    from ..animation.files import atomic_write

    mpath = Path(path) / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest.update(updates)
    atomic_write(mpath, json.dumps(manifest, indent=2).encode())  # as closet export writes it
    return manifest


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class BodyInfo:
    name: str
    num_vertices: int
    num_joints: int
    body_joints: int  # 21 (SMPL-X/H) or 23 (SMPL) entries in body_pose
    num_betas: int
    topology_sha256: str
    #: the SMPL-X fields the body graph is driven by (jaw and eyes only for bodies with those joints)
    pose_inputs: tuple[str, ...] = BODY_INPUTS

    def check_pose(self, pose: SMPLXPose) -> None:
        """Refuse a pose this body cannot take, with a :class:`PoseError` naming the field: another number of
        ``body_pose`` joints, or fields the body graph does not have (``check_pose_fields``: nonzero jaw or
        eye poses on a body without those joints, more betas or expression than it takes). The one pose
        check of the bundle, the service and the motion files."""
        joints = pose.body_pose.shape[1]
        if joints != self.body_joints:
            raise PoseError(f"body_pose has {joints} joints; body {self.name!r} takes {self.body_joints}",
                            field="body_pose")
        check_pose_fields(pose, self.pose_inputs, self.name, self.num_betas)

    def check_vertex_shape(self, shape: tuple[int, ...], field: str = "vertices", lead: str = "B",
                           single: bool = False) -> None:
        """Refuse vertex arrays of another shape than ``(lead,V,3)`` (or ``(V,3)`` where ``single``) for this
        body, with an :class:`InputError` on ``field``: the one vertex-shape check of the bundle, the service
        and the motion files (``lead`` names the leading axis in the message: ``B`` poses, ``T`` frames)."""
        V = self.num_vertices
        shape = tuple(int(d) for d in shape)
        if shape[-2:] == (V, 3) and len(shape) in ((2, 3) if single else (3,)):
            return
        want = f"({V},3) or ({lead},{V},3)" if single else f"({lead},{V},3)"
        raise InputError(f"{field}: expected shape {want} for body {self.name!r}, got {list(shape)}", field)


class Bundle:
    """A verified bundle with onnxruntime sessions. Thread-safe for concurrent ``run`` calls (onnxruntime)."""

    def __init__(self, path: str | Path, verify: bool = True, threads: int = 0, spinning: bool | None = None,
                 runtime: str | None = None, precision: str | None = None):
        self.path = Path(path)
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            raise BundleError(f"{self.path}: no manifest.json (not a closet bundle)")
        try:
            self.manifest = json.loads(mpath.read_text())
        except json.JSONDecodeError as exc:
            raise BundleError(f"{mpath}: not valid JSON ({exc})") from None
        fmt = self.manifest.get("format")
        if fmt not in FORMAT_GRAPHS:
            raise BundleError(f"{mpath}: bundle format {fmt!r} is not supported (this release loads "
                              f"{BUNDLE_FORMAT!r} only); re-export the outfit from its checkpoint with `closet export`",
                              code="unsupported_bundle_format")
        self.format = fmt
        self.graphs = FORMAT_GRAPHS[fmt]
        files = self.manifest.get("files", {})
        for name in REQUIRED_FILES + tuple(f"{g}.onnx" for g in self.graphs):
            if name not in files:
                raise BundleError(f"{mpath}: lists no {name}")
        for name, digest in files.items():
            f = self.path / name
            if not f.is_file():
                raise BundleError(f"{self.path}: missing file {name}")
            if verify and sha256_file(f) != digest:
                raise BundleError(f"{f}: sha256 mismatch (corrupt or modified file)")
        b = self.manifest["body"]
        inputs = tuple(self.manifest.get("graphs", {}).get("body", {}).get("inputs", BODY_INPUTS))
        self.body = BodyInfo(b["name"], int(b["num_vertices"]), int(b["num_joints"]), int(b.get("body_joints", 21)),
                             int(b.get("num_betas", 0)), b["topology_sha256"], tuple(k for k in inputs if k != "betas"))
        frozen = read_frozen(self.path / "body.npz")
        topo = topology_sha256(frozen["rest_vertices"].shape[0], frozen["faces"], frozen["parents"])
        if topo != self.body.topology_sha256 or frozen["rest_vertices"].shape[0] != self.body.num_vertices:
            raise BundleError(f"{self.path}: body.npz topology does not match the manifest (hash {topo[:12]} vs "
                              f"{self.body.topology_sha256[:12]})")
        self.rest_vertices = frozen["rest_vertices"].astype(np.float64)
        self.weights = frozen["weights"]
        self.parents = frozen["parents"].astype(np.int64).tolist()
        self.faces = frozen["faces"].astype(np.int64)
        self.max_points = int(self.manifest["query"]["max_points"])
        self.name = self.manifest["outfit"]
        self.threads = threads
        self.spinning = spinning
        self._sessions: dict = {}
        self.runtime, self.precision, self.precision_reason = "onnxruntime", "fp32", None
        self.requested = ("onnxruntime", "fp32")
        self._bindings: dict = {}  # (thread, session) -> its onnxruntime IOBinding (decode writes into the result)
        self._arange = np.arange(self.max_points, dtype=np.int64)  # point_index(n) is a view of its first n
        self._arange.flags.writeable = False
        self._pool = None  # decode workers (threads calling the single-threaded decode session)
        self._lock = threading.Lock()  # session creation and replacement (warm-up and requests run in threads)
        self._template = None
        self._labels: np.ndarray | None = None
        self._recovery: JointRecovery | None = None
        self.set_runtime(runtime, precision)  # refuses a precision the CPU or the accuracy record does not allow

    # ---- graphs --------------------------------------------------------------------------------
    def configure(self, threads: int = 0, spinning: bool | None = None, runtime: str | None = None,
                  precision: str | None = None) -> None:
        """Set the session options (and the runtime and precision, where given); sessions are re-created on
        their next use."""
        if runtime is not None or precision is not None:
            self.set_runtime(runtime or self.requested[0], precision or self.requested[1])
        with self._lock:
            if (threads, spinning) != (self.threads, self.spinning):
                self.threads, self.spinning, self._sessions, self._bindings = threads, spinning, {}, {}
                if self._pool is not None:
                    self._pool.shutdown(wait=False)
                    self._pool = None

    def set_runtime(self, runtime: str | None = None, precision: str | None = None) -> None:
        """Choose the runtime (``onnxruntime``, ``openvino``) and precision (``fp32``, ``bf16``, ``int8``, ``auto``;
        None: ``CLOSET_RUNTIME`` / ``CLOSET_PRECISION`` from the environment, else onnxruntime fp32). Raises
        :class:`BundleError` for a precision this CPU, this runtime or the manifest's accuracy record does not
        allow (``auto`` falls back to fp32 and says why in :attr:`precision_reason`), and
        :class:`~closet.export.runtime_openvino.RuntimeUnavailable` where the openvino extra is missing."""
        from .runtime_openvino import resolve_precision

        runtime = runtime or os.environ.get("CLOSET_RUNTIME") or "onnxruntime"
        precision = precision or os.environ.get("CLOSET_PRECISION") or "fp32"
        try:
            rt, prec, why = resolve_precision(self.manifest, runtime, precision)
        except ValueError as exc:
            raise BundleError(f"{self.path}: {exc}") from None
        with self._lock:
            if (rt, prec) != (self.runtime, self.precision):
                self._sessions, self._bindings = {}, {}
            self.requested = (runtime, precision)
            self.runtime, self.precision, self.precision_reason = rt, prec, why

    def run_as_recorded(self, precision: str) -> None:
        """Run ``precision`` in the current runtime as the manifest's accuracy record describes it, without the
        checks :meth:`set_runtime` makes for serving (the CPU's support, the accuracy bound): what calibration
        and the benches measure, including a record serving refuses. Sessions are re-created on their next use."""
        with self._lock:
            self.precision, self._sessions, self._bindings = precision, {}, {}

    def runtime_info(self) -> dict:
        """What runs this bundle: runtime, precision, what was asked for, why (auto), the accuracy record used."""
        from .runtime_openvino import ACCURACY_BOUND, record_key

        rec = dict((self.manifest.get("accuracy") or {}).get("records", {}).get(record_key(self.runtime, self.precision)) or {})
        rec.pop("activation_ranges", None)
        graphs = {g: self.runtime if g in OPENVINO_GRAPHS else "onnxruntime" for g in ("body", *self.graphs)}
        return {"runtime": self.runtime, "precision": self.precision, "graphs": graphs,
                "requested": {"runtime": self.requested[0], "precision": self.requested[1]},
                "reason": self.precision_reason, "accuracy": rec or None, "bound": ACCURACY_BOUND}

    def open_sessions(self) -> None:
        """Create every onnxruntime session now (the service does so at load, before any request or warm-up)."""
        for graph in ("body", *self.graphs):
            self.session(graph)

    def session(self, graph: str):
        """The onnxruntime session of ``graph``, created once: concurrent first calls (warm-up in one thread,
        a request in another) wait for the one creation instead of each building their own."""
        sess = self._sessions.get(graph)
        if sess is not None:
            return sess
        with self._lock:
            if graph not in self._sessions and self.runtime == "openvino" and graph in OPENVINO_GRAPHS:
                self._sessions[graph] = self._openvino_session(graph)
            if graph not in self._sessions:
                import onnxruntime as ort

                opts = ort.SessionOptions()
                if graph == "decode":  # one thread per run: the chunks run side by side (decode)
                    opts.intra_op_num_threads = 1
                elif self.threads:
                    opts.intra_op_num_threads = self.threads
                if self.spinning is not None:  # busy-waiting worker threads: faster alone, slower on shared cores
                    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if self.spinning else "0")
                if self.spinning is not False:  # spinning threads stop when a run ends: the body's and encoder's
                    # pools do not spin on the cores the decode chunks run on next (results do not change)
                    opts.add_session_config_entry("session.force_spinning_stop", "1")
                self._sessions[graph] = ort.InferenceSession(str(self.path / f"{graph}.onnx"), opts,
                                                             providers=["CPUExecutionProvider"])
            return self._sessions[graph]

    def _openvino_session(self, graph: str):
        """``graph`` compiled by OpenVINO at this bundle's precision: the reduced layers (decode only) as the
        manifest's accuracy record lists them, so that what runs is what was measured."""
        from .runtime_openvino import OpenVINOSession, record_key

        bf16 = int8 = None
        if graph == "decode" and self.precision != "fp32":
            rec = self.manifest["accuracy"]["records"][record_key(self.runtime, self.precision)]
            if self.precision == "bf16":
                bf16 = list(rec["layers"])
            else:
                int8 = (list(rec["layers"]), rec["activation_ranges"])
        return OpenVINOSession(self.path / f"{graph}.onnx", threads=self.threads, bf16=bf16, int8=int8)

    def pose_to_body(self, pose: SMPLXPose) -> tuple[np.ndarray, np.ndarray]:
        """SMPL-X parameters -> posed vertices ``(B,V,3)`` and joint transforms ``(B,J,4,4)`` (float32).

        Raises ``PoseError`` (a ``ValueError``) for a pose this body cannot take (:meth:`BodyInfo.check_pose`)."""
        self.body.check_pose(pose)
        feed = {k: np.ascontiguousarray(getattr(pose, k), np.float32) for k in self.body.pose_inputs}
        if self.body.num_betas:
            betas = np.zeros((pose.batch_size, self.body.num_betas), np.float32)
            betas[:, : pose.betas.shape[1]] = pose.betas
            feed["betas"] = betas
        verts, transforms = self.session("body").run(["vertices", "joint_transforms"], feed)
        return verts, transforms

    def transforms_from_vertices(self, vertices: np.ndarray) -> tuple[np.ndarray, FitResidual]:
        """Posed vertices ``(B,V,3)`` -> joint transforms ``(B,J,4,4)`` float32 and their fit residual per pose
        (see ``ops.frames``). The recovery always yields transforms; only the residual says whether the
        vertices were an LBS posing of this body (not another shape, vertex order or a non-LBS deformation)."""
        A, res = self.recovery().recover(vertices, return_residual=True)
        return A.astype(np.float32), res

    def recovery(self) -> JointRecovery:
        """The body's :class:`~closet.model.ops.frames.JointRecovery` (its pose-independent moments are
        computed once, on first use)."""
        if self._recovery is None:
            with self._lock:
                if self._recovery is None:
                    self._recovery = JointRecovery(self.rest_vertices, self.weights, self.parents)
        return self._recovery

    def fit_residual(self, vertices: np.ndarray, joint_transforms: np.ndarray) -> FitResidual:
        """How well given joint transforms ``(B,J,4,4)`` skin this body's rest mesh onto ``vertices (B,V,3)``:
        the same residual as for recovered transforms (``ops.frames.lbs_residual``)."""
        return lbs_residual(vertices, self.rest_vertices, self.weights, joint_transforms)

    def point_index(self, num_points: int | None) -> np.ndarray:
        """``arange(n)`` int64 (a read-only view, made once per bundle); :class:`InputError` for ``n`` out of
        range (:func:`check_num_points`)."""
        n = self.max_points if num_points is None else check_num_points(num_points, self.max_points, self.name)
        return self._arange[:n]

    @property
    def network_digest(self) -> str:
        """The sha256 of the network graphs (one digest over the format's graph files): what identifies
        the outfit's weights in versions and run fingerprints."""
        files = self.manifest["files"]
        return hashlib.sha256("".join(files[f"{g}.onnx"] for g in self.graphs).encode()).hexdigest()

    def clothe(self, vertices: np.ndarray, joint_transforms: np.ndarray, num_points: int | None = None,
               chunk: int = DECODE_CHUNK):
        """Posed body ``(B,V,3)`` + ``(B,J,4,4)`` -> points ``(B,n,3)``, unit normals ``(B,n,3)`` (float32).

        The pose half runs once; the point half runs over ``chunk`` points at a time (the result does not
        depend on ``chunk``: every point is computed from the pose and its own features alone). Raises
        :class:`InputError` for vertices of another shape or a point count out of range."""
        v = np.ascontiguousarray(vertices, np.float32)
        self.body.check_vertex_shape(v.shape)
        A = np.ascontiguousarray(joint_transforms, np.float32)
        idx = self.point_index(num_points)
        feats, root = self.encode(v, A)
        return self.decode(feats, root, idx, chunk)

    def encode(self, vertices: np.ndarray, joint_transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The per-pose half (format 3): ``vertex_features (B,V,F)``, ``root (B,3,4)``."""
        feeds = {"body_vertices": vertices, "joint_transforms": joint_transforms}
        feats, root = self.session("encode").run(["vertex_features", "root"], feeds)
        return feats, root

    @property
    def decode_workers(self) -> int:
        """Point chunks decoded side by side: the bundle's thread count (when 0, the cores this process may
        run on)."""
        if self.threads:
            return self.threads
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def decode(self, vertex_features: np.ndarray, root: np.ndarray, point_index: np.ndarray,
               chunk: int = DECODE_CHUNK, session=None) -> tuple[np.ndarray, np.ndarray]:
        """The per-point half (format 3) at ``point_index (n,)``: points, normals ``(B,n,3)``.

        The points are cut into chunks of at most ``chunk`` rows (``chunk // B`` points of each of the
        ``B`` poses) and at least :attr:`decode_workers` chunks, which run side by side (the calling thread
        and ``decode_workers - 1`` pool threads) on a single-threaded session: a chunk's activations stay in
        its core's caches, and every op of the graph runs in parallel, where one multi-threaded run
        parallelises only inside its large ops. With one pose, each chunk's graph writes its points into the
        result itself (IOBinding: no per-chunk output arrays, no copy). An OpenVINO session runs the chunks one
        after the other, since it compiles each input shape: every chunk as long as the first, rounded up to a
        multiple of :data:`OPENVINO_CHUNK_QUANTUM` points (the last one padded with its last point).
        ``session``: another onnxruntime session of a graph with the decode signature (e.g. a quantised
        copy); default the bundle's own."""
        if chunk < 1:
            raise ValueError(f"chunk must be at least 1, got {chunk}")
        feats = np.ascontiguousarray(vertex_features, np.float32)
        root = np.ascontiguousarray(root, np.float32)
        point_index = np.ascontiguousarray(point_index, np.int64)
        B, n = feats.shape[0], point_index.shape[0]
        pts, nrm = np.empty((B, n, 3), np.float32), np.empty((B, n, 3), np.float32)
        sess = session if session is not None else self.session("decode")
        # OpenVINO: one stream with its own threads, the chunks one after the other (its requests run side by side
        # from several Python threads gave wrong points)
        pad = not hasattr(sess, "io_binding")  # OpenVINO: it compiles each input shape (OpenVINOSession)
        workers = 1 if pad else self.decode_workers
        rounds = -(-n * B // (workers * chunk))  # chunks per worker, so that every chunk has <= chunk rows
        step = max(1, -(-n // (workers * rounds)))  # equal chunks: no worker waits on a remainder
        if pad:  # few shapes: nearby point counts share a compile
            step = -(-step // OPENVINO_CHUNK_QUANTUM) * OPENVINO_CHUNK_QUANTUM

        def run(i: int) -> None:
            j = min(n, i + step)
            if B == 1 and hasattr(sess, "io_binding"):  # onnxruntime, one pose: the rows are contiguous in the
                # result, so the graph writes them there (no copy)
                io = self._binding(sess)
                io.bind_cpu_input("vertex_features", feats)
                io.bind_cpu_input("root", root)
                io.bind_cpu_input("point_index", point_index[i:j])
                for name, out in (("points", pts), ("normals", nrm)):
                    io.bind_output(name, "cpu", 0, np.float32, (1, j - i, 3), out[:, i:j].ctypes.data)
                sess.run_with_iobinding(io)
                return
            idx = point_index[i:j]
            if pad and j - i < step:  # the last chunk repeats its last point up to the others' length: one shape
                idx = np.concatenate([idx, np.full(step - (j - i), idx[-1], np.int64)])
            feed = {"vertex_features": feats, "root": root, "point_index": idx}
            p, q = sess.run(["points", "normals"], feed)
            pts[:, i:j], nrm[:, i:j] = p[:, :j - i], q[:, :j - i]

        starts = range(0, n, step)
        if workers == 1 or len(starts) == 1:
            for i in starts:
                run(i)
        else:
            if self._pool is None:
                with self._lock:
                    if self._pool is None:
                        self._pool = ThreadPoolExecutor(workers - 1, thread_name_prefix=f"decode-{self.name}")
            # the calling thread decodes beside workers - 1 pool threads instead of waiting idle: each takes
            # the next chunk until none is left
            todo, take = iter(starts), threading.Lock()

            def drain() -> None:
                while True:
                    with take:
                        i = next(todo, None)
                    if i is None:
                        return
                    run(i)

            futures = [self._pool.submit(drain) for _ in range(min(workers, len(starts)) - 1)]
            try:
                drain()
            finally:
                for f in futures:
                    f.result()
        return pts, nrm

    def _binding(self, sess):
        """This thread's IOBinding of ``sess`` (an IOBinding is not shared between concurrent runs)."""
        key = (threading.get_ident(), id(sess))
        hit = self._bindings.get(key)
        if hit is None or hit[0] is not sess:
            hit = self._bindings[key] = (sess, sess.io_binding())
        return hit[1]

    def template(self) -> tuple[np.ndarray, np.ndarray | None]:
        """The garment template in rest space: points ``(M,3)``, normals ``(M,3)``."""
        if self._template is None:
            try:
                self._template = read_ply_points(self.path / "template.ply")
            except PlyError as exc:
                raise BundleError(str(exc)) from None
        return self._template

    def point_labels(self, num_points: int | None = None) -> np.ndarray:
        """Labels ``(n,)`` uint8 of the points :meth:`clothe` returns for ``num_points`` (1 garment, 0 body):
        :func:`closet.model.ops.labels.point_labels` of their template points on the rest body. Each point's
        label depends on its template point alone, so the labels are computed once, as far as asked for."""
        idx = self.point_index(num_points)
        with self._lock:
            have = 0 if self._labels is None else len(self._labels)
            if have < len(idx):
                from ..model.ops.labels import point_labels

                tp = self.template()[0]
                if len(tp) != self.max_points:
                    raise BundleError(f"{self.path}: template.ply has {len(tp)} points, the bundle bakes "
                                      f"{self.max_points} query points")
                more = point_labels(tp[have : len(idx)], self.rest_vertices, self.faces)
                self._labels = more if self._labels is None else np.concatenate([self._labels, more])
            return self._labels[idx]

    def describe(self) -> dict:
        m = self.manifest
        return {"name": self.name, "format": m["format"], "body": m["body"], "query": m["query"], "units": m.get("units"),
                "frame": m.get("frame"), "metrics": m.get("metrics", {}), "training": m.get("training", {}),
                "versions": m.get("versions", {}), "created": m.get("created")}


def load_bundle(path: str | Path, verify: bool = True, threads: int = 0, spinning: bool | None = None,
                runtime: str | None = None, precision: str | None = None) -> Bundle:
    """Open and verify a bundle folder (raises :class:`BundleError`). ``threads``/``spinning`` set the
    onnxruntime sessions' intra-op thread count and spin policy (None: onnxruntime's default);
    ``runtime``/``precision``: see :meth:`Bundle.set_runtime`."""
    return Bundle(path, verify=verify, threads=threads, spinning=spinning, runtime=runtime, precision=precision)
