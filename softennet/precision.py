"""Training precision: which autocast dtype the networks run in, and what this machine offers.

``train.precision`` is one of :data:`PRECISIONS`:

- ``fp32``: no autocast.
- ``bf16``: the networks under ``torch.autocast(dtype=torch.bfloat16)`` (CPU or CUDA); no gradient
  scaler (bfloat16 has float32's exponent range, so gradients do not underflow).
- ``fp16``: the networks under float16 autocast with a gradient scaler; CUDA only (CPUs have no fast
  float16 path worth the scaler; asking for it on a CPU is an error, not a silent fallback).
- ``auto``: bf16 on a CPU with native bfloat16 instructions (x86 ``avx512_bf16`` or ``amx_bf16``,
  ARM ``bf16`` / ``sve_bf16``) and on a CUDA device that supports it
  (``torch.cuda.is_bf16_supported()``), fp16 with the scaler on an older CUDA device, fp32 otherwise.

Only the networks run in reduced precision: view synthesis, the losses, the task weights, the
optimiser state and evaluation stay in float32 (the trainer casts the networks' outputs to float32
before the losses). The resolved choice is recorded in ``env.json`` (``precision``) and in the
checkpoint metadata, and a resumed ``auto`` run keeps the precision it started with.

:func:`cpu_features` reads the instruction-set flags that matter for numerics without importing
torch when torch is absent (``/proc/cpuinfo``), so ``env.json`` can record them everywhere.
"""
from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass
from typing import Any, Iterator, Mapping, Optional

from softennet.errors import UserError

PRECISIONS = ("fp32", "bf16", "fp16", "auto")
# instruction sets relevant to numerics, as torch.cpu.get_capabilities names them
CPU_NUMERIC_FEATURES = ("avx2", "fma3", "f16c", "avx512_f", "avx512_vnni", "avx512_bf16", "avx512_fp16",
                        "amx_tile", "amx_bf16", "amx_int8", "amx_fp16", "neon", "bf16", "sve", "sve_bf16")
# /proc/cpuinfo spells a few of them differently
_PROC_NAMES = {"avx512_f": "avx512f", "fma3": "fma", "neon": "asimd", "bf16": "bf16", "sve_bf16": "svebf16"}
CPU_BF16_FEATURES = ("avx512_bf16", "amx_bf16", "bf16", "sve_bf16")


class PrecisionError(UserError, ValueError):
    """A ``train.precision`` that this device cannot run; the message names the key and the options."""


@dataclass(frozen=True)
class Precision:
    """A resolved precision: ``name`` fp32 | bf16 | fp16, the ``requested`` value, ``reason`` in words."""

    name: str
    requested: str
    reason: str

    @property
    def dtype(self):
        """The autocast dtype, or None for fp32."""
        import torch

        return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[self.name]

    @property
    def uses_scaler(self) -> bool:
        """Whether gradients go through a GradScaler (float16 only)."""
        return self.name == "fp16"

    def to_dict(self) -> dict:
        return asdict(self)


def _proc_cpuinfo_flags(path: str = "/proc/cpuinfo") -> set[str]:
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def cpu_features() -> dict[str, bool]:
    """``{feature: bool}`` for :data:`CPU_NUMERIC_FEATURES`: torch's runtime CPU detection
    (``torch.cpu.get_capabilities``) where available, else the kernel's ``/proc/cpuinfo`` flags."""
    caps: Optional[Mapping[str, Any]] = None
    try:
        import torch

        caps = torch.cpu.get_capabilities()
    except (ImportError, AttributeError, RuntimeError):
        caps = None
    if caps is not None:
        return {name: bool(caps.get(name, False)) for name in CPU_NUMERIC_FEATURES}
    flags = _proc_cpuinfo_flags()
    return {name: _PROC_NAMES.get(name, name) in flags for name in CPU_NUMERIC_FEATURES}


def cpu_has_native_bf16(features: Optional[Mapping[str, bool]] = None) -> bool:
    """Whether the CPU executes bfloat16 arithmetic natively (``features``: as :func:`cpu_features`)."""
    features = cpu_features() if features is None else features
    return any(features.get(name, False) for name in CPU_BF16_FEATURES)


def resolve_precision(requested: str, device_type: str, *, cpu_bf16: Optional[bool] = None,
                      cuda_bf16: Optional[bool] = None) -> Precision:
    """The precision ``requested`` (one of :data:`PRECISIONS`) means on a ``device_type`` ("cpu" | "cuda").

    ``cpu_bf16`` / ``cuda_bf16``: whether the device has native bfloat16 (None: ask this machine;
    tests pass them to check the selection rule for hardware they do not have).

    Raises:
        PrecisionError: an unknown value, fp16 on a CPU, or bf16 on a CUDA device without it.
    """
    if requested not in PRECISIONS:
        raise PrecisionError(f"train.precision: expected one of {', '.join(PRECISIONS)}, got {requested!r}")
    if device_type not in ("cpu", "cuda"):
        raise PrecisionError(f"train.precision: unknown device type {device_type!r} (expected cpu or cuda)")
    if device_type == "cuda" and cuda_bf16 is None:
        import torch

        cuda_bf16 = bool(torch.cuda.is_bf16_supported())
    if device_type == "cpu" and cpu_bf16 is None:
        cpu_bf16 = cpu_has_native_bf16()
    native_bf16 = cuda_bf16 if device_type == "cuda" else cpu_bf16
    if requested == "fp32":
        return Precision("fp32", requested, "asked for")
    if requested == "fp16":
        if device_type != "cuda":
            raise PrecisionError("train.precision: fp16 needs a CUDA device (float16 autocast with a gradient "
                                 "scaler); on a CPU use bf16, auto or fp32")
        return Precision("fp16", requested, "asked for; gradients through a GradScaler")
    if requested == "bf16":
        if device_type == "cuda" and not native_bf16:
            raise PrecisionError("train.precision: bf16 asked for but this CUDA device does not support "
                                 "bfloat16; use fp16, auto or fp32")
        why = "asked for" if native_bf16 else "asked for; this CPU has no native bfloat16 (emulated, slow)"
        return Precision("bf16", requested, why)
    # auto
    if native_bf16:
        return Precision("bf16", requested, f"auto: the {device_type.upper()} has native bfloat16")
    if device_type == "cuda":
        return Precision("fp16", requested, "auto: CUDA device without bfloat16; float16 with a GradScaler")
    return Precision("fp32", requested, "auto: this CPU has no native bfloat16")


@contextlib.contextmanager
def network_autocast(precision: Precision, device_type: str) -> Iterator[None]:
    """Autocast for the networks' forward pass at ``precision`` (a no-op for fp32)."""
    import torch

    dtype = precision.dtype
    with torch.autocast(device_type=device_type, dtype=dtype or torch.float32, enabled=dtype is not None):
        yield


def to_float32(outputs: Any) -> Any:
    """Floating tensors in ``outputs`` (a tensor, or dicts / lists / tuples of them) cast to float32,
    so everything after the networks (view synthesis, losses, metrics) computes in float32."""
    import torch

    if torch.is_tensor(outputs):
        return outputs.float() if outputs.is_floating_point() else outputs
    if isinstance(outputs, dict):
        return {k: to_float32(v) for k, v in outputs.items()}
    if isinstance(outputs, (list, tuple)):
        return type(outputs)(to_float32(v) for v in outputs)
    return outputs
