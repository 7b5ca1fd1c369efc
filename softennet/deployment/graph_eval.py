"""Accuracy of an exported graph on a split of its run's data, run by onnxruntime.

What an fp32 graph's parity check cannot vouch for (an int8 graph, say) is measured here the way
evaluation measures the PyTorch model (``softennet/evaluation/metrics.py``): per frame, the depth metrics after
median scaling on the pixels :func:`softennet.evaluation.metrics.valid_depth` scores, and each frame's lumen
pixel counts, reduced to the split's values by the registry's rule
(:func:`softennet.evaluation.reductions.split_value`: depth averaged over frames with ground truth, lumen IoU
from the counts summed over the split's labelled pixels); and, per frame where both the
prediction and the ground truth have a lumen, the distance in pixels between the centres of their
largest regions (:func:`softennet.deployment.predict.lumen_centre`, the centre the robot steers to). Frames and
labels are the split's own (:class:`softennet.data.pairs.PairDataset`, at the model's input size).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np

from softennet.metric_registry import CENTRE_ERROR, GRAPH_ACCURACY, GRAPH_FIGURES, LUMEN_COUNTS, METRICS
from softennet.evaluation.metrics import depth_metrics, lumen_count_values, valid_depth
from softennet.deployment.onnxrt import make_session
from softennet.deployment.predict import lumen_centre
from softennet.evaluation.reductions import split_value

ACCURACY_KEYS = GRAPH_FIGURES
DEPTH_FIGURES = tuple(n for n in GRAPH_ACCURACY if METRICS[n].group == "depth")
LUMEN_FIGURES = tuple(n for n in GRAPH_ACCURACY if METRICS[n].group == "lumen")


class _Tally:
    """The per-frame figures of one graph: depth metrics and lumen pixel counts per frame, reduced to
    the split's values by :func:`softennet.evaluation.reductions.split_value` (as evaluation reduces them)."""

    def __init__(self):
        self.columns: dict[str, list] = {name: [] for name in (*DEPTH_FIGURES, *LUMEN_COUNTS)}
        self.centre_errors: list[float] = []
        self.centre_missed = 0  # ground truth has a lumen, the prediction none
        self.frames = 0
        self.saw_lumen = False

    def add_depth(self, pred: np.ndarray, gt: np.ndarray, has_depth: bool) -> None:
        if has_depth and valid_depth(gt).any():
            m = depth_metrics(pred, gt)
            for k in DEPTH_FIGURES:
                self.columns[k].append(m[k])

    def add_lumen(self, prob: np.ndarray, labels: np.ndarray) -> None:
        self.saw_lumen = True
        pred = prob.argmax(0)
        for name, count in lumen_count_values(pred[None], labels[None]).items():
            self.columns[name].extend(count)
        if not (labels == 1).any():
            return
        mine, truth = lumen_centre(pred == 1), lumen_centre(labels == 1)
        if mine["lumen_found"]:
            self.centre_errors.append(math.hypot(mine["centre_x"] - truth["centre_x"],
                                                 mine["centre_y"] - truth["centre_y"]))
        else:
            self.centre_missed += 1

    def result(self) -> dict:
        out: dict = {"n_frames": self.frames, "n_depth_frames": len(self.columns[DEPTH_FIGURES[0]])}
        for k in DEPTH_FIGURES:
            out[k] = split_value(METRICS[k], self.columns)
        if self.saw_lumen:
            out.update({name: split_value(METRICS[name], self.columns) for name in LUMEN_FIGURES})
            e = self.centre_errors
            out[CENTRE_ERROR] = float(np.mean(e)) if e else None
            out["n_centre_frames"] = len(e)
            out["n_centre_missed"] = self.centre_missed
        return out


def graph_accuracy(onnx_path: Path, data_cfg, split: str = "test", batch_size: int = 8,
                   threads: Optional[int] = None, max_frames: Optional[int] = None) -> dict:
    """``{abs_rel, rmse (cm), lumen_iou, centre_error_px, n_frames, ...}`` of the graph at ``onnx_path``
    on the ``split`` frames of ``data_cfg`` (the split's own frame cap, or ``max_frames``); figures a
    graph lacks (no depth or lumen output) are absent or None."""
    from softennet.data.pairs import PairDataset, evenly_spaced

    sess = make_session(onnx_path, threads)
    outputs = [o.name for o in sess.get_outputs()]
    ds = PairDataset(data_cfg, split)
    tally = _Tally()
    indices = [int(i) for i in evenly_spaced(len(ds), max_frames)]
    for start in range(0, len(indices), batch_size):
        items = [ds[i] for i in indices[start:start + batch_size]]
        x = np.stack([it["target"].numpy() for it in items]).astype(np.float32)
        got = dict(zip(outputs, sess.run(outputs, {"image": x})))
        for k, it in enumerate(items):
            tally.frames += 1
            if "depth" in got:
                tally.add_depth(got["depth"][k, 0], it["depth_target"][0].numpy(), bool(it["has_depth"]))
            if "lumen" in got:
                tally.add_lumen(got["lumen"][k], it["lumen_target"].numpy())
    return tally.result()
