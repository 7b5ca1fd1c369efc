"""Run checkpoints: the one module that writes and reads ``RUN_DIR/checkpoints/{best,last}.pt``.

A checkpoint file holds one dict::

    {"format": FORMAT, "meta": CheckpointMeta as a dict, "model": the network's state_dict,
     "weighting": the TaskWeighting's state_dict or None, "training": dict or None}

``training`` is the trainer's resumable state (optimiser, LR scheduler, gradient scaler, RNG states,
position in the epoch, length of ``metrics.jsonl``); only an unfinished ``last.pt`` has it.
``best.pt`` and a finished ``last.pt`` (``meta.complete``) hold weights only.

Files are read with ``torch.load(weights_only=True)``: a checkpoint holds tensors and plain values
(dicts, lists, tuples, numbers, strings, None) only, RNG states included (the trainer stores them
as byte tensors and plain ints), so opening a run folder someone else made cannot run code. A file
that carries any other pickled object is refused (:class:`CheckpointError` naming it).

A file may hold no weights of its own but name a sibling that holds the same weights
(``"weights_of": "best"``, ``"model": None``): a finished ``last.pt`` whose final weights are
``best.pt``'s (every run with ``eval.best_metric: last``, or whose last evaluation was its best) so
that a finished run does not store its weights twice. :func:`read_checkpoint` resolves it, checking
that the sibling is from the same step.

Epochs have one meaning each:

- ``epochs_completed``: a count, the whole epochs trained into the weights; a resumed run goes on
  with the epoch whose 0-based index is ``epochs_completed``.
- ``best_epoch``: the 0-based index of the evaluated epoch whose weights are ``best.pt``, the same
  index as the ``epoch`` of that evaluation's line in ``metrics.jsonl`` (so ``best.pt`` has
  ``epochs_completed == best_epoch + 1``).

Checkpoints of the earlier flat layout (keys ``epoch`` (= epochs completed), ``global_step``,
``best_value``, ... beside ``model``) and of format ``softennet-checkpoint/2`` (no ``weights_of``,
no ``precision``) are read as well.
"""
from __future__ import annotations

import pickle
import re
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any, Optional, Union

import torch
from torch import nn

from softennet.config import Config, load_config
from softennet.errors import DataError, UserError
from softennet.losses import TaskWeighting, build_weighting
from softennet.nets.softennet import SoftEnNet
from softennet.runfiles import atomic_torch_save

FORMAT = "softennet-checkpoint/3"
_READABLE_FORMATS = ("softennet-checkpoint/2", FORMAT)
WHICH = ("best", "last")
# the resumable state of the flat layout, moved under "training" by this one
_FLAT_TRAINING_KEYS = ("optimizer", "scheduler", "scaler", "rng", "step_in_epoch", "data_order", "jsonl_lines")

Device = Union[str, torch.device]


class CheckpointError(DataError):
    """A checkpoint (or the run directory holding it) is missing, unreadable or does not fit its
    configuration; the message names the file."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint says about the weights it holds (see the module docstring for the epochs)."""

    epochs_completed: int           # whole epochs trained into these weights
    global_step: int                # optimiser steps taken
    best_value: Optional[float]     # eval.best_metric at best_epoch (None: not yet, or best_metric 'last')
    best_epoch: Optional[int]       # 0-based index of the evaluated epoch kept as best.pt (None: none yet)
    config_hash: str                # the run's id, config_hash of its configuration
    camera_model: str               # "pinhole" | "double_sphere", the training data's camera
    complete: bool = False          # training finished (every epoch trained); weights only
    wall_s: Optional[float] = None  # training wall time so far (s); None where a flat-layout file lacks it
    precision: Optional[str] = None  # fp32 | bf16 | fp16 the weights were trained in; None: older files

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any, path: Path) -> "CheckpointMeta":
        """Parse ``data`` (the ``meta`` entry of the file at ``path``); errors name the file and the keys."""
        if not isinstance(data, dict):
            raise CheckpointError(f"{path}: checkpoint metadata: expected a dict, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        required = {f.name for f in fields(cls) if f.default is MISSING}
        missing, unknown = sorted(required - set(data)), sorted(set(data) - known)
        if missing or unknown:
            raise CheckpointError(f"{path}: checkpoint metadata: missing keys {missing}, unknown keys {unknown}")
        return cls(**data)


@dataclass
class Checkpoint:
    """One checkpoint file as read: state dicts on the requested device."""

    path: Path
    meta: CheckpointMeta
    model: dict                      # SoftEnNet state_dict
    weighting: Optional[dict]        # TaskWeighting state_dict, None without learned weighting
    training: Optional[dict] = None  # the trainer's resumable state (unfinished last.pt only)
    weights_path: Optional[Path] = None  # the file the weights were read from, when not ``path``


@dataclass
class LoadedRun:
    """A run directory's configuration and one checkpoint's weights in a model (eval mode)."""

    run_dir: Path
    path: Path                          # the checkpoint file
    config: Config                      # run_dir/config.yaml, resolved
    model: SoftEnNet
    weighting: Optional[TaskWeighting]  # with learned task weighting (both tasks), else None
    meta: CheckpointMeta


# ---------------------------------------------------------------------------------------------
# files


def checkpoint_path(run_dir: Union[str, Path], which: str) -> Path:
    """``run_dir/checkpoints/<which>.pt`` for ``which`` in best | last."""
    if which not in WHICH:
        raise UserError(f"checkpoint: expected one of {', '.join(WHICH)}, got {which!r}")
    return Path(run_dir) / "checkpoints" / f"{which}.pt"


def save_checkpoint(path: Union[str, Path], meta: CheckpointMeta, model_state: Optional[dict],
                    weighting_state: Optional[dict] = None, training: Optional[dict] = None, *,
                    weights_of: Optional[str] = None) -> None:
    """Write one checkpoint atomically (a crash leaves the previous file intact).

    ``weights_of`` ("best" | "last"): instead of ``model_state`` / ``weighting_state`` (both None then),
    the sibling checkpoint in the same folder that holds these weights (written at the same step).
    """
    if (model_state is None) == (weights_of is None):
        raise ValueError("save_checkpoint: give either model_state or weights_of, not both or neither")
    if weights_of is not None:
        if weights_of not in WHICH or Path(path).stem == weights_of:
            raise ValueError(f"save_checkpoint: weights_of must name the other checkpoint of {WHICH}, got {weights_of!r}")
        if weighting_state is not None:
            raise ValueError("save_checkpoint: weights_of takes the task weighting from the sibling too")
    state = {"format": FORMAT, "meta": meta.to_dict(), "model": model_state, "weighting": weighting_state,
             "training": training, "weights_of": weights_of}
    atomic_torch_save(state, Path(path))


def read_checkpoint(path: Union[str, Path], map_location: Device = "cpu") -> Checkpoint:
    """Read one checkpoint file; :class:`CheckpointError` names the file when it is missing,
    unreadable or not a checkpoint of this tool."""
    path = Path(path)
    if not path.is_file():
        folder = path.parent
        have = sorted(p.stem for p in folder.glob("*.pt")) if folder.is_dir() else []
        raise CheckpointError(f"{path}: no such checkpoint (available: {', '.join(have) or 'none'})")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for a truncated or foreign file
        raise _load_error(path, exc) from None
    if not isinstance(state, dict) or "model" not in state:
        got = sorted(state) if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path}: expected a dict with key 'model' (a state_dict), got {got}")
    if state.get("format") in _READABLE_FORMATS:
        meta = CheckpointMeta.from_dict(state.get("meta"), path)
        if state.get("weights_of"):
            return _with_sibling_weights(path, meta, state, map_location)
        return Checkpoint(path, meta, state["model"], state.get("weighting"), state.get("training"))
    if "format" not in state and "epoch" in state:
        return _from_flat_layout(path, state)
    raise CheckpointError(f"{path}: unknown checkpoint format {state.get('format')!r} (expected {FORMAT!r})")


def _load_error(path: Path, exc: Exception) -> CheckpointError:
    """The error for a file ``torch.load(weights_only=True)`` would not read: one carrying a pickled
    object beyond tensors and plain values (which a full unpickle could run as code) is refused as
    such; anything else (truncated, not a torch file) cannot be loaded."""
    found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
    if isinstance(exc, pickle.UnpicklingError) and found:
        return CheckpointError(f"{path}: refused: the file holds a pickled object ({found.group(1)}) that "
                               "loading could run as code; a checkpoint of this tool holds only tensors and plain "
                               "values (dicts, lists, tuples, numbers, strings)")
    return CheckpointError(f"{path}: cannot load checkpoint ({exc})")


def _with_sibling_weights(path: Path, meta: CheckpointMeta, state: dict, map_location: Device) -> Checkpoint:
    """A checkpoint whose weights are its sibling's (``weights_of``): read them from there, after
    checking that the sibling holds weights of the same step."""
    sibling_path = path.with_name(f"{state['weights_of']}.pt")
    if not sibling_path.is_file():
        raise CheckpointError(f"{path}: its weights are in {sibling_path.name}, which is missing")
    sibling = read_checkpoint(sibling_path, map_location)
    if sibling.weights_path is not None or (sibling.meta.global_step, sibling.meta.epochs_completed) != (
            meta.global_step, meta.epochs_completed):
        raise CheckpointError(f"{path}: its weights are in {sibling_path.name}, but that file holds the weights "
                              f"of step {sibling.meta.global_step} (epochs {sibling.meta.epochs_completed}), not "
                              f"step {meta.global_step} (epochs {meta.epochs_completed})")
    return Checkpoint(path, meta, sibling.model, sibling.weighting, state.get("training"), weights_path=sibling_path)


def _from_flat_layout(path: Path, state: dict) -> Checkpoint:
    """A checkpoint written before ``format`` existed: metadata beside the weights, ``epoch`` = epochs completed."""
    meta = {"epochs_completed": state["epoch"],
            **{f.name: state[f.name] for f in fields(CheckpointMeta) if f.name in state}}
    training = {k: state[k] for k in _FLAT_TRAINING_KEYS} if "optimizer" in state else None
    return Checkpoint(path, CheckpointMeta.from_dict(meta, path), state["model"], state.get("weighting"), training)


# ---------------------------------------------------------------------------------------------
# weights into modules


def load_weights(ckpt: Checkpoint, model: nn.Module, weighting: Optional[nn.Module] = None) -> None:
    """Copy the checkpoint's weights into ``model`` (and ``weighting``); a mismatch names the file."""
    try:
        model.load_state_dict(ckpt.model)
    except RuntimeError as exc:
        first = " ".join(str(exc).splitlines()[:3])
        raise CheckpointError(f"{ckpt.path}: weights do not match the configured model: {first}") from None
    if (weighting is None) != (ckpt.weighting is None):
        raise CheckpointError(f"{ckpt.path}: the configuration {'has' if weighting is not None else 'has no'} "
                              f"learned task weighting but the checkpoint "
                              f"{'holds none' if ckpt.weighting is None else 'holds one'}")
    if weighting is not None:
        weighting.load_state_dict(ckpt.weighting)


def load_run(run_dir: Union[str, Path], which: str = "best", device: Device = "cpu") -> LoadedRun:
    """Load ``run_dir/config.yaml`` and ``run_dir/checkpoints/<which>.pt`` (best | last) into the
    configured network (and task weighting), on ``device``, in eval mode.

    Raises :class:`CheckpointError` naming the missing or unusable file.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"{run_dir}: not a run directory (it does not exist)")
    cfg_file = run_dir / "config.yaml"
    if not cfg_file.is_file():
        raise CheckpointError(f"{cfg_file}: missing; is {run_dir} a run directory written by 'softennet train'?")
    cfg = load_config(str(cfg_file))
    device = torch.device(device)
    ckpt = read_checkpoint(checkpoint_path(run_dir, which), map_location=device)
    model = SoftEnNet.from_config(cfg.model)
    weighting = build_weighting(cfg.loss, cfg.model.tasks)
    load_weights(ckpt, model, weighting)
    model.to(device).eval()
    if weighting is not None:
        weighting.to(device).eval()
    return LoadedRun(run_dir=run_dir, path=ckpt.path, config=cfg, model=model, weighting=weighting, meta=ckpt.meta)
