"""Quasi-static cloth: XPBD with Jacobi averaging against a posed body, vectorised torch (CPU).

Every frame the garment is warm-started from the previous frame's solution *re-skinned by the pose
delta* (``x <- M_t M_{t-1}^{-1} x`` with ``M`` the garment's blended LBS transforms; on the first frame
from the simply-skinned rest garment) and relaxed to equilibrium under gravity against the body at
that frame's pose. There is no inertia: the target is the map pose -> shape. Per substep (time step
``h = 1 / (fps * substeps)``): a gravity displacement ``g h^2``, then ``iterations`` Jacobi rounds of

1. stretch: edge-length distance constraints (zero compliance, i.e. PBD);
2. bending: distance constraints across every interior edge (the two opposite vertices), XPBD with a
   compliance, so the cloth can fold;
3. pins: the attached vertices go to their body attachment (soft pins move part of the way);
4. long-range tethers (Kim et al. 2012): no vertex may be further from its pin than its geodesic rest
   distance times ``1 + tether_slack`` (a Jacobi skirt over-stretches by 50-80 % without them);
5. collision: nearest posed-body sample (vertices with smooth normals and face centroids with face
   normals; a cKDTree gives each vertex its ``candidates`` nearest samples every ``query_every``
   rounds, and every round picks the nearest of those); a vertex closer than ``thickness`` to the
   tangent plane there (or behind it) is pushed out along the normal;
6. friction, Coulomb-like: every round, a vertex in contact has its slide along the body since the substep
   began (the tangential part of its move; the warm start already carried it with the body) taken back, all
   of it while it is at most ``friction`` times the normal push the vertex has received so far in this
   substep, else by that much. Cloth pressed onto the skin (by gravity, or by a tight tube's tension) sticks;
   cloth pulled harder along the body slides. The bound applies anew every round, so over a substep more
   than ``friction`` times the push can be taken back: ``friction`` is the rule's coefficient, not a
   measured coefficient of the cloth, and its effect grows with ``iterations``. Without it, a trouser leg on a raised
   or bent leg slides along it under gravity frame after frame, off the leg in a motion that lies with the
   knees up (measured in docs/results/skirt_study.md).
   Tension releases the hold: a vertex with an edge longer than ``friction_release`` times its rest length
   (measured at the round's start) slides. Friction holds a vertex wherever it lies, also one caught on the
   wrong side of a limb, whose triangles then span the limb stretched to several times their size; the
   release lets the cloth's own pull free it.

A frame runs ``substeps`` substeps and then, while one substep still moves the 99th percentile of the free
vertices by more than ``settle_tol``, more, up to ``max_substeps``: a quasi-static step moves cloth by at
most ``g h^2`` (2.7 mm at 60 substeps/s), so without this a garment far from equilibrium (a skirt left
spread out behind a body that gets up from the floor) takes seconds of frames to fall and the shape
depends on the motion's history, which no pose-conditioned model can learn. With it such a garment
falls up to about 4 cm per frame; a frame near equilibrium stops after its ``substeps`` as before.

Deterministic: no RNG; scatter sums are ``index_add_`` on the CPU, a fixed order.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial import cKDTree

from ..ops.lbs import blend_transforms, skin
from ..ops.mesh import face_normals, vertex_normals
from ..ops.sampling import surface_points
from .garments import Garment, MeshProximity, unique_edges


@dataclass
class ClothConfig:
    """Solver settings (defaults: 2 substeps x 16 rounds per 30 fps frame, 20 substeps to settle the first)."""

    fps: float = 30.0
    substeps: int = 2
    iterations: int = 16
    settle_substeps: int = 20
    #: equilibrium test (module docstring): more substeps, up to ``max_substeps``, while the 99th percentile of
    #: the free vertices' movement over one substep exceeds this (metres); 0 disables
    settle_tol: float = 1.5e-3
    max_substeps: int = 16
    gravity: float = 9.81
    thickness: float = 0.005
    collision_radius: float = 0.08
    query_every: int = 16
    candidates: int = 8
    stretch_compliance: float = 0.0
    bend_compliance: float = 2e-3
    relaxation: float = 1.5
    tether_slack: float = 0.02
    tether_mode: str = "euclidean"
    soft_pin_slack: float = 0.01
    #: the friction rule's coefficient (module docstring, step 6); 0 disables
    friction: float = 0.5
    #: tension releases friction: a vertex with an edge stretched beyond this factor of its rest length slides
    #: (module docstring, step 6); 0 disables
    friction_release: float = 0.0
    chebyshev_rho: float = 0.99
    chebyshev_delay: int = 3
    threads: int = 1

    def to_dict(self) -> dict:
        return asdict(self)


def bending_pairs(faces: np.ndarray) -> np.ndarray:
    """The two vertices opposite each interior edge ``(B,2)``."""
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    opp = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    e = np.sort(e, axis=1)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, opp = e[order], opp[order]
    same = (e[1:] == e[:-1]).all(1)
    i = np.nonzero(same)[0]
    # keep only edges shared by exactly two faces
    first = np.r_[True, ~same]
    counts = np.diff(np.r_[np.nonzero(first)[0], len(e)])
    n_at = np.repeat(counts, counts)
    i = i[n_at[i] == 2]
    return np.stack([opp[i], opp[i + 1]], 1)


def geodesic_to_pins(vertices: np.ndarray, faces: np.ndarray, pins: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edge-graph geodesic distance of every vertex to its nearest pin, and which pin (index into pins)."""
    e = unique_edges(faces)
    L = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    n = len(vertices)
    G = sp.coo_matrix((np.r_[L, L], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    dist, _, src = sp.csgraph.dijkstra(G, directed=False, indices=pins, min_only=True, return_predecessors=True)
    pos = -np.ones(n, np.int64)
    pos[pins] = np.arange(len(pins))
    anchor = pos[np.where(src < 0, pins[0], src)]
    dist = np.where(np.isfinite(dist), dist, np.linalg.norm(vertices - vertices[pins[anchor]], axis=1))
    return dist, anchor


class PosedBody:
    """One posed body frame prepared for the solver: vertices, smooth normals and a KD-tree over
    vertices + face centroids (with their normals)."""

    def __init__(self, vertices: torch.Tensor, faces: torch.Tensor):
        self.vertices = vertices
        self.faces = faces
        vn = vertex_normals(vertices, faces)
        fnrm = face_normals(vertices, faces)
        cen = vertices[faces].mean(1)
        self.normals = vn
        self.points = torch.cat([vertices, cen]).contiguous()
        self.point_normals = torch.cat([vn, fnrm]).contiguous()
        self.tree = cKDTree(self.points.numpy(), balanced_tree=False, compact_nodes=False)

    def nearest(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest body sample of each point and its normal."""
        _, idx = self.tree.query(x.numpy(), k=1)
        i = torch.from_numpy(idx.astype(np.int64))
        return self.points[i], self.point_normals[i]

    def candidates(self, x: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` nearest body samples of each point and their normals, ``(N,k,3)`` each: a cheap
        superset of the nearest sample while the points move a little (re-picked by :meth:`pick`)."""
        _, idx = self.tree.query(x.numpy(), k=k)
        i = torch.from_numpy(idx.reshape(-1).astype(np.int64))
        return self.points.index_select(0, i).view(len(x), k, 3), self.point_normals.index_select(0, i).view(len(x), k, 3)

    @staticmethod
    def pick(x: torch.Tensor, cand: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest among the candidates: points ``(N,3)`` and normals ``(N,3)``."""
        P, Nr = cand
        d2 = ((P - x[:, None]) ** 2).sum(-1)
        j = d2.argmin(1, keepdim=True)[..., None].expand(-1, 1, 3)
        return P.gather(1, j)[:, 0], Nr.gather(1, j)[:, 0]


class ClothSolver:
    """Quasi-static XPBD solver for one garment on one body topology."""

    def __init__(self, garment: Garment, body_faces: torch.Tensor | np.ndarray, config: ClothConfig | None = None):
        self.garment = garment
        self.cfg = config or ClothConfig()
        dt = torch.float32
        self.body_faces = torch.as_tensor(np.asarray(body_faces), dtype=torch.long)
        V = np.asarray(garment.vertices, np.float64)
        F = np.asarray(garment.faces, np.int64)
        self.N = len(V)
        self.rest = torch.as_tensor(V, dtype=dt)
        self.faces = torch.as_tensor(F)
        self.weights = torch.as_tensor(garment.weights, dtype=dt)
        e = unique_edges(F)
        b = bending_pairs(F)
        self.edges = torch.as_tensor(e)
        self.edge_len = torch.as_tensor(np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1), dtype=dt)
        self.bend = torch.as_tensor(b)
        self.bend_len = torch.as_tensor(np.linalg.norm(V[b[:, 0]] - V[b[:, 1]], axis=1), dtype=dt)
        pins = np.asarray(garment.pin_indices, np.int64)
        self.pins = torch.as_tensor(pins)
        self.pin_face = torch.as_tensor(np.asarray(garment.pin_face, np.int64))
        self.pin_bary = torch.as_tensor(np.asarray(garment.pin_bary), dtype=dt)
        self.pin_offset = torch.as_tensor(np.asarray(garment.pin_offset), dtype=dt)
        self.hard_pins = garment.pin_stiffness >= 1.0
        w = np.ones(self.N)
        if self.hard_pins and len(pins):
            w[pins] = 0.0
        self.inv_mass = torch.as_tensor(w, dtype=dt)
        self.free = torch.as_tensor(w > 0)
        cnt_e = np.bincount(e.reshape(-1), minlength=self.N).astype(np.float64)
        cnt_b = np.bincount(b.reshape(-1), minlength=self.N).astype(np.float64)
        self.cnt_e = torch.as_tensor(np.maximum(cnt_e, 1), dtype=dt)[:, None]
        self.cnt_b = torch.as_tensor(np.maximum(cnt_b, 1), dtype=dt)[:, None]
        self.e_idx = torch.cat([self.edges[:, 0], self.edges[:, 1]])
        self.b_idx = torch.cat([self.bend[:, 0], self.bend[:, 1]])
        if len(pins):
            geo, anchor = geodesic_to_pins(V, F, pins)
            if self.cfg.tether_mode == "euclidean":
                geo = np.linalg.norm(V - V[pins[anchor]], axis=1)
            L = geo * (1.0 + self.cfg.tether_slack)
            if not self.hard_pins:
                L = L + self.cfg.soft_pin_slack
            self.tether_anchor = torch.as_tensor(anchor)
            self.tether_len = torch.as_tensor(L, dtype=dt)
        else:
            self.tether_anchor = None
            self.tether_len = None

    # ---- body attachment / skinning -------------------------------------------------------------------
    def pin_targets(self, body: PosedBody) -> torch.Tensor:
        p, n = surface_points(body.vertices, body.faces, self.pin_face, self.pin_bary)
        return p + self.pin_offset[:, None] * n

    def skinned(self, joint_transforms: torch.Tensor) -> torch.Tensor:
        """The rest garment simply skinned: ``(J,4,4)`` or ``(B,J,4,4)`` -> ``(N,3)`` or ``(B,N,3)``."""
        A = joint_transforms if joint_transforms.dim() == 4 else joint_transforms[None]
        out = skin(self.rest, self.weights, A.to(self.rest.dtype))
        return out if joint_transforms.dim() == 4 else out[0]

    def reskin(self, x: torch.Tensor, A_from: torch.Tensor, A_to: torch.Tensor) -> torch.Tensor:
        """Carry a solution from one pose to another by the garment's LBS delta ``M_to M_from^-1``."""
        M0 = blend_transforms(self.weights, A_from[None].to(x.dtype))[0]
        M1 = blend_transforms(self.weights, A_to[None].to(x.dtype))[0]
        u = torch.linalg.solve(M0[..., :3], (x - M0[..., 3])[..., None])
        return (M1[..., :3] @ u)[..., 0] + M1[..., 3]

    # ---- the solve -------------------------------------------------------------------------------------
    def _operators(self):
        """Sparse gather (``D x`` = edge vectors) and scatter (inverse-mass weighted, count-averaged,
        relaxed) operators for the stretch and bending constraints, built once."""
        if getattr(self, "_ops", None) is not None:
            return self._ops
        import warnings

        ops = {}
        omega = self.cfg.relaxation
        w = self.inv_mass
        for key, pairs, cnt in (("e", self.edges, self.cnt_e), ("b", self.bend, self.cnt_b)):
            K = pairs.shape[0]
            rows = torch.arange(K).repeat(2)
            cols = torch.cat([pairs[:, 0], pairs[:, 1]])
            vals = torch.cat([-torch.ones(K), torch.ones(K)])
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                D = torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, (K, self.N)).coalesce().to_sparse_csr()
                # scatter: vertex i of pair k gets +w_i s_k (i = first) or -w_j s_k (j = second), / count
                sv = torch.cat([w[pairs[:, 0]] * omega / cnt[pairs[:, 0], 0], -w[pairs[:, 1]] * omega / cnt[pairs[:, 1], 0]])
                S = torch.sparse_coo_tensor(torch.stack([cols, rows]), sv, (self.N, K)).coalesce().to_sparse_csr()
            ops[key] = (D, S, (w[pairs[:, 0]] + w[pairs[:, 1]]).clamp_min(1e-12))
        self._ops = ops
        return ops

    def relax(self, x: torch.Tensor, body: PosedBody, substeps: int, max_substeps: int | None = None,
              tol: float = 0.0) -> tuple[torch.Tensor, int]:
        """Relax ``x (N,3)`` against ``body`` for ``substeps`` substeps, then, with ``tol > 0``, more (up to
        ``max_substeps`` in all) until one substep moves the 99th percentile of the free vertices less than
        ``tol`` metres. Returns the new positions and the substeps run."""
        cfg = self.cfg
        x = x.clone()
        h = 1.0 / (cfg.fps * cfg.substeps)
        gdy = cfg.gravity * h * h
        alpha_b = cfg.bend_compliance / (h * h)
        alpha_s = cfg.stretch_compliance / (h * h)
        ops = self._operators()
        De, Se, we = ops["e"]
        Db, Sb, wb = ops["b"]
        targets = self.pin_targets(body) if len(self.pins) else None
        free = self.free[:, None].to(x.dtype)
        one = torch.ones(3, dtype=x.dtype)
        thick, rad2 = cfg.thickness, cfg.collision_radius**2
        anchor_pos = targets[self.tether_anchor] if targets is not None else None
        limit = substeps if (tol <= 0 or max_substeps is None) else max(substeps, int(max_substeps))
        moving = self.free.bool()
        done = 0
        while done < limit:
            x_start = x.clone()
            x[:, 1] -= gdy * free[:, 0]
            lam_b = torch.zeros_like(self.bend_len)
            pushed = torch.zeros_like(x[:, 0])  # normal push received in this substep (the friction's bound)
            cand = None
            x_old = x.clone()
            omega_c = 1.0
            for it in range(cfg.iterations):
                x_it = x.clone() if cfg.chebyshev_rho > 0 else None
                # stretch (PBD when the compliance is 0)
                d = De @ x
                ln = torch.mv(d * d, one).sqrt_().clamp_min_(1e-9)
                if cfg.friction > 0 and cfg.friction_release > 0:  # the round's tension, per vertex
                    taut = torch.zeros_like(x[:, 0]).scatter_reduce_(
                        0, self.e_idx, (ln / self.edge_len).repeat(2), "amax") > cfg.friction_release
                x += Se @ (d * ((ln - self.edge_len) / (ln * (we + alpha_s)))[:, None])
                # bending (XPBD across edges)
                d = Db @ x
                ln = torch.mv(d * d, one).sqrt_().clamp_min_(1e-9)
                dl = (self.bend_len - ln - alpha_b * lam_b) / (wb + alpha_b)
                lam_b += dl
                x -= Sb @ (d * (dl / ln)[:, None])
                # pins and tethers
                if targets is not None:
                    if self.hard_pins:
                        x[self.pins] = targets
                    else:
                        x[self.pins] += self.garment.pin_stiffness * (targets - x[self.pins])
                    d = x - anchor_pos
                    ln = torch.mv(d * d, one).sqrt_().clamp_min_(1e-9)
                    x = anchor_pos + d * (self.tether_len / ln).clamp_(max=1.0)[:, None]
                # Chebyshev semi-iterative acceleration (Wang 2015) of the constraint rounds
                if x_it is not None:
                    rho = cfg.chebyshev_rho
                    if it < cfg.chebyshev_delay:
                        omega_c = 1.0
                    elif it == cfg.chebyshev_delay:
                        omega_c = 2.0 / (2.0 - rho * rho)
                    else:
                        omega_c = 4.0 / (4.0 - rho * rho * omega_c)
                    if omega_c != 1.0:
                        x = x_old + omega_c * (x - x_old)
                    x_old = x_it
                # collision with the posed body, then Coulomb friction against sliding within the substep
                if it % cfg.query_every == 0 or cand is None:
                    cand = body.candidates(x, cfg.candidates)
                p, nrm = PosedBody.pick(x, cand)
                off = x - p
                dist = torch.mv(off * nrm, one)
                act = (dist < thick) & (torch.mv(off * off, one) < rad2)
                push = torch.where(act, thick - dist, torch.zeros_like(dist))
                x += (push[:, None] * nrm) * free
                if cfg.friction > 0:
                    pushed += push
                    slide = x - x_start
                    slide -= torch.mv(slide * nrm, one)[:, None] * nrm
                    s = torch.mv(slide * slide, one).sqrt_()
                    bound = cfg.friction * pushed
                    take = torch.where(s <= bound, torch.ones_like(s), bound / s.clamp_min(1e-12))
                    held = act & self.free
                    if cfg.friction_release > 0:
                        held &= ~taut
                    x -= slide * (take * held.to(x.dtype))[:, None]
            if targets is not None and self.hard_pins:
                x[self.pins] = targets
            done += 1
            if done >= substeps and tol > 0 and done < limit and bool(moving.any()):
                if float(torch.quantile((x - x_start)[moving].norm(dim=1), 0.99)) < tol:
                    break
        return x, done

    def solve_sequence(self, body_vertices: torch.Tensor, joint_transforms: torch.Tensor,
                       init: tuple[torch.Tensor, torch.Tensor] | None = None, callback=None,
                       carry=None) -> tuple[torch.Tensor, list[dict]]:
        """Solve a clip frame by frame.

        Args:
            body_vertices: ``(T,V,3)`` posed body vertices (world frame, gravity along -Y).
            joint_transforms: ``(T,J,4,4)`` the matching rest-to-posed joint transforms.
            init: ``(x, A)`` a previous solution and the joint transforms it was solved at, to continue a
                clip (resuming); None starts from the skinned rest garment and settles it.
            callback: called as ``callback(t, x)`` after each frame.
            carry: ``carry(t, x) -> x'``, the state the next frame starts from in place of frame ``t``'s solution
                ``x``: e.g. ``x`` as a file stores it, so that a clip resumed from that file continues exactly as
                the uninterrupted solve does. None carries ``x`` itself.
        Returns:
            ``(T,N,3)`` positions and per-frame timing dicts.
        """
        cfg = self.cfg
        T = body_vertices.shape[0]
        out = torch.empty(T, self.N, 3, dtype=self.rest.dtype)
        info = []
        threads = torch.get_num_threads()
        torch.set_num_threads(max(1, int(cfg.threads)))
        try:
            return self._solve(body_vertices, joint_transforms, init, callback, out, info, carry)
        finally:
            torch.set_num_threads(threads)

    def _solve(self, body_vertices, joint_transforms, init, callback, out, info, carry=None):
        cfg = self.cfg
        T = body_vertices.shape[0]
        with torch.no_grad():
            if init is None:
                x, A_prev, first = None, None, True
            else:
                x, A_prev = init[0].to(self.rest.dtype), init[1]
                first = False
            for t in range(T):
                t0, c0 = time.perf_counter(), time.process_time()
                body = PosedBody(body_vertices[t].to(self.rest.dtype), self.body_faces)
                A = joint_transforms[t]
                if x is None:
                    x = self.skinned(A)
                else:
                    x = self.reskin(x, A_prev, A)
                x, n_sub = self.relax(x, body, cfg.settle_substeps if first else cfg.substeps,
                                      max(cfg.max_substeps, cfg.settle_substeps) if first else cfg.max_substeps,
                                      cfg.settle_tol)
                first = False
                A_prev = A
                out[t] = x
                info.append({"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
                             "substeps": n_sub})
                if callback is not None:
                    callback(t, x)
                if carry is not None:
                    x = carry(t, x).to(self.rest.dtype)
        return out, info


# =====================================================================================================
# measurements
# =====================================================================================================
def stretch_stats(x: torch.Tensor | np.ndarray, garment: Garment) -> dict:
    """Edge strain of ``x (N,3)`` against the rest garment: mean positive strain, p99 and max (fractions)."""
    X = np.asarray(x, np.float64)
    e = garment.edges()
    L0 = np.linalg.norm(garment.vertices[e[:, 0]].astype(np.float64) - garment.vertices[e[:, 1]], axis=1)
    L = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    strain = L / np.maximum(L0, 1e-12) - 1.0
    pos = np.clip(strain, 0, None)
    return {"stretch_mean": float(pos.mean()), "stretch_p99": float(np.percentile(pos, 99)), "stretch_max": float(pos.max()),
            "strain_abs_mean": float(np.abs(strain).mean())}


def inside_fraction(points: np.ndarray, body_vertices: np.ndarray, body_faces: np.ndarray, depth: float = 0.0) -> float:
    """Fraction of ``points`` inside the (closed) body by more than ``depth``: signed distance through the
    closest face with a pseudo-normal tie-break (the Anny mesh is watertight and consistently oriented)."""
    prox = MeshProximity(np.asarray(body_vertices, np.float64), np.asarray(body_faces, np.int64))
    _, _, _, s = prox.query(np.asarray(points, np.float64))
    return float((s < -depth).mean())


def frame_stats(x: torch.Tensor, skinned: torch.Tensor, garment: Garment, body_vertices: torch.Tensor,
                body_faces: torch.Tensor, inside: bool = True) -> dict:
    """Per-frame statistics: distance to the simply-skinned rest garment (mean, p95, max), stretch and
    the fraction of garment vertices inside the body."""
    d = (x - skinned).norm(dim=1).numpy()
    st = {"dist_mean": float(d.mean()), "dist_p95": float(np.percentile(d, 95)), "dist_max": float(d.max())}
    st.update(stretch_stats(x.numpy(), garment))
    if inside:
        st["inside"] = inside_fraction(x.numpy(), body_vertices.numpy(), body_faces.numpy())
    return st
