"""onnxruntime sessions for exported graphs: the one place they are made (no torch here).

Export's parity check and latency, predict, the int8 calibration and the benchmarks all get their
session from :func:`make_session`, so thread count, graph optimisation level and providers are
decided once.

- Threads: ``intra_op_num_threads`` = ``threads``, default :func:`default_threads` (the CPUs this
  process may run on). One inter-op thread (the graph is a chain; parallel branches are too small to
  pay for a second pool).
- Graph optimisation: ``"all"`` (onnxruntime's ``ORT_ENABLE_ALL``: constant folding, Conv+BN/Add/
  activation fusions and the NCHWc blocked layout for convolutions) by default; ``"extended"`` drops
  the layout change, ``"basic"`` keeps only the graph-level rewrites, ``"none"`` runs the graph as
  stored. docs/inference.md has the measured effect of each.
- ``optimized_path``: also write the optimised graph there (onnxruntime's ``optimized_model_filepath``).
- ``profile_prefix``: turn on onnxruntime's profiler (``enable_profiling``); the JSON trace is
  written on ``session.end_profiling()`` (see :mod:`softennet.deployment.onnx_profile`).
- ``spinning``: whether idle intra-op threads spin between nodes (onnxruntime's default, best
  latency on an otherwise idle CPU) or sleep (better when other threads share the cores, as the
  pipelined predict's decoder and writer do).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

from softennet.errors import UserError

OPTIMIZATION_LEVELS = ("none", "basic", "extended", "all")
PROVIDERS = ("CPUExecutionProvider",)


class OnnxModelError(UserError):
    """A model file that is missing or that onnxruntime cannot load; the message names it."""


def default_threads() -> int:
    """The number of CPUs this process may run on (the affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def session_options(threads: Optional[int] = None, *, optimization: str = "all",
                    optimized_path: Optional[Path] = None, profile_prefix: Optional[str] = None,
                    spinning: bool = True):
    """``onnxruntime.SessionOptions`` for the settings above."""
    import onnxruntime as ort

    if optimization not in OPTIMIZATION_LEVELS:
        raise UserError(f"graph optimisation: expected one of {', '.join(OPTIMIZATION_LEVELS)}, "
                        f"got {optimization!r}")
    threads = default_threads() if threads is None else int(threads)
    if threads < 1:
        raise UserError(f"threads: expected a positive number, got {threads}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = {
        "none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[optimization]
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    if optimized_path is not None:
        opts.optimized_model_filepath = str(optimized_path)
    if profile_prefix is not None:
        opts.enable_profiling = True
        opts.profile_file_prefix = str(profile_prefix)
    opts.log_severity_level = 3  # errors only: the NCHWc "hardware specific" notice is expected
    return opts


def make_session(model: Union[Path, str, bytes], threads: Optional[int] = None, *, optimization: str = "all",
                 optimized_path: Optional[Path] = None, profile_prefix: Optional[str] = None,
                 spinning: bool = True):
    """An onnxruntime CPU ``InferenceSession`` on ``model`` (a file path, or the serialised bytes).

    Raises :class:`OnnxModelError` naming the file when it is missing or not a loadable model.
    """
    import onnxruntime as ort

    name = "<in-memory model>" if isinstance(model, bytes) else str(model)
    if not isinstance(model, bytes) and not Path(model).is_file():
        raise OnnxModelError(f"{name}: model file not found")
    opts = session_options(threads, optimization=optimization, optimized_path=optimized_path,
                           profile_prefix=profile_prefix, spinning=spinning)
    try:
        return ort.InferenceSession(model if isinstance(model, bytes) else name, opts, providers=list(PROVIDERS))
    except Exception as exc:  # onnxruntime raises its own exception types per failure
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise OnnxModelError(f"{name}: not a valid ONNX model ({first})") from None
