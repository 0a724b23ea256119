"""The CloSET network's hyper-parameters: :class:`ClosetConfig`, whose defaults are the paper's (Supp.
"Architecture" / "Garment Code"), with :meth:`ClosetConfig.small` the reduced network of tests and CPU studies."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ..config import check_fields
from .pointnet2 import (
    DEFAULT_RADII,
    PAPER_GARMENT_FP,
    PAPER_GARMENT_SA,
    PAPER_LEVEL_POINTS,
    PAPER_POSE_FP,
    PAPER_POSE_SA,
    Widths,
)
from .unet import PAPER_UNET, SMALL_UNET

__all__ = ["ClosetConfig"]


@dataclass
class ClosetConfig:
    """Network hyper-parameters; defaults are the paper's (Supp. "Architecture" / "Garment Code")."""

    pose_dim: int = 64  #: C_p
    garment_dim: int = 64  #: C_g
    code_dim: int = 64  #: garment code channels per vertex (N x 64 per outfit)
    num_outfits: int = 1
    code_init_std: float = 0.01  #: garment codes ~ N(0, 0.01^2), as POP's geometric feature map
    etd: bool = True  #: explicit template decomposition (garment + pose decoders)
    normal_prior: bool = False  #: normals as a residual on the body normal (see module docstring)
    normal_prior_space: str = "rest"  #: "rest": skinned rest normal (baked); "posed": the posed mesh's normal
    pose_decoder_garment: bool = True  #: feed phi_g to the pose decoder (Supp. ablation: False)
    #: the query points' skinning: "body" (the paper: the body's frames at the point and the posed body point)
    #: or "learned" (a per-vertex weight table started at the body's weights; see the module docstring)
    query_skinning: str = "body"
    #: where a query point's pose features, frame and anchor are blended: "body" (the paper: its body face) or
    #: "template" (the rest vertices nearest its template point; needs learned query skinning)
    query_placement: str = "body"
    encoder: str = "pointnet2"  #: "pointnet2" | "pointnet" (global-feature ablation) | "uv" (the POP baseline)
    pose_input_rest: bool = False  #: also feed the rest positions to F_p (Eq. 1 feeds only V^u)
    gravity_input: bool = False  #: also feed F_p the world's down direction in the canonical frame (ours; paper: off)
    frame_scale: float = 0.02  #: POP's local-displacement scale (metres per unit)
    level_points: tuple[int, ...] = PAPER_LEVEL_POINTS
    level_policy: str = "clamp"  #: how level sizes adapt to a small template: "clamp" | "scale"
    radii: tuple[float, ...] = DEFAULT_RADII
    nsample: int = 32
    ball_order: str = "nearest"  #: "nearest" | "index" (reference ball-query order)
    pose_sa: Widths = PAPER_POSE_SA
    pose_fp: Widths = PAPER_POSE_FP
    garment_sa: Widths = PAPER_GARMENT_SA
    garment_fp: Widths = PAPER_GARMENT_FP
    norm: str = "bn"  #: encoder norm: "bn" | "gn" | "none"
    decoder_hidden: int = 256
    decoder_norm: str = "bn"
    decoder_activation: str = "softplus"  #: POP's Softplus; "relu" | "leaky_relu" | "silu" (decoder.ACTIVATIONS)
    pointnet_widths: dict = field(default_factory=lambda: {"local": (64, 64), "global": (64, 128, 1024), "head": (512, 256, 128)})
    # the POP baseline (encoder="uv"): feature maps of uv_size^2, queries at the valid pixels of query_uv_size^2
    uv_size: int = 128  #: POP's pose map and garment code resolution
    query_uv_size: int = 256  #: POP's query map: one point per valid pixel (about 50K)
    unet_widths: tuple[int, ...] = PAPER_UNET
    code_smooth_layers: int = 3  #: POP smooths the UV garment code by three 5x5 convolutions
    code_smooth_kernel: int = 5

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ClosetConfig:
        check_fields(cls, d, "ClosetConfig fields")
        kw = {}
        for k, v in d.items():
            if k in ("pose_sa", "pose_fp", "garment_sa", "garment_fp"):
                v = tuple(tuple(int(x) for x in row) for row in v)
            elif k in ("level_points", "unet_widths"):
                v = tuple(int(x) for x in v)
            elif k == "radii":
                v = tuple(float(x) for x in v)
            elif k == "pointnet_widths":
                v = {kk: tuple(int(x) for x in vv) for kk, vv in v.items()}
            kw[k] = v
        return cls(**kw)

    @classmethod
    def small(cls, **overrides) -> ClosetConfig:
        """A reduced network (about 0.6M parameters) for tests and quick CPU experiments: same structure,
        levels 512..16, narrow encoders, 128-wide decoders."""
        kw = dict(
            level_points=(512, 256, 128, 64, 32, 16),
            nsample=16,
            pose_sa=((32, 32), (32, 64), (64, 64), (64, 128), (128, 128), (128, 128)),
            pose_fp=((128,), (128,), (64,), (64,), (64,), (64, 64)),
            garment_sa=((16, 32), (32, 32), (32, 64), (64, 64), (64, 64), (64, 64)),
            garment_fp=((64,), (64,), (64,), (32,), (32,), (32, 64)),
            decoder_hidden=128,
            pointnet_widths={"local": (32, 32), "global": (64, 128), "head": (64,)},
            uv_size=32,
            query_uv_size=64,
            unet_widths=SMALL_UNET,
            code_smooth_layers=2,
            code_smooth_kernel=3,
        )
        kw.update(overrides)
        return cls(**kw)
