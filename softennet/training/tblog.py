"""TensorBoard event files of one run (``<run_dir>/tb/``): what the trainer logs for people to watch.

:class:`TrainLog` is called at the trainer's existing log points only, never per step:

- :meth:`TrainLog.train` with the ``metrics.jsonl`` training record (every ``train.log_every_steps``
  steps): each loss term as ``loss/<term>``, the learned task weights as ``weights/g1`` (depth) and
  ``weights/g2`` (lumen), and ``train/alpha``, ``train/lr``, ``train/pairs_per_s``;
- :meth:`TrainLog.evaluation` after each validation: the registry's metrics as ``val/<metric>`` and
  ``val/frames``, an image grid of :data:`GRID_FRAMES` fixed validation frames, one row per frame:
  input, predicted depth (colour map, near = bright, one scale over the grid) and lumen probability.

The x axis is the global step. The writer opens on the first event (a finished run that is only
re-evaluated writes nothing). A resumed run passes the step of its checkpoint to :meth:`begin`; when
event files exist already, the writer starts with ``purge_step = step + 1``, so TensorBoard drops
the points the stopped attempt wrote after its checkpoint and every step appears once. The trainer
logs an evaluation after the checkpoint that follows it, for the same reason. Writes are queued
and flushed by the writer's thread, after each evaluation and on :meth:`close`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch

from softennet.metric_registry import METRICS

GRID_FRAMES = 3  # validation frames in the image grid
TASK_WEIGHTS = ("g1", "g2")  # the learned task weights of a training record (depth, lumen)
TRAIN_SCALARS = ("alpha", "lr", "pairs_per_s")
NOT_LOGGED = ("kind", "epoch", "step", "split")
DEPTH_COLORMAP = "magma"


def grid_indices(n_items: int, n: int = GRID_FRAMES) -> list[int]:
    """``n`` frame indices spread evenly over ``n_items`` (first and last included; fewer when short)."""
    if n_items <= 0:
        return []
    return sorted({int(i) for i in torch.linspace(0, n_items - 1, min(n, n_items)).round().tolist()})


def depth_colours(depth: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` depth (cm) -> ``(B, 3, H, W)`` RGB in [0, 1], near bright. One scale for the
    batch: its 2nd to 98th depth percentile, so frames of one grid compare."""
    import matplotlib

    d = depth.detach().float().cpu()
    lo, hi = torch.quantile(d.flatten(), torch.tensor([0.02, 0.98])).tolist()
    near = 1.0 - ((d - lo) / max(hi - lo, 1e-6)).clamp(0, 1)
    rgb = matplotlib.colormaps[DEPTH_COLORMAP](near[:, 0].numpy())[..., :3]  # (B, H, W, 3)
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float()


def frame_grid(model, dataset, device: torch.device, n: int = GRID_FRAMES) -> Optional[torch.Tensor]:
    """``(3, H', W')`` grid of ``n`` fixed frames of ``dataset`` (:func:`grid_indices`): per row the input,
    the predicted depth (:func:`depth_colours`, when the model has depth) and the lumen probability
    (when it has lumen). None for an empty dataset. The model is left in the mode it was in."""
    from torchvision.utils import make_grid

    indices = grid_indices(len(dataset), n)
    if not indices:
        return None
    images = torch.stack([dataset[i]["target"] for i in indices])
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            out = model(images.to(device))
    finally:
        model.train(was_training)
    columns = [images]
    if "disp" in out:
        columns.append(depth_colours(model.depth(out["disp"][0])))
    if "lumen_logits" in out:
        columns.append(torch.softmax(out["lumen_logits"].float(), 1)[:, 1:2].cpu().expand(-1, 3, -1, -1))
    rows = torch.stack(columns, 1).flatten(0, 1)  # frame-major: each frame's columns side by side
    return make_grid(rows, nrow=len(columns), padding=2, pad_value=1.0)


class TrainLog:
    """TensorBoard writer of one run; a disabled one (``enabled=False``) does nothing."""

    def __init__(self, log_dir: Path, enabled: bool = True):
        self.log_dir = Path(log_dir)
        self.enabled = enabled
        self.after_step = 0
        self._writer = None

    def begin(self, after_step: int) -> None:
        """Training goes on after global step ``after_step`` (0: from scratch, else a checkpoint's)."""
        self.after_step = int(after_step)

    @property
    def writer(self):
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            earlier = self.log_dir.is_dir() and any(self.log_dir.glob("events.out.tfevents.*"))
            self._writer = SummaryWriter(str(self.log_dir), purge_step=self.after_step + 1 if earlier else None)
        return self._writer

    def train(self, record: dict) -> None:
        """One training record of ``metrics.jsonl`` (``step``, loss terms, g1/g2, alpha, lr, pairs_per_s)."""
        if not self.enabled:
            return
        step = int(record["step"])
        for key, value in record.items():
            if key in NOT_LOGGED or not isinstance(value, (int, float)):
                continue
            group = "weights" if key in TASK_WEIGHTS else "train" if key in TRAIN_SCALARS else "loss"
            self.writer.add_scalar(f"{group}/{key}", value, step)

    def evaluation(self, step: int, metrics: dict, model, dataset, device: torch.device) -> None:
        """The validation ``metrics`` at global ``step`` and the frame grid of ``model`` on ``dataset``."""
        if not self.enabled:
            return
        for name in METRICS:
            value = metrics.get(name)
            if isinstance(value, (int, float)):
                self.writer.add_scalar(f"val/{name}", value, step)
        grid = frame_grid(model, dataset, device)
        if grid is not None:
            self.writer.add_image("val/frames", grid, step)
        self.writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
