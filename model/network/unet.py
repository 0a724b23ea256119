"""The UV-space backbone of the POP baseline (Ma et al., ICCV 2021), for the ablation against CloSET's
continuous surface features: a UNet pose encoder on the UV position map of the posed body, and the
per-outfit garment code as a UV feature map smoothed by convolutions.

Both return feature maps ``(B, C, S, S)``; :func:`closet.model.ops.uv.sample_uv_map` reads them at the
query points' UV coordinates (docs/method.md, "The POP baseline").
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["UNet", "CodeSmoother", "PAPER_UNET", "SMALL_UNET"]

#: POP's pose encoder: 7 levels on a 128x128 map (128 -> 1); with these widths the POP network has 11.4M
#: parameters (the paper: 11.33M)
PAPER_UNET: tuple[int, ...] = (32, 64, 128, 256, 256, 256, 256)
SMALL_UNET: tuple[int, ...] = (32, 64, 64, 128)


def _norm(channels: int, norm: str) -> nn.Module:
    if norm == "bn":
        return nn.BatchNorm2d(channels)
    if norm == "gn":
        return nn.GroupNorm(min(8, channels), channels)
    if norm == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {norm!r} (bn | gn | none)")


class UNet(nn.Module):
    """``UNet(in_channels, out_channels, widths)``: ``x (B, in, S, S)`` -> ``(B, out, S, S)``.

    ``len(widths)`` stride-2 4x4 convolutions down (``S`` must be divisible by ``2**len(widths)``), as many
    transposed convolutions up with the skip connections concatenated, LeakyReLU(0.2) and a norm between,
    then a 3x3 convolution to ``out_channels`` at the input resolution (POP's layout)."""

    def __init__(self, in_channels: int, out_channels: int, widths: tuple[int, ...] = PAPER_UNET, norm: str = "bn"):
        super().__init__()
        if not widths:
            raise ValueError("UNet needs at least one level")
        self.levels = len(widths)
        self.down = nn.ModuleList()
        c = in_channels
        for i, w in enumerate(widths):
            layers: list[nn.Module] = [nn.Conv2d(c, w, 4, stride=2, padding=1)]
            if 0 < i < len(widths) - 1:  # no norm on the input level and the innermost (1x1 at 7 levels)
                layers.append(_norm(w, norm))
            layers.append(nn.LeakyReLU(0.2))
            self.down.append(nn.Sequential(*layers))
            c = w
        self.up = nn.ModuleList()
        skips = [in_channels, *widths[:-1]]
        for i in reversed(range(len(widths))):
            w_out = widths[i - 1] if i > 0 else widths[0]
            cin = c if i == len(widths) - 1 else c + widths[i]
            self.up.append(nn.Sequential(nn.ConvTranspose2d(cin, w_out, 4, stride=2, padding=1), _norm(w_out, norm),
                                         nn.LeakyReLU(0.2)))
            c = w_out
        self.head = nn.Conv2d(c + skips[0], out_channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        S = x.shape[-1]
        if S % (2 ** self.levels):
            raise ValueError(f"UNet with {self.levels} levels needs a map size divisible by {2 ** self.levels}, got {S}")
        feats = [x]
        h = x
        for d in self.down:
            h = d(h)
            feats.append(h)
        for i, u in enumerate(self.up):
            if i > 0:
                h = torch.cat([h, feats[self.levels - i]], 1)
            h = u(h)
        return self.head(torch.cat([h, x], 1))


class CodeSmoother(nn.Module):
    """POP's garment code: a learned UV feature map per outfit, smoothed by ``layers`` ``k x k``
    convolutions: ``code (B, C_in, S, S)`` -> ``(B, C_out, S, S)``."""

    def __init__(self, in_channels: int, out_channels: int, layers: int = 3, kernel: int = 5, norm: str = "bn"):
        super().__init__()
        mods: list[nn.Module] = []
        c = in_channels
        for i in range(layers):
            last = i == layers - 1
            mods.append(nn.Conv2d(c, out_channels, kernel, padding=kernel // 2))
            if not last:
                mods += [_norm(out_channels, norm), nn.LeakyReLU(0.2)]
            c = out_channels
        self.net = nn.Sequential(*mods)

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        return self.net(code)
