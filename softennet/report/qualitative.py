"""The paper's qualitative grid from saved checkpoints (imports torch: load it only to draw).

For a few test frames: input, ground-truth depth (where the data has it), the depth baseline's
depth, SoftEnNet's depth and its lumen probability (drawn as an overlay by
:func:`softennet.report.figures.qualitative_grid`). Predicted depths are median-scaled to the
ground truth like the evaluation (SPEC 7) so the colour scales are comparable.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from softennet.errors import DataError


def load_model(run_dir: Path, config, device: str = "cpu"):
    """Build the network of ``config`` and load ``run_dir/checkpoints/best.pt`` (its ``model`` entry)."""
    import torch

    from softennet.nets.build import build_model

    path = Path(run_dir) / "checkpoints" / "best.pt"
    if not path.is_file():
        raise DataError(f"{path}: no best checkpoint (the run is not finished)")
    try:
        state = torch.load(path, map_location=device, weights_only=False)
    except Exception as exc:
        raise DataError(f"{path}: cannot load checkpoint ({exc})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise DataError(f"{path}: expected a dict with a 'model' state_dict")
    model = build_model(config.model)
    model.load_state_dict(state["model"])
    return model.to(device).eval()


def frame_indices(n_items: int, n: int) -> list[int]:
    """``n`` test frames spread evenly over the split (first and last included)."""
    if n_items <= 0:
        raise DataError("qualitative grid: the test split is empty")
    n = max(1, min(n, n_items))
    return sorted({int(round(x)) for x in np.linspace(0, n_items - 1, n)})


def _median_scaled(depth: np.ndarray, gt: Optional[np.ndarray], max_depth: float) -> np.ndarray:
    if gt is None:
        return depth
    valid = (gt > 1e-3) & (gt <= max_depth)
    if not valid.any():
        return depth
    ratio = np.median(gt[valid]) / max(np.median(depth[valid]), 1e-6)
    return np.clip(depth * ratio, 1e-3, max_depth)


def predict_samples(dataset, indices: Sequence[int], softennet, baseline=None, device: str = "cpu") -> list[dict]:
    """Run the models on ``dataset[i]`` for ``i`` in ``indices``; return the dicts that
    :func:`~softennet.report.figures.qualitative_grid` draws (numpy, depth in cm)."""
    import torch

    from softennet.nets.build import disp_to_depth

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
                   baseline_cfg=None, n_frames: int = 3, title: str = "") -> Path:
    """Load the checkpoints, take ``n_frames`` frames of the SoftEnNet run's test split, draw the grid."""
    import torch

    from softennet.data.pairs import build_datasets
    from softennet.report.figures import qualitative_grid

    torch.manual_seed(0)
    test = build_datasets(softennet_cfg.data)["test"]
    model = load_model(softennet_dir, softennet_cfg)
    base = load_model(baseline_dir, baseline_cfg) if baseline_dir is not None else None
    samples = predict_samples(test, frame_indices(len(test), n_frames), model, base)
    return qualitative_grid(samples, path, title=title)
