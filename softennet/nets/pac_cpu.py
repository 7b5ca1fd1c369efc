"""The fused CPU kernel of PAC (``pac_cpu.cpp``): built on first use, then loaded from torch's extension cache.

``kernel()`` returns the compiled module, or None where it cannot be built (no C++ compiler or ninja,
a non-x86 machine, ``SOFTENNET_PAC_KERNEL=eager``); callers then use the eager implementation in
``softennet.nets.pac``. The first build takes about a minute and prints one line to stderr; later
processes load the cached library in well under a second. The cache entry's name carries a hash of
the source, the compiler flags and this CPU's feature flags, so differing versions never overwrite
each other and a cached library is never loaded on a CPU it was not compiled for.

Module functions (all tensors contiguous; see the comments in ``pac_cpu.cpp``):
    forward(x, f, w2, bias, k, floor, tile_bytes, min_pixels) -> [out, K]
        x (B, C, H, W), f (B, C_f, H, W) of one dtype (w2's, or float32); w2 (C_out, C*k*k) and bias
        (C_out,) or None of the compute dtype. out (B, C_out, H, W) in the compute dtype, K (B, k*k, H, W)
        in float32 (float64 for float64).
    backward(g, x, f, w2, K, k, need_x, need_f, need_w, tile_bytes, min_pixels) -> [gx, gf, gw2]
        g (B, C_out, H, W) in the compute dtype; gx, gf in x's dtype, gw2 (C_out, C*k*k) in K's dtype.
"""
from __future__ import annotations

import functools
import hashlib
import os
import platform
import sys
import warnings
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("pac_cpu.cpp")
CFLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-fopenmp"]
ENV_SWITCH = "SOFTENNET_PAC_KERNEL"  # "eager" turns the fused kernel off

# Tile size: the k*k weighted slices of one tile (C*k*k x P values) fit in about this many bytes (a
# core's L2 cache), but a tile has at least MIN_TILE_PIXELS pixels, so that the weight, which every
# tile's GEMMs read again, is amortised when the channels are many. Measured in benchmarks/bench_pac.py.
TILE_BYTES = 1 << 20
MIN_TILE_PIXELS = 512


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    return platform.processor()


def _build_name() -> str:
    digest = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(CFLAGS).encode(), _cpu_flags().encode()):
        digest.update(part)
    return f"softennet_pac_cpu_{digest.hexdigest()[:12]}"


def _is_built(cpp_extension, name: str) -> bool:
    try:  # torch's own cache location (a private helper: only used to decide whether to print)
        build_dir = Path(cpp_extension._get_build_directory(name, verbose=False))
    except Exception:
        return False
    return any(build_dir.glob(f"{name}*.so"))


@functools.lru_cache(maxsize=None)
def kernel():
    """The compiled kernel module, or None (with one warning) where it cannot be built."""
    if os.environ.get(ENV_SWITCH, "").lower() == "eager" or platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    from torch.utils import cpp_extension

    name = _build_name()
    if not _is_built(cpp_extension, name):
        print("softennet: building the fused PAC CPU kernel (once per machine, about a minute)",
              file=sys.stderr, flush=True)
    try:
        return cpp_extension.load(name=name, sources=[str(SOURCE)], extra_cflags=CFLAGS,
                                  extra_ldflags=["-fopenmp"], verbose=False)
    except Exception as exc:  # no compiler / ninja, or a failed build: the eager form still works
        warnings.warn(f"softennet: the fused PAC CPU kernel could not be built ({type(exc).__name__}: "
                      f"{str(exc).strip().splitlines()[-1] if str(exc).strip() else exc}); using the eager "
                      f"PAC, which is 2-5x slower on CPU. Set {ENV_SWITCH}=eager to skip this attempt.")
        return None


FUSED_DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)


def available(x: torch.Tensor, compute_dtype: torch.dtype) -> bool:
    """Whether the fused kernel takes this call: a CPU tensor, a supported dtype, a kernel that builds."""
    return x.device.type == "cpu" and compute_dtype in FUSED_DTYPES and kernel() is not None


def _inputs_for(x: torch.Tensor, guidance: torch.Tensor, compute_dtype: torch.dtype):
    """x and guidance as the kernel reads them: contiguous, of one dtype, the compute dtype or float32
    (a float32 input under a lower-precision compute dtype is converted inside, not copied first)."""
    keep = x.dtype == guidance.dtype and x.dtype in (compute_dtype, torch.float32)
    dtype = x.dtype if keep else compute_dtype
    return x.to(dtype).contiguous(), guidance.to(dtype).contiguous()


class _FusedPac(torch.autograd.Function):
    """PAC through the fused kernel. Saves x, the guidance, the weight and the k*k kernel maps (in
    float32: k*k / C_in of an activation), never the k*k weighted slices."""

    @staticmethod
    def forward(ctx, x, guidance, weight, bias, k, compute_dtype, floor):
        w2 = weight.reshape(weight.shape[0], -1).to(compute_dtype).contiguous()
        b = bias.to(compute_dtype) if bias is not None else None
        out, kern = kernel().forward(x, guidance, w2, b, k, floor, TILE_BYTES, MIN_TILE_PIXELS)
        ctx.save_for_backward(x, guidance, w2, kern)
        ctx.k = k
        ctx.weight_meta = (weight.shape, weight.dtype)
        ctx.bias_dtype = bias.dtype if bias is not None else None
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, guidance, w2, kern = ctx.saved_tensors
        need_x, need_f, need_w, need_b = ctx.needs_input_grad[:4]
        g = grad_out.to(w2.dtype).contiguous()
        gx, gf, gw2 = kernel().backward(g, x, guidance, w2, kern, ctx.k, need_x, need_f, need_w,
                                        TILE_BYTES, MIN_TILE_PIXELS)
        shape, dtype = ctx.weight_meta
        grad_w = gw2.view(shape).to(dtype) if need_w else None
        grad_b = g.sum(dim=(0, 2, 3), dtype=torch.float32).to(ctx.bias_dtype) if need_b and ctx.bias_dtype else None
        return gx if need_x else None, gf if need_f else None, grad_w, grad_b, None, None, None


def pac_fused(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
              k: int, compute_dtype: torch.dtype, floor: float) -> torch.Tensor:
    """PAC on CPU through the fused kernel (the caller checked :func:`available` and the shapes).

    x (B, C_in, H, W), guidance (B, C_f, H, W), weight (C_out, C_in, k, k), bias (C_out,) or None
    -> (B, C_out, H, W) in ``compute_dtype``; gradients come back in each input's own dtype."""
    x, guidance = _inputs_for(x, guidance, compute_dtype)
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (x, guidance, weight, bias)):
        return _FusedPac.apply(x, guidance, weight, bias, k, compute_dtype, floor)
    w2 = weight.reshape(weight.shape[0], -1).to(compute_dtype).contiguous()
    b = bias.to(compute_dtype) if bias is not None else None
    return kernel().forward(x, guidance, w2, b, k, floor, TILE_BYTES, MIN_TILE_PIXELS)[0]
