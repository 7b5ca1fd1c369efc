"""Pixel-adaptive convolution (PAC; Su et al., CVPR 2019) in an export-friendly form.

    out_i = sum_j K(f_i, f_j) W[p_i - p_j] x_j + b,    K(f_i, f_j) = exp(-0.5 * |f_i - f_j|^2)

``x`` is the input (B, C_in, H, W), ``f`` the guidance (B, C_f, H, W) with the same H, W and any
channel count. The squared distance is summed over the guidance channels, so one kernel per pixel
pair is shared by all input and output channels. The kernel is NOT normalised: as the guidance goes to
0, K -> 1 and PAC becomes exactly ``F.conv2d(x, W, b, padding=k//2)`` (the reason PAC-alpha starts
small in SoftEnNet).

Padding: zero padding of both ``x`` and ``f`` by ``k // 2`` ("same" output size, stride 1, dilation 1).
Because padded ``x`` is zero, the value of the padded guidance never reaches the output; padding it
the same way only keeps the shifted slices aligned.

Implementation (``pac_conv2d``): take the k^2 shifted slices of padded ``x`` and ``f``, weight each
slice of ``x`` by its kernel, concatenate the k^2 weighted slices along channels (offset-major), and
apply one 1x1 convolution whose weight is the (out, in, k, k) weight permuted to (out, k, k, in) and
reshaped from its own parameter shape. Only slicing, exp, mul, cat and conv: it traces to ONNX
(opset >= 11) with dynamic batch/size and runs in onnxruntime. ``pac_conv2d_unfold`` is the naive
``F.unfold`` formulation, kept as a reference for tests and benchmarks.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def _check_inputs(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
                  bias: torch.Tensor | None) -> int:
    if x.dim() != 4:
        raise ValueError(f"pac_conv2d: x must be (B, C, H, W), got shape {tuple(x.shape)}")
    if guidance.dim() != 4:
        raise ValueError(f"pac_conv2d: guidance must be (B, C_f, H, W), got shape {tuple(guidance.shape)}")
    if guidance.shape[0] != x.shape[0] or guidance.shape[-2:] != x.shape[-2:]:
        raise ValueError(
            f"pac_conv2d: guidance {tuple(guidance.shape)} must match x {tuple(x.shape)} in batch, H and W")
    if weight.dim() != 4 or weight.shape[1] != x.shape[1] or weight.shape[2] != weight.shape[3]:
        raise ValueError(
            f"pac_conv2d: weight must be (C_out, {x.shape[1]}, k, k), got shape {tuple(weight.shape)}")
    k = weight.shape[-1]
    if k % 2 != 1:
        raise ValueError(f"pac_conv2d: kernel size must be odd, got {k}")
    if bias is not None and bias.shape != (weight.shape[0],):
        raise ValueError(f"pac_conv2d: bias must be ({weight.shape[0]},), got shape {tuple(bias.shape)}")
    return k


def pac_kernel(guidance: torch.Tensor, kernel_size: int) -> list[torch.Tensor]:
    """The k^2 Gaussian kernels between each pixel and its neighbours.

    guidance (B, C_f, H, W) -> list of k^2 tensors (B, 1, H, W), offset-major (row dy, then column dx):
    entry ``dy * k + dx`` is exp(-0.5 * sum_c (f[p + (dy - k//2, dx - k//2)] - f[p])^2), with the
    guidance zero padded outside the image.
    """
    k = kernel_size
    pad = k // 2
    H, W = guidance.shape[-2:]
    fp = F.pad(guidance, (pad, pad, pad, pad))
    kernels = []
    for dy in range(k):
        for dx in range(k):
            if dy == pad and dx == pad:
                kernels.append(torch.ones_like(guidance[:, :1]))
                continue
            diff = fp[:, :, dy:dy + H, dx:dx + W] - guidance
            kernels.append(torch.exp(-0.5 * (diff * diff).sum(dim=1, keepdim=True)))
    return kernels


def pac_conv2d(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
               bias: torch.Tensor | None = None, kernel_size: int | None = None) -> torch.Tensor:
    """Pixel-adaptive convolution, shifted-slice form (stride 1, "same" zero padding).

    x (B, C_in, H, W), guidance (B, C_f, H, W), weight (C_out, C_in, k, k), bias (C_out,) or None
    -> (B, C_out, H, W). ``kernel_size`` (optional, = k) keeps k a Python constant under ONNX tracing.
    """
    if torch.jit.is_tracing() and kernel_size is not None:
        k = kernel_size  # shapes are tensors under tracing: keep k a constant, skip the checks
    else:
        k = _check_inputs(x, guidance, weight, bias)
        if kernel_size is not None and kernel_size != k:
            raise ValueError(f"pac_conv2d: kernel_size={kernel_size} but weight has k={k}")
    pad = k // 2
    H, W = x.shape[-2:]
    xp = F.pad(x, (pad, pad, pad, pad))
    fp = F.pad(guidance, (pad, pad, pad, pad))
    slices = []
    for dy in range(k):
        for dx in range(k):
            if dy == pad and dx == pad:  # K(f_i, f_i) = 1: the centre slice is x itself
                slices.append(x)
                continue
            diff = fp[:, :, dy:dy + H, dx:dx + W] - guidance
            kern = torch.exp(-0.5 * (diff * diff).sum(dim=1, keepdim=True))  # (B, 1, H, W)
            slices.append(xp[:, :, dy:dy + H, dx:dx + W] * kern)
    stacked = torch.cat(slices, dim=1)  # (B, k*k*C_in, H, W), offset-major
    c_out, c_in, kh, kw = weight.shape
    w1x1 = weight.permute(0, 2, 3, 1).reshape(c_out, kh * kw * c_in, 1, 1)
    return F.conv2d(stacked, w1x1, bias)


def pac_conv2d_unfold(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
                      bias: torch.Tensor | None = None) -> torch.Tensor:
    """Naive PAC through ``F.unfold`` (holds k^2 copies of x and of the guidance). Same maths and
    shapes as :func:`pac_conv2d`; a reference for tests and benchmarks."""
    k = _check_inputs(x, guidance, weight, bias)
    pad = k // 2
    B, C, H, W = x.shape
    cf = guidance.shape[1]
    xu = F.unfold(x, k, padding=pad).view(B, C, k * k, H * W)
    fu = F.unfold(guidance, k, padding=pad).view(B, cf, k * k, H * W)
    centre = guidance.reshape(B, cf, 1, H * W)
    kern = torch.exp(-0.5 * ((fu - centre) ** 2).sum(dim=1, keepdim=True))  # (B, 1, k*k, HW)
    cols = (xu * kern).view(B, C * k * k, H * W)
    out = torch.matmul(weight.reshape(weight.shape[0], C * k * k), cols).view(B, -1, H, W)
    if bias is not None:
        out = out + bias.view(1, -1, 1, 1)
    return out


class PacConv2d(nn.Module):
    """PAC layer with the parameters of ``nn.Conv2d(in_channels, out_channels, kernel_size)``.

    ``weight`` (out, in, k, k) and ``bias`` (out,) are initialised exactly as nn.Conv2d does
    (kaiming_uniform with a = sqrt(5); bias uniform in +-1/sqrt(fan_in)).
    forward(x (B, in, H, W), guidance (B, C_f, H, W)) -> (B, out, H, W).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = True):
        super().__init__()
        if kernel_size % 2 != 1 or kernel_size < 1:
            raise ValueError(f"PacConv2d: kernel_size must be a positive odd number, got {kernel_size}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # the same initialisation as torch.nn.Conv2d.reset_parameters
        nn.init.kaiming_uniform_(self.weight, a=math.sqrt(5))
        if self.bias is not None:
            fan_in = self.in_channels * self.kernel_size * self.kernel_size
            bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor, guidance: torch.Tensor) -> torch.Tensor:
        return pac_conv2d(x, guidance, self.weight, self.bias, self.kernel_size)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"padding=zeros, bias={self.bias is not None}")
