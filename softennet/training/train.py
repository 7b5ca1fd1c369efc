"""The training loop: one variant, resumable. The only place that steps an optimiser.

``train(config, run_dir)`` trains one configuration and writes into ``run_dir``:

- ``config.yaml``   the resolved configuration
- ``metrics.jsonl`` one JSON object per line: ``{"kind": "train", ...}`` every ``log_every_steps``
  steps (losses, alpha, lr, g1/g2, pairs/s) and ``{"kind": "val", ...}`` per evaluation; ``epoch``
  is the 0-based index of the epoch in progress (train) or just evaluated (val), ``step`` the
  global step
- ``metrics_frames.csv`` the same test evaluation per frame (:mod:`softennet.evaluation.frames_csv`): one row
  per test frame, whose means are ``metrics.json``'s depth values
- ``metrics.json``  final test metrics of the best checkpoint (written last: its presence means done),
  with ``best_epoch`` (0-based index), ``best_metric``, ``best_value``, ``epochs_completed``,
  ``global_step``, ``train_wall_s``, ``camera_model``
- ``checkpoints/last.pt`` and ``checkpoints/best.pt`` (atomic), ``log.txt``, ``env.json``
- ``tb/``           TensorBoard event files (``logging.tensorboard``; :mod:`softennet.training.tblog`)
- ``fingerprint.json``  the digests of the code and data the run came from (:mod:`softennet.fingerprint`)

With ``data.lumen_labels`` the run's lumen labels are another run's pseudo-labels: ``train`` computes
them first, or reuses them (:mod:`softennet.training.pseudo`; a run directory named by ``from`` is resolved to
its id before this run's id is taken).

Checkpoints are written and read through :mod:`softennet.checkpoint` (their layout and the
meaning of their epoch fields are documented there). The policy (what resuming and evaluation need,
no more):

- ``last.pt`` with the full training state every ``train.checkpoint_every_steps`` steps and at the
  end of every epoch but the last, never twice for one step;
- ``best.pt`` (weights only: model, task weighting, metadata) when an evaluation is the best so far;
  with ``eval.best_metric: last`` only at the final evaluation (it always wins, so an earlier
  ``best.pt`` would only be overwritten);
- at the end of the last epoch ``last.pt`` becomes weights only (``complete=True``, before the test
  evaluation), as a finished run's optimiser state can never be used again (another epoch count is
  another configuration); where those final weights are ``best.pt``'s it holds none of its own but
  names ``best.pt`` (``weights_of``), so a finished run stores its weights once.

Precision (:mod:`softennet.precision`, ``train.precision``): the networks run under autocast at the
resolved precision; their outputs are cast to float32 before view synthesis and the losses, and the
weights, task weights, optimiser state and evaluation stay float32. Evaluation runs in float32.

Compilation (:mod:`softennet.training.compile`, ``train.compile``): the forward pass of a training step (the
networks and the losses) runs through ``torch.compile`` where the choice resolves so (its backward is
compiled with it); evaluation stays eager. Not part of the run id; ``env.json`` records the choice
(``compile``), also when ``auto`` fell back to eager after a failed compile.

An interrupted run resumes from ``checkpoints/last.pt``: model, optimiser, schedulers, task weights,
gradient scaler, RNG states, epochs completed, position in the epoch's data order, the precision and
the length of ``metrics.jsonl`` at that moment are restored, so a resumed CPU run ends with the same
numbers as an uninterrupted one.
"""
from __future__ import annotations

import json
import math
import os
import random
import time
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from softennet.checkpoint import CheckpointError, CheckpointMeta, load_weights, read_checkpoint, save_checkpoint
from softennet.training.compile import CompileChoice, CompiledStep, resolve_compile
from softennet.config import LAST_CHECKPOINT, Config, config_hash, dump_yaml, load_config
from softennet.data.pairs import build_datasets
from softennet.device import resolve_device
from softennet.errors import UserError
from softennet.events import ProgressFn, check_progress, emit
from softennet.fingerprint import run_fingerprint, write_run_fingerprint
from softennet.evaluation.frames_csv import FRAMES_FILE, write_frame_table
from softennet.losses import build_weighting, compute_losses
from softennet.evaluation.metrics import evaluate, evaluate_frames, frame_table_rows
from softennet.nets.softennet import SoftEnNet
from softennet.precision import Precision, PrecisionError, network_autocast, resolve_precision, to_float32
from softennet.training.pseudo import ensure_pseudo_labels, resolve_source
from softennet.runfiles import append_jsonl, atomic_write_text, env_info, truncate_jsonl
from softennet.training.tblog import TrainLog


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or infinite; the message names the step and the term."""




# ---------------------------------------------------------------------------------------------
# small pieces


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def epoch_order(n_items: int, seed: int, epoch: int) -> list[int]:
    """Deterministic shuffled order of the training pairs for one epoch."""
    gen = torch.Generator().manual_seed(seed * 100_003 + epoch)
    return torch.randperm(n_items, generator=gen).tolist()


def _rng_state() -> dict:
    """The RNG states as tensors and plain values, as a weights-only checkpoint holds them: torch's
    (and CUDA's) as uint8 tensors, numpy's MT19937 as ints and a list of 624 ints, Python's as a
    tuple of ints."""
    np_state = np.random.get_state(legacy=False)
    version, internal, gauss = random.getstate()
    state = {"torch": torch.get_rng_state(),
             "numpy": {"bit_generator": np_state["bit_generator"], "key": np_state["state"]["key"].tolist(),
                       "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                       "gauss": float(np_state["gauss"])},
             "python": (version, tuple(internal), gauss)}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    # the generators take CPU byte tensors, wherever the checkpoint was mapped to
    torch.set_rng_state(state["torch"].cpu())
    saved = state["numpy"]
    np.random.set_state({"bit_generator": saved["bit_generator"],
                         "state": {"key": np.asarray(saved["key"], dtype=np.uint32), "pos": saved["pos"]},
                         "has_gauss": saved["has_gauss"], "gauss": saved["gauss"]})
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def _scalar(v: Any) -> float:
    return float(v.detach().float().item()) if torch.is_tensor(v) else float(v)


class _Log:
    """Appends human-readable lines to ``log.txt`` (and flushes each one)."""

    def __init__(self, path: Path):
        self.path = path

    def __call__(self, msg: str) -> None:
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        with open(self.path, "a") as fh:
            fh.write(f"{stamp} {msg}\n")


# ---------------------------------------------------------------------------------------------
# the loop


def check_lumen_supervision(cfg: Config) -> None:
    """A lumen task needs labels to train on: the dataset's own, or pseudo-labels from another run."""
    if "lumen" in cfg.model.tasks and cfg.data.train_labels == "none" and cfg.data.lumen_labels is None:
        raise UserError("data.train_labels: 'none' hides the lumen labels the lumen task trains on; give "
                        "data.lumen_labels (pseudo-labels from a depth run) or drop the lumen task")


class Trainer:
    """Holds the state of one training run; :func:`train` is the public entry point."""

    def __init__(self, cfg: Config, run_dir: Path, progress: Optional[ProgressFn] = None):
        self.cfg = cfg
        self.run_dir = run_dir
        self.ckpt_dir = run_dir / "checkpoints"
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = run_dir / "metrics.jsonl"
        self.log = _Log(run_dir / "log.txt")
        self.tb = TrainLog(run_dir / "tb", enabled=cfg.logging.tensorboard)
        self.progress = check_progress(progress)
        self.env_written = False
        self.device = resolve_device(cfg.device)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)

        check_lumen_supervision(cfg)
        self.datasets = build_datasets(cfg.data, seed=cfg.seed, progress=self.progress)
        self.camera_model = self.datasets["train"].camera_model
        if cfg.data.num_workers > 0:  # decoded once here, shared by the forked DataLoader workers
            self.datasets["train"].preload()
        # after the data: rendering or decoding it on first use (not when cached) may draw from the
        # global generators (Python's does), which must not make a run depend on the cache
        seed_everything(cfg.seed)
        self.model = SoftEnNet.from_config(cfg.model).to(self.device)
        self.has_depth = "depth" in cfg.model.tasks
        self.weighting = build_weighting(cfg.loss, cfg.model.tasks)
        if self.weighting is not None:
            self.weighting.to(self.device)
        groups = [{"params": [p for p in self.model.parameters() if p.requires_grad],
                   "weight_decay": cfg.optim.weight_decay}]
        if self.weighting is not None:
            groups.append({"params": list(self.weighting.parameters()), "weight_decay": 0.0})
        # the fused kernel: one pass over each parameter instead of several (half the step's optimiser
        # time for the 32M parameters of the two-task model on a CPU); same update up to rounding
        self.optimizer = torch.optim.Adam(groups, lr=cfg.optim.lr, fused=self.device.type in ("cpu", "cuda"))
        self.scheduler = torch.optim.lr_scheduler.MultiStepLR(
            self.optimizer, milestones=cfg.optim.lr_milestones, gamma=cfg.optim.lr_gamma)
        n_train = len(self.datasets["train"])
        if n_train == 0:
            raise UserError(f"data: the training split is empty ({cfg.data.dataset} at {cfg.data.root or 'phantom cache'})")
        batches = n_train // cfg.train.batch_size or 1
        self.steps_per_epoch = min(batches, cfg.train.max_steps_per_epoch or batches)
        self._set_precision(resolve_precision(cfg.train.precision, self.device.type))
        self.epochs_completed = 0  # also the 0-based index of the epoch in progress
        self.step_in_epoch = 0
        self.global_step = 0
        self.best_value: Optional[float] = None
        self.best_epoch: Optional[int] = None
        self.wall_s = 0.0

    def _set_precision(self, precision: Precision) -> None:
        """Use ``precision`` for the networks (a gradient scaler only for fp16), and the compile
        choice for it (``train.compile``, :mod:`softennet.training.compile`)."""
        self.precision = precision
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=precision.uses_scaler)
        choice = resolve_compile(self.cfg.train.compile, self.device.type, precision.name)
        self.step_fn = CompiledStep(self._forward_losses, choice, on_fallback=self._compile_fell_back)

    def _compile_fell_back(self, choice: CompileChoice) -> None:
        self.log(f"train.compile: {choice.reason}")
        if self.env_written:  # env.json says what the run trains with
            self.write_env()

    def write_env(self) -> None:
        """``env.json``: versions, host, device, the resolved precision and compile choice."""
        env = env_info(self.device, precision=self.precision.to_dict())
        env["compile"] = self.step_fn.choice.to_dict()
        atomic_write_text(self.run_dir / "env.json", json.dumps(env, indent=2, sort_keys=True))
        self.env_written = True

    # -- checkpoints -----------------------------------------------------------------------
    def _meta(self, complete: bool = False) -> CheckpointMeta:
        return CheckpointMeta(epochs_completed=self.epochs_completed, global_step=self.global_step,
                              best_value=self.best_value, best_epoch=self.best_epoch,
                              config_hash=config_hash(self.cfg), camera_model=self.camera_model,
                              complete=complete, wall_s=self.wall_s, precision=self.precision.name)

    def _weighting_state(self) -> Optional[dict]:
        return self.weighting.state_dict() if self.weighting is not None else None

    def _training_state(self) -> dict:
        """What resuming needs beyond the weights: optimiser, schedulers, RNG and data position."""
        return {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "rng": _rng_state(),
            "step_in_epoch": self.step_in_epoch,
            "data_order": epoch_order(len(self.datasets["train"]), self.cfg.seed, self.epochs_completed),
            "jsonl_lines": _count_lines(self.jsonl),
        }

    def save(self, name: str) -> None:
        """``last``: the full resumable state; ``best``: weights only."""
        training = self._training_state() if name == "last" else None
        save_checkpoint(self.ckpt_dir / f"{name}.pt", self._meta(), self.model.state_dict(),
                        self._weighting_state(), training)

    def save_final(self, weights_in_best: bool) -> None:
        """``last.pt`` once every epoch is trained: weights only (``complete``), or, when
        ``weights_in_best`` (best.pt was just written from these weights), a reference to best.pt."""
        path = self.ckpt_dir / "last.pt"
        if weights_in_best:
            save_checkpoint(path, self._meta(complete=True), None, weights_of="best")
        else:
            save_checkpoint(path, self._meta(complete=True), self.model.state_dict(), self._weighting_state())

    def try_resume(self) -> bool:
        path = self.ckpt_dir / "last.pt"
        if not path.exists():
            return False
        try:
            ckpt = read_checkpoint(path, map_location=self.device)
        except CheckpointError as exc:  # a corrupt checkpoint is never silently replaced
            raise CheckpointError(f"{exc}; move it away to restart the run") from None
        meta = ckpt.meta
        if meta.config_hash != config_hash(self.cfg):
            raise CheckpointError(f"{path}: checkpoint belongs to another configuration "
                                  f"({meta.config_hash} != {config_hash(self.cfg)})")
        load_weights(ckpt, self.model, self.weighting)
        self.epochs_completed, self.global_step = meta.epochs_completed, meta.global_step
        self.best_value, self.best_epoch = meta.best_value, meta.best_epoch
        self.wall_s = meta.wall_s or 0.0
        self._keep_precision(meta.precision, path)
        if meta.complete:  # training finished: nothing left to train, only to evaluate (again)
            self.log(f"resumed from {path}: run already complete after {self.epochs_completed} epochs; "
                     "evaluating again")
            return True
        if ckpt.training is None:
            raise CheckpointError(f"{path}: neither complete nor holding a training state; move it away "
                                  "to restart the run")
        self._restore_training(ckpt.training)
        self.log(f"resumed from {path} after {self.epochs_completed} epochs, step {self.global_step}")
        return True

    def _keep_precision(self, trained_in: Optional[str], path: Path) -> None:
        """A resumed run goes on in the precision it was trained in (``auto`` may resolve otherwise
        on another machine); an explicit ``train.precision`` never differs (it is part of the id)."""
        if trained_in is None or trained_in == self.precision.name:
            return
        try:
            resolve_precision(trained_in, self.device.type)  # only: can this device continue it?
        except PrecisionError as exc:
            raise CheckpointError(f"{path}: trained in {trained_in}, which this device cannot continue ({exc})") from None
        self.log(f"train.precision {self.cfg.train.precision}: keeping {trained_in}, the precision {path} was "
                 f"trained in (this machine would pick {self.precision.name})")
        self._set_precision(Precision(trained_in, self.cfg.train.precision, f"kept from {path.name}"))

    def _restore_training(self, training: dict) -> None:
        self.optimizer.load_state_dict(training["optimizer"])
        self.scheduler.load_state_dict(training["scheduler"])
        self.scaler.load_state_dict(training["scaler"])
        _set_rng_state(training["rng"])
        self.step_in_epoch = training["step_in_epoch"]
        truncate_jsonl(self.jsonl, training["jsonl_lines"])

    # -- one step --------------------------------------------------------------------------
    def _forward_networks(self, batch: dict) -> tuple[dict, dict, Optional[torch.Tensor]]:
        """The networks on one batch, under autocast at the run's precision: (outputs of the targets,
        of the sources, T_t2s (B, 4, 4) or None), every floating tensor cast to float32."""
        target, source = batch["target"], batch["source"]
        with network_autocast(self.precision, self.device.type):
            # both frames in one batch through the networks; the pose decoder reuses their depth encoding
            both = self.model(torch.cat([target, source], 0), return_features=self.has_depth)
            n = target.shape[0]
            outputs_t = {k: ([d[:n] for d in v] if isinstance(v, list) else v[:n]) for k, v in both.items()}
            outputs_s = {k: ([d[n:] for d in v] if isinstance(v, list) else v[n:]) for k, v in both.items()}
            T_t2s = None
            if self.has_depth:  # the pose decoder's convolutions autocast, its geometry float32
                T_t2s = self.model.pose(target, source, target_features=outputs_t.pop("pose_features"),
                                        source_features=outputs_s.pop("pose_features"),
                                        source_after=batch.get("source_after"))
        return to_float32(outputs_t), to_float32(outputs_s), T_t2s

    def _forward_losses(self, batch: dict) -> dict:
        outputs_t, outputs_s, T_t2s = self._forward_networks(batch)
        # outside autocast: view synthesis, the losses and the task weights in float32
        return compute_losses(batch, outputs_t, outputs_s, T_t2s, self.cfg.loss, self.camera_model,
                              weighting=self.weighting, model_cfg=self.cfg.model)

    def _check_finite(self, losses: dict) -> None:
        for name, value in losses.items():
            if torch.is_tensor(value) and not torch.isfinite(value.detach()).all():
                raise NonFiniteLossError(
                    f"step {self.global_step}: loss term '{name}' is not finite ({_scalar(value)})")

    def _forward_backward(self, batch: dict, forward_losses: Callable[[dict], dict]) -> dict:
        losses = forward_losses(batch)
        self._check_finite(losses)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses["total"]).backward()
        return losses

    def train_step(self, batch: dict) -> dict:
        self.model.train()
        batch = _to_device(batch, self.device)
        # the forward pass compiled or eager (train.compile); a failed compile falls back before the update
        losses = self.step_fn(lambda forward_losses: self._forward_backward(batch, forward_losses))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return losses

    # -- evaluation --------------------------------------------------------------------------
    def evaluate(self, split: str) -> dict:
        return evaluate(self.model, self.datasets[split], self.cfg.eval, self.device,
                        max_frames=self.cfg.data.max_eval_frames, progress=self.progress)

    def _is_better(self, metrics: dict) -> bool:
        if self.cfg.eval.best_metric == "last":
            return True
        value = metrics.get(self.cfg.eval.best_metric)
        if value is None or not math.isfinite(value):
            return self.best_value is None
        if self.best_value is None:
            return True
        return value < self.best_value if self.cfg.eval.best_mode == "min" else value > self.best_value

    # -- the loop --------------------------------------------------------------------------
    def _loader(self, order: list[int], epoch: int) -> DataLoader:
        bs = self.cfg.train.batch_size
        start = self.step_in_epoch * bs
        indices = order[start:self.steps_per_epoch * bs]
        ds = self.datasets["train"]
        # the loader's own generator: a new iterator draws its workers' base seed from it, not from the
        # global one, so a run resumed mid-epoch (one iterator more) leaves the global generator as
        # the uninterrupted run does
        generator = torch.Generator().manual_seed(self.cfg.seed * 100_003 + epoch)
        return DataLoader(Subset(ds, indices), batch_size=bs, shuffle=False, drop_last=True,
                          num_workers=self.cfg.data.num_workers, pin_memory=self.device.type == "cuda",
                          generator=generator)

    def run(self) -> dict:
        self.tb.begin(self.global_step)
        try:
            while self.epochs_completed < self.cfg.train.epochs:
                epoch = self.epochs_completed  # the 0-based index of the epoch trained now
                self._train_epoch(epoch)
                self._end_epoch(epoch)
        finally:
            self.tb.close()
        return self.finish()

    def _train_epoch(self, epoch: int) -> None:
        """The remaining steps of epoch ``epoch`` (all of them unless resumed mid-epoch)."""
        cfg = self.cfg
        alpha = cfg.alpha.at(epoch)
        if hasattr(self.model, "set_alpha"):
            self.model.set_alpha(alpha)
        ds = self.datasets["train"]
        if hasattr(ds, "set_epoch"):
            ds.set_epoch(epoch)
        order = epoch_order(len(ds), cfg.seed, epoch)
        t_last = time.perf_counter()
        pairs_since = 0
        for batch in self._loader(order, epoch):
            t0 = time.perf_counter()
            losses = self.train_step(batch)
            self.step_in_epoch += 1
            self.global_step += 1
            pairs_since += batch["target"].shape[0]
            self.wall_s += time.perf_counter() - t0
            now = time.perf_counter()
            pairs_per_s = pairs_since / max(now - t_last, 1e-9)
            scalars = {k: _scalar(v) for k, v in losses.items()}
            if self.global_step % cfg.train.log_every_steps == 0 or self.step_in_epoch == self.steps_per_epoch:
                record = {"kind": "train", "epoch": epoch, "step": self.global_step, "alpha": alpha,
                          "lr": self.optimizer.param_groups[0]["lr"], **scalars,
                          "pairs_per_s": round(pairs_per_s, 3)}
                append_jsonl(self.jsonl, record)
                self.tb.train(record)
                t_last, pairs_since = now, 0
            emit(self.progress, "train", self.global_step, cfg.train.epochs * self.steps_per_epoch, epoch=epoch,
                 losses=scalars, pairs_per_s=pairs_per_s)
            # the epoch's last step is saved by _end_epoch
            if self.global_step % cfg.train.checkpoint_every_steps == 0 and self.step_in_epoch < self.steps_per_epoch:
                self.save("last")

    def _end_epoch(self, epoch: int) -> None:
        """After epoch ``epoch``: step the LR schedule, evaluate when due, keep best.pt, save last.pt
        (the checkpoint policy of the module docstring)."""
        cfg = self.cfg
        final = epoch + 1 == cfg.train.epochs
        best_saved = False
        self.scheduler.step()
        val = None
        if (epoch + 1) % cfg.train.eval_every_epochs == 0 or final:
            val = self.evaluate(cfg.eval.val_split)
            append_jsonl(self.jsonl, {"kind": "val", "epoch": epoch, "step": self.global_step,
                                      "split": cfg.eval.val_split, **val})
            self.log(f"epoch {epoch} {cfg.eval.val_split}: "
                     + ", ".join(f"{k}={v:.4f}" for k, v in val.items() if isinstance(v, float)))
            if self._is_better(val):
                self.best_value = val.get(cfg.eval.best_metric)
                self.best_epoch = epoch
                self.epochs_completed, self.step_in_epoch = epoch + 1, 0
                if final or cfg.eval.best_metric != LAST_CHECKPOINT:
                    self.save("best")
                    best_saved = True
        self.epochs_completed, self.step_in_epoch = epoch + 1, 0
        if final:
            self.save_final(weights_in_best=best_saved)
        else:
            self.save("last")
        if val is not None:  # after last.pt: an attempt stopped before it re-evaluates, never logs twice
            self.tb.evaluation(self.global_step, val, self.model, self.datasets[cfg.eval.val_split], self.device)

    def finish(self) -> dict:
        best = self.ckpt_dir / "best.pt"
        if best.exists():
            load_weights(read_checkpoint(best, map_location=self.device), self.model, self.weighting)
        test_frames = evaluate_frames(self.model, self.datasets["test"], self.cfg.eval, self.device,
                                      max_frames=self.cfg.data.max_eval_frames, progress=self.progress)
        test = test_frames.summary()
        # the per-frame table first: metrics.json, written last, marks the run done, and its depth
        # values are the means of these rows
        write_frame_table(self.run_dir / FRAMES_FILE, frame_table_rows(test_frames, self.datasets["test"]))
        result = {**test, "best_epoch": self.best_epoch, "best_metric": self.cfg.eval.best_metric,
                  "best_value": self.best_value, "epochs_completed": self.epochs_completed,
                  "global_step": self.global_step, "train_wall_s": round(self.wall_s, 3),
                  "camera_model": self.camera_model}
        atomic_write_text(self.run_dir / "metrics.json", json.dumps(result, indent=2, sort_keys=True))
        self.log("finished: " + ", ".join(f"{k}={v:.4f}" for k, v in test.items() if isinstance(v, float)))
        return result


def _count_lines(path: Path) -> int:
    if not path.exists():
        return 0
    with open(path, "rb") as fh:
        return sum(1 for _ in fh)


def train(config: Union[Config, dict, str, Path], run_dir: Union[str, Path],
          progress: Optional[ProgressFn] = None) -> dict:
    """Train one configuration into ``run_dir`` (resuming if a checkpoint is there); return test metrics.

    ``progress``: None (or False) reports nothing; a callable receives the run's
    :class:`~softennet.events.ProgressEvent` s: ``train`` after each step (``done`` the global step
    of ``total`` over all epochs; ``info``: ``epoch``, ``losses``, ``pairs_per_s``) and those of the
    data it reads, the pseudo-labels it computes and its evaluations (``decode``, ``pseudo_labels``,
    ``eval``). Bars on stderr: :func:`softennet.bars.event_bars`.
    """
    cfg = config if isinstance(config, Config) else load_config(config)
    cfg = resolve_source(cfg)  # data.lumen_labels.from as a run directory: its id and place
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_file = run_dir / "config.yaml"
    if cfg_file.exists():
        existing = load_config(str(cfg_file))
        if config_hash(existing) != config_hash(cfg):
            raise UserError(f"{cfg_file}: run directory holds another configuration "
                            f"(id {config_hash(existing)}, asked {config_hash(cfg)}); use a new --run-dir")
    atomic_write_text(cfg_file, dump_yaml(cfg))
    if cfg.data.lumen_labels is not None:  # computed once, cached in the labels' run directory
        ensure_pseudo_labels(cfg.data.lumen_labels, progress=progress,
                             log=_Log(run_dir / "log.txt"), device=resolve_device(cfg.device))
    trainer = Trainer(cfg, run_dir, progress)
    resuming = (trainer.ckpt_dir / "last.pt").exists()
    changed = write_run_fingerprint(run_dir, run_fingerprint(cfg), resuming)  # code and data digests (fingerprint.py)
    if changed:
        trainer.log(changed)
    if not trainer.try_resume():
        trainer.log(f"train_started id={config_hash(cfg)} device={trainer.device} pid={os.getpid()} "
                    f"precision={trainer.precision.name}")
    trainer.write_env()  # after resuming: a resumed run records the precision it goes on in
    return trainer.run()
