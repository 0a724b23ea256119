"""The CloSET network (CVPR 2023): continuous surface features + explicit template decomposition.

Data flow for one frame (paper Sec. 3; symbols as in docs/method.md, whose canonical frame every input here is in):

1. ``phi_g(v) = F_g(phi_gc)`` - garment features on the template vertices, from the learned per-outfit
   garment code ``phi_gc (V, 64)`` through the smaller PointNet++ ``F_g``; pose independent.
2. ``phi_p(v) = F_p(V^t, V^u)`` - pose features: PointNet++ on the constant rest template whose input
   features are the posed vertices ``V^u`` (Eq. 1).
3. A query point is ``(face_idx, bary)`` on the body mesh; its features are the barycentric blend of
   its face's three vertex features (Eq. 2, :func:`closet.model.ops.sampling.interpolate`), and its rest
   position ``p^t`` the blend of the template vertices.
4. ETD (Eq. 3): garment decoder ``D_g(phi_g ++ p^t) -> (r_g, n_g)``; pose decoder
   ``D_p(phi_g ++ phi_p ++ p^t) -> (r_p, n_p)``; ``r = r_g + r_p``.
5. ``x = T (s r) + p^u`` with ``T`` the barycentric blend of the per-vertex frames ``vtransf`` (POP's
   ``sum_j w_vj R_j``, not re-orthonormalised), ``p^u`` the point on the posed body and ``s = 0.02``
   (POP's ``transf_scaling``: the decoders predict displacements in units of about 2 cm).

Learned query skinning (``query_skinning="learned"``, ours; the paper: ``"body"``): step 5's ``T`` and ``p^u``
come from a per-vertex skinning weight table that starts at the body's weights and is learned with the rest
(:meth:`ClosetModel.query_frames`), so that a point whose garment does not follow its body part (a skirt between
the thighs) need not be carried there by the pose residual. Pose independent: an exported graph holds the
final table in place of the body's weights. docs/method.md, "Learned query skinning".

Template placement (``query_placement="template"``, ours, with learned skinning; the paper: ``"body"``): a query
point's pose features, frame, skinning origin and posed normal prior are blended at its template point
``p^t + s r_g`` instead of at its body face: over the three rest vertices nearest the template point, with
PointNet++'s inverse-distance weights (:meth:`ClosetModel.placement`). A skirt point rooted on an inner thigh
then sees and moves with the body where its garment hangs, not where it was sampled. The neighbours follow the
template without gradient; an exported graph holds them as constants, like the face corners they replace.
docs/method.md, "Template placement".

Normals: the paper predicts a normal "together with r_i from D" (Sec. 3.2). With ETD we predict one
unnormalised local normal per decoder and use ``n_local = n_g + n_p``, ``n = normalize(T n_local)``:
the same additive decomposition as the displacement, so the garment branch (which is baked for a fixed
outfit at export) carries the template's normal and the pose branch the wrinkle correction, and both
normal heads receive gradient. Only the sum is supervised (no data term on the template, as in the
paper), so ``n_g`` alone is not a calibrated template normal.

``normal_prior=True`` (our addition, off in the paper configuration, on for the default outfit) adds
the rest template's unit vertex normal at the query point to the garment branch's normal,
``n_g <- n_body(p^t) + D_g(...)_n``, and zero-initialises both normal output layers, so training starts
from ``normalize(T n_body)`` (the posed body's normal: frames ``T`` are the skinning rotations) and
the heads learn a residual. ``normal_prior_space="posed"`` instead adds the posed mesh's own (smooth,
area-weighted) normal in the network's (canonical) axes, ``n = normalize(n_body^u(p) + T n_local)``: exact where the skinned
rest normal is only approximate (bent joints; ``T`` is a blend of rotations), computed per pose with
gathers (:func:`closet.model.ops.mesh.vertex_normals` with an incidence table) so that it exports. Why a
prior: the normal term is on only for the last part of a schedule, and a short CPU schedule leaves the heads
too little of it to learn normals from scratch. The rest
prior is pose independent and is baked with the garment branch at export; the posed prior is computed in
the exported graph for every pose.

Repeated outfits in a batch: when every distinct outfit of the batch appears equally often (always the
case for outfit-specific training), :meth:`garment_branch` runs the garment encoder and decoder once per
distinct outfit and indexes the result back. This is exact, BatchNorm included (repeating every row the
same number of times changes neither a batch mean nor the biased variance, and the gradient of an index
is the sum over the copies) and saves 3/4 of the garment branch at batch 4 with one outfit. Uneven
repeats would change the BatchNorm statistics, so they are computed per item as before.

``etd=False`` is the "w/o ETD" ablation: no garment decoder, a single decoder
``D(phi_g ++ phi_p ++ p^t) -> (r, n)`` (reported as ``r_p``; ``r_g = 0``). ``encoder="pointnet"`` is the
PointNet (global feature) backbone ablation. ``encoder="uv"`` is the POP baseline: UV feature maps (a UNet
on the posed body's UV position map, a UV garment code map) sampled at the query points' UV coordinates,
and query points at the valid pixels of a UV map (:meth:`ClosetModel.features_at`,
:meth:`ClosetModel.sample_queries`; docs/method.md, "The POP baseline and the ablation"). ``pose_decoder_garment=False`` is the Supp. ablation that
feeds only ``phi_p`` to the pose decoder.

Export: :meth:`ClosetModel.garment_branch` depends only on the outfit and the query points, so for a fixed
outfit and a fixed query set it can be evaluated once and its outputs ``(phi_g, r_g, n_g)`` baked as
constants; :meth:`ClosetModel.pose_branch` is the per-request part.

Inference chunking: in eval mode the decoders run over the query points in chunks of
``ClosetModel.decode_chunk`` (16,384) points. The result is identical (the decoders are per point once
BatchNorm uses running statistics), but 50K x 256 fp32 activations (51 MB each) are no longer allocated
and page-faulted afresh for every layer, which makes a 50K-point decoder pass on CPU faster (measured by
``bench/bench_export.py``). Chunking is off in training mode (BatchNorm needs the whole batch) and while
tracing/exporting (a traced loop would bake the point count in); set ``decode_chunk = 0`` to disable it.
"""

from __future__ import annotations

import torch
from torch import nn

from ..ops.mesh import vertex_face_incidence, vertex_normals
from ..ops.sampling import blend, interpolate, sample_fixed, sample_random
from ..ops.uv import points_uv, position_map, rasterize_uv, sample_uv_map
from .config import ClosetConfig
from .decoder import PopDecoder, fuse_batchnorm_
from .placement import QueryPlacement, apply_frames
from .pointnet2 import PointNet2, PointNetEncoder, TemplateIndex, count_parameters
from .unet import CodeSmoother, UNet

__all__ = ["ClosetConfig", "ClosetModel", "apply_frames"]


def _tracing() -> bool:
    if torch.jit.is_tracing() or torch.jit.is_scripting() or torch.onnx.is_in_onnx_export():
        return True
    comp = getattr(torch, "compiler", None)
    if comp is not None:
        for name in ("is_compiling", "is_exporting", "is_dynamo_compiling"):
            f = getattr(comp, name, None)
            if f is not None and f():
                return True
    return False


class ClosetModel(QueryPlacement, nn.Module):
    """CloSET. ``ClosetModel(config, template_vertices (V,3), faces (F,3))``.

    Parameters: ``garment_codes (num_outfits, V, code_dim)`` (``(num_outfits, uv_size^2, code_dim)`` for
    ``encoder="uv"``; the body's ``uv (T,2)``, ``uv_faces (F,3)`` are then required), the encoders ``pose_encoder`` (F_p) and
    ``garment_encoder`` (F_g), the decoders ``garment_decoder`` (D_g; absent without ETD) and
    ``pose_decoder`` (D_p). Buffers: ``template (V,3)``, ``faces (F,3)`` and the encoders' shared
    :class:`~closet.model.network.pointnet2.TemplateIndex`.
    """

    #: eval-mode decoder chunk size in points (0 = no chunking); see the module docstring
    decode_chunk: int = 16384

    def __init__(self, config: ClosetConfig, template_vertices: torch.Tensor, faces: torch.Tensor,
                 uv: torch.Tensor | None = None, uv_faces: torch.Tensor | None = None,
                 skin_weights: torch.Tensor | None = None):
        super().__init__()
        self.config = c = config
        tv = torch.as_tensor(template_vertices).detach().float()
        self.register_buffer("template", tv.clone())
        self.register_buffer("faces", torch.as_tensor(faces).detach().long().clone())
        V = tv.shape[0]
        self.num_vertices = V
        pose_in = 3 + (3 if c.pose_input_rest else 0) + (3 if c.gravity_input else 0)
        code_rows = V
        if c.encoder == "pointnet2":
            self.index = TemplateIndex(tv, c.level_points, c.radii, c.nsample, c.level_policy, c.ball_order)
            self.pose_encoder: nn.Module = PointNet2(pose_in, c.pose_dim, c.pose_sa, c.pose_fp, self.index, c.norm)
            self.garment_encoder: nn.Module = PointNet2(c.code_dim, c.garment_dim, c.garment_sa, c.garment_fp, self.index, c.norm)
        elif c.encoder == "pointnet":
            self.index = None
            pw = c.pointnet_widths
            self.pose_encoder = PointNetEncoder(pose_in, c.pose_dim, tv, pw["local"], pw["global"], pw["head"], c.norm)
            self.garment_encoder = PointNetEncoder(c.code_dim, c.garment_dim, tv, pw["local"], pw["global"], pw["head"], c.norm)
        elif c.encoder == "uv":
            if uv is None or uv_faces is None:
                raise ValueError("encoder='uv' (the POP baseline) needs the body's UV layout (uv, uv_faces)")
            self.index = None
            self._init_uv(torch.as_tensor(uv).float(), torch.as_tensor(uv_faces).long(), pose_in)
            code_rows = c.uv_size * c.uv_size
        else:
            raise ValueError(f"unknown encoder {c.encoder!r} (pointnet2 | pointnet | uv)")
        # per outfit: one code row per template vertex, or per pixel of the UV code map (encoder="uv")
        self.garment_codes = nn.Parameter(torch.randn(c.num_outfits, code_rows, c.code_dim) * c.code_init_std)
        if c.etd:
            self.garment_decoder: PopDecoder | None = PopDecoder(c.garment_dim + 3, c.decoder_hidden, norm=c.decoder_norm,
                                                               act=c.decoder_activation)
        else:
            self.garment_decoder = None
        pose_dec_in = c.pose_dim + 3 + (c.garment_dim if (c.pose_decoder_garment or not c.etd) else 0)
        self.pose_decoder = PopDecoder(pose_dec_in, c.decoder_hidden, norm=c.decoder_norm, act=c.decoder_activation)
        if c.query_skinning not in ("body", "learned"):
            raise ValueError(f"query_skinning must be 'body' or 'learned', got {c.query_skinning!r}")
        if c.query_skinning == "learned":
            if skin_weights is None or tuple(skin_weights.shape)[:1] != (V,):
                raise ValueError("query_skinning='learned' needs the body's skinning weights (V, J) as skin_weights")
            self.register_buffer("body_weights", torch.as_tensor(skin_weights).detach().float().clone())
            self.skin_logits = nn.Parameter(torch.zeros_like(self.body_weights))
        if c.query_placement not in ("body", "template"):
            raise ValueError(f"query_placement must be 'body' or 'template', got {c.query_placement!r}")
        if c.query_placement == "template" and (c.query_skinning != "learned" or c.encoder == "uv"):
            raise ValueError("query_placement='template' needs query_skinning='learned' and vertex features "
                             "(encoder 'pointnet2' or 'pointnet')")
        if c.normal_prior_space not in ("rest", "posed"):
            raise ValueError(f"normal_prior_space must be 'rest' or 'posed', got {c.normal_prior_space!r}")
        if c.normal_prior:
            # derived from the template, so not saved: checkpoints stay loadable either way
            self.register_buffer("template_normals", vertex_normals(tv, self.faces), persistent=False)
            if c.normal_prior_space == "posed":  # per-pose vertex normals in the graph
                self.register_buffer("incidence", vertex_face_incidence(self.faces, V), persistent=False)
            with torch.no_grad():
                for d in (self.garment_decoder, self.pose_decoder):
                    if d is not None:
                        d.out_n.weight.zero_()
                        d.out_n.bias.zero_()

    def _init_uv(self, uv: torch.Tensor, uv_faces: torch.Tensor, pose_in: int) -> None:
        """The POP baseline's parts: the UNet pose encoder, the code smoother, and the constant pixel tables
        (derived from the body's UV layout, so not saved)."""
        c = self.config
        self.pose_encoder = UNet(pose_in, c.pose_dim, c.unet_widths, c.norm)
        self.garment_encoder = CodeSmoother(c.code_dim, c.garment_dim, c.code_smooth_layers, c.code_smooth_kernel, c.norm)
        self.register_buffer("uv", uv.clone(), persistent=False)
        self.register_buffer("uv_faces", uv_faces.clone(), persistent=False)
        for name, size in (("map", c.uv_size), ("query", c.query_uv_size)):
            pixel, fi, b = rasterize_uv(uv.numpy(), uv_faces.numpy(), size)
            self.register_buffer(f"{name}_pixel", torch.as_tensor(pixel).long(), persistent=False)
            self.register_buffer(f"{name}_face", torch.as_tensor(fi).long(), persistent=False)
            self.register_buffer(f"{name}_bary", torch.as_tensor(b).float(), persistent=False)

    @property
    def uv_features(self) -> bool:
        """Whether features live in UV maps (the POP baseline) instead of on the template vertices."""
        return self.config.encoder == "uv"

    # ---- encoders ------------------------------------------------------------------------------------
    def encode_garment(self, outfit_idx: torch.Tensor | None = None, code: torch.Tensor | None = None) -> torch.Tensor:
        """Garment features on the template vertices ``(B, V, C_g)`` (UV maps ``(B, C_g, S, S)`` for
        ``encoder="uv"``).

        ``outfit_idx (B,)`` picks the learned codes; or pass ``code (B, rows, code_dim)`` directly (e.g. a
        code being fitted to an unseen outfit)."""
        if code is None:
            if outfit_idx is None:
                raise ValueError("encode_garment needs outfit_idx or code")
            code = self.garment_codes.index_select(0, outfit_idx.reshape(-1).long())
        if self.uv_features:
            S = self.config.uv_size
            return self.garment_encoder(code.transpose(1, 2).reshape(code.shape[0], -1, S, S))
        return self.garment_encoder(code)

    def encode_pose(self, posed_verts: torch.Tensor, gravity: torch.Tensor | None = None) -> torch.Tensor:
        """Pose features on the template vertices ``(B, V, C_p)`` from posed vertices ``(B, V, 3)`` (Eq. 1);
        for ``encoder="uv"``, the UNet over the posed body's UV position map, ``(B, C_p, S, S)``.

        ``gravity (B, 3)``: the world's down direction in the canonical frame
        (:func:`closet.model.ops.canonical.gravity_direction`), required exactly when ``gravity_input`` is on;
        every vertex gets it as three more input channels."""
        x = posed_verts
        if self.config.pose_input_rest:
            x = torch.cat([x, self.template.expand_as(posed_verts)], -1)
        if self.config.gravity_input:
            if gravity is None:
                raise ValueError("this network takes the gravity direction (gravity_input=True): pass gravity (B,3)")
            x = torch.cat([x, gravity.to(x.dtype)[:, None, :].expand(-1, x.shape[1], -1)], -1)
        elif gravity is not None:
            raise ValueError("this network was trained without the gravity direction (gravity_input=False)")
        if self.uv_features:
            x = position_map(x, self.faces, self.map_pixel, self.map_face, self.map_bary, self.config.uv_size)
        return self.pose_encoder(x)

    def features_at(self, features: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
        """Encoder features at query points ``(B, M, C)``: the barycentric blend of per-vertex features
        ``(B, V, C)`` (Eq. 2), or for ``encoder="uv"`` the bilinear sample of a UV map ``(B, C, S, S)`` at the
        points' UV coordinates."""
        if self.uv_features:
            return sample_uv_map(features, points_uv(self.uv, self.uv_faces, face_idx, bary))
        return interpolate(features, self.faces, face_idx, bary)

    # ---- query points --------------------------------------------------------------------------------
    def sample_queries(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Fresh training query points ``face_idx (n,)``, ``bary (n,3)``: uniform on the body surface, or for
        ``encoder="uv"`` ``n`` valid pixels of the query UV map drawn at random (POP's query points)."""
        if self.uv_features:
            P = self.query_face.shape[0]
            pick = torch.randperm(P, generator=generator)[:n] if n <= P else torch.randint(P, (n,), generator=generator)
            return self.query_face[pick], self.query_bary[pick]
        return sample_random(self.template, self.faces, n, generator)

    def fixed_queries(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The evaluation's query points: ``n`` stratified surface samples, or for ``encoder="uv"`` every valid
        pixel of the query UV map (``n`` evenly spaced ones where there are more)."""
        if self.uv_features:
            P = self.query_face.shape[0]
            pick = torch.arange(P) if n >= P else torch.linspace(0, P - 1, n).round().long()
            return self.query_face[pick], self.query_bary[pick]
        return sample_fixed(self.template, self.faces, n)

    # ---- decoders ------------------------------------------------------------------------------------
    def _run_decoder(self, dec: PopDecoder, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        chunk = int(self.decode_chunk)
        M = x.shape[1]
        if _tracing() or self.training or chunk <= 0 or M <= chunk:
            return dec(x)
        parts = [dec(x[:, i : i + chunk]) for i in range(0, M, chunk)]
        return torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1)

    def rest_points(self, face_idx: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
        """Query points on the rest template ``p^t (M, 3)``."""
        return interpolate(self.template, self.faces, face_idx, bary)

    def normal_prior(self, face_idx: torch.Tensor, bary: torch.Tensor) -> torch.Tensor | None:
        """The rest body's unit normal at the query points ``(M, 3)`` (barycentric blend of the vertex
        normals, not renormalised), or ``None`` without ``normal_prior``."""
        if not self.config.normal_prior or self.config.normal_prior_space != "rest":
            return None
        return interpolate(self.template_normals, self.faces, face_idx, bary)

    def decode_garment(self, phi_g: torch.Tensor, p_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``D_g(phi_g ++ p^t)``: ``phi_g (B, M, C_g)``, ``p_t (M, 3)`` -> ``r_g, n_g (B, M, 3)`` (zeros without ETD)."""
        if self.garment_decoder is None:
            z = phi_g.new_zeros(phi_g.shape[:-1] + (3,))
            return z, z
        x = torch.cat([phi_g, p_t.expand(phi_g.shape[0], -1, -1)], -1)
        return self._run_decoder(self.garment_decoder, x)

    def pose_input_columns(self) -> dict[str, slice]:
        """Where each input of the pose decoder sits in its input vector ``phi_g ++ phi_p ++ p^t``
        (``phi_g`` only where the pose decoder sees it): ``{"phi_g": slice, "phi_p": slice, "p_t": slice}``."""
        c = self.config
        sizes = {"phi_g": c.garment_dim} if (c.pose_decoder_garment or not c.etd) else {}
        sizes.update(phi_p=c.pose_dim, p_t=3)
        cols, start = {}, 0
        for name, size in sizes.items():
            cols[name] = slice(start, start + size)
            start += size
        return cols

    def decode_pose(self, phi_g: torch.Tensor, phi_p: torch.Tensor, p_t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``D_p(phi_g ++ phi_p ++ p^t)`` -> ``r_p, n_p (B, M, 3)`` (the single decoder ``D`` without ETD)."""
        parts = {"phi_g": phi_g, "phi_p": phi_p, "p_t": p_t.expand(phi_p.shape[0], -1, -1)}
        x = torch.cat([parts[k] for k in self.pose_input_columns()], -1)
        return self._run_decoder(self.pose_decoder, x)

    def place(self, frames: torch.Tensor, body_points: torch.Tensor, r: torch.Tensor, n_local: torch.Tensor,
              posed_normals: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Local predictions -> posed points and unit normals (step 5 of the module docstring).

        ``frames T (B, M, 3, 3)``, ``body_points p^u (B, M, 3)``, ``r, n_local (B, M, 3)``; ``posed_normals
        (B, M, 3)`` is the posed normal prior at the points (``normal_prior_space="posed"``, else ``None``).
        Returns ``x = p^u + s T r`` and ``normalize(T n_local [+ posed_normals])``."""
        x = body_points + apply_frames(frames, r) * self.config.frame_scale
        n = apply_frames(frames, n_local)
        if posed_normals is not None:
            n = n + posed_normals
        return x, n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    @property
    def posed_prior(self) -> bool:
        """Whether normals are a residual on the posed mesh's own normal (``normal_prior_space="posed"``)."""
        return bool(self.config.normal_prior and self.config.normal_prior_space == "posed")

    def posed_prior_vertices(self, posed_verts: torch.Tensor) -> torch.Tensor | None:
        """The posed normal prior on the vertices ``(B, V, 3)`` (area-weighted, not normalised), or ``None``
        unless :attr:`posed_prior`."""
        if not self.posed_prior:
            return None
        return vertex_normals(posed_verts, self.faces, self.incidence)

    # ---- the two branches ----------------------------------------------------------------------------
    def garment_branch(
        self, outfit_idx: torch.Tensor | None, face_idx: torch.Tensor, bary: torch.Tensor, code: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pose-independent part at the query points: ``phi_g (B, M, C_g)``, ``r_g``, ``n_g (B, M, 3)``.
        Constant for a fixed outfit and query set (bake it for export). ``n_g`` includes the body-normal
        prior when ``normal_prior`` is on. Repeated outfits are computed once (module docstring)."""
        inverse = None
        if code is None and outfit_idx is not None and outfit_idx.numel() > 1 and not _tracing():
            uniq, inv, counts = torch.unique(outfit_idx.reshape(-1), return_inverse=True, return_counts=True)
            if uniq.numel() < outfit_idx.numel() and bool((counts == counts[0]).all()):
                outfit_idx, inverse = uniq, inv
        phi_g = self.features_at(self.encode_garment(outfit_idx, code), face_idx, bary)
        r_g, n_g = self.decode_garment(phi_g, self.rest_points(face_idx, bary))
        prior = self.normal_prior(face_idx, bary)
        if prior is not None:
            n_g = n_g + prior
        if inverse is not None:
            phi_g, r_g, n_g = (t.index_select(0, inverse) for t in (phi_g, r_g, n_g))
        return {"phi_g": phi_g, "r_g": r_g, "n_g": n_g}

    def pose_branch(
        self,
        posed_verts: torch.Tensor,
        vtransf: torch.Tensor,
        phi_g: torch.Tensor,
        r_g: torch.Tensor,
        n_g: torch.Tensor,
        face_idx: torch.Tensor,
        bary: torch.Tensor,
        gravity: torch.Tensor | None = None,
        joint_transforms: torch.Tensor | None = None,
        vertex_weights: torch.Tensor | None = None,
        placement: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """Per-pose part, given the garment branch's outputs at the same query points.

        Args:
            posed_verts: ``(B, V, 3)`` posed body vertices ``V^u``.
            vtransf: ``(B, V, 3, 3)`` per-vertex local frames (``body.vertex_frames``); unused (may be None)
                with learned query skinning.
            phi_g, r_g, n_g: from :meth:`garment_branch` (``(B, M, .)``; batch 1 broadcasts).
            face_idx ``(M,)``, bary ``(M, 3)``: the query points.
            gravity: ``(B, 3)`` the down direction in the canonical frame, for a ``gravity_input`` network.
            joint_transforms: ``(B, J, 4, 4)`` the body's rest-to-posed transforms in the canonical frame,
                required with learned query skinning (:meth:`query_frames`).
            vertex_weights: ``(V, J)`` a frozen copy of :meth:`vertex_skin_weights` (an exported graph's
                constant); None computes them from the learned table.
            placement: ``(corners, weights)`` of :meth:`placement` for these points (an exported graph's
                constants); None computes them.
        Returns:
            ``points (B, M, 3)``, ``normals (B, M, 3)`` unit, ``r_g``, ``r_p``, ``r = r_g + r_p`` (local
            units), ``n_local``, ``offset = x - p^u`` and ``offset_p = T s r_p`` (metres, world axes; the
            regulariser's ``r`` and ``r^p``), ``template_points (B, M, 3) = p^t + s r_g`` (rest space:
            the learned garment template) and its branch's ``n_g`` (:meth:`garment_template_normals` makes its
            unit normals), ``body_points = p^u``.
        """
        B = posed_verts.shape[0]
        s = self.config.frame_scale
        p_t = self.rest_points(face_idx, bary)
        corners, weights = self.placement(face_idx, bary, r_g) if placement is None else placement
        pose_features = self.encode_pose(posed_verts, gravity)
        phi_p = (self.features_at(pose_features, face_idx, bary) if self.uv_features
                 else blend(pose_features, corners, weights))
        phi_g = phi_g.expand(B, -1, -1)
        r_g = r_g.expand(B, -1, -1)
        n_g = n_g.expand(B, -1, -1)
        r_p, n_p = self.decode_pose(phi_g, phi_p, p_t)
        r = r_g + r_p
        n_local = n_g + n_p
        T, p_u = self.query_frames(posed_verts, vtransf, joint_transforms, p_t, face_idx, bary, vertex_weights,
                                   (corners, weights))
        prior_v = self.posed_prior_vertices(posed_verts)
        prior = None if prior_v is None else blend(prior_v, corners, weights)
        points, n = self.place(T, p_u, r, n_local, prior)
        offset = points - p_u
        offset_p = apply_frames(T, r_p) * s
        return {
            "points": points,
            "normals": n,
            "r_g": r_g,
            "r_p": r_p,
            "r": r,
            "n_local": n_local,
            "offset": offset,
            "offset_p": offset_p,
            "template_points": p_t + s * r_g,
            "n_g": n_g,
            "body_points": p_u,
        }

    def forward(
        self,
        posed_verts: torch.Tensor,
        vtransf: torch.Tensor | None,
        outfit_idx: torch.Tensor,
        face_idx: torch.Tensor,
        bary: torch.Tensor,
        gravity: torch.Tensor | None = None,
        joint_transforms: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Full model: ``posed_verts (B,V,3)``, ``vtransf (B,V,3,3)``, ``outfit_idx (B,)``, query points
        ``face_idx (M,)``, ``bary (M,3)`` (and ``gravity (B,3)`` for a ``gravity_input`` network,
        ``joint_transforms (B,J,4,4)`` with learned query skinning) -> the dict of :meth:`pose_branch`."""
        g = self.garment_branch(outfit_idx, face_idx, bary)
        return self.pose_branch(posed_verts, vtransf, g["phi_g"], g["r_g"], g["n_g"], face_idx, bary, gravity,
                                joint_transforms)

    # ---- utilities -------------------------------------------------------------------------------------
    def garment_template_normals(self, n_g: torch.Tensor, face_idx: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
        """Unit normals ``(B, M, 3)`` of the learned garment template (rest space, no pose term) from
        :meth:`garment_branch`'s ``n_g``. In the rest pose the frames are the identity and the posed body is
        the rest body, so a posed-space prior is the rest normal there (a rest-space one is in ``n_g``)."""
        n = n_g
        if self.posed_prior:
            n = n + interpolate(self.template_normals, self.faces, face_idx, bary)
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def garment_code(self, outfit_idx: torch.Tensor) -> torch.Tensor:
        """The batch's garment codes ``(B, V, code_dim)`` (for the regulariser)."""
        return self.garment_codes.index_select(0, outfit_idx.reshape(-1).long())

    def network_parameters(self):
        """All parameters except the garment codes (POP trains codes with their own learning rate) and the
        learned skinning table (its own rate too)."""
        return [p for n, p in self.named_parameters() if n not in ("garment_codes", "skin_logits")]

    def parameter_summary(self) -> dict[str, int]:
        """Parameter counts per part; ``network`` excludes the garment codes (the paper's 11.76M is a
        network size: codes scale with the template and the outfit count)."""
        parts = {
            "pose_encoder": count_parameters(self.pose_encoder),
            "garment_encoder": count_parameters(self.garment_encoder),
            "garment_decoder": count_parameters(self.garment_decoder) if self.garment_decoder is not None else 0,
            "pose_decoder": count_parameters(self.pose_decoder),
        }
        parts["network"] = sum(parts.values())
        parts["garment_codes"] = self.garment_codes.numel()
        parts["skin_logits"] = self.skin_logits.numel() if self.learned_skinning else 0
        parts["total"] = parts["network"] + parts["garment_codes"] + parts["skin_logits"]
        return parts

    def fuse_batchnorm_(self) -> ClosetModel:
        """Fold BatchNorm into the Linears (eval mode only; for inference and export)."""
        fuse_batchnorm_(self)
        return self

    @torch.no_grad()
    def zero_decoders_(self) -> ClosetModel:
        """Zero the decoders' output layers, so that points sit on the posed body (tests; a possible init)."""
        for d in (self.garment_decoder, self.pose_decoder):
            if d is not None:
                d.zero_output_()
        return self
