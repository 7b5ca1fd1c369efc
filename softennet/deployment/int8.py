"""Static int8 quantization of an exported graph (onnxruntime QDQ) and the tolerance it is accepted with.

- Calibration: frames of the run's own training split (:func:`calibration_frames`), min-max ranges of
  every activation (onnxruntime's ``CalibrationMethod.MinMax``).
- Format: QDQ (QuantizeLinear/DequantizeLinear pairs that onnxruntime fuses into integer kernels);
  weights int8 per output channel, activations uint8 (onnxruntime's u8s8 path, which uses VNNI /
  AMX-INT8 where the CPU has them).
- Kept in float (:data:`FLOAT_PARTS`): the pathways (PAC: exp of squared feature differences times
  shifted features, all element-wise; quantizing them costs a quantize/dequantize per element and
  loses the kernel's dynamic range) and the output heads (the disparity head feeds 1/depth, where an
  int8 step near disparity 0 is centimetres of depth; the lumen logits decide the mask at 0.5).
  Quantized: the encoders' and decoders' convolutions, residual additions and max-pooling
  (:data:`QUANTIZED_OPS`).

An int8 graph is not verified by fp32 parity: :func:`accept` compares its accuracy on the test split
with the fp32 graph's against :data:`TOLERANCE`.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Optional

import numpy as np

from softennet.errors import UserError
from softennet.metric_registry import GRAPH_FIGURES, INT8_TOLERANCE, figure_direction
from softennet.deployment.onnx_profile import _scopes, node_parts

INT8_FILE = "model_int8.onnx"
QUANTIZED_OPS = ("Conv", "Add", "MaxPool")
FLOAT_PARTS = ("pathways", "depth decoder heads", "lumen decoder head", "outputs")
# how much worse than the fp32 graph the int8 graph may be on the test split (the other figures are
# reported, not gated); a figure's direction comes from the metric registry
TOLERANCE = INT8_TOLERANCE
CALIBRATION_FRAMES = 64


class QuantizationError(UserError):
    """The graph cannot be quantized (no calibration frames, a graph onnxruntime cannot quantize)."""


def calibration_frames(data_cfg, n: int = CALIBRATION_FRAMES) -> tuple[np.ndarray, str]:
    """``n`` evenly spaced target frames (n, 3, H, W) float32 of the training split, and a description."""
    from softennet.data.pairs import PairDataset, evenly_spaced

    ds = PairDataset(data_cfg, "train")
    idx = [int(i) for i in evenly_spaced(len(ds), n)]
    frames = np.stack([ds[i]["target"].numpy() for i in idx]).astype(np.float32)
    return frames, f"{data_cfg.dataset} train split, {len(idx)} of {len(ds)} target frames, evenly spaced"


def float_nodes(model) -> list[str]:
    """Names of the nodes of an exported ``onnx.ModelProto`` that stay in float (see the module doc):
    the pathways, the heads (``dispconv``, ``segconv``) and the output conversion."""
    parts = node_parts(model)
    keep = []
    for n in model.graph.node:
        scope = " ".join(_scopes(n))
        if parts[n.name].startswith(("pathways", "outputs")) or "dispconv" in scope or "segconv" in scope:
            keep.append(n.name)
    return keep


class _FrameFeed:
    """onnxruntime's CalibrationDataReader protocol over frames (n, 3, H, W), one frame per call."""

    def __init__(self, frames: np.ndarray, input_name: str = "image"):
        self.frames, self.name, self.i = frames, input_name, 0

    def get_next(self) -> Optional[dict]:
        if self.i >= len(self.frames):
            return None
        self.i += 1
        return {self.name: self.frames[self.i - 1:self.i]}

    def rewind(self) -> None:
        self.i = 0


def quantize_int8(fp32_path: Path, out_path: Path, frames: np.ndarray) -> dict:
    """Quantize the fp32 graph at ``fp32_path`` into ``out_path`` (written atomically), calibrated on
    ``frames`` (n, 3, H, W) float32. Returns what the card records about it."""
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if len(frames) == 0:
        raise QuantizationError("int8: no calibration frames")
    out_path = Path(out_path)
    exported = onnx.load(str(fp32_path))
    keep = float_nodes(exported)
    with tempfile.TemporaryDirectory(dir=out_path.parent) as tmp:
        pre = Path(tmp) / "pre.onnx"
        # shape inference only: onnxruntime's own graph optimisations run when the session loads, and
        # skipping them here keeps the exported node names that float_nodes() picked
        quant_pre_process(str(fp32_path), str(pre), skip_optimization=True, skip_symbolic_shape=True)
        staged = Path(tmp) / out_path.name
        try:
            quantize_static(str(pre), str(staged), _FrameFeed(frames), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            op_types_to_quantize=list(QUANTIZED_OPS), nodes_to_exclude=keep,
                            calibrate_method=CalibrationMethod.MinMax,
                            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
        except Exception as exc:  # onnxruntime.quantization raises bare exceptions of many kinds
            raise QuantizationError(f"{fp32_path}: onnxruntime could not quantize the graph: {exc}") from None
        q = onnx.load(str(staged))
        for prop in exported.metadata_props:  # the run id, input size and depth range travel along
            entry = q.metadata_props.add()
            entry.key = prop.key
            entry.value = "int8" if prop.key == "softennet.precision" else prop.value
        onnx.save_model(q, str(staged))
        os.replace(staged, out_path)
    counts = {op: sum(n.op_type == op for n in q.graph.node) for op in ("QuantizeLinear", "DequantizeLinear")}
    return {"model_file": out_path.name, "format": "QDQ", "weights": "int8, per output channel (symmetric)",
            "activations": "uint8, per tensor (min-max calibration)", "quantized_ops": list(QUANTIZED_OPS),
            "float_parts": list(FLOAT_PARTS), "float_nodes": len(keep),
            "quantize_nodes": counts["QuantizeLinear"], "calibration_frames": int(len(frames))}


def accept(fp32: dict, int8: dict, tolerance: Optional[dict] = None) -> dict:
    """Compare test-split accuracies (:func:`softennet.deployment.graph_eval.graph_accuracy` results) against
    ``tolerance`` ``{metric: how much worse int8 may be}`` (worse = higher for abs_rel, rmse and the
    centre error, lower for lumen IoU; a negative tolerance demands an improvement).

    Returns ``{"accepted", "tolerance", "deltas": {metric: int8 - fp32}, "worse_by": {metric: ...},
    "failed": [...]}``. A metric neither graph has is skipped; one the int8 graph lacks, or a
    non-finite int8 figure, fails.
    """
    tolerance = dict(TOLERANCE if tolerance is None else tolerance)
    deltas, worse_by, failed = {}, {}, []
    for key, allowed in tolerance.items():
        if key not in GRAPH_FIGURES:
            raise UserError(f"int8 tolerance: unknown metric {key!r} (expected one of {', '.join(GRAPH_FIGURES)})")
        a, b = fp32.get(key), int8.get(key)
        if a is None and b is None:
            continue
        if a is None or b is None or not np.isfinite(b):
            failed.append(key)
            continue
        deltas[key] = b - a
        worse_by[key] = (a - b) if figure_direction(key) == "max" else (b - a)
        if worse_by[key] > allowed:
            failed.append(key)
    return {"accepted": not failed, "tolerance": tolerance, "deltas": deltas, "worse_by": worse_by,
            "failed": failed}
