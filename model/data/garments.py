"""Garment templates built from the body's rest mesh: a flared skirt, a loose T-shirt, long trousers.

Every garment is a single-layer triangle mesh in the body's rest pose (SMPL-X axes, metres, Anny's
A-pose), oriented so its normals point away from the body, with

* ``pin_indices`` and their body attachment (``pin_face``, ``pin_bary``, ``pin_offset``): a pinned vertex
  sits at ``surface point(face, bary) + offset * smooth normal`` of the *posed* body;
* per-vertex skinning ``weights (N, J)``: the barycentric blend of the body weights at the closest body
  point (optionally diffused over the garment), so the rest garment can be simply skinned to a pose
  (the "skinned rest garment" baseline and the cloth solver's warm start).

Construction:

* ``skirt``: a cone of rings hung from the waist. Each ring's radius per azimuth is the running maximum
  (waist downwards) of the body's horizontal extent plus a clearance, and at least the waist radius plus
  a flare, so the hem is wider than the hips. The waist ring is pinned.
* ``tshirt``: the body faces dominated by the spine, collar and upper-arm bones (neck, head, forearms,
  hands and legs excluded; sleeves cut at mid upper arm, hem at the hips), morphologically closed,
  offset outward along the body normals, Taubin-smoothed, refined to the target size. The collar ring
  is pinned softly.
* ``trousers``: the same recipe on the pelvis and leg bones, from the waist to just above the ankles
  (the cuffs); the waist ring is pinned.

Everything is deterministic (no RNG). The target vertex count is met approximately by bisection on the
refinement edge length; a region that already has more vertices than the target keeps its own.

The mesh helpers live in :mod:`closet.model.data.mesh`, the closest points on the body in
:mod:`closet.model.data.proximity` (both importable from here too, as before).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .mesh import (
    adjacency,
    boundary_loops,
    compact,
    diffuse_weights,
    face_normals_np,
    largest_component,
    mesh_area,
    order_loop,
    refine_to_count,
    relax,
    smooth_loop,
    taubin,
    unique_edges,
    vertex_normals_np,
)
from .proximity import MeshProximity

GARMENT_NAMES: tuple[str, ...] = ("skirt", "tshirt", "trousers")
#: each garment's friction release in the cloth solve (``ClothConfig.friction_release``): a tube's vertex
#: caught on the wrong side of a limb is freed by the tension of its edges; on the skirt a release lets the
#: arms of a body lying down through the fabric (measured: docs/results/skirt_study.md section 8)
FRICTION_RELEASE = {"skirt": 0.0, "tshirt": 1.5, "trousers": 1.5}

#: garment -> label in scans (0 is skin)
GARMENT_LABELS = {name: i + 1 for i, name in enumerate(GARMENT_NAMES)}


# =====================================================================================================
# the garment record
# =====================================================================================================
@dataclass
class Garment:
    """A garment template in the body's rest pose.

    Attributes:
        name: ``skirt`` / ``tshirt`` / ``trousers``.
        vertices: ``(N,3)`` float32 rest positions.
        faces: ``(F,3)`` int64, normals pointing away from the body.
        pin_indices: ``(P,)`` int64 garment vertices attached to the body.
        pin_face, pin_bary, pin_offset: ``(P,)`` body face, ``(P,3)`` barycentric coordinates, ``(P,)``
            signed offset along the body's smooth normal.
        pin_stiffness: 1 = hard pins; below 1 the pins pull their vertex that fraction of the way per
            solver iteration (soft attachment).
        weights: ``(N,J)`` float32 skinning weights (rows sum to 1).
        cover_distance: a body point whose normal ray hits this garment within this distance is covered
            (dropped from scans).
        body_name, body_vertices: the body it was built on (name, vertex count).
        params: the construction parameters.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    pin_indices: np.ndarray
    pin_face: np.ndarray
    pin_bary: np.ndarray
    pin_offset: np.ndarray
    weights: np.ndarray
    pin_stiffness: float = 1.0
    cover_distance: float = 0.1
    body_name: str = ""
    body_vertices: int = 0
    params: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def label(self) -> int:
        return GARMENT_LABELS.get(self.name, 1)

    def edges(self) -> np.ndarray:
        """Unique undirected edges ``(E,2)`` (sorted pairs, sorted rows)."""
        return unique_edges(self.faces)

    def info(self) -> dict:
        e = self.edges()
        L = np.linalg.norm(self.vertices[e[:, 0]] - self.vertices[e[:, 1]], axis=1)
        return {
            "name": self.name,
            "vertices": self.num_vertices,
            "faces": int(self.faces.shape[0]),
            "pins": int(self.pin_indices.shape[0]),
            "pin_stiffness": float(self.pin_stiffness),
            "mean_edge_m": float(L.mean()),
            "area_m2": float(mesh_area(self.vertices, self.faces)),
            "bounds": [self.vertices.min(0).round(4).tolist(), self.vertices.max(0).round(4).tolist()],
            "cover_distance": float(self.cover_distance),
            "body": self.body_name,
            "body_vertices": int(self.body_vertices),
            "params": self.params,
        }

    # ---- storage -------------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write an ``.npz`` (no pickles) atomically."""
        import os

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                format=np.array("closet-garment/1"),
                name=np.array(self.name),
                vertices=self.vertices.astype(np.float32),
                faces=self.faces.astype(np.int64),
                pin_indices=self.pin_indices.astype(np.int64),
                pin_face=self.pin_face.astype(np.int64),
                pin_bary=self.pin_bary.astype(np.float32),
                pin_offset=self.pin_offset.astype(np.float32),
                weights=self.weights.astype(np.float32),
                pin_stiffness=np.float64(self.pin_stiffness),
                cover_distance=np.float64(self.cover_distance),
                body_name=np.array(self.body_name),
                body_vertices=np.int64(self.body_vertices),
                params=np.array(json.dumps(self.params, sort_keys=True)),
            )
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Garment:
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z.files or str(z["format"]) != "closet-garment/1":
                raise ValueError(f"{path}: not a closet garment file")
            return cls(
                name=str(z["name"]),
                vertices=z["vertices"],
                faces=z["faces"],
                pin_indices=z["pin_indices"],
                pin_face=z["pin_face"],
                pin_bary=z["pin_bary"],
                pin_offset=z["pin_offset"],
                weights=z["weights"],
                pin_stiffness=float(z["pin_stiffness"]),
                cover_distance=float(z["cover_distance"]),
                body_name=str(z["body_name"]),
                body_vertices=int(z["body_vertices"]),
                params=json.loads(str(z["params"])),
            )


# =====================================================================================================
# body helpers
# =====================================================================================================
def _body_np(body) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], np.ndarray]:
    V = body.rest_vertices.detach().cpu().double().numpy()
    F = body.faces.detach().cpu().numpy().astype(np.int64)
    W = body.weights.detach().cpu().double().numpy()
    names = [n.split(":")[-1] for n in body.joint_names]
    J = body.rest_joints.detach().cpu().double().numpy()
    return V, F, W, names, J


def _joint(names: list[str], J: np.ndarray, *candidates: str) -> np.ndarray:
    for c in candidates:
        if c in names:
            return J[names.index(c)]
    raise KeyError(f"body has none of the joints {candidates}")


def _group_weight(W: np.ndarray, names: list[str], keys: tuple[str, ...]) -> np.ndarray:
    """Sum of the weights of every joint whose (mixamo or SMPL-X) name contains one of ``keys``."""
    cols = [i for i, n in enumerate(names) if any(k.lower() in n.lower() for k in keys)]
    return W[:, cols].sum(1) if cols else np.zeros(len(W))


# mixamo / SMPL-X name fragments (matched as case-insensitive substrings)
_ARM = ("Arm", "Hand", "left_shoulder", "right_shoulder", "elbow", "wrist", "index", "middle", "pinky", "ring", "thumb")
_FOREARM_HAND = ("ForeArm", "Hand", "elbow", "wrist", "index", "middle", "pinky", "ring", "thumb")
_UPPERARM = ("LeftArm", "RightArm", "left_shoulder", "right_shoulder")
_HEAD = ("Neck", "Head", "jaw", "eye")
_HIPS = ("Hips", "pelvis")
_LEGS = ("UpLeg", "LeftLeg", "RightLeg", "left_hip", "right_hip", "left_knee", "right_knee")
_FEET = ("Foot", "Toe", "ankle", "foot")


def attach(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray,
           prox: MeshProximity | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Barycentric attachment of ``points`` to the closest body triangles: (face, bary, offset along the
    smooth normal at that point)."""
    prox = prox or MeshProximity(body_vertices, body_faces)
    f, b, q, _ = prox.query(points)
    vn = vertex_normals_np(body_vertices, body_faces)
    n = (vn[body_faces[f]] * b[:, :, None]).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    off = ((np.asarray(points, np.float64) - q) * n).sum(1)
    return f, b.astype(np.float32), off.astype(np.float32)


def borrow_weights(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, body_weights: np.ndarray,
                   prox: MeshProximity | None = None) -> np.ndarray:
    """Skinning weights of the closest body points (barycentric blend of the body's vertex weights)."""
    prox = prox or MeshProximity(body_vertices, body_faces)
    f, b, _, _ = prox.query(points)
    w = (body_weights[body_faces[f]] * b[:, :, None]).sum(1)
    return w / np.maximum(w.sum(1, keepdims=True), 1e-12)



def _orient_outward(vertices: np.ndarray, faces: np.ndarray, prox: MeshProximity) -> np.ndarray:
    """Flip the winding if most face normals point towards the body."""
    c = vertices[faces].mean(1)
    _, _, q, _ = prox.query(c)
    n = face_normals_np(vertices, faces)
    if float(((c - q) * n).sum(1).mean()) < 0:
        return faces[:, ::-1].copy()
    return faces


def _push_out(vertices: np.ndarray, prox: MeshProximity, min_clearance: float, fixed: np.ndarray | None = None) -> np.ndarray:
    """Move every vertex closer than ``min_clearance`` to the body (or inside it) out along the
    closest face's normal to that clearance."""
    V = vertices.copy()
    f, _, q, s = prox.query(V)
    bad = s < min_clearance
    if fixed is not None:
        bad[fixed] = False
    V[bad] = q[bad] + min_clearance * prox.fnormals[f[bad]]
    return V



# =====================================================================================================
# skirt
# =====================================================================================================
def _section_extent(V: np.ndarray, edges: np.ndarray, keep: np.ndarray, y: float, n_bins: int, cx: float, cz: float) -> np.ndarray:
    """Largest radius about ``(cx, cz)`` of the body's cross-section at height ``y`` per azimuth bin
    (``x = sin``, ``z = cos``), counting only edges between ``keep`` vertices; 0 where the section is empty."""
    e = edges[keep[edges[:, 0]] & keep[edges[:, 1]]]
    y0, y1 = V[e[:, 0], 1], V[e[:, 1], 1]
    cross = (y0 - y) * (y1 - y) <= 0
    e, y0, y1 = e[cross], y0[cross], y1[cross]
    t = np.where(np.abs(y1 - y0) > 1e-12, (y - y0) / np.where(np.abs(y1 - y0) > 1e-12, y1 - y0, 1.0), 0.5)
    p = V[e[:, 0]] + t[:, None] * (V[e[:, 1]] - V[e[:, 0]])
    ang = np.mod(np.arctan2(p[:, 0] - cx, p[:, 2] - cz), 2 * np.pi)
    rad = np.hypot(p[:, 0] - cx, p[:, 2] - cz)
    bins = np.minimum((ang / (2 * np.pi) * n_bins).astype(np.int64), n_bins - 1)
    out = np.zeros(n_bins)
    np.maximum.at(out, bins, rad)
    return out


def make_skirt(body, target_vertices: int = 6000, length: float = 0.55, flare_deg: float = 14.0,
               clearance: float = 0.012, waist_ease: float = 0.006, waist_height: float | None = None,
               weight_sigma: float = 0.12) -> Garment:
    """A flared skirt hung from the waist (see the module docstring)."""
    V, F, W, names, J = _body_np(body)
    prox = MeshProximity(V, F)
    hips = _joint(names, J, "Hips", "pelvis")
    spine = _joint(names, J, "Spine", "spine1")
    y_w = float(0.5 * (hips[1] + spine[1])) if waist_height is None else float(waist_height)
    # body vertices that count for the silhouette: not arms/hands
    arm = _group_weight(W, names, _ARM)
    keep = arm < 0.3
    slab = np.abs(V[:, 1] - y_w) < 0.03
    cx, cz = float(np.median(V[keep & slab, 0])), 0.5 * float(V[keep & slab, 2].min() + V[keep & slab, 2].max())

    # ring / column counts with roughly square cells
    slant = length / np.cos(np.deg2rad(flare_deg))
    circ_est = 2 * np.pi * (0.17 + 0.5 * slant * np.tan(np.deg2rad(flare_deg)))
    n_rings = max(4, int(round(np.sqrt(target_vertices * slant / circ_est))))
    n_around = max(12, int(round(target_vertices / n_rings)))
    theta = 2 * np.pi * np.arange(n_around) / n_around  # x = sin, z = cos: theta=0 is the front
    ys = y_w - length * np.arange(n_rings) / (n_rings - 1)

    # horizontal extent of the body per azimuth at each ring height: the largest radius of the exact
    # cross-section (edge/plane intersections) in each angular bin, arms excluded, slightly dilated
    edges = unique_edges(F)
    half = max(1, n_around // 90)  # +-4 degrees
    extent = np.zeros((n_rings, n_around))
    for i, y in enumerate(ys):
        e = _section_extent(V, edges, keep, y, n_around, cx, cz)
        extent[i] = np.max(np.stack([np.roll(e, s) for s in range(-half, half + 1)]), 0)
    run = np.maximum.accumulate(extent, axis=0)
    waist = extent[0] + waist_ease
    waist = np.where(extent[0] > 0, waist, waist.max())
    drop = (y_w - ys)[:, None]
    r = np.maximum(run + clearance, waist[None] + drop * np.tan(np.deg2rad(flare_deg)))
    r[0] = waist
    # smooth around and down, never below the clearance
    for _ in range(3):
        r = 0.25 * np.roll(r, 1, 1) + 0.5 * r + 0.25 * np.roll(r, -1, 1)
    for _ in range(2):
        r[1:-1] = 0.25 * r[:-2] + 0.5 * r[1:-1] + 0.25 * r[2:]
    r[1:] = np.maximum(r[1:], run[1:] + clearance)
    r[0] = waist
    verts = np.stack([cx + r * np.sin(theta)[None], np.broadcast_to(ys[:, None], r.shape), cz + r * np.cos(theta)[None]], -1).reshape(-1, 3)
    idx = np.arange(n_rings * n_around).reshape(n_rings, n_around)
    a, b = idx[:-1], np.roll(idx[:-1], -1, 1)
    c, d = idx[1:], np.roll(idx[1:], -1, 1)
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    faces = _orient_outward(verts, faces, prox)
    pins = idx[0].copy()
    # the waist ring hugs the body: closest body point plus the ease along the face normal, smoothed
    f0, _, q0, _ = prox.query(verts[pins])
    verts[pins] = q0 + waist_ease * prox.fnormals[f0]
    verts = smooth_loop(verts, pins, iterations=2)
    verts[pins, 1] = y_w
    verts = _push_out(verts, prox, 0.5 * clearance, fixed=pins)
    pf, pb, po = attach(verts[pins], V, F, prox)
    w = borrow_weights(verts, V, F, W, prox)
    w = diffuse_weights(w, verts, faces, weight_sigma, fixed=pins)
    return Garment(
        name="skirt", vertices=verts.astype(np.float32), faces=faces.astype(np.int64), pin_indices=pins.astype(np.int64),
        pin_face=pf, pin_bary=pb, pin_offset=po, weights=w.astype(np.float32), pin_stiffness=1.0, cover_distance=0.35,
        body_name=getattr(body, "name", ""), body_vertices=len(V),
        params={"target_vertices": target_vertices, "length": length, "flare_deg": flare_deg, "clearance": clearance,
                "waist_ease": waist_ease, "waist_height": y_w, "weight_sigma": weight_sigma,
                "rings": n_rings, "around": n_around},
    )


# =====================================================================================================
# region garments (T-shirt, trousers)
# =====================================================================================================
def _close_selection(sel: np.ndarray, A: sp.csr_matrix, rounds: int) -> np.ndarray:
    """Morphological closing of a vertex selection on the mesh graph (fills small holes and notches)."""
    s = sel.copy()
    for _ in range(rounds):
        s = s | (A @ s.astype(np.float64) > 0)
    for _ in range(rounds):
        outside = ~s
        s = s & ~(A @ outside.astype(np.float64) > 0)
    return s | sel


def _region_garment(name: str, body, select: np.ndarray, offset: np.ndarray, target_vertices: int, pin_loop: str,
                    pin_stiffness: float, cover_distance: float, weight_sigma: float, close_rounds: int,
                    smooth_iters: int, params: dict, extra_pins=None) -> Garment:
    V, F, W, names, J = _body_np(body)
    prox = MeshProximity(V, F)
    A = adjacency(F, len(V))
    sel = _close_selection(select, A, close_rounds)
    fsel = sel[F].all(1)
    sub = F[fsel]
    sub = sub[largest_component(sub)]
    verts, faces, used = compact(V, sub)
    # offset along the body normals, then smooth (Taubin: no shrinkage) and clean the borders
    vn = vertex_normals_np(V, F)[used]
    verts = verts + offset[used, None] * vn
    verts = taubin(verts, faces, iterations=smooth_iters)
    for loop in boundary_loops(faces):
        verts = smooth_loop(verts, order_loop(faces, loop), iterations=4)
    min_clear = float(0.5 * offset[used].min())
    verts = _push_out(verts, prox, min_clear)
    verts, faces = refine_to_count(verts, faces, target_vertices)
    verts = relax(verts, faces, iterations=6)
    verts = taubin(verts, faces, iterations=3)
    verts = _push_out(verts, prox, min_clear)
    faces = _orient_outward(verts, faces, prox)
    loops = boundary_loops(faces)
    if not loops:
        raise RuntimeError(f"{name}: the garment region has no boundary")
    heights = [verts[lp, 1].mean() for lp in loops]
    if pin_loop == "top":
        pins = loops[int(np.argmax(heights))]
    else:
        raise ValueError(pin_loop)
    if extra_pins is not None:
        pins = np.union1d(pins, np.nonzero(extra_pins(verts, vertex_normals_np(verts, faces)))[0])
    pins = np.sort(pins)
    pf, pb, po = attach(verts[pins], V, F, prox)
    w = borrow_weights(verts, V, F, W, prox)
    w = diffuse_weights(w, verts, faces, weight_sigma)
    return Garment(
        name=name, vertices=verts.astype(np.float32), faces=faces.astype(np.int64), pin_indices=pins.astype(np.int64),
        pin_face=pf, pin_bary=pb, pin_offset=po, weights=w.astype(np.float32), pin_stiffness=pin_stiffness,
        cover_distance=cover_distance, body_name=getattr(body, "name", ""), body_vertices=len(V),
        params={"target_vertices": target_vertices, "weight_sigma": weight_sigma, **params},
    )


def make_tshirt(body, target_vertices: int = 6000, offset: float = 0.02, hem_offset: float = 0.035,
                sleeve: float = 0.5, hem_height: float | None = None, pin_stiffness: float = 0.5,
                shoulder_normal_y: float | None = None,
                weight_sigma: float = 0.01) -> Garment:
    """A loose T-shirt from the torso and upper-arm region of the body (see the module docstring)."""
    V, F, W, names, J = _body_np(body)
    head = _group_weight(W, names, _HEAD)
    fore = _group_weight(W, names, _FOREARM_HAND)
    legs = _group_weight(W, names, _LEGS + _FEET)
    hips = _joint(names, J, "Hips", "pelvis")
    y_hem = float(hips[1] - 0.02) if hem_height is None else float(hem_height)
    sel = (head < 0.35) & (fore < 0.3) & (legs < 0.3) & (V[:, 1] > y_hem)
    # short sleeves: keep the upper arm up to `sleeve` of its length
    upper = _group_weight(W, names, _UPPERARM)
    for side in ("Left", "Right"):
        try:
            sh = _joint(names, J, f"{side}Arm", f"{side.lower()}_shoulder")
            el = _joint(names, J, f"{side}ForeArm", f"{side.lower()}_elbow")
        except KeyError:
            continue
        axis = el - sh
        t = ((V - sh) @ axis) / float(axis @ axis)
        on_side = (V[:, 0] * (1 if side == "Left" else -1)) > 0
        sel &= ~(on_side & (upper > 0.25) & (t > sleeve))
    # looser towards the hem
    h = np.clip((V[:, 1] - y_hem) / max(float(V[sel, 1].max() - y_hem), 1e-6), 0, 1)
    off = hem_offset + (offset - hem_offset) * np.clip(h / 0.6, 0, 1)
    # optionally, the shirt rests on the shoulders: attach (softly) the upward-facing shoulder line
    y_sh = float(_joint(names, J, "LeftArm", "left_shoulder")[1])

    def shoulder_tops(gv: np.ndarray, gn: np.ndarray) -> np.ndarray:
        return (gn[:, 1] > shoulder_normal_y) & (gv[:, 1] > y_sh - 0.02)

    # (off by default: pins on the LBS-deformed shoulder skin add more strain than they remove)

    return _region_garment("tshirt", body, sel, off, target_vertices, "top", pin_stiffness, 0.12, weight_sigma,
                           close_rounds=2, smooth_iters=12,
                           extra_pins=shoulder_tops if shoulder_normal_y is not None else None,
                           params={"offset": offset, "hem_offset": hem_offset, "sleeve": sleeve, "hem_height": y_hem,
                                   "shoulder_normal_y": shoulder_normal_y})


def make_trousers(body, target_vertices: int = 6000, offset: float = 0.015, cuff_offset: float = 0.03,
                  waist_height: float | None = None, cuff_above_ankle: float = 0.04, weight_sigma: float = 0.01) -> Garment:
    """Long trousers from the pelvis and leg region (see the module docstring)."""
    V, F, W, names, J = _body_np(body)
    hips_w = _group_weight(W, names, _HIPS)
    legs_w = _group_weight(W, names, _LEGS)
    fore = _group_weight(W, names, _FOREARM_HAND + _UPPERARM)
    hips = _joint(names, J, "Hips", "pelvis")
    spine = _joint(names, J, "Spine", "spine1")
    ankle = _joint(names, J, "LeftFoot", "left_ankle")
    y_w = float(0.5 * (hips[1] + spine[1])) if waist_height is None else float(waist_height)
    y_c = float(ankle[1] + cuff_above_ankle)
    sel = (hips_w + legs_w + _group_weight(W, names, ("Spine",) + _FEET) > 0.6) & (fore < 0.2) & (V[:, 1] < y_w) & (V[:, 1] > y_c)
    h = np.clip((y_w - V[:, 1]) / max(y_w - y_c, 1e-6), 0, 1)
    off = offset + (cuff_offset - offset) * h**2
    return _region_garment("trousers", body, sel, off, target_vertices, "top", 1.0, 0.12, weight_sigma,
                           close_rounds=2, smooth_iters=10,
                           params={"offset": offset, "cuff_offset": cuff_offset, "waist_height": y_w, "cuff_height": y_c})


_BUILDERS = {"skirt": make_skirt, "tshirt": make_tshirt, "trousers": make_trousers}


def build_garment(name: str, body, target_vertices: int = 6000, **params) -> Garment:
    """Build the named garment (``skirt``, ``tshirt``, ``trousers``) on ``body``'s rest mesh."""
    if name not in _BUILDERS:
        raise ValueError(f"unknown garment {name!r}; known: {', '.join(GARMENT_NAMES)}")
    if target_vertices < 50:
        raise ValueError(f"target_vertices must be at least 50, got {target_vertices}")
    return _BUILDERS[name](body, target_vertices=target_vertices, **params)
