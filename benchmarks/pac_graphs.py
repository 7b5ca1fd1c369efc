"""Two other ways onnxruntime could run a PAC layer, built as one-node graphs for the inference
benchmark (not what the exporter writes; see docs/inference.md, "What bounds the fp32 graph").

- ``DeformConv`` (ONNX opset 19; onnxruntime 1.32's CPU provider has it): with zero offsets and
  the kernel maps as its mask it computes PAC exactly, out(p) = sum_o mask_o(p) W_o x(p + s_o) + b.
  The mask is a constant here: the time excludes computing the kernel maps.
- The ``MatMul`` of the export's scatter form alone (every W_o' x: (k^2 C, C) by (C, H*W)): the
  GEMM every PAC form has to do, so its time bounds any rewrite of the element-wise work around it.

Times are onnxruntime's kernel times (``softennet.deployment.onnx_profile``), comparable with the exported
graph's profile.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

OPSET = 19  # DeformConv's first opset


def _model(nodes, inputs: dict[str, tuple], initializers: dict[str, np.ndarray]):
    import onnx.helper as oh
    from onnx import TensorProto, numpy_helper

    graph = oh.make_graph(
        nodes, "pac_form", [oh.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in inputs.items()],
        [oh.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(v, k) for k, v in initializers.items()])
    return oh.make_model(graph, opset_imports=[oh.make_opsetid("", OPSET)])


def deformconv_pac_model(weight: np.ndarray, bias: np.ndarray, mask: np.ndarray):
    """PAC as ``DeformConv`` with zero offsets: input ``x`` (1, C_in, H, W); ``mask`` (1, k*k, H, W), the
    kernel maps offset-major (tap dy * k + dx), a constant here; weight (C_out, C_in, k, k), bias (C_out,)."""
    import onnx.helper as oh

    k = weight.shape[-1]
    node = oh.make_node("DeformConv", ["x", "w", "offset", "b", "mask"], ["y"], kernel_shape=[k, k],
                        pads=[k // 2] * 4)
    height, width = mask.shape[-2:]
    offsets = np.zeros((1, 2 * k * k, height, width), np.float32)
    return _model([node], {"x": (1, weight.shape[1], height, width)},
                  {"w": weight.astype(np.float32), "b": bias.astype(np.float32), "offset": offsets,
                   "mask": mask.astype(np.float32)})


def tap_matmul_model(channels: int, pixels: int, k: int = 3, seed: int = 0):
    """The scatter form's GEMM: a constant (k*k*C, C) matrix times ``x`` (1, C, pixels)."""
    import onnx.helper as oh

    rng = np.random.default_rng(seed)
    taps = rng.standard_normal((k * k * channels, channels)).astype(np.float32)
    return _model([oh.make_node("MatMul", ["taps", "x"], ["y"])], {"x": (1, channels, pixels)}, {"taps": taps})


def _kernel_ms(model, path: Path, threads: int, runs: int) -> float:
    """The graph's time inside onnxruntime's kernels (its profiler: no input or output copies)."""
    import onnx

    from softennet.deployment.onnx_profile import profile_graph

    onnx.save_model(model, str(path))
    return profile_graph(path, runs=runs, threads=threads)["total_ms"]


def level_rows(size: int, channels: tuple[int, ...], threads: int, runs: int) -> list[dict]:
    """Per decoder level (level i: ``channels[i]`` at size / 2^i), the kernel time of both directions'
    PAC as DeformConv and of the scatter form's two MatMuls, with the MatMul's GFLOP/s."""
    import tempfile

    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory(prefix="pac-forms-") as tmp:
        for level in range(len(channels) - 1, -1, -1):
            c, s = channels[level], size // 2 ** level
            weight = (rng.standard_normal((c, c, 3, 3)) * 0.05).astype(np.float32)
            mask = rng.random((1, 9, s, s), dtype=np.float32)
            deform_ms = 2 * _kernel_ms(deformconv_pac_model(weight, np.zeros(c), mask), Path(tmp) / "d.onnx",
                                       threads, runs)
            matmul_ms = 2 * _kernel_ms(tap_matmul_model(c, s * s), Path(tmp) / "m.onnx", threads, runs)
            gflop = 2 * 2 * 9 * c * c * s * s / 1e9  # two directions, multiply-add = 2 flops
            rows.append({"level": level, "channels": c, "size": f"{s}x{s}",
                         "deformconv_both_ms": round(deform_ms, 2), "tap_matmul_both_ms": round(matmul_ms, 2),
                         "tap_matmul_gflop_per_s": round(gflop / matmul_ms * 1e3, 1)})
    return rows
