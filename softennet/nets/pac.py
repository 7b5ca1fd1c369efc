"""Pixel-adaptive convolution (PAC; Su et al., CVPR 2019) in an export-friendly form.

    out_i = sum_j K(f_i, f_j) W[p_i - p_j] x_j + b,    K(f_i, f_j) = exp(-0.5 * |f_i - f_j|^2)

(K values below ``KERNEL_FLOOR`` = 1e-12 are taken as 0: see the constant.)

``x`` is the input (B, C_in, H, W), ``f`` the guidance (B, C_f, H, W) with the same H, W and any
channel count. The squared distance is summed over the guidance channels, so one kernel per pixel
pair is shared by all input and output channels. The kernel is NOT normalised: as the guidance goes to
0, K -> 1 and PAC becomes exactly ``F.conv2d(x, W, b, padding=k//2)`` (the reason PAC-alpha starts
small in SoftEnNet).

Padding: zero padding of both ``x`` and ``f`` by ``k // 2`` ("same" output size, stride 1, dilation 1).
Because padded ``x`` is zero, the value of the padded guidance never reaches the output; padding it
the same way only keeps the shifted slices aligned.

Export forms (what ONNX export records):

- ``pac_conv2d_slices`` (TorchScript tracing): take the k^2 shifted slices of padded ``x`` and ``f``,
  weight each slice of ``x`` by its kernel, concatenate the k^2 weighted slices along channels
  (offset-major), and apply one 1x1 convolution whose weight is the (out, in, k, k) weight permuted
  to (out, k, k, in) and reshaped from its own parameter shape. Only slicing, exp, mul, cat and conv:
  it traces to ONNX (opset >= 11) with dynamic batch/size and runs in onnxruntime.
- ``pac_conv2d_fold`` (torch.export, the default ONNX exporter; opset >= 18, fixed H and W): the same
  sum scattered instead of gathered, so that ``x`` is never sliced. With s_o the offset of tap o and
  o' its mirror (s_o' = -s_o), out(p) = sum_o K_o(p) W_o x(p + s_o) = sum_o V_o(p - s_o) where
  V_o(q) = K_o(q) (W_o' x)(q) (the kernel is symmetric: K_o'(q + s_o) = K_o(q)). So one matrix
  product gives every W_o' x (k^2 C_out channels), one broadcast multiply weights them by the kernel
  maps, and ``Col2Im`` (``F.fold``) adds the k^2 shifted maps. The kernel maps are computed in a
  padded-row layout (the padded guidance flattened per channel, where a shift is a contiguous window),
  half of them from the other half by symmetry. In onnxruntime this graph avoids the k^2 strided
  slices and the channel concatenation of the slice form (docs/inference.md has the profile).

Training form (``pac_conv2d`` outside tracing): the same sum with a hand-written backward that
recomputes the slices, so autograd keeps x, f, the weight and the k^2 kernel maps instead of k^2
copies of the activation. On CPU it is the fused kernel of ``softennet.nets.pac_cpu`` (C++, built on
first use: tiles of pixels whose k^2 weighted slices stay in cache, one GEMM per tile; float32,
float64, bfloat16 and float16), registered as the custom ops ``softennet::pac_forward`` /
``softennet::pac_backward`` so that torch.compile (``train.compile``) keeps it in its graph.
Elsewhere (CUDA, or where that kernel cannot be built) it is the eager form below (under
torch.compile there, the scatter form ``pac_conv2d_fold``, whose passes inductor fuses): maps
larger than 32 pixels go offset by offset through one slice-sized buffer; tiny maps put all slices
in one buffer for one GEMM; kernels are computed once per symmetric pair of offsets.
Costs are in benchmarks/bench_pac.py.
``pac_conv2d_unfold`` is the naive ``F.unfold`` formulation, a reference for tests and benchmarks.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from softennet.nets import pac_cpu


# Kernel values below this are set to 0 (in both forms). They are far below float32 resolution next
# to the centre weight K = 1, and products with them would reach the denormal range, whose arithmetic
# is ~100x slower on x86 CPUs (seen with 64-channel random guidance: K ~ exp(-64)).
KERNEL_FLOOR = 1e-12

# Maps of at most this many pixels (per image) whose k^2 weighted slices fit in COLUMNS_MAX_BYTES are
# computed with all slices in one buffer and one GEMM; larger ones offset by offset with one
# slice-sized buffer. Measured on CPU (benchmarks/bench_pac.py shapes, batch 4-16): offset by offset
# wins from 8x8 up (its per-image GEMMs get wide enough, and big fresh buffers are slow to fault in);
# the single GEMM wins at 4x4 (1.6x).
COLUMNS_MAX_PIXELS = 32
COLUMNS_MAX_BYTES = 32 * 2**20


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


def _resolve_k(x, guidance, weight, bias, kernel_size) -> int:
    if torch.jit.is_tracing() and kernel_size is not None:
        return kernel_size  # shapes are tensors under tracing: keep k a constant, skip the checks
    k = _check_inputs(x, guidance, weight, bias)
    if kernel_size is not None and kernel_size != k:
        raise ValueError(f"pac_conv2d: kernel_size={kernel_size} but weight has k={k}")
    return k


def pac_conv2d_slices(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
                      bias: torch.Tensor | None = None, kernel_size: int | None = None) -> torch.Tensor:
    """PAC in the shifted-slice form, what TorchScript tracing records (the module docstring).

    Autograd through it holds the k^2 weighted slices (k^2 times the activation).

    Args:
        x: (B, C_in, H, W) float input.
        guidance: (B, C_f, H, W) guidance of the same H, W.
        weight: (C_out, C_in, k, k), k odd; bias: (C_out,) or None.
        kernel_size: k again (optional): keeps it a Python constant under ONNX tracing.

    Returns:
        (B, C_out, H, W), the dtype of ``x``.

    Example:
        >>> x, w = torch.rand(1, 2, 5, 5), torch.rand(3, 2, 3, 3)
        >>> out = pac_conv2d_slices(x, torch.zeros(1, 4, 5, 5), w)  # zero guidance: a convolution
        >>> out.shape, torch.allclose(out, F.conv2d(x, w, padding=1), atol=1e-6)
        (torch.Size([1, 3, 5, 5]), True)
    """
    k = _resolve_k(x, guidance, weight, bias, kernel_size)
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
            kern = kern * (kern >= KERNEL_FLOOR).to(kern.dtype)
            slices.append(xp[:, :, dy:dy + H, dx:dx + W] * kern)
    stacked = torch.cat(slices, dim=1)  # (B, k*k*C_in, H, W), offset-major
    c_out, c_in, kh, kw = weight.shape
    w1x1 = weight.permute(0, 2, 3, 1).reshape(c_out, kh * kw * c_in, 1, 1)
    return F.conv2d(stacked, w1x1, bias)


def _kernel_maps_rows(guidance: torch.Tensor, k: int) -> torch.Tensor:
    """Kernel maps (B, k*k, H, W), offset-major as in :func:`_kernels`, for the export form.

    The guidance is zero-padded and flattened per channel (rows of W + 2p values), so a shift by
    (dy, dx) is the window starting at dy * (W + 2p) + dx; the last p columns of each output row are
    discarded at the end. Only the first half of the offsets is computed: the mirrored map is the same
    map read |shift| values further on (the windows run that much longer for it).
    """
    p, kk = k // 2, k * k
    H, W = guidance.shape[-2:]
    row = W + 2 * p
    n = H * row
    longest = p * row + p  # the largest mirror shift
    # p + 1 rows below: the longest window ends at (H + 2p) * row + 2p < (H + 2p + 1) * row
    flat = F.pad(guidance, (p, p, p, p + 1)).flatten(2)
    centre = p * row + p
    f_centre = flat[:, :, centre:centre + n + longest]
    maps: list[torch.Tensor | None] = [None] * kk
    maps[kk // 2] = torch.ones_like(f_centre[:, :1, :n])
    for o in range(kk // 2):
        dy, dx = divmod(o, k)
        start = dy * row + dx
        diff = flat[:, :, start:start + n + longest] - f_centre
        kern = torch.exp(-0.5 * (diff * diff).sum(dim=1, keepdim=True))
        kern = torch.where(kern >= KERNEL_FLOOR, kern, torch.zeros((), dtype=kern.dtype))
        maps[o] = kern[:, :, :n]
        shift = centre - start
        maps[kk - 1 - o] = kern[:, :, shift:shift + n]
    return torch.cat(maps, dim=1).unflatten(2, (H, row))[..., :W]


def pac_conv2d_fold(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
                    bias: torch.Tensor | None = None, kernel_size: int | None = None) -> torch.Tensor:
    """PAC in the scatter form torch.export records for ONNX (see the module doc; ``Col2Im``, opset 18).

    Args:
        x: (B, C_in, H, W) float input; H and W must be fixed numbers (not symbolic) when exporting.
        guidance: (B, C_f, H, W) guidance of the same H, W.
        weight: (C_out, C_in, k, k), k odd; bias: (C_out,) or None.
        kernel_size: k again (optional).

    Returns:
        (B, C_out, H, W), the dtype of ``x``.

    Example:
        >>> x, f, w = torch.rand(1, 2, 5, 5), torch.rand(1, 4, 5, 5), torch.rand(3, 2, 3, 3)
        >>> torch.allclose(pac_conv2d_fold(x, f, w), pac_conv2d_slices(x, f, w), atol=1e-5)
        True
    """
    k = _resolve_k(x, guidance, weight, bias, kernel_size)
    p, kk = k // 2, k * k
    H, W = x.shape[-2:]
    c_out, c_in = weight.shape[:2]
    kern = _kernel_maps_rows(guidance, k).flatten(2).unsqueeze(1)  # (B, 1, k*k, H*W)
    # row (c, o) of the product is W_o' x: the spatially flipped weight, tap-major per output channel
    w_taps = weight.flip(-2, -1).permute(0, 2, 3, 1).reshape(c_out * kk, c_in)
    taps = torch.matmul(w_taps, x.flatten(2)).unflatten(1, (c_out, kk))  # (B, C_out, k*k, H*W)
    out = F.fold((taps * kern).flatten(1, 2), (H, W), k, padding=p)
    return out if bias is None else out + bias.view(1, -1, 1, 1)


def _offsets(k: int):
    return [(dy, dx) for dy in range(k) for dx in range(k)]


def _kernels(guidance: torch.Tensor, fp: torch.Tensor, k: int) -> torch.Tensor:
    """Kernel maps (B, k*k, H, W), offset-major: [:, dy*k + dx] is K(f_p, f_{p+s}), s = (dy, dx) - k//2.

    K is symmetric, so only the first half of the offsets is computed; the mirrored offset -s is the
    same map shifted by s: K_{-s}(p) = K_s(p - s). Where p - s falls outside the image the value is 0,
    which is harmless because the x it multiplies is zero padding there.
    """
    B, cf, H, W = guidance.shape
    kk, pad = k * k, k // 2
    kern = guidance.new_empty(B, kk, H, W)
    kern[:, kk // 2] = 1.0
    fbuf = torch.empty_like(guidance)
    for o, (dy, dx) in enumerate(_offsets(k)[:kk // 2]):
        d = torch.sub(fp[:, :, dy:dy + H, dx:dx + W], guidance, out=fbuf).square_().sum(dim=1)
        ko = torch.exp(d.mul_(-0.5), out=kern[:, o])
        ko.mul_(ko >= KERNEL_FLOOR)
        mdy, mdx = k - 1 - dy, k - 1 - dx  # the mirrored offset
        kern[:, kk - 1 - o] = F.pad(ko, (pad, pad, pad, pad))[:, mdy:mdy + H, mdx:mdx + W]
    return kern


def _columns(xp: torch.Tensor, kern: torch.Tensor, k: int, H: int, W: int) -> torch.Tensor:
    """The k^2 weighted slices as one (k*k, C, B, H, W) tensor: [o] = (x_shift_o * K_o), channels first
    so that one GEMM over all offsets, pixels and images applies the weight."""
    B, C = xp.shape[:2]
    cols = xp.new_empty(k * k, C, B, H, W)
    for o, (dy, dx) in enumerate(_offsets(k)):
        xs = xp[:, :, dy:dy + H, dx:dx + W].transpose(0, 1)
        torch.mul(xs, kern[:, o].unsqueeze(0), out=cols[o])
    return cols


def _use_columns(x: torch.Tensor, k: int) -> bool:
    return (x.shape[-1] * x.shape[-2] <= COLUMNS_MAX_PIXELS
            and x.numel() * k * k * x.element_size() <= COLUMNS_MAX_BYTES)


def _fused_forward(x, guidance, weight, bias, k):
    """PAC without autograd. Returns out (B, C_out, H, W), the kernels K (B, k*k, H, W), the
    zero-padded x and guidance, and the tap-major weight (k, k, C_out, C_in).

    Small inputs: all weighted slices in one buffer and one GEMM (:func:`_columns`). Large inputs:
    offset by offset, out += W[:, :, dy, dx] @ (x_shift * K_shift), with one (B, C, H, W) scratch
    buffer instead of k^2 of them (large fresh buffers are slow to fault in and hold memory).
    """
    B, C, H, W = x.shape
    c_out = weight.shape[0]
    pad = k // 2
    xp = F.pad(x, (pad, pad, pad, pad))
    fp = F.pad(guidance, (pad, pad, pad, pad))
    kern = _kernels(guidance, fp, k)
    taps = weight.permute(2, 3, 0, 1).contiguous()  # (k, k, C_out, C_in): each tap BLAS-contiguous
    if _use_columns(x, k):
        cols = _columns(xp, kern, k, H, W).view(k * k * C, B * H * W)
        w2 = taps.permute(2, 0, 1, 3).reshape(c_out, k * k * C)  # offset-major, like the columns
        out = torch.mm(w2, cols) if bias is None else torch.addmm(bias.unsqueeze(1), w2, cols)
        return out.view(c_out, B, H, W).transpose(0, 1).contiguous(), kern, xp, fp, taps
    out = x.new_zeros(B, c_out, H * W) if bias is None else bias.view(1, c_out, 1).expand(B, c_out, H * W).clone()
    buf = x.new_empty(B, C, H, W)
    for o, (dy, dx) in enumerate(_offsets(k)):
        if dy == pad and dx == pad:
            y = x
        else:
            y = torch.mul(xp[:, :, dy:dy + H, dx:dx + W], kern[:, o:o + 1], out=buf)
        out.baddbmm_(taps[dy, dx].expand(B, c_out, C), y.reshape(B, C, H * W))
    return out.view(B, c_out, H, W), kern, xp, fp, taps


def _backward_columns(g, xp, taps, kern, k, need_x, need_f, need_w):
    """x-side gradients, all offsets in one GEMM each. Returns (grad_xp, t, grad_w) (None where not needed)."""
    B, c_out, H, W = g.shape
    C, kk = xp.shape[1], k * k
    gt = g.transpose(0, 1).reshape(c_out, B * H * W)
    cols = _columns(xp, kern, k, H, W)
    w2 = taps.permute(2, 0, 1, 3).reshape(c_out, kk * C)
    grad_w = grad_xp = t = None
    if need_w:
        grad_w = torch.mm(gt, cols.view(kk * C, -1).t()).view(c_out, k, k, C).permute(0, 3, 1, 2).contiguous()
    if need_x or need_f:
        dcols = torch.mm(w2.t(), gt).view(kk, C, B, H, W)  # dL/d(x_shift * K)
        if need_f:  # sum_c dL/d(x_s K) * x_s K = dL/dK * K
            t = (dcols * cols).sum(dim=1).transpose(0, 1)
        if need_x:
            grad_xp = torch.zeros_like(xp)
            for o, (dy, dx) in enumerate(_offsets(k)):
                grad_xp[:, :, dy:dy + H, dx:dx + W].addcmul_(dcols[o].transpose(0, 1), kern[:, o:o + 1])
    return grad_xp, t, grad_w


def _backward_taps(g, xp, taps, kern, k, need_x, need_f, need_w):
    """x-side gradients offset by offset (large inputs). Same returns as :func:`_backward_columns`."""
    B, c_out, H, W = g.shape
    C, kk, pad = xp.shape[1], k * k, k // 2
    x = xp[:, :, pad:pad + H, pad:pad + W]
    g = g.contiguous().view(B, c_out, H * W)
    grad_xp = torch.zeros_like(xp) if need_x else None
    t = xp.new_zeros(B, kk, H, W) if need_f else None
    ybuf = xp.new_empty(B, C, H, W)
    dybuf = xp.new_empty(B, C, H * W)
    gw = xp.new_empty(k, k, c_out, C) if need_w else None
    for o, (dy, dx) in enumerate(_offsets(k)):
        centre = o == kk // 2
        xs = xp[:, :, dy:dy + H, dx:dx + W]
        ko = kern[:, o:o + 1]
        if need_w:
            y = torch.mul(xs, ko, out=ybuf) if not centre else ybuf.copy_(x)
            gw[dy, dx] = torch.bmm(g, y.reshape(B, C, H * W).transpose(1, 2)).sum(0)
        if not (need_x or (need_f and not centre)):
            continue
        # dL/d(x_shift * K) = W_o^T g
        dy_o = torch.bmm(taps[dy, dx].t().expand(B, C, c_out), g, out=dybuf).view(B, C, H, W)
        if need_x:
            grad_xp[:, :, dy:dy + H, dx:dx + W].addcmul_(dy_o, ko)
        if need_f and not centre:
            torch.mul(dy_o, xs, out=ybuf)
            torch.sum(ybuf, dim=1, out=t[:, o]).mul_(kern[:, o])
    grad_w = gw.permute(2, 3, 0, 1).contiguous() if need_w else None
    return grad_xp, t, grad_w


class _PacFunction(torch.autograd.Function):
    """PAC with a hand-written backward that recomputes the shifted slices instead of storing them:
    it saves the padded x and guidance, the weight (tap-major) and the k^2 kernel maps (k^2 / C_in of
    an activation)."""

    @staticmethod
    def forward(ctx, x, guidance, weight, bias, k):
        out, kern, xp, fp, taps = _fused_forward(x, guidance, weight, bias, k)
        ctx.save_for_backward(xp, fp, taps, kern)
        ctx.k = k
        ctx.has_bias = bias is not None
        ctx.columns = _use_columns(x, k)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        xp, fp, taps, kern = ctx.saved_tensors
        k = ctx.k
        need_x, need_f, need_w, need_b = ctx.needs_input_grad[:4]
        B, c_out, H, W = grad_out.shape
        kk, pad = k * k, k // 2
        x_side = _backward_columns if ctx.columns else _backward_taps
        # t[:, o] = dL/dK_o * K_o, the kernel's share of the gradient (one channel per offset)
        grad_xp, t, grad_w = x_side(grad_out, xp, taps, kern, k, need_x, need_f, need_w)
        grad_f = None
        if need_f:
            # K_o(p) and K_{-o}(p + s) are one kernel (the pair p, p + s): add their shares, then
            # K = exp(-0.5 |f_{p+s} - f_p|^2) gives dL/df_{p+s} = -t (f_{p+s} - f_p), dL/df_p = +t (...)
            guidance = fp[:, :, pad:pad + H, pad:pad + W]
            grad_fp = torch.zeros_like(fp)
            grad_f = torch.zeros_like(guidance, memory_format=torch.contiguous_format)
            fbuf = torch.empty_like(grad_f)
            for o, (dy, dx) in enumerate(_offsets(k)[:kk // 2]):
                t_mirror = F.pad(t[:, kk - 1 - o], (pad, pad, pad, pad))[:, dy:dy + H, dx:dx + W]
                to = (t[:, o] + t_mirror).unsqueeze(1)
                diff = torch.sub(fp[:, :, dy:dy + H, dx:dx + W], guidance, out=fbuf)
                grad_fp[:, :, dy:dy + H, dx:dx + W].addcmul_(diff, to, value=-1.0)
                grad_f.addcmul_(diff, to)
            grad_f += grad_fp[:, :, pad:pad + H, pad:pad + W]
        grad_x = grad_xp[:, :, pad:pad + H, pad:pad + W] if need_x else None
        grad_b = grad_out.sum(dim=(0, 2, 3)) if (need_b and ctx.has_bias) else None
        return grad_x, grad_f, grad_w, grad_b, None


def _exporting() -> bool:
    """True under TorchScript tracing/scripting and under torch.export (ONNX dynamo=True), not under
    torch.compile, which trains through the fused kernel's custom op."""
    return torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_exporting()


def _export_form():
    """The export form for the tracer at work: the scatter form under torch.export, the slice form
    under TorchScript (whose tracer records sizes as tensors, which ``Col2Im`` cannot take)."""
    if torch.compiler.is_exporting() and not (torch.jit.is_tracing() or torch.jit.is_scripting()):
        return pac_conv2d_fold
    return pac_conv2d_slices


def pac_conv2d(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
               bias: torch.Tensor | None = None, kernel_size: int | None = None) -> torch.Tensor:
    """Pixel-adaptive convolution (stride 1, "same" zero padding).

    Args:
        x: (B, C_in, H, W) float input (float32, float64, bfloat16 or float16).
        guidance: (B, C_f, H, W) guidance of the same H, W.
        weight: (C_out, C_in, k, k), k odd; bias: (C_out,) or None.
        kernel_size: k again (optional): keeps it a Python constant under tracing.

    Returns:
        (B, C_out, H, W), the promoted dtype of ``x`` and ``weight`` (under autocast: its dtype).

    Example:
        >>> x, f, w = torch.rand(2, 2, 6, 6), torch.rand(2, 3, 6, 6), torch.rand(4, 2, 3, 3)
        >>> out = pac_conv2d(x, f, w, torch.zeros(4))
        >>> out.shape, torch.allclose(out, pac_conv2d_unfold(x, f, w), atol=1e-5)
        (torch.Size([2, 4, 6, 6]), True)

    Under TorchScript (tracing or scripting) this is :func:`pac_conv2d_slices`, under torch.export
    :func:`pac_conv2d_fold` (the export forms); otherwise the same maths through a memory-lean
    autograd function (the k^2 slices are recomputed in backward rather than stored): the fused
    kernel on CPU (a ``torch.library`` custom op, which torch.compile keeps as one node of its graph),
    the eager form elsewhere (under torch.compile there, :func:`pac_conv2d_fold`, which inductor fuses). The forms agree to float rounding. Under
    autocast the layer runs in the autocast dtype, like a convolution (its output has that dtype; on
    CPU float32 inputs are converted inside the kernel and their gradients come back in float32).
    """
    if _exporting():
        return _export_form()(x, guidance, weight, bias, kernel_size)
    k = _resolve_k(x, guidance, weight, bias, kernel_size)
    device_type = x.device.type
    if torch.is_autocast_enabled(device_type):
        # autocast would treat the ops inside differently (exp in float32, in-place GEMMs untouched):
        # run the whole layer in the autocast dtype, like a convolution, with autocast off inside
        dtype = torch.get_autocast_dtype(device_type)
    else:
        dtype = torch.promote_types(x.dtype, weight.dtype)
    if pac_cpu.available(x, dtype):
        with torch.autocast(device_type, enabled=False):
            return pac_cpu.pac_fused(x, guidance, weight, bias, k, dtype, KERNEL_FLOOR)
    x, guidance, weight = x.to(dtype).contiguous(), guidance.to(dtype).contiguous(), weight.to(dtype)
    bias = bias.to(dtype) if bias is not None else None
    with torch.autocast(device_type, enabled=False):
        if torch.compiler.is_compiling():  # no fused kernel here: inductor fuses the scatter form's passes
            return pac_conv2d_fold(x, guidance, weight, bias, k)
        if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (x, guidance, weight, bias)):
            return _PacFunction.apply(x, guidance, weight, bias, k)
        return _fused_forward(x, guidance, weight, bias, k)[0]


def pac_conv2d_unfold(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
                      bias: torch.Tensor | None = None) -> torch.Tensor:
    """Naive PAC through ``F.unfold`` (holds k^2 copies of x and of the guidance); a reference for
    tests and benchmarks.

    Args:
        x: (B, C_in, H, W) float input; guidance: (B, C_f, H, W).
        weight: (C_out, C_in, k, k), k odd; bias: (C_out,) or None.

    Returns:
        (B, C_out, H, W), the dtype of ``x``: :func:`pac_conv2d`'s maths and shapes.

    Example:
        >>> pac_conv2d_unfold(torch.ones(1, 1, 3, 3), torch.zeros(1, 1, 3, 3), torch.ones(1, 1, 3, 3))[0, 0].tolist()
        [[4.0, 6.0, 4.0], [6.0, 9.0, 6.0], [4.0, 6.0, 4.0]]
    """
    k = _check_inputs(x, guidance, weight, bias)
    pad = k // 2
    B, C, H, W = x.shape
    cf = guidance.shape[1]
    xu = F.unfold(x, k, padding=pad).view(B, C, k * k, H * W)
    fu = F.unfold(guidance, k, padding=pad).view(B, cf, k * k, H * W)
    centre = guidance.reshape(B, cf, 1, H * W)
    kern = torch.exp(-0.5 * ((fu - centre) ** 2).sum(dim=1, keepdim=True))  # (B, 1, k*k, HW)
    kern = kern * (kern >= KERNEL_FLOOR).to(kern.dtype)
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
