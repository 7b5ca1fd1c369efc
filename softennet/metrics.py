"""Evaluation metrics (SPEC 7): Eigen et al. depth metrics per image, lumen IoU over a split.

- :func:`depth_metrics` one image: mask 1e-3 < gt <= 20 cm, per-image median scaling
  ``pred *= median(gt) / median(pred)``, clamp pred to [1e-3, 20], then abs_rel, sq_rel, rmse (cm),
  rmse_log, a1, a2, a3 (and ``scale``, the median ratio).
- :class:`IoUAccumulator` a confusion matrix over a whole split; ``lumen_iou`` is the IoU of class 1,
  ``mean_iou`` the mean of both class IoUs.
- :func:`evaluate` runs a model (docs/INTERFACES.md nets contract) over a dataset's target frames:
  depth metrics averaged over images, IoU accumulated over all pixels, plus ``scale_median`` /
  ``scale_std`` of the median-scaling ratios and frame counts.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Optional, Union

import numpy as np

MIN_EVAL_DEPTH = 1e-3  # cm
MAX_EVAL_DEPTH = 20.0  # cm
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _as_numpy(x: Any, name: str) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor, without importing torch here
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a numeric array or tensor, got dtype {arr.dtype}")
    return arr


def depth_metrics(pred: Any, gt: Any, min_depth: float = MIN_EVAL_DEPTH, max_depth: float = MAX_EVAL_DEPTH) -> dict:
    """Eigen depth metrics of one image after per-image median scaling.

    Args:
        pred: predicted depth (cm), numpy array or tensor of any shape.
        gt: ground-truth depth (cm), the same shape; pixels outside (min_depth, max_depth] are ignored.

    Returns:
        dict of floats: abs_rel, sq_rel, rmse (cm), rmse_log, a1, a2, a3, scale (median ratio applied
        to pred), n_valid (pixels used).

    Raises:
        ValueError: shapes differ, no valid ground-truth pixel, or a non-finite / non-positive
            prediction on a valid pixel.
    """
    p = _as_numpy(pred, "pred").astype(np.float64)
    g = _as_numpy(gt, "gt").astype(np.float64)
    if p.shape != g.shape:
        raise ValueError(f"depth_metrics: pred {p.shape} and gt {g.shape} must have the same shape")
    mask = (g > min_depth) & (g <= max_depth)
    if not mask.any():
        raise ValueError(f"depth_metrics: no valid ground-truth pixel ({min_depth} < gt <= {max_depth} cm)")
    p, g = p[mask], g[mask]
    if not np.isfinite(p).all() or (p <= 0).any():
        raise ValueError("depth_metrics: the prediction must be finite and positive on valid pixels")
    scale = float(np.median(g) / np.median(p))
    p = np.clip(p * scale, min_depth, max_depth)

    thresh = np.maximum(g / p, p / g)
    diff = g - p
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "sq_rel": float(np.mean(diff ** 2 / g)),
        "rmse": float(np.sqrt(np.mean(diff ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25 ** 2)),
        "a3": float(np.mean(thresh < 1.25 ** 3)),
        "scale": scale,
        "n_valid": int(mask.sum()),
    }


class IoUAccumulator:
    """Confusion matrix of integer label maps over many images.

    ``confusion[i, j]`` counts pixels of ground-truth class i predicted as j; pixels whose ground
    truth is ``ignore_index`` are skipped. IoU_c = TP / (TP + FP + FN); a class absent from both
    prediction and ground truth has no IoU (NaN) and is left out of ``mean_iou``.
    """

    def __init__(self, num_classes: int = 2, ignore_index: int = -1):
        if num_classes < 2:
            raise ValueError(f"num_classes: expected >= 2, got {num_classes}")
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.confusion = np.zeros((num_classes, num_classes), dtype=np.int64)

    def reset(self) -> None:
        self.confusion[:] = 0

    def update(self, pred: Any, gt: Any) -> None:
        """Add one or more label maps: pred and gt integer arrays/tensors of the same shape."""
        p = _as_numpy(pred, "pred")
        g = _as_numpy(gt, "gt")
        if p.shape != g.shape:
            raise ValueError(f"IoUAccumulator.update: pred {p.shape} and gt {g.shape} must have the same shape")
        keep = g != self.ignore_index
        p, g = p[keep].astype(np.int64), g[keep].astype(np.int64)
        k = self.num_classes
        for name, arr in (("pred", p), ("gt", g)):
            if arr.size and (arr.min() < 0 or arr.max() >= k):
                raise ValueError(f"IoUAccumulator.update: {name} labels must be in 0..{k - 1} "
                                 f"(gt may also be {self.ignore_index}), got {sorted(set(arr.tolist()))[:5]}")
        self.confusion += np.bincount(g * k + p, minlength=k * k).reshape(k, k)

    def iou(self) -> np.ndarray:
        """(num_classes,) per-class IoU, NaN where the class is in neither prediction nor ground truth."""
        tp = np.diag(self.confusion).astype(np.float64)
        union = self.confusion.sum(0) + self.confusion.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / np.maximum(union, 1), np.nan)

    def compute(self) -> dict:
        """``lumen_iou`` (class 1) and ``mean_iou`` (mean over the classes that occur)."""
        iou = self.iou()
        present = iou[~np.isnan(iou)]
        return {"lumen_iou": float(iou[1]), "mean_iou": float(present.mean()) if present.size else float("nan")}


# ---------------------------------------------------------------------------------------------
# evaluation of a model over a split


def _eval_indices(n: int, max_frames: Optional[int]) -> list[int]:
    """All indices, or ``max_frames`` evenly spaced ones (deterministic, spanning every sequence)."""
    if max_frames is None or max_frames >= n:
        return list(range(n))
    if max_frames <= 0:
        raise ValueError(f"max_frames: expected a positive number, got {max_frames}")
    return sorted(set(np.linspace(0, n - 1, max_frames).round().astype(int).tolist()))


class _Bar:
    """Progress of :func:`evaluate`: None/False nothing, True an own rich bar, a rich ``Progress`` gets a
    task, a callable receives ``{"event": "eval", "done": i, "total": n}``."""

    def __init__(self, progress: Union[None, bool, Callable, Any], total: int, label: str):
        self.callback = None
        self.bar = None
        self.own = False
        if progress is True:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn(f"[bold]eval[/] {label}"), BarColumn(), MofNCompleteColumn(),
                                TimeRemainingColumn())
            self.bar.start()
            self.own = True
        elif progress is not None and progress is not False and hasattr(progress, "add_task"):
            self.bar = progress
        elif callable(progress):
            self.callback = progress
        self.total = total
        self.task = self.bar.add_task(f"eval {label}", total=total) if self.bar is not None else None

    def advance(self, done: int) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=done)
        if self.callback is not None:
            self.callback({"event": "eval", "done": done, "total": self.total})

    def close(self) -> None:
        if self.bar is not None and self.own:
            self.bar.stop()
        elif self.bar is not None:
            self.bar.remove_task(self.task)


def evaluate(model, dataset, eval_cfg, device, max_frames: Optional[int] = None, progress=None) -> dict:
    """Evaluate ``model`` on every target frame of ``dataset`` (or ``max_frames`` evenly spaced ones).

    Args:
        model: nets contract: ``model(image (B, 3, H, W))`` -> dict with ``disp`` (list, ``disp[0]``
            full resolution) and/or ``lumen_logits`` (B, 2, H, W); ``model.depth(disp)`` converts
            disparity to cm when present (else ``disp_to_depth`` with model.min_depth/max_depth).
        dataset: items with ``target`` (3, H, W), ``depth_target`` (1, Hg, Wg) cm, ``has_depth``,
            ``lumen_target`` (Hl, Wl) int64 (-1 unknown), as :class:`softennet.data.pairs.PairDataset`.
        eval_cfg: :class:`softennet.config.EvalConfig` (``batch_size``).
        device: torch device (or string).
        max_frames: cap on the number of frames.
        progress: see :class:`_Bar`.

    Returns:
        dict: the depth metrics averaged over frames with valid ground truth (when the model has the
        depth task and the split has depth), ``scale_median``, ``scale_std``, ``n_depth_frames``;
        ``lumen_iou``, ``mean_iou`` (lumen task, over labelled pixels); ``n_frames``. An empty
        dataset gives ``{"n_frames": 0}``.
        For a model with a ``pose`` method and pairs with ``source`` and ``cam``: ``photometric``, the
        photometric error (SPEC 4, eta 0.85, SSIM window 3) of the source warped into the target
        with the predicted full-resolution depth and pose, averaged over each frame's ego-mask
        pixels, with no validity mask or clip; ``photometric_identity``, the same for the unwarped
        source. Unlike the training term (a mean over V, whose support grows as the model learns),
        both are means over a fixed support, so they are comparable across epochs.
        The model is run in eval mode under no_grad and put back in its previous mode.
    """
    import torch
    import torch.nn.functional as F
    from torch.utils.data import DataLoader, Subset

    device = torch.device(device)
    indices = _eval_indices(len(dataset), max_frames)
    if not indices:  # e.g. a data set too small for a val split: nothing to measure
        return {"n_frames": 0}
    loader = DataLoader(Subset(dataset, indices), batch_size=int(eval_cfg.batch_size), shuffle=False, num_workers=0)

    per_image: dict[str, list[float]] = {k: [] for k in (*DEPTH_KEYS, "scale")}
    photo: dict[str, list[float]] = {"photometric": [], "photometric_identity": []}
    camera_model = getattr(dataset, "camera_model", "pinhole")
    iou = IoUAccumulator(num_classes=2, ignore_index=-1)
    saw_depth = saw_lumen = False
    n_frames = 0
    bar = _Bar(progress, len(indices), getattr(dataset, "split", ""))
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in loader:
                image = batch["target"].to(device).float()
                out = model(image)
                n_frames += image.shape[0]
                if "disp" in out:
                    saw_depth = True
                    _depth_batch(model, out["disp"][0], batch, per_image)
                    if hasattr(model, "pose") and "source" in batch and "cam" in batch:
                        _photometric_batch(model, image, out["disp"][0], batch, camera_model, device, photo)
                if "lumen_logits" in out:
                    saw_lumen = True
                    logits = out["lumen_logits"].float()
                    labels = batch["lumen_target"]
                    if tuple(logits.shape[-2:]) != tuple(labels.shape[-2:]):
                        logits = F.interpolate(logits, size=tuple(labels.shape[-2:]), mode="bilinear",
                                               align_corners=False)
                    iou.update(logits.argmax(1).cpu(), labels)
                bar.advance(n_frames)
    finally:
        model.train(was_training)
        bar.close()

    result: dict = {}
    if saw_depth:
        n_depth = len(per_image["scale"])
        if n_depth:
            result.update({k: float(np.mean(per_image[k])) for k in DEPTH_KEYS})
            result["scale_median"] = float(np.median(per_image["scale"]))
            result["scale_std"] = float(np.std(per_image["scale"]))
        result["n_depth_frames"] = n_depth
        if photo["photometric"]:
            result.update({k: float(np.mean(v)) for k, v in photo.items()})
    if saw_lumen:
        result.update(iou.compute())
    result["n_frames"] = n_frames
    return result


def _photometric_batch(model, target, disp, batch: dict, camera_model: str, device, photo: dict) -> None:
    """Per-frame photometric error of the predicted warp and of the unwarped source (see evaluate)."""
    import torch.nn.functional as F

    from softennet.geometry.warp import view_synthesis
    from softennet.losses import photometric_map

    source = batch["source"].to(device).float()
    disp = disp.float()
    if tuple(disp.shape[-2:]) != tuple(target.shape[-2:]):
        disp = F.interpolate(disp, size=tuple(target.shape[-2:]), mode="bilinear", align_corners=False)
    depth = model.depth(disp)
    after = batch.get("source_after")
    T_t2s = model.pose(target, source, source_after=None if after is None else after.to(device))
    warped = view_synthesis(source, depth, T_t2s, batch["cam"].to(device).float(),
                            model=camera_model)
    mask = warped["mask"].float().flatten(1)                          # (B, H*W)
    support = mask.sum(1)
    keep = support > 0                                                 # frames whose warp lands nowhere are skipped
    for key, synth in (("photometric", warped["image"]), ("photometric_identity", source)):
        per_frame = (photometric_map(target, synth).flatten(1) * mask).sum(1) / support.clamp(min=1)
        photo[key].extend(per_frame[keep].tolist())


def _depth_batch(model, disp, batch: dict, per_image: dict) -> None:
    """Depth metrics of each frame of one batch with ground truth, appended to ``per_image``."""
    import torch.nn.functional as F

    gt = batch["depth_target"]
    has = batch.get("has_depth")
    if gt.ndim == 3:
        gt = gt[:, None]
    disp = disp.float()
    if tuple(disp.shape[-2:]) != tuple(gt.shape[-2:]):
        # resize the disparity, not the depth: interpolating depth across an edge would invent
        # in-between depths that no disparity map produces (Monodepth2's evaluation does the same)
        disp = F.interpolate(disp, size=tuple(gt.shape[-2:]), mode="bilinear", align_corners=False)
    if hasattr(model, "depth"):
        depth = model.depth(disp)
    else:
        from softennet.geometry.depth import disp_to_depth

        depth = disp_to_depth(disp, model.min_depth, model.max_depth)
    depth = depth.cpu().numpy()
    gt = gt.cpu().numpy()
    for b in range(gt.shape[0]):
        if has is not None and not bool(has[b]):
            continue
        g = gt[b, 0]
        if not ((g > MIN_EVAL_DEPTH) & (g <= MAX_EVAL_DEPTH)).any():
            continue
        m = depth_metrics(depth[b, 0], g)
        for k in per_image:
            per_image[k].append(m[k])


def format_metrics(metrics: dict) -> list[tuple[str, str]]:
    """(name, value) rows in the paper's column order, for tables."""
    order = (*DEPTH_KEYS, "lumen_iou", "mean_iou", "photometric", "photometric_identity", "scale_median", "scale_std",
             "n_depth_frames", "n_frames")
    rows = []
    for k in order:
        if k in metrics:
            v = metrics[k]
            rows.append((k, f"{v:.4f}" if isinstance(v, float) and math.isfinite(v) else str(v)))
    return rows
