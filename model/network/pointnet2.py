"""PointNet++ on the constant rest template, with every sampling/grouping index computed once.

CloSET's encoders (paper Sec. 3.1, Supp. "Architecture") are PointNet++ networks whose *point cloud* is
the constant rest-pose template ``V^t`` and whose per-point *features* are the input (posed vertices for
the pose encoder ``F_p``, the learned garment code for the garment encoder ``F_g``). Since the point cloud
never changes, farthest point sampling, ball query and the 3-NN interpolation of the feature
propagation are computed once, in :class:`TemplateIndex`, and held as buffers. At forward time the
network only gathers with these constant indices, so it traces into TorchScript/ONNX with the indices
baked in as constants (no FPS loop in the graph).

Index construction (deterministic, numpy float64 + ``scipy.spatial.cKDTree``):

* **FPS**: one farthest-point ordering of the template vertices, started at the vertex nearest the
  centroid. Level ``l`` is the first ``n_l`` points of that ordering. FPS prefixes are themselves FPS
  results, so this equals running FPS on each previous level (PointNet++'s hierarchy) - and level ``l``'s
  points are the *first* ``n_l`` points of level ``l-1``. 13,718 -> 2,048 takes about 0.1 s.
* **Grouping** (set abstraction at level ``l``, centres = level-``l`` points, candidates = level ``l-1``):
  ``nsample`` neighbours within ``radius_l``. ``ball_order="nearest"`` (default) takes the ``nsample``
  nearest candidates inside the ball (independent of the mesh's vertex order); ``"index"`` takes the
  first ``nsample`` in candidate order, as the CUDA ``ball_query`` of the reference PointNet++ code does
  (at levels >= 1 candidate order is FPS order, i.e. spread over the ball). Either way short rows are
  padded with the first neighbour (the centre itself for "nearest"), like the standard ball query.
* **Feature propagation** ``l -> l-1``: the 3 nearest level-``l`` points of each level-``l-1`` point and
  inverse-distance weights ``1/(d + 1e-8)`` normalised to sum 1 (the reference PointNet++ convention).

Level sizes default to the paper's 2048/1024/512/256/128/64. On a small mesh they are resolved by
:func:`resolve_level_points`: ``"clamp"`` (``n_l = min(n_l, n_{l-1})``, ``n_0 = V``) or ``"scale"``
(all counts scaled by the paper's ratio of vertices to first-level points, 10,475 / 2,048).

Layers: a set-abstraction (SA) layer gathers the neighbours' features, concatenates the constant relative
rest positions (neighbour minus centre), applies a shared MLP (``Linear + BN + ReLU``) and max-pools over
the neighbours. A feature-propagation (FP) layer interpolates the coarse features with the 3-NN weights,
concatenates the skip features of the finer level and applies an MLP. Both first layers are evaluated
*before* the gather (``W [f_nbr; rel] = (W_f f)_nbr + W_r rel``; ``W interp(f) = interp(W f)`` because the
weights sum to 1), which is exact and saves most of the first layer's FLOPs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from ..ops.sampling import three_nn
from .decoder import LinearBlock, fold_batchnorm, make_norm

__all__ = [
    "PAPER_LEVEL_POINTS",
    "DEFAULT_RADII",
    "PAPER_POSE_SA",
    "PAPER_POSE_FP",
    "PAPER_GARMENT_SA",
    "PAPER_GARMENT_FP",
    "TemplateIndex",
    "PointNet2",
    "PointNetEncoder",
    "farthest_point_sampling",
    "resolve_level_points",
]

#: the paper's level sizes (Supp. "Architecture")
PAPER_LEVEL_POINTS: tuple[int, ...] = (2048, 1024, 512, 256, 128, 64)
#: ball radii in metres for a ~1.7 m body, one per level
DEFAULT_RADII: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.5, 0.8)
#: the paper's template (SMPL-X) vertices per first-level point
_PAPER_RATIO = 10475 / 2048

Widths = tuple[tuple[int, ...], ...]
# Encoder widths. The paper gives levels (6 SA + 6 FP; 2048..64 points), C_p = C_g = 64 and the total
# size (11.76M with two POP decoders) but not the per-layer widths; these are chosen to land at that size
# with most parameters in the coarse FP layers (few points, cheap) - see the model's parameter_summary().
PAPER_POSE_SA: Widths = ((64, 64, 128), (128, 128, 256), (256, 256, 512), (256, 256, 512), (512, 512, 1024), (512, 512, 1024))
PAPER_POSE_FP: Widths = ((1024, 1024), (512, 512), (512, 256), (256, 256), (128, 128), (128, 128, 64))
PAPER_GARMENT_SA: Widths = ((32, 32, 64), (64, 64, 128), (128, 128, 256), (128, 128, 256), (256, 256, 512), (256, 256, 512))
PAPER_GARMENT_FP: Widths = ((512, 512), (512, 256), (256, 256), (128, 128), (128, 128), (64, 64, 64))


def farthest_point_sampling(points: np.ndarray, n: int, start: int | None = None) -> np.ndarray:
    """Deterministic FPS. ``points (N,3)`` -> ``(n,)`` int64 indices in selection order.

    Starts at ``start`` or, by default, the point nearest the centroid; ties in the argmax go to the lowest
    index (numpy's ``argmax``)."""
    p = np.asarray(points, dtype=np.float64)
    N = p.shape[0]
    n = int(min(n, N))
    if start is None:
        start = int(np.argmin(((p - p.mean(0)) ** 2).sum(1)))
    out = np.empty(n, dtype=np.int64)
    d = np.full(N, np.inf)
    last = start
    for i in range(n):
        out[i] = last
        diff = p - p[last]
        d = np.minimum(d, np.einsum("ij,ij->i", diff, diff))
        last = int(np.argmax(d))
    return out


def resolve_level_points(
    num_vertices: int, requested: Sequence[int] = PAPER_LEVEL_POINTS, policy: str = "clamp"
) -> tuple[int, ...]:
    """Level sizes for a template of ``num_vertices`` points.

    ``"clamp"``: ``n_l = min(n_l, n_{l-1})`` with ``n_0 = V`` (the paper's sizes whenever ``V >= 2048``).
    ``"scale"``: if ``V < ratio * n_1`` (ratio = 10,475/2,048, the paper's SMPL-X setting), every level is
    scaled by ``V / (ratio * n_1)`` (at least 1 point), then clamped. Sizes never increase with ``l``.
    """
    req = [int(n) for n in requested]
    if policy == "scale":
        f = min(1.0, num_vertices / (_PAPER_RATIO * req[0]))
        req = [max(1, int(round(n * f))) for n in req]
    elif policy != "clamp":
        raise ValueError(f"unknown level policy {policy!r} (clamp | scale)")
    out, prev = [], int(num_vertices)
    for n in req:
        prev = max(1, min(n, prev))
        out.append(prev)
    return tuple(out)


class TemplateIndex(nn.Module):
    """Constant FPS / grouping / interpolation indices for one rest template (buffers only, no parameters).

    Buffers (levels ``l = 1..L``, level 0 = all ``V`` template vertices in mesh order):

    * ``fps`` ``(n_1,)``: template vertex ids in FPS order; level ``l`` = ``fps[:n_l]``.
    * ``sa{l}_nbr`` ``(n_l, K)`` long: neighbour ids into level ``l-1``.
    * ``sa{l}_rel`` ``(n_l, K, 3)``: rest position of each neighbour minus that of its centre (metres).
    * ``fp{l}_idx`` ``(n_{l-1}, 3)`` long: 3 nearest level-``l`` points of each level-``l-1`` point.
    * ``fp{l}_w`` ``(n_{l-1}, 3)``: their normalised inverse-distance weights.

    Build it once per template; two builds from the same vertices are bit-identical.
    """

    def __init__(
        self,
        rest_vertices: torch.Tensor | np.ndarray,
        level_points: Sequence[int] = PAPER_LEVEL_POINTS,
        radii: Sequence[float] = DEFAULT_RADII,
        nsample: int | Sequence[int] = 32,
        level_policy: str = "clamp",
        ball_order: str = "nearest",
    ):
        super().__init__()
        v = (
            rest_vertices.detach().cpu().double().numpy()
            if isinstance(rest_vertices, torch.Tensor)
            else np.asarray(rest_vertices, np.float64)
        )
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"rest_vertices must be (V,3), got {v.shape}")
        if len(radii) != len(level_points):
            raise ValueError("need one radius per level")
        if ball_order not in ("nearest", "index"):
            raise ValueError(f"unknown ball_order {ball_order!r} (nearest | index)")
        ns = [int(nsample)] * len(level_points) if isinstance(nsample, int) else [int(k) for k in nsample]
        self.num_vertices = int(v.shape[0])
        self.level_points: tuple[int, ...] = resolve_level_points(self.num_vertices, level_points, level_policy)
        self.radii: tuple[float, ...] = tuple(float(r) for r in radii)
        self.nsample: tuple[int, ...] = tuple(ns)
        self.ball_order = ball_order
        self.num_levels = len(self.level_points)

        fps = farthest_point_sampling(v, self.level_points[0])
        self.register_buffer("fps", torch.from_numpy(fps))
        prev_xyz = v  # level 0: all vertices, mesh order
        for lvl, (n, r, k) in enumerate(zip(self.level_points, self.radii, self.nsample), start=1):
            xyz = v[fps[:n]]
            nbr = self._group(prev_xyz, xyz, r, k, ball_order)
            rel = prev_xyz[nbr] - xyz[:, None, :]
            fidx, fw = three_nn(xyz, prev_xyz)
            self.register_buffer(f"sa{lvl}_nbr", torch.from_numpy(nbr))
            self.register_buffer(f"sa{lvl}_rel", torch.from_numpy(rel).float())
            self.register_buffer(f"fp{lvl}_idx", torch.from_numpy(fidx))
            self.register_buffer(f"fp{lvl}_w", torch.from_numpy(fw).float())
            prev_xyz = xyz

    # ---- construction helpers ------------------------------------------------------------------
    @staticmethod
    def _group(src: np.ndarray, centres: np.ndarray, radius: float, k: int, order: str) -> np.ndarray:
        """``(n, k)`` neighbour ids into ``src`` (each centre is itself a point of ``src``)."""
        tree = cKDTree(src)
        n_src = src.shape[0]
        if order == "nearest":
            kq = min(k, n_src)
            d, idx = tree.query(centres, k=kq, distance_upper_bound=radius)
            idx = idx.reshape(len(centres), kq)
            d = d.reshape(len(centres), kq)
            miss = ~np.isfinite(d)
            first = idx[:, :1]
            idx = np.where(miss, first, idx)
            if kq < k:
                idx = np.concatenate([idx, np.repeat(first, k - kq, 1)], 1)
            return idx.astype(np.int64)
        lists = tree.query_ball_point(centres, r=radius, return_sorted=True)
        out = np.empty((len(centres), k), dtype=np.int64)
        for i, lst in enumerate(lists):
            row = lst[:k]
            out[i, : len(row)] = row
            out[i, len(row) :] = row[0]
        return out

    # ---- accessors -------------------------------------------------------------------------------
    def sa(self, lvl: int) -> tuple[torch.Tensor, torch.Tensor]:
        return getattr(self, f"sa{lvl}_nbr"), getattr(self, f"sa{lvl}_rel")

    def fp(self, lvl: int) -> tuple[torch.Tensor, torch.Tensor]:
        return getattr(self, f"fp{lvl}_idx"), getattr(self, f"fp{lvl}_w")

    def level_vertex_ids(self, lvl: int) -> torch.Tensor:
        """Template vertex ids of the level-``lvl`` points (level 0: all vertices)."""
        if lvl == 0:
            return torch.arange(self.num_vertices, device=self.fps.device)
        return self.fps[: self.level_points[lvl - 1]]

    def extra_repr(self) -> str:
        return f"V={self.num_vertices}, levels={self.level_points}, radii={self.radii}, nsample={self.nsample}, order={self.ball_order}"


def _gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x (B, N, C)``, constant ``idx (...)`` into N -> ``(B, *idx.shape, C)`` (one index_select)."""
    out = x.index_select(1, idx.reshape(-1))
    return out.reshape(x.shape[0], *idx.shape, x.shape[-1])


class SetAbstraction(nn.Module):
    """SA layer at one level: gather ``K`` neighbours, ``[feature ++ rel_xyz] -> MLP -> max over K``."""

    def __init__(self, c_in: int, widths: Sequence[int], norm: str = "bn"):
        super().__init__()
        self.c_in = c_in
        self.first = nn.Linear(c_in + 3, widths[0])
        self.first_norm = make_norm(norm, widths[0])
        self.act = nn.ReLU(inplace=True)
        self.mlp = nn.Sequential(*[LinearBlock(a, b, norm, "relu") for a, b in zip(widths[:-1], widths[1:])])
        self.c_out = widths[-1]

    def forward(self, feat: torch.Tensor, nbr: torch.Tensor, rel: torch.Tensor) -> torch.Tensor:
        """``feat (B, n_{l-1}, C_in)``, constant ``nbr (n_l, K)``, ``rel (n_l, K, 3)`` -> ``(B, n_l, C_out)``."""
        w = self.first.weight
        g = torch.matmul(feat, w[:, : self.c_in].t())  # first layer before the gather
        h = _gather_rows(g, nbr)  # (B, n_l, K, C1)
        h = h + (torch.matmul(rel, w[:, self.c_in :].t()) + self.first.bias)
        if not isinstance(self.first_norm, nn.Identity):
            s = h.shape
            h = self.first_norm(h.reshape(-1, s[-1])).reshape(s)
        h = self.mlp(self.act(h))
        return h.amax(dim=2)

    def fuse_(self) -> None:
        self.first_norm = fold_batchnorm(self.first, self.first_norm)


class FeaturePropagation(nn.Module):
    """FP layer ``l -> l-1``: 3-NN inverse-distance interpolation ++ skip features -> MLP."""

    def __init__(self, c_coarse: int, c_skip: int, widths: Sequence[int], norm: str = "bn", last_linear: bool = False):
        super().__init__()
        self.c_coarse = c_coarse
        self.first = nn.Linear(c_coarse + c_skip, widths[0])
        single = last_linear and len(widths) == 1
        self.first_norm = make_norm("none" if single else norm, widths[0])
        self.act = nn.Identity() if single else nn.ReLU(inplace=True)
        layers = []
        for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
            final = last_linear and i == len(widths) - 2
            layers.append(LinearBlock(a, b, "none" if final else norm, "none" if final else "relu"))
        self.mlp = nn.Sequential(*layers)
        self.c_out = widths[-1]

    def forward(self, coarse: torch.Tensor, skip: torch.Tensor, idx: torch.Tensor, wts: torch.Tensor) -> torch.Tensor:
        """``coarse (B, n_l, C_c)``, ``skip (B, n_{l-1}, C_s)``, constant ``idx, wts (n_{l-1}, 3)`` ->
        ``(B, n_{l-1}, C_out)``."""
        w = self.first.weight
        g = torch.matmul(coarse, w[:, : self.c_coarse].t())  # first layer before the interpolation
        g = (_gather_rows(g, idx) * wts[..., None]).sum(2)
        h = g + torch.matmul(skip, w[:, self.c_coarse :].t()) + self.first.bias
        if not isinstance(self.first_norm, nn.Identity):
            s = h.shape
            h = self.first_norm(h.reshape(-1, s[-1])).reshape(s)
        return self.mlp(self.act(h))

    def fuse_(self) -> None:
        self.first_norm = fold_batchnorm(self.first, self.first_norm)


class PointNet2(nn.Module):
    """PointNet++ encoder on the constant template: ``features (B, V, C_in) -> (B, V, C_out)``.

    Args:
        in_channels: input feature channels per template vertex.
        out_channels: output channels (the paper's ``C_p = C_g = 64``); the last FP layer is linear
            (no norm, no activation), like the last layer of POP's UNet.
        sa_widths: one MLP (list of widths) per SA level, coarse levels last.
        fp_widths: one MLP per FP layer, listed from the coarsest (``L -> L-1``) to the finest
            (``1 -> 0``); the last MLP's last width is replaced by ``out_channels``.
        index: the shared :class:`TemplateIndex` (its level count must match ``sa_widths``).
        norm: ``"bn"`` (default, folds into the Linear for inference) | ``"gn"`` | ``"none"``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int = 64,
        sa_widths: Sequence[Sequence[int]] = PAPER_POSE_SA,
        fp_widths: Sequence[Sequence[int]] = PAPER_POSE_FP,
        index: TemplateIndex | None = None,
        norm: str = "bn",
    ):
        super().__init__()
        if index is None:
            raise ValueError("PointNet2 needs a TemplateIndex")
        L = index.num_levels
        if len(sa_widths) != L or len(fp_widths) != L:
            raise ValueError(f"need {L} SA and {L} FP width lists for a {L}-level index")
        self.index = index
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.sa = nn.ModuleList()
        chans = [in_channels]
        c = in_channels
        for lvl in range(1, L + 1):
            layer = SetAbstraction(c, list(sa_widths[lvl - 1]), norm)
            self.sa.append(layer)
            c = layer.c_out
            chans.append(c)
        self.fp = nn.ModuleList()
        for j, lvl in enumerate(range(L, 0, -1)):
            widths = list(fp_widths[j])
            last = lvl == 1
            if last:
                widths[-1] = out_channels
            layer = FeaturePropagation(c, chans[lvl - 1], widths, norm, last_linear=last)
            self.fp.append(layer)
            c = layer.c_out

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        feats = [features]
        x = features
        for lvl, layer in enumerate(self.sa, start=1):
            x = layer(x, *self.index.sa(lvl))
            feats.append(x)
        L = len(self.sa)
        for j, layer in enumerate(self.fp):
            lvl = L - j
            x = layer(x, feats[lvl - 1], *self.index.fp(lvl))
        return x


class PointNetEncoder(nn.Module):
    """The PointNet ablation (paper Supp. Tab. 'PointNet'): per-vertex shared MLP, one global max-pooled
    feature concatenated back to every vertex (PointNet segmentation layout), then a per-vertex head.

    Input per vertex: ``features ++ rest position``. ``(B, V, C_in) -> (B, V, C_out)``.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        rest_vertices: torch.Tensor,
        local_widths: Sequence[int] = (64, 64),
        global_widths: Sequence[int] = (64, 128, 1024),
        head_widths: Sequence[int] = (512, 256, 128),
        norm: str = "bn",
    ):
        super().__init__()
        self.register_buffer("rest", rest_vertices.detach().float().clone())
        ws = [in_channels + 3, *local_widths]
        self.local = nn.Sequential(*[LinearBlock(a, b, norm, "relu") for a, b in zip(ws[:-1], ws[1:])])
        gs = [ws[-1], *global_widths]
        self.glob = nn.Sequential(*[LinearBlock(a, b, norm, "relu") for a, b in zip(gs[:-1], gs[1:])])
        hs = [ws[-1] + gs[-1], *head_widths]
        self.head = nn.Sequential(*[LinearBlock(a, b, norm, "relu") for a, b in zip(hs[:-1], hs[1:])])
        self.out = nn.Linear(hs[-1], out_channels)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        B, V = features.shape[:2]
        x = torch.cat([features, self.rest.expand(B, V, 3)], -1)
        loc = self.local(x)
        g = self.glob(loc).amax(dim=1, keepdim=True)
        h = torch.cat([loc, g.expand(B, V, g.shape[-1])], -1)
        return self.out(self.head(h))


def count_parameters(module: nn.Module) -> int:
    """Trainable parameters (buffers excluded)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def mean_spacing(points: np.ndarray) -> float:
    """Mean nearest-neighbour distance of a cloud (diagnostics for radii)."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.mean(d[:, 1])) if len(points) > 1 else math.nan
