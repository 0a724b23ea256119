"""POP's point decoder (re-implemented from its published description), and the shared MLP block.

Architecture (POP, ICCV 2021, ``ShapeDecoder``; facts from its paper and repository, code not copied):

* a per-point MLP; every hidden layer is ``Linear -> BatchNorm -> Softplus`` (the activation is a
  parameter here: ``ACTIVATIONS``; POP's Softplus is the default);
* trunk: ``C_in -> 256 -> 256 -> 256 -> 256``, then the *input* is concatenated again with the trunk
  output (DeepSDF-style skip) for layer 5: ``256 + C_in -> 256``;
* two branches of ``256 -> 256 -> 256 -> 3`` each: the local displacement ``r`` and the unnormalised
  local normal ``n`` (last layer linear: no norm, no activation).

About 0.6M parameters for ``C_in = 132`` (POP's input). Here ``C_in`` is the surface feature plus the
query point's *rest-template position* ``p^t`` (3, in metres, raw: the first layer's BatchNorm takes care
of scale), as in the paper's Eq. 3 ``D(phi(p^t), p^t)``.

Implementation: the points are flattened to one ``(B*M, C)`` matrix, so every layer is one 2D ``Linear``
(a GEMM; faster on CPU than ``Conv1d(k=1)`` on ``(1, C, M)``), which exports to ONNX as ``Gemm`` and lets
onnxruntime fuse the bias and the activation into it where it has a fused kernel (ReLU, LeakyReLU);
Softplus and SiLU are separate elementwise passes over every activation (compared in
``bench/bench_activation.py``). :func:`fuse_batchnorm_` folds every eval-mode BatchNorm into the preceding
``Linear`` for inference/export.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ACTIVATIONS", "LinearBlock", "PopDecoder", "fold_batchnorm", "fuse_batchnorm_", "make_activation", "make_norm"]

#: decoder activations: POP's Softplus, and the ones onnxruntime runs fused or cheaply
ACTIVATIONS = ("softplus", "relu", "leaky_relu", "silu")


def make_activation(kind: str) -> nn.Module:
    """``"relu"``, ``"softplus"`` (beta 1), ``"leaky_relu"`` (slope 0.01), ``"silu"`` or ``"none"``."""
    acts = {"relu": lambda: nn.ReLU(inplace=True), "softplus": nn.Softplus, "leaky_relu": lambda: nn.LeakyReLU(0.01),
            "silu": nn.SiLU, "none": nn.Identity}
    if kind not in acts:
        raise ValueError(f"unknown activation {kind!r} ({' | '.join(acts)})")
    return acts[kind]()


def make_norm(kind: str, channels: int) -> nn.Module:
    """``"bn"`` -> BatchNorm1d, ``"gn"`` -> GroupNorm (8 groups or fewer), ``"none"`` -> Identity."""
    if kind == "bn":
        return nn.BatchNorm1d(channels)
    if kind == "gn":
        g = next(g for g in (8, 4, 2, 1) if channels % g == 0)
        return nn.GroupNorm(g, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r} (bn | gn | none)")


class LinearBlock(nn.Module):
    """``Linear -> norm -> activation`` on the last dimension of a ``(..., C)`` tensor.

    The norm sees the flattened ``(N, C)`` matrix, so BatchNorm statistics are over all points of the
    batch (POP's and PointNet++'s convention). ``act``: see :func:`make_activation`.
    """

    def __init__(self, c_in: int, c_out: int, norm: str = "bn", act: str = "relu"):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=True)
        self.norm = make_norm(norm, c_out)
        self.act = make_activation(act)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.post(self.linear(x))

    def post(self, y: torch.Tensor) -> torch.Tensor:
        """Norm and activation of a pre-activation ``y (..., C_out)`` (``forward`` is ``post(linear(x))``)."""
        if not isinstance(self.norm, nn.Identity):
            shape = y.shape
            y = self.norm(y.reshape(-1, shape[-1])).reshape(shape)
        return self.act(y)

    def fuse_(self) -> None:
        """Fold an eval-mode BatchNorm into the Linear (inference only; idempotent)."""
        self.norm = fold_batchnorm(self.linear, self.norm)


@torch.no_grad()
def fold_batchnorm(linear: nn.Linear, norm: nn.Module) -> nn.Module:
    """Fold ``norm`` (if an eval BatchNorm1d) into ``linear`` in place; returns the norm to keep
    (``Identity`` after folding, else ``norm`` unchanged)."""
    if not isinstance(norm, nn.BatchNorm1d):
        return norm
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    linear.weight.mul_(scale[:, None])
    linear.bias.copy_((linear.bias - norm.running_mean) * scale + norm.bias)
    return nn.Identity()


def fuse_batchnorm_(module: nn.Module) -> nn.Module:
    """Fold every BatchNorm of the blocks in ``module`` (anything with a ``fuse_()`` method: decoder and
    PointNet++ layers) into the preceding Linear, in place. The module must be in eval mode (the folded
    model has no batch statistics). Returns the module; outputs are unchanged up to fp32 rounding."""
    if module.training:
        raise RuntimeError("fuse_batchnorm_ needs an eval-mode module (call .eval() first)")
    for m in list(module.modules()):
        if hasattr(m, "fuse_"):
            m.fuse_()
    return module


class PopDecoder(nn.Module):
    """POP's decoder: ``x (..., C_in) -> (r (..., 3), n (..., 3))`` (local displacement, unnormalised normal).

    Args:
        in_channels: ``C_in`` (feature channels + 3 for the rest position).
        hidden: trunk/branch width (256 in POP).
        trunk_layers: hidden layers before the skip (4 in POP); the skip layer is one more.
        branch_layers: hidden layers per branch after the trunk (2 in POP), then the linear output layer.
        norm: ``"bn"`` (POP) | ``"gn"`` | ``"none"``.
        out_dims: output widths of the two branches.
        act: hidden-layer activation (``ACTIVATIONS``; POP: ``"softplus"``).
    """

    def __init__(
        self,
        in_channels: int,
        hidden: int = 256,
        trunk_layers: int = 4,
        branch_layers: int = 2,
        norm: str = "bn",
        out_dims: tuple[int, int] = (3, 3),
        act: str = "softplus",
    ):
        super().__init__()
        self.in_channels = in_channels
        self.hidden = hidden
        trunk = [LinearBlock(in_channels, hidden, norm, act)]
        trunk += [LinearBlock(hidden, hidden, norm, act) for _ in range(trunk_layers - 1)]
        self.trunk = nn.Sequential(*trunk)
        self.skip = LinearBlock(hidden + in_channels, hidden, norm, act)
        self.branch_r = nn.Sequential(*[LinearBlock(hidden, hidden, norm, act) for _ in range(branch_layers)])
        self.out_r = nn.Linear(hidden, out_dims[0])
        self.branch_n = nn.Sequential(*[LinearBlock(hidden, hidden, norm, act) for _ in range(branch_layers)])
        self.out_n = nn.Linear(hidden, out_dims[1])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])  # (B*M, C): 2D GEMMs (see the module docstring)
        a1, a_skip = self.input_terms(x, slice(0, self.in_channels), bias=True)
        r, n = self.forward_pre(a1, a_skip)
        return r.reshape(*lead, r.shape[-1]), n.reshape(*lead, n.shape[-1])

    def input_terms(self, x: torch.Tensor, cols: slice, bias: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """The pre-activation terms of the two layers that see the input (the first trunk layer and the
        skip layer), from the input columns ``cols`` alone: ``x (..., cols)`` -> ``a1, a_skip (..., H)``.

        Both layers are linear in the input, so the full terms are the sums of these over any partition of
        the input columns, with the biases added once (``bias=True``). The export bakes the terms of the
        constant inputs (garment features, rest positions) and computes the pose features' term on the
        template vertices, where the barycentric blend commutes with it."""
        first, skip = self.trunk[0].linear, self.skip.linear
        w = torch.cat([first.weight[:, cols], skip.weight[:, self.hidden :][:, cols]], 0)  # (2H, |cols|): one GEMM
        b = torch.cat([first.bias, skip.bias]) if bias else None
        y = torch.nn.functional.linear(x, w, b)
        return y[..., : self.hidden], y[..., self.hidden :]

    def forward_pre(self, a1: torch.Tensor, a_skip: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The decoder from :meth:`input_terms`' pre-activations ``a1, a_skip (N, H)`` -> ``r, n (N, 3)``:
        the skip layer is ``W_h h + a_skip``, the concatenation ``[h, x]`` written as a sum."""
        h = self.trunk[0].post(a1)
        for block in self.trunk[1:]:
            h = block(h)
        h = self.skip.post(torch.nn.functional.linear(h, self.skip.linear.weight[:, : self.hidden]) + a_skip)
        return self.out_r(self.branch_r(h)), self.out_n(self.branch_n(h))

    @torch.no_grad()
    def zero_output_(self) -> None:
        """Zero both output layers (the decoder then predicts ``r = n = 0``); used by tests and as an
        optional 'start at the body' initialisation."""
        for lin in (self.out_r, self.out_n):
            lin.weight.zero_()
            lin.bias.zero_()
