"""One served bundle (:class:`Outfit`): its limits, its micro-batcher and the batched compute path, with the
checks that turn a bad body, a bad fit or a non-finite output into that request's error alone."""

from __future__ import annotations

import logging
import time
from collections import defaultdict

import numpy as np

from ..export.bundle import Bundle
from ..model.body.pose import POSE_FIELDS, ROTATION_FIELDS, SMPLXPose, concat_poses
from ..model.ops.frames import FitResidual
from . import meshing
from .batcher import MicroBatcher
from .errors import ApiError
from .metrics import Metrics
from .settings import Settings
from .validation import ClotheInput, Limits
from .work import ClotheRequest, ClotheResult

log = logging.getLogger("closet.service")


#: magnitudes beyond which a field is implausible: axis-angle beyond two full turns; shape/expression
#: coefficients are a few standard deviations (transl: the coordinate bound itself)
IMPLAUSIBLE = {**dict.fromkeys(ROTATION_FIELDS, 4 * np.pi), "betas": 10.0, "expression": 10.0}


def pose_suspects(pose: SMPLXPose, row: int, max_abs_coordinate: float) -> list[tuple[str, float]]:
    """The fields of pose ``row`` to look at when its body is non-finite or out of range, largest first:
    every field beyond its plausible magnitude, or else the one closest to it. ``[(name, max |value|)]``."""
    scored = []
    for name in POSE_FIELDS:
        a = getattr(pose, name)[row]
        m = float(np.abs(a).max()) if a.size else 0.0
        if m > 0:
            scored.append((m / IMPLAUSIBLE.get(name, max_abs_coordinate), name, m))
    scored.sort(key=lambda x: -x[0])  # stable: ties in the SMPL-X field order
    out = [(name, m) for score, name, m in scored if score > 1] or [(name, m) for _, name, m in scored[:1]]
    return out


class Outfit:
    """A served bundle: metadata, limits and the batched compute path."""

    def __init__(self, bundle: Bundle, settings: Settings, metrics: Metrics):
        self.bundle = bundle
        # for bundles opened elsewhere; refuses (BundleError) a precision the CPU or the accuracy record does not allow
        bundle.configure(settings.onnx_threads, settings.onnx_spinning, settings.runtime, settings.precision)
        # created now, before warm-up and requests run in their threads
        bundle.open_sessions()
        bundle.recovery()
        self.name = bundle.name
        self.settings = settings
        self.version = bundle.network_digest[:12]
        self.limits = Limits(settings.max_request_batch, settings.max_abs_coordinate)
        self.metrics = metrics
        self.warm = False
        self.batcher = MicroBatcher(self.run_batch, max_batch=settings.max_batch, max_wait_s=settings.max_wait_ms / 1000,
                                    queue_size=settings.queue_size, workers=settings.workers_threads,
                                    observer=metrics.observer(self.name), name=f"outfit-{self.name}",
                                    max_batch_points=settings.max_batch_points)
        metrics.queue_depth.labels(self.name).set_function(lambda: self.batcher.qsize)
        metrics.runtime.labels(self.name, bundle.runtime, bundle.precision).set(1)
        if bundle.precision_reason:
            log.info("outfit %s: %s %s (%s)", self.name, bundle.runtime, bundle.precision, bundle.precision_reason)

    @property
    def body(self):
        return self.bundle.body

    @property
    def max_points(self) -> int:
        return self.bundle.max_points

    # ---- compute (worker thread) ---------------------------------------------------------------
    def run_batch(self, reqs: list[ClotheRequest]) -> list:
        """Body from pose parameters in one call, joint transforms recovered for vertex inputs, then one
        ``clothe`` call per distinct point count: a :class:`ClotheResult` per request. Per-request exceptions
        are returned in place of results: a request whose posed body is non-finite or out of range, whose
        vertices the transforms do not fit, or whose model output is non-finite gets its 422 and leaves the
        other requests of the batch untouched."""
        out: list = [None] * len(reqs)
        verts: dict[int, np.ndarray] = {}
        trans: dict[int, np.ndarray] = {}
        fits: dict[int, FitResidual] = {}
        pose_idx = [i for i, r in enumerate(reqs) if r.input.kind == "pose"]
        if pose_idx:
            try:
                v, t = self.bundle.pose_to_body(concat_poses([reqs[i].input.pose for i in pose_idx]))
                a = 0
                for i in pose_idx:
                    b = a + reqs[i].input.batch
                    err = self.check_posed_body(reqs[i], v[a:b], t[a:b])
                    if err is None:
                        verts[i], trans[i] = v[a:b], t[a:b]
                    else:
                        out[i] = err
                    a = b
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("pose_to_body failed")
                for i in pose_idx:
                    out[i] = exc
        for i, r in enumerate(reqs):
            if r.input.kind != "vertices":
                continue
            try:
                given = r.input.joint_transforms is not None
                if given:
                    t = r.input.joint_transforms
                    fit = self.bundle.fit_residual(r.input.vertices, t)
                else:
                    t, fit = self.bundle.transforms_from_vertices(r.input.vertices)
                err = self.check_fit(r, fit, given)
                if err is None:
                    verts[i], trans[i], fits[i] = r.input.vertices, t, fit
                else:
                    out[i] = err
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("transform recovery failed")
                out[i] = exc
        groups: dict[int, list[int]] = defaultdict(list)
        for i in verts:
            groups[reqs[i].num_points].append(i)
        for n, idx in groups.items():
            try:
                v = np.concatenate([verts[i] for i in idx]) if len(idx) > 1 else verts[idx[0]]
                t = np.concatenate([trans[i] for i in idx]) if len(idx) > 1 else trans[idx[0]]
                pts, nrm = self.bundle.clothe(v, t, n)
                a = 0
                for i in idx:
                    b = a + reqs[i].input.batch
                    err = self.check_output(reqs[i], pts[a:b], nrm[a:b])
                    out[i] = err if err is not None else ClotheResult(pts[a:b], nrm[a:b], verts[i], fits.get(i))
                    a = b
            except Exception as exc:  # pragma: no cover - validated inputs
                log.exception("clothe failed")
                for i in idx:
                    out[i] = exc
        return out

    def check_posed_body(self, req: ClotheRequest, vertices: np.ndarray, transforms: np.ndarray) -> ApiError | None:
        """The bounds vertex inputs get (finite, within ``max_abs_coordinate``), applied to the body that the
        body graph posed from a request's pose parameters; the 422 names the pose fields to look at."""
        lim = self.settings.max_abs_coordinate
        for k in range(req.input.batch):
            finite = bool(np.isfinite(vertices[k]).all() and np.isfinite(transforms[k]).all())
            m = float(np.abs(vertices[k]).max()) if finite else float("inf")
            if finite and m <= lim:
                continue
            suspects = pose_suspects(req.input.pose, k, lim)
            problem = (f"reaches {m:.3g} m from the origin" if finite else
                       "is not finite (NaN or infinite: the pose overflows inside the body model)")
            look = (", ".join(f"{name} (|value| up to {v:.3g})" for name, v in suspects)
                    or "the body model (all fields are 0)")
            amass = any(name in ROTATION_FIELDS for name, _ in suspects)
            msg = (f"{req.where(k)}the body posed from these parameters {problem}; posed bodies must be finite and "
                   f"within {lim:g} m of the origin (units are metres). Look at {look}"
                   + (" (if you sent AMASS poses: it fills global_orient, body_pose and the hand, jaw and eye poses)"
                      if amass else "")
                   + ": axis-angle fields are radians (a few pi at most), transl is metres.")
            field = req.pose_field(k, suspects[0][0]) if suspects else req.input.field
            return ApiError(422, f"{field}: {msg}", field=field, code="pose_out_of_range")
        return None

    def check_fit(self, req: ClotheRequest, fit: FitResidual, given: bool) -> ApiError | None:
        """Refuse a vertex input whose joint transforms (recovered, or given with it) do not reproduce its
        vertices by linear blend skinning of this body to ``max_fit_residual_m`` (RMS over vertices)."""
        tol = self.settings.max_fit_residual_m
        bad = np.flatnonzero(~(np.asarray(fit.rms) <= tol))  # NaN-safe
        if not len(bad):
            return None
        k = int(bad[0])
        rms, mx = float(fit.rms[k]), float(fit.max[k])
        if given:
            field = req.input.transforms_field
            what = f"skinning body {self.body.name!r} with the given joint transforms misses the given vertices by"
            causes = ("transforms of another pose than the vertices, transforms that are not rest-to-posed (e.g. "
                      "world joint frames), another body shape, another vertex order, or a mesh that is not an LBS "
                      "posing of this body")
        else:
            field = req.input.field
            what = f"the joint transforms recovered from the vertices reproduce them (LBS of body {self.body.name!r}) only to"
            causes = ("another body shape or scale (another person, betas, units), another vertex order than the "
                      "outfit's body topology, or a mesh that is not an LBS posing of this body (pose correctives, "
                      "cloth, a scan, noise)")
        msg = (f"{field}: {req.where(k)}{what} {rms:.3g} m RMS (max {mx:.3g} m), above the tolerance of {tol:g} m. "
               f"Likely causes: {causes}. Send pose parameters instead; if the mesh is right, raise the server's "
               "max_fit_residual_m (config file or CLOSET_MAX_FIT_RESIDUAL_M).")
        return ApiError(422, msg, field=field, code="fit_residual_too_large")

    def check_output(self, req: ClotheRequest, points: np.ndarray, normals: np.ndarray) -> ApiError | None:
        """Non-finite model output is that request's 422 (never a 200 full of NaN, never a 500)."""
        for k in range(req.input.batch):
            bad = [name for name, a in (("points", points[k]), ("normals", normals[k])) if not np.isfinite(a).all()]
            if not bad:
                continue
            field = req.input.field
            if req.input.kind == "pose":
                suspects = pose_suspects(req.input.pose, k, self.settings.max_abs_coordinate)
                look = "look at " + ", ".join(name for name, _ in suspects) if suspects else "look at the pose"
            else:
                look = "look at the body: its shape and pose must be ones the outfit's body can take"
            msg = (f"{field}: {req.where(k)}the model produced non-finite {' and '.join(bad)} (NaN or infinite) from "
                   f"an input that passed validation; nothing is returned for this request ({look}).")
            return ApiError(422, msg, field=field, code="non_finite_output")
        return None

    def warm_up(self) -> None:
        t0 = time.perf_counter()
        pose = SMPLXPose.zeros(1, self.body.body_joints)
        res = self.run_batch([ClotheRequest(ClotheInput.of_pose(pose, False), self.max_points)])[0]
        if isinstance(res, Exception):
            raise res
        if not (np.isfinite(res.points).all() and np.isfinite(res.normals).all()):
            raise RuntimeError(f"outfit {self.name}: warm-up produced non-finite points")
        vin = ClotheInput.of_vertices(res.body_vertices, False)
        res2 = self.run_batch([ClotheRequest(vin, min(16, self.max_points))])[0]
        if isinstance(res2, Exception):
            raise res2
        self.warm = True
        log.info("outfit %s warm in %.2f s", self.name, time.perf_counter() - t0)

    # ---- metadata ------------------------------------------------------------------------------
    def summary(self) -> dict:
        return {"name": self.name, "body": self.body.name, "num_vertices": self.body.num_vertices,
                "max_points": self.max_points, "version": self.version, "url": f"/v1/outfits/{self.name}"}

    def detail(self) -> dict:
        d = strip_paths(self.bundle.describe())
        d["version"] = self.version
        d["limits"] = {"max_points": self.max_points, "max_request_batch": self.settings.max_request_batch,
                       "json_max_points": self.settings.json_max_points,
                       "max_body_bytes": self.settings.body_limit("clothe"),
                       "max_abs_coordinate_m": self.settings.max_abs_coordinate,
                       "max_fit_residual_m": self.settings.max_fit_residual_m,
                       "poisson_depth": [meshing.MIN_DEPTH, self.settings.poisson_max_depth]}
        d["formats"] = {"input": ["application/json", "application/octet-stream", "application/x-npy"],
                        "points": ["application/x-npz", "application/x-ply", "model/gltf-binary", "application/json"],
                        "mesh": ["application/x-ply", "model/gltf-binary", "model/obj", "application/x-npz"]}
        d["mesh_available"] = meshing.available()
        d["runtime"] = self.bundle.runtime_info()
        return d


#: metadata keys that name places on the machine that built a bundle (never served)
PATH_KEYS = ("root", "dir", "path", "file", "folder")


def strip_paths(obj):
    """``obj`` (a bundle's metadata) without the values that are file-system paths: keys ending in one of
    :data:`PATH_KEYS` whose value is a string, and any string that is an absolute path."""
    if isinstance(obj, dict):
        return {k: strip_paths(v) for k, v in obj.items()
                if not (isinstance(v, str) and (str(k).lower().endswith(PATH_KEYS) or _is_path(v)))}
    if isinstance(obj, list):
        return [strip_paths(v) for v in obj if not (isinstance(v, str) and _is_path(v))]
    return obj


def _is_path(text: str) -> bool:
    return text.startswith(("/", "~/", "\\\\")) or (len(text) > 2 and text[1] == ":" and text[2] in "\\/")
