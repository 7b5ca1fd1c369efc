"""Whether the training step runs compiled (``train.compile``), and the on-disk cache compiling reuses.

``train.compile`` is one of :data:`COMPILE_MODES`:

- ``on``: the networks and the loss computation (the trainer's forward pass, up to the total loss)
  are compiled with ``torch.compile`` (inductor; CPU and CUDA). A compile that fails at run time is a
  :class:`CompileError` naming the cause.
- ``off``: eager, as before the option existed.
- ``auto``: compiled where it was measured faster (:data:`COMPILED_FASTER`: nowhere yet, so eager);
  a compile that fails at run time falls back to eager with one warning on stderr.

Compilation changes float rounding (fused passes, another summation order), not the method, so it is
not part of the run id (like the thread count): the resolved choice is recorded in ``env.json``
(``compile``) and in the report's provenance.

Inductor's caches (compiled graphs, generated kernels, autotuning) are kept in
:func:`compile_cache_dir`, beside the phantom cache, so the runs of a sweep with the same shapes
compile once per machine and later ones load the cached code (``$TORCHINDUCTOR_CACHE_DIR``, when set,
wins).
"""
from __future__ import annotations

import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Optional

from softennet.errors import UserError
from softennet.paths import phantom_cache_root

COMPILE_MODES = ("auto", "on", "off")
CACHE_ENV = "TORCHINDUCTOR_CACHE_DIR"
# Inductor's layout optimisation turns convolution inputs channels-last; the replicate padding of the
# decoders' convolutions then fails its check in the backward pass (torch 2.16: the real
# replication_pad2d_backward keeps channels-last where its shape function says contiguous).
INDUCTOR_OPTIONS = {"layout_optimization": False}


class CompileError(UserError, RuntimeError):
    """``train.compile: on`` and torch.compile failed; the message names the cause."""


@dataclass(frozen=True)
class CompileChoice:
    """A resolved ``train.compile``: ``enabled``, the ``requested`` value, ``reason`` in words."""

    enabled: bool
    requested: str
    reason: str

    def to_dict(self) -> dict:
        return asdict(self)


# (device type, precision) where a compiled training step was measured faster than eager: ``auto``
# compiles there only. None yet: on a 2-core AMD EPYC (AVX2 only, fp32, one thread) the compiled
# SoftEnNet step at 64 px batch 8 ran at 0.96x eager's pairs/s (docs/method.md#compilation); bf16 on
# a CPU with native bfloat16 and CUDA have not been measured.
COMPILED_FASTER: frozenset = frozenset()


def resolve_compile(requested: str, device_type: str, precision: str) -> CompileChoice:
    """What ``requested`` (one of :data:`COMPILE_MODES`) means for a training step on ``device_type``
    ("cpu" | "cuda") at the resolved ``precision`` (fp32 | bf16 | fp16): ``auto`` compiles only where
    :data:`COMPILED_FASTER` lists the pair (measured with benchmarks/bench_train.py: compiled and
    eager steps interleaved in one run)."""
    if requested not in COMPILE_MODES:
        raise UserError(f"train.compile: expected one of {', '.join(COMPILE_MODES)}, got {requested!r}")
    if requested in ("on", "off"):
        return CompileChoice(requested == "on", requested, "asked for")
    if (device_type, precision) in COMPILED_FASTER:
        return CompileChoice(True, requested, f"auto: {precision} on {device_type.upper()} measured faster compiled")
    return CompileChoice(False, requested, f"auto: no compiled {precision} step measured faster on "
                                           f"{device_type.upper()}")


def compile_cache_dir() -> Path:
    """Inductor's on-disk cache: ``inductor`` beside the phantom cache (``$SOFTENNET_CACHE``'s parent,
    by default ``~/.cache/softennet/inductor``)."""
    return phantom_cache_root().parent / "inductor"


def _torch_default_cache() -> Optional[str]:
    """Inductor's own default cache folder (``torchinductor_<user>`` in the temp folder), or None where torch has none."""
    try:
        from torch._inductor.runtime.cache_dir_utils import default_cache_dir
    except ImportError:
        return None
    return os.path.abspath(default_cache_dir())


def use_compile_cache() -> str:
    """Point inductor at :func:`compile_cache_dir` unless the user set ``$TORCHINDUCTOR_CACHE_DIR``;
    returns the folder in use. Call before the first compile (inductor reads the variable then).

    Importing torch's dynamo sets the variable to inductor's default, a temporary folder, so a value
    equal to that default counts as unset (a reboot would empty it and every shape would compile again)."""
    current = os.environ.get(CACHE_ENV)
    if not current or os.path.abspath(current) == _torch_default_cache():
        folder = compile_cache_dir()
        folder.mkdir(parents=True, exist_ok=True)
        os.environ[CACHE_ENV] = str(folder)
    return os.environ[CACHE_ENV]


def compile_failures() -> tuple[type, ...]:
    """The exception types that mean torch.compile failed (tracing, the backend, the C++ or Triton
    build), as opposed to an error of the step itself."""
    import torch

    kinds: list[type] = [torch._dynamo.exc.TorchDynamoException]
    inductor_exc = getattr(torch._inductor, "exc", None)
    for name in ("InductorError", "CppCompileError"):
        kind = getattr(inductor_exc, name, None)
        if isinstance(kind, type):
            kinds.append(kind)
    return tuple(kinds)


def _first_line(exc: BaseException) -> str:
    """The root cause's type and first line (dynamo wraps the backend's error in its own)."""
    inner = getattr(exc, "inner_exception", None)
    exc = inner if isinstance(inner, BaseException) else exc
    while exc.__cause__ is not None:
        exc = exc.__cause__
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


class CompiledStep:
    """Runs a step function compiled or eager as ``choice`` says, falling back to eager where a
    compile fails under ``auto``.

    ``fn``: the function to compile (the trainer's forward pass to the losses). ``run(fn)`` gets the
    function to use and does the whole step up to, not including, the optimiser update (the forward
    and the backward pass, whose graph inductor compiles on its first call), so a failure of either
    compile is caught before the weights change; after a fallback ``run`` is called again, eager.
    ``on_fallback(choice)`` is told the new, eager choice. ``backend``: torch.compile's (inductor
    with :data:`INDUCTOR_OPTIONS` unless given).
    """

    def __init__(self, fn: Callable, choice: CompileChoice,
                 on_fallback: Optional[Callable[[CompileChoice], None]] = None, backend: Any = None):
        self.eager = fn
        self.choice = choice
        self.on_fallback = on_fallback
        self.fn = fn
        if choice.enabled:
            import torch

            use_compile_cache()
            # static shapes: with automatic dynamic shapes, a run whose shapes differ from an earlier
            # one's (recorded in the cache) recompiled for symbolic sizes, which failed in inductor
            # (torch 2.16: "Cannot convert expression to float" in the backward pass)
            self.fn = (torch.compile(fn, dynamic=False, options=INDUCTOR_OPTIONS) if backend is None
                       else torch.compile(fn, dynamic=False, backend=backend))

    def __call__(self, run: Callable[[Callable], object]):
        if not self.choice.enabled:
            return run(self.eager)
        try:
            return run(self.fn)
        except compile_failures() as exc:
            if self.choice.requested == "on":
                raise CompileError(f"train.compile: on, but torch.compile failed ({_first_line(exc)}); "
                                   "use train.compile: off or auto") from exc
            self.choice = CompileChoice(False, self.choice.requested,
                                        f"auto: torch.compile failed ({_first_line(exc)}); eager")
            print(f"softennet: warning: train.compile auto: torch.compile failed ({_first_line(exc)}); "
                  "training eager", file=sys.stderr, flush=True)
            if self.on_fallback is not None:
                self.on_fallback(self.choice)
            return run(self.eager)
