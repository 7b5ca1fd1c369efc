"""The paper's qualitative grid from saved checkpoints (imports torch: load it only to draw).

For a few test frames: input, ground-truth depth (where the data has it), the depth baseline's
depth, SoftEnNet's depth and its lumen probability (drawn as an overlay by
:func:`softennet.report.figures.qualitative_grid`). Predicted depths are median-scaled to the
ground truth like the evaluation (docs/method.md#depth-metrics) so the colour scales are comparable.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from softennet.checkpoint import load_run
from softennet.data.pairs import build_datasets
from softennet.errors import DataError
from softennet.geometry.depth import disp_to_depth
from softennet.evaluation.metrics import valid_depth
from softennet.report.figures import qualitative_grid


def load_model(run_dir: Path, device: str = "cpu"):
    """The network of ``run_dir`` with its ``checkpoints/best.pt`` weights, in eval mode
    (:func:`softennet.checkpoint.load_run`; a missing or unusable file raises a ``DataError``)."""
    return load_run(run_dir, "best", device=device).model


def frame_indices(n_items: int, n: int) -> list[int]:
    """``n`` test frames spread evenly over the split (first and last included)."""
    if n_items <= 0:
        raise DataError("qualitative grid: the test split is empty")
    n = max(1, min(n, n_items))
    return sorted({int(round(x)) for x in np.linspace(0, n_items - 1, n)})


def _median_scaled(depth: np.ndarray, gt: Optional[np.ndarray], max_depth: float) -> np.ndarray:
    if gt is None:
        return depth
    valid = valid_depth(gt, max_depth=max_depth)  # the evaluation's mask (docs/method.md#depth-metrics)
    if not valid.any():
        return depth
    ratio = np.median(gt[valid]) / max(np.median(depth[valid]), 1e-6)
    return np.clip(depth * ratio, 1e-3, max_depth)


def predict_samples(dataset, indices: Sequence[int], softennet, baseline=None, device: str = "cpu") -> list[dict]:
    """Run the models on ``dataset[i]`` for ``i`` in ``indices``; return the dicts that
    :func:`~softennet.report.figures.qualitative_grid` draws (numpy, depth in cm)."""
    def depth_of(model, image):
        out = model(image)
        if "disp" not in out:
            return None
        return disp_to_depth(out["disp"][0], model.min_depth, model.max_depth)[0, 0].cpu().numpy()

    samples = []
    with torch.no_grad():
        for i in indices:
            item = dataset[i]
            image = item["target"][None].to(device)
            has_depth = bool(item.get("has_depth", False))
            gt = item["depth_target"][0].numpy() if has_depth else None
            out = softennet(image)
            if "lumen_logits" not in out or "disp" not in out:
                raise DataError("qualitative grid: the SoftEnNet run must have both tasks (depth and lumen)")
            sample = {
                "image": item["target"].permute(1, 2, 0).numpy(),
                "gt_depth": gt,
                "depth": _median_scaled(depth_of(softennet, image), gt, softennet.max_depth),
                "lumen": torch.softmax(out["lumen_logits"], 1)[0, 1].cpu().numpy(),
            }
            if baseline is not None:
                d = depth_of(baseline, image)
                sample["baseline_depth"] = None if d is None else _median_scaled(d, gt, baseline.max_depth)
            samples.append(sample)
    return samples


def grid_from_runs(path: Path, softennet_dir: Path, softennet_cfg, baseline_dir: Optional[Path] = None,
                   n_frames: int = 3, title: str = "") -> Path:
    """Load the runs' best checkpoints, take ``n_frames`` frames of the test split of
    ``softennet_cfg.data`` (the SoftEnNet run's data, as the sweep resolves it), draw the grid."""
    torch.manual_seed(0)
    test = build_datasets(softennet_cfg.data)["test"]
    model = load_model(softennet_dir)
    base = load_model(baseline_dir) if baseline_dir is not None else None
    samples = predict_samples(test, frame_indices(len(test), n_frames), model, base)
    return qualitative_grid(samples, path, title=title)
