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
from typing import Optional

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


def _build_dir(cpp_extension, name: str) -> Path:
    """Where the library is built and cached: torch's extension cache (``$TORCH_EXTENSIONS_DIR``, a
    private helper of torch's), else the user's cache folder."""
    try:
        build_dir = Path(cpp_extension._get_build_directory(name, verbose=False))
    except Exception:
        build_dir = Path.home() / ".cache" / "softennet" / name
    build_dir.mkdir(parents=True, exist_ok=True)
    return build_dir


def _stable_source(build_dir: Path) -> Path:
    """The source, copied into the build folder. torch's build file records the source's path, and a
    different path (another checkout, a test's copy of the tree, an installed package) rewrites it and
    triggers a full rebuild (about a minute) even for identical code; the copy's path is fixed by the
    build name, which hashes the content."""
    target = build_dir / SOURCE.name
    if not target.is_file() or target.read_bytes() != SOURCE.read_bytes():
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        tmp.write_bytes(SOURCE.read_bytes())
        os.replace(tmp, target)
    return target


@functools.lru_cache(maxsize=None)
def kernel():
    """The compiled kernel module, or None (with one warning) where it cannot be built."""
    if os.environ.get(ENV_SWITCH, "").lower() == "eager" or platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    from torch.utils import cpp_extension

    name = _build_name()
    try:
        build_dir = _build_dir(cpp_extension, name)
        if not any(build_dir.glob(f"{name}*.so")):
            print("softennet: building the fused PAC CPU kernel (once per machine, about a minute)",
                  file=sys.stderr, flush=True)
        return cpp_extension.load(name=name, sources=[str(_stable_source(build_dir))], extra_cflags=CFLAGS,
                                  extra_ldflags=["-fopenmp"], build_directory=str(build_dir), verbose=False)
    except Exception as exc:  # no compiler / ninja, or a failed build: the eager form still works
        warnings.warn(f"softennet: the fused PAC CPU kernel could not be built ({type(exc).__name__}: "
                      f"{str(exc).strip().splitlines()[-1] if str(exc).strip() else exc}); using the eager "
                      f"PAC, which is 2-5x slower on CPU. Set {ENV_SWITCH}=eager to skip this attempt.")
        return None


FUSED_DTYPES = (torch.float32, torch.float64, torch.bfloat16, torch.float16)


@torch.compiler.assume_constant_result
def kernel_available() -> bool:
    """Whether the fused kernel is built and loaded here (a constant to torch.compile: the build is
    attempted before tracing, never traced)."""
    return kernel() is not None


def available(x: torch.Tensor, compute_dtype: torch.dtype) -> bool:
    """Whether the fused kernel takes this call: a CPU tensor, a supported dtype, a kernel that builds."""
    return x.device.type == "cpu" and compute_dtype in FUSED_DTYPES and kernel_available()


def _inputs_for(x: torch.Tensor, guidance: torch.Tensor, compute_dtype: torch.dtype):
    """x and guidance as the kernel reads them: contiguous, of one dtype, the compute dtype or float32
    (a float32 input under a lower-precision compute dtype is converted inside, not copied first)."""
    keep = x.dtype == guidance.dtype and x.dtype in (compute_dtype, torch.float32)
    dtype = x.dtype if keep else compute_dtype
    return x.to(dtype).contiguous(), guidance.to(dtype).contiguous()


# The kernel as torch.library custom ops (``softennet::pac_forward`` / ``softennet::pac_backward``),
# with fake (shape-only) implementations and autograd, so that torch.compile traces PAC as one opaque
# node instead of breaking the graph there; eager calls go through the same ops.


def _kernel_dtype(compute_dtype: torch.dtype) -> torch.dtype:
    """The dtype of the kernel maps K (and of the weight gradient): the compute dtype's math type."""
    return torch.float64 if compute_dtype == torch.float64 else torch.float32


def _weight_for(weight: torch.Tensor, bias: Optional[torch.Tensor], compute_dtype: torch.dtype):
    """The weight as the kernel reads it, (C_out, C_in*k*k) contiguous, and the bias, in ``compute_dtype``."""
    w2 = weight.reshape(weight.shape[0], -1).to(compute_dtype).contiguous()
    return w2, (bias.to(compute_dtype) if bias is not None else None)


@torch.library.custom_op("softennet::pac_forward", mutates_args=(), device_types="cpu")
def pac_forward_op(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor],
                   k: int, floor: float, compute_dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """x (B, C, H, W) and guidance (B, C_f, H, W), contiguous, of one dtype (``compute_dtype`` or
    float32); weight (C_out, C, k, k) and bias (C_out,) or None in any dtype -> out (B, C_out, H, W) in
    ``compute_dtype`` and the kernel maps K (B, k*k, H, W) in its math type (float32; float64 for
    float64)."""
    w2, b = _weight_for(weight, bias, compute_dtype)
    out, kern = kernel().forward(x, guidance, w2, b, k, floor, TILE_BYTES, MIN_TILE_PIXELS)
    return out, kern


@pac_forward_op.register_fake
def _pac_forward_fake(x, guidance, weight, bias, k, floor, compute_dtype):
    B, _, H, W = x.shape
    return (x.new_empty((B, weight.shape[0], H, W), dtype=compute_dtype),
            x.new_empty((B, k * k, H, W), dtype=_kernel_dtype(compute_dtype)))


@torch.library.custom_op("softennet::pac_backward", mutates_args=(), device_types="cpu")
def pac_backward_op(g: torch.Tensor, x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor,
                    kern: torch.Tensor, k: int, compute_dtype: torch.dtype, need_x: bool, need_f: bool,
                    need_w: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """g (B, C_out, H, W) contiguous in ``compute_dtype``; x, guidance, weight, kern as
    :func:`pac_forward_op` took and gave them -> (gx like x, gf like guidance, gw like weight); an
    empty tensor (0,) where a gradient is not asked for (a custom op returns tensors, never None)."""
    w2, _ = _weight_for(weight, None, compute_dtype)
    gx, gf, gw2 = kernel().backward(g, x, guidance, w2, kern, k, need_x, need_f, need_w,
                                    TILE_BYTES, MIN_TILE_PIXELS)
    return (gx if need_x else x.new_empty(0), gf if need_f else guidance.new_empty(0),
            gw2.view(weight.shape).to(weight.dtype) if need_w else weight.new_empty(0))


@pac_backward_op.register_fake
def _pac_backward_fake(g, x, guidance, weight, kern, k, compute_dtype, need_x, need_f, need_w):
    return (torch.empty_like(x) if need_x else x.new_empty(0),
            torch.empty_like(guidance) if need_f else guidance.new_empty(0),
            torch.empty_like(weight) if need_w else weight.new_empty(0))


def _pac_setup_context(ctx, inputs, output) -> None:
    """Saves x, the guidance, the weight and the k*k kernel maps (k*k / C_in of an activation), never
    the k*k weighted slices."""
    x, guidance, weight, bias, k, _floor, compute_dtype = inputs
    ctx.save_for_backward(x, guidance, weight, output[1])
    ctx.mark_non_differentiable(output[1])
    ctx.k, ctx.compute_dtype = k, compute_dtype
    ctx.bias_dtype = bias.dtype if bias is not None else None


def _pac_backward(ctx, grad_out, _grad_kern):
    x, guidance, weight, kern = ctx.saved_tensors
    need_x, need_f, need_w, need_b = ctx.needs_input_grad[:4]
    g = grad_out.to(ctx.compute_dtype).contiguous()
    gx, gf, gw = pac_backward_op(g, x, guidance, weight, kern, ctx.k, ctx.compute_dtype, need_x, need_f, need_w)
    grad_b = (g.sum(dim=(0, 2, 3), dtype=torch.float32).to(ctx.bias_dtype)
              if need_b and ctx.bias_dtype is not None else None)
    return gx if need_x else None, gf if need_f else None, gw if need_w else None, grad_b, None, None, None


pac_forward_op.register_autograd(_pac_backward, setup_context=_pac_setup_context)


def pac_fused(x: torch.Tensor, guidance: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
              k: int, compute_dtype: torch.dtype, floor: float) -> torch.Tensor:
    """PAC on CPU through the fused kernel (the caller checked :func:`available` and the shapes).

    x (B, C_in, H, W), guidance (B, C_f, H, W), weight (C_out, C_in, k, k), bias (C_out,) or None
    -> (B, C_out, H, W) in ``compute_dtype``; gradients come back in each input's own dtype."""
    x, guidance = _inputs_for(x, guidance, compute_dtype)
    return pac_forward_op(x, guidance, weight, bias, k, floor, compute_dtype)[0]
