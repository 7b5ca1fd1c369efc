"""Evaluation metrics (docs/method.md#evaluation): Eigen et al. depth metrics per image, lumen IoU over a split.

- :func:`depth_metrics` one image: mask 1e-3 < gt < 20 cm (strict: a depth at the cap means "20 cm or
  farther", docs/method.md#depth-metrics), per-image median scaling
  ``pred *= median(gt) / median(pred)``, clamp pred to [1e-3, 20], then abs_rel, sq_rel, rmse (cm),
  rmse_log, a1, a2, a3 (and ``scale``, the median ratio).
- :func:`confusion_counts` per-frame confusion matrices; :class:`IoUAccumulator` one over a whole
  split; ``lumen_iou`` is the IoU of class 1, ``mean_iou`` the mean of both class IoUs.
- :func:`evaluate` runs a model (docs/INTERFACES.md nets contract) over a dataset's target frames in
  three steps: :func:`batch_frame_values` gives one batch's per-frame values (the columns of
  :data:`softennet.metric_registry.FRAME_COLUMNS`), :class:`FrameValues` collects them (one row per
  frame) and reduces them to the split's metrics as :data:`softennet.metric_registry.METRICS` says
  (:func:`softennet.evaluation.reductions.split_value`: depth metrics averaged over frames, IoU over all
  labelled pixels, ``scale_median`` / ``scale_std`` of the median-scaling ratios),
  :func:`evaluate_frames` drives the loop and progress,
  :func:`frame_table_rows` names each frame by its sequence and frame index (the rows of a run's
  ``metrics_frames.csv``, :mod:`softennet.evaluation.frames_csv`).
"""
from __future__ import annotations

import inspect
from typing import Any, Callable, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset

from softennet.events import ProgressFn, emit
from softennet.geometry.depth import disp_to_depth
from softennet.geometry.warp import view_synthesis
from softennet.losses import photometric_map
from softennet.metric_registry import FRAME_KEYS, LUMEN_COUNTS, METRICS, Metric, frame_columns, group_metrics
from softennet.evaluation.reductions import split_value

MIN_EVAL_DEPTH = 1e-3  # cm
MAX_EVAL_DEPTH = 20.0  # cm
# the order evaluate's result dict has always had its groups in (metrics.jsonl lines keep it)
_RESULT_GROUPS = ("depth", "photometric", "lumen")


def _as_numpy(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"{name}: expected a numeric array or tensor, got dtype {arr.dtype}")
    return arr


def valid_depth(gt: np.ndarray, min_depth: float = MIN_EVAL_DEPTH, max_depth: float = MAX_EVAL_DEPTH) -> np.ndarray:
    """Boolean mask of the ground-truth depths (cm) that are scored: ``min_depth < gt < max_depth``.

    Strict at both ends, as Monodepth2's ``evaluate_depth``: a depth code at its maximum means
    "``max_depth`` or farther", so scoring it as ``max_depth`` would inflate the far-field errors.

    Args:
        gt: (...) float ground-truth depth (cm), numpy array (or tensor), any shape.
        min_depth, max_depth: the scored range (cm), both ends excluded.

    Returns:
        (...) bool mask of ``gt``'s shape.

    Example:
        >>> valid_depth(np.array([0.0, 5.0, 20.0]), 0.1, 20.0).tolist()
        [False, True, False]
    """
    return (gt > min_depth) & (gt < max_depth)


def depth_metrics(pred: Any, gt: Any, min_depth: float = MIN_EVAL_DEPTH, max_depth: float = MAX_EVAL_DEPTH) -> dict:
    """Eigen depth metrics of one image after per-image median scaling.

    Args:
        pred: (...) predicted depth (cm), numpy array or tensor of any shape (a frame: (H, W)).
        gt: (...) ground-truth depth (cm), the same shape; pixels outside (min_depth, max_depth) are
            ignored (see :func:`valid_depth`).

    Returns:
        dict of floats: abs_rel, sq_rel, rmse (cm), rmse_log, a1, a2, a3, scale (median ratio applied
        to pred), n_valid (pixels used).

    Raises:
        ValueError: shapes differ, no valid ground-truth pixel, or a non-finite / non-positive
            prediction on a valid pixel.

    Example:
        >>> gt = np.array([[2.0, 4.0], [6.0, 8.0]])
        >>> m = depth_metrics(gt / 2, gt)  # right up to scale: median scaling removes the factor
        >>> m["abs_rel"], m["a1"], m["scale"], m["n_valid"]
        (0.0, 1.0, 2.0, 4)
    """
    p = _as_numpy(pred, "pred").astype(np.float64)
    g = _as_numpy(gt, "gt").astype(np.float64)
    if p.shape != g.shape:
        raise ValueError(f"depth_metrics: pred {p.shape} and gt {g.shape} must have the same shape")
    mask = valid_depth(g, min_depth, max_depth)
    if not mask.any():
        raise ValueError(f"depth_metrics: no valid ground-truth pixel ({min_depth} < gt < {max_depth} cm)")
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


def confusion_counts(pred: Any, gt: Any, num_classes: int = 2, ignore_index: int = -1,
                     where: str = "confusion_counts") -> np.ndarray:
    """Confusion matrix of each frame.

    Args:
        pred, gt: (B, ...) integer label maps of one shape (numpy arrays or tensors; a frame is
            (H, W)), labels in 0..num_classes-1; ``gt`` may also be ``ignore_index``.
        num_classes: K; ignore_index: the ground-truth label that is not counted.
        where: names the caller in errors.

    Returns:
        (B, K, K) int64, ``[b, i, j]`` = pixels of frame b with ground truth i predicted as j.

    Example:
        >>> confusion_counts(np.array([[1, 1, 0]]), np.array([[1, 0, -1]])).tolist()
        [[[0, 1], [0, 1]]]
    """
    p = _as_numpy(pred, "pred")
    g = _as_numpy(gt, "gt")
    if p.shape != g.shape or g.ndim == 0:
        raise ValueError(f"{where}: pred {p.shape} and gt {g.shape} must have the same shape (B, ...)")
    frames = g.shape[0]
    frame = np.broadcast_to(np.arange(frames).reshape(frames, *([1] * (g.ndim - 1))), g.shape)
    keep = g != ignore_index
    p, g, frame = p[keep].astype(np.int64), g[keep].astype(np.int64), frame[keep]
    k = num_classes
    for name, arr in (("pred", p), ("gt", g)):
        if arr.size and (arr.min() < 0 or arr.max() >= k):
            raise ValueError(f"{where}: {name} labels must be in 0..{k - 1} "
                             f"(gt may also be {ignore_index}), got {sorted(set(arr.tolist()))[:5]}")
    return np.bincount((frame * k + g) * k + p, minlength=frames * k * k).reshape(frames, k, k)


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
        self.confusion += confusion_counts(p.reshape(1, -1), g.reshape(1, -1), self.num_classes, self.ignore_index,
                                           where="IoUAccumulator.update")[0]

    def add_confusion(self, confusion: Any) -> None:
        """Add counts already made: a (num_classes, num_classes) or (B, num_classes, num_classes) array."""
        c = np.asarray(confusion, dtype=np.int64)
        k = self.num_classes
        if c.shape[-2:] != (k, k) or c.ndim not in (2, 3):
            raise ValueError(f"IoUAccumulator.add_confusion: expected ({k}, {k}) or (B, {k}, {k}) counts, got {c.shape}")
        self.confusion += c.reshape(-1, k, k).sum(0)

    def iou(self) -> np.ndarray:
        """(num_classes,) per-class IoU, NaN where the class is in neither prediction nor ground truth."""
        tp = np.diag(self.confusion).astype(np.float64)
        union = self.confusion.sum(0) + self.confusion.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, tp / np.maximum(union, 1), np.nan)

    def mean_iou(self) -> float:
        """Mean IoU over the classes that occur (NaN when none does)."""
        iou = self.iou()
        present = iou[~np.isnan(iou)]
        return float(present.mean()) if present.size else float("nan")

    def compute(self) -> dict:
        """``lumen_iou`` (class 1) and ``mean_iou`` (mean over the classes that occur)."""
        return {"lumen_iou": float(self.iou()[1]), "mean_iou": self.mean_iou()}


# ---------------------------------------------------------------------------------------------
# evaluation of a model over a split: per-frame values, their collection, the loop


def _eval_indices(n: int, max_frames: Optional[int]) -> list[int]:
    """All indices, or ``max_frames`` evenly spaced ones (deterministic, spanning every sequence)."""
    if max_frames is None or max_frames >= n:
        return list(range(n))
    if max_frames <= 0:
        raise ValueError(f"max_frames: expected a positive number, got {max_frames}")
    return sorted(set(np.linspace(0, n - 1, max_frames).round().astype(int).tolist()))


def _resize(x: torch.Tensor, size) -> torch.Tensor:
    """(B, C, h, w) float map bilinearly resized to ``size`` (H, W), unchanged when it already is."""
    x = x.float()
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
    return x


def _depth_cm(model, disp: torch.Tensor) -> torch.Tensor:
    """Depth (B, 1, H, W) cm of disparity ``disp`` (B, 1, H, W) by the model's own conversion."""
    if hasattr(model, "depth"):
        return model.depth(disp)
    return disp_to_depth(disp, model.min_depth, model.max_depth)


def _depth_values(model, disp: torch.Tensor, batch: dict) -> dict[str, list]:
    """Each frame's Eigen metrics and median-scaling ratio; None for a frame without ground truth."""
    gt = batch["depth_target"]
    has = batch.get("has_depth")
    if gt.ndim == 3:
        gt = gt[:, None]
    # resize the disparity, not the depth: interpolating depth across an edge would invent
    # in-between depths that no disparity map produces (Monodepth2's evaluation does the same)
    depth = _depth_cm(model, _resize(disp, gt.shape[-2:])).cpu().numpy()
    gt = gt.cpu().numpy()
    columns: dict[str, list] = {name: [] for name in frame_columns("depth")}
    for b in range(gt.shape[0]):
        g = gt[b, 0]
        valid = (has is None or bool(has[b])) and bool(valid_depth(g).any())
        m = depth_metrics(depth[b, 0], g) if valid else {}
        for name, values in columns.items():
            values.append(m.get(name))
    return columns


def _photometric_values(model, target: torch.Tensor, disp: torch.Tensor, batch: dict, camera_model: str,
                        device, target_features: Optional[torch.Tensor] = None) -> dict[str, list]:
    """Each frame's photometric error of the predicted warp and of the unwarped source (see evaluate);
    None for a frame whose warp lands nowhere in the source. ``target_features``: the target's depth
    encoding from the forward pass, so the pose does not encode the target a second time."""
    source = batch["source"].to(device).float()
    depth = model.depth(_resize(disp, target.shape[-2:]))
    after = batch.get("source_after")
    reuse = {} if target_features is None else {"target_features": target_features}
    T_t2s = model.pose(target, source, source_after=None if after is None else after.to(device), **reuse)
    warped = view_synthesis(source, depth, T_t2s, batch["cam"].to(device).float(), model=camera_model)
    mask = warped["mask"].float().flatten(1)                          # (B, H*W)
    support = mask.sum(1)
    keep = (support > 0).tolist()
    columns = {}
    for name, synth in (("photometric", warped["image"]), ("photometric_identity", source)):
        per_frame = (photometric_map(target, synth).flatten(1) * mask).sum(1) / support.clamp(min=1)
        columns[name] = [v if k else None for v, k in zip(per_frame.tolist(), keep)]
    return columns


def _lumen_values(logits: torch.Tensor, labels: torch.Tensor) -> dict[str, list]:
    """Each frame's lumen pixel counts (:data:`~softennet.metric_registry.LUMEN_COUNTS`: tp, fp, fn, tn;
    class 1 is lumen, label -1 not counted) of the argmax of ``logits`` (B, 2, h, w) resized to
    ``labels`` (B, H, W)."""
    return lumen_count_values(_resize(logits, labels.shape[-2:]).argmax(1).cpu(), labels)


def lumen_count_values(pred: Any, labels: Any) -> dict[str, list]:
    """Each frame's :data:`~softennet.metric_registry.LUMEN_COUNTS` (tp, fp, fn, tn; class 1 is lumen,
    label -1 not counted).

    Args:
        pred: (B, H, W) int64 predicted labels (0 background, 1 lumen).
        labels: (B, H, W) int64 ground-truth labels (-1 not counted).

    Returns:
        ``{name: [B ints]}``, one list of pixel counts per name of ``LUMEN_COUNTS``.
    """
    c = confusion_counts(pred, labels, num_classes=2, ignore_index=-1, where="lumen")  # (B, gt, pred)
    counts = (c[:, 1, 1], c[:, 0, 1], c[:, 1, 0], c[:, 0, 0])
    return {name: values.tolist() for name, values in zip(LUMEN_COUNTS, counts)}


def _takes(fn: Callable, name: str) -> bool:
    """Whether the callable ``fn`` has a parameter ``name`` (models of the nets contract may not)."""
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def batch_frame_values(model, batch: dict, camera_model: str, device) -> dict[str, list]:
    """Run ``model`` on one batch; return its per-frame values, not yet averaged.

    Args:
        model, camera_model, device: as :func:`evaluate` (the model already in eval mode, no_grad).
        batch: a collated batch of the dataset's items (``target`` (B, 3, H, W) float in [0, 1], ...).

    Returns:
        {column of :data:`softennet.metric_registry.FRAME_COLUMNS`: list of B values (Python floats,
        ints for the pixel counts)}, with the columns
        of what the model and the batch give: depth (``disp``): the Eigen metrics and ``scale`` (None
        for a frame without valid ground truth); a model with ``pose`` on pairs with ``source`` and
        ``cam``: ``photometric``, ``photometric_identity`` (None where the warp lands nowhere);
        lumen (``lumen_logits``): ``tp``, ``fp``, ``fn``, ``tn`` pixel counts.
    """
    image = batch["target"].to(device).float()
    with_pose = hasattr(model, "pose") and "source" in batch and "cam" in batch
    reuse = with_pose and _takes(model.forward, "return_features") and _takes(model.pose, "target_features")
    out = dict(model(image, return_features=True) if reuse else model(image))
    features = out.pop("pose_features", None)
    values: dict[str, list] = {}
    if "disp" in out:
        values.update(_depth_values(model, out["disp"][0], batch))
        if with_pose:
            values.update(_photometric_values(model, image, out["disp"][0], batch, camera_model, device,
                                              target_features=features))
    if "lumen_logits" in out:
        values.update(_lumen_values(out["lumen_logits"].float(), batch["lumen_target"]))
    return values


class FrameValues:
    """The per-frame values of one evaluation: ``dataset_index`` (each frame's position in the
    evaluated dataset) and one list per column of
    :data:`~softennet.metric_registry.FRAME_COLUMNS`, all of the same length (None where a frame has
    no value), and their reduction to the split's metrics."""

    def __init__(self) -> None:
        self.dataset_index: list[int] = []
        self.columns: dict[str, list] = {}

    def __len__(self) -> int:
        return len(self.dataset_index)

    def add(self, values: dict[str, list], dataset_index: Sequence[int]) -> None:
        """Append the frames at ``dataset_index`` with their ``values`` (as :func:`batch_frame_values` returns)."""
        n = len(dataset_index)
        for name, column in values.items():
            if len(column) != n:
                raise ValueError(f"FrameValues.add: column {name} has {len(column)} values for {n} frames")
            self.columns.setdefault(name, [None] * len(self.dataset_index)).extend(column)
        for name, column in self.columns.items():
            if name not in values:
                column.extend([None] * n)
        self.dataset_index.extend(int(i) for i in dataset_index)

    def rows(self) -> list[dict]:
        """One dict per frame: ``dataset_index`` and every column (None where the frame has no value)."""
        return [{"dataset_index": i, **{name: column[r] for name, column in self.columns.items()}}
                for r, i in enumerate(self.dataset_index)]

    def reduce(self, metric: Metric) -> Optional[float]:
        """The split value of ``metric`` (:func:`softennet.evaluation.reductions.split_value`, by its ``reduce``),
        or None when no frame has its columns."""
        return split_value(metric, self.columns)

    def summary(self) -> dict:
        """The split's metrics: every registered metric the frames give, ``n_depth_frames`` (frames
        with depth ground truth, when the model has depth) and ``n_frames``."""
        result: dict = {}
        for group in _RESULT_GROUPS:
            for metric in group_metrics(group):
                value = self.reduce(metric)
                if value is not None:
                    result[metric.name] = value
            if group == "depth" and "scale" in self.columns:
                result["n_depth_frames"] = sum(v is not None for v in self.columns["scale"])
        result["n_frames"] = len(self)
        return result


def evaluate_frames(model, dataset, eval_cfg, device, max_frames: Optional[int] = None,
                    progress: Optional[ProgressFn] = None) -> FrameValues:
    """Run ``model`` over ``dataset``'s target frames (or ``max_frames`` evenly spaced ones) and return
    their per-frame values. The model runs in eval mode under no_grad and is put back in its
    previous mode.

    Args:
        model, dataset, eval_cfg, device, max_frames, progress: as :func:`evaluate` (images
            ``target`` (B, 3, H, W) float in [0, 1]).

    Returns:
        :class:`FrameValues`: one row per frame evaluated (floats and int pixel counts per column of
        :data:`softennet.metric_registry.FRAME_COLUMNS`), its :meth:`~FrameValues.summary` the split's
        metrics.
    """
    device = torch.device(device)
    indices = _eval_indices(len(dataset), max_frames)
    frames = FrameValues()
    if not indices:  # e.g. a data set too small for a val split: nothing to measure
        return frames
    loader = DataLoader(Subset(dataset, indices), batch_size=int(eval_cfg.batch_size), shuffle=False, num_workers=0)
    camera_model = getattr(dataset, "camera_model", "pinhole")
    split = getattr(dataset, "split", "")
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for batch in loader:
                n = batch["target"].shape[0]
                frames.add(batch_frame_values(model, batch, camera_model, device), indices[len(frames):len(frames) + n])
                emit(progress, "eval", len(frames), len(indices), split)
    finally:
        model.train(was_training)
    return frames


def evaluate(model, dataset, eval_cfg, device, max_frames: Optional[int] = None,
             progress: Optional[ProgressFn] = None) -> dict:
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
        progress: None, or a callback receiving an ``eval`` :class:`~softennet.events.ProgressEvent`
            (``label`` the dataset's ``split``) after each batch.

    Returns:
        dict: the depth metrics averaged over frames with valid ground truth (when the model has the
        depth task and the split has depth), ``scale_median`` (median of the median-scaling ratios),
        ``scale_std`` (std of ratio / median, as Monodepth2), ``n_depth_frames``;
        ``lumen_iou``, ``mean_iou`` (lumen task, over labelled pixels); ``n_frames``. An empty
        dataset gives ``{"n_frames": 0}``.
        For a model with a ``pose`` method and pairs with ``source`` and ``cam``
        (docs/method.md#photometric-diagnostics): ``photometric``, the
        photometric error (the training loss's ``photometric_map`` at its defaults: eta 0.85, the
        3x3 box SSIM, whatever the run's ``loss.ssim``, so that runs compare on one yardstick) of the
        source warped into the target with the predicted full-resolution depth and pose, averaged
        over each frame's ego-mask pixels, with no validity mask or clip; ``photometric_identity``,
        the same for the unwarped source. Unlike the training term (a mean over V, whose support
        grows as the model learns), both are means over a fixed support, so they are comparable
        across epochs. Every key but the counts is a metric of :mod:`softennet.metric_registry`.
    """
    return evaluate_frames(model, dataset, eval_cfg, device, max_frames, progress).summary()


def frame_table_rows(frames: FrameValues, dataset) -> list[dict]:
    """The rows of the per-frame table (:func:`softennet.evaluation.frames_csv.write_frame_table`).

    Args:
        frames: the :class:`FrameValues` of :func:`evaluate_frames` (no tensors: Python numbers).
        dataset: what was evaluated, with ``target_frame(i) -> (sequence, frame index)``, as
            :meth:`softennet.data.pairs.PairDataset.target_frame`.

    Returns:
        list of dicts, one per frame: ``sequence``, ``index`` (the frame index of its file name)
        and its values (None where it has none).
    """
    if not hasattr(dataset, "target_frame"):
        raise TypeError(f"frame_table_rows: {type(dataset).__name__} cannot name its frames "
                        "(no target_frame(index) -> (sequence, frame index))")
    rows = []
    for row in frames.rows():
        key = dataset.target_frame(row.pop("dataset_index"))
        rows.append({**dict(zip(FRAME_KEYS, key)), **row})
    return rows


def format_metrics(metrics: dict) -> list[tuple[str, str]]:
    """The metrics as text rows for a table.

    Args:
        metrics: the dict of :func:`evaluate` (Python floats and ints, no tensors).

    Returns:
        list of (name, formatted value) in the registry's order (the paper's columns first), then
        the frame counts.

    Example:
        >>> format_metrics({"n_frames": 4, "abs_rel": 0.123456})
        [('abs_rel', '0.1235'), ('n_frames', '4')]
    """
    rows = [(m.name, m.format(metrics[m.name])) for m in METRICS.values() if m.name in metrics]
    return rows + [(k, str(metrics[k])) for k in ("n_depth_frames", "n_frames") if k in metrics]
