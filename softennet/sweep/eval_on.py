"""A sweep's ``eval_on:`` datasets: evaluate every finished run on each of them, once.

After ``sweep run`` trains what is missing, :func:`run_eval_on` evaluates each finished run of the
given sweeps on each ``eval_on`` entry it has not been evaluated on yet
(:func:`softennet.evaluation.eval_data.evaluate_on`, in this process: an evaluation costs little beside a
training run). An entry whose ``root`` is unset or missing is skipped with a message; a failing
evaluation is reported and the others go on. ``report`` shows the results as extra tables.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from softennet.evaluation.eval_data import evaluate_on, read_eval_metrics
from softennet.sweep.spec import SweepSpec
from softennet.sweep.state import RunState


@dataclass
class EvalOnSummary:
    evaluated: list[str] = field(default_factory=list)  # "id on dataset" of the evaluations made now
    already: int = 0  # evaluations found made
    skipped: list[str] = field(default_factory=list)  # why an entry was not evaluated
    failed: dict[str, str] = field(default_factory=dict)  # "id on dataset" -> error

    def to_dict(self) -> dict:
        return {"evaluated": self.evaluated, "already": self.already, "skipped": self.skipped, "failed": self.failed}


def _usable(spec: SweepSpec, i: int, entry) -> Optional[str]:
    """Why entry ``i`` of ``spec.eval_on`` cannot be evaluated (None: it can)."""
    where = f"{spec.path}: eval_on[{i}] ({entry.dataset})"
    if entry.root is None:
        env = [var for key, var in spec.unset_env if key.startswith(f"eval_on[{i}]")]
        return f"{where}: root: not set" + (f" ({env[0]} is unset)" if env else "")
    if not Path(entry.root).expanduser().exists():
        return f"{where}: root: no such data folder: {entry.root}"
    return None


def run_eval_on(specs: list[SweepSpec], store, log: Optional[Callable[[str], None]] = None,
                device: Optional[str] = None) -> EvalOnSummary:
    """Evaluate every done run of ``specs`` on their ``eval_on`` datasets it lacks (module docstring)."""
    log = log or (lambda msg: None)
    summary = EvalOnSummary()
    done: set = set()  # (run id, EvalTarget) pairs seen
    for spec in specs:
        for i, entry in enumerate(spec.eval_on):
            why = _usable(spec, i, entry)
            if why is not None:
                summary.skipped.append(why)
                log(f"eval_on: skipped {why}")
                continue
            target = entry.target()
            for v in spec.variants:
                key = (v.id, target)
                if key in done or store.state(v.id) != RunState.DONE:
                    continue
                done.add(key)
                name = f"{v.label} ({v.id}) on {target.describe()}"
                if read_eval_metrics(store.run_dir(v.id), target) is not None:
                    summary.already += 1
                    continue
                try:
                    evaluate_on(store.run_dir(v.id), target, device=device, progress=False)
                except Exception as exc:  # one failing evaluation does not stop the others
                    summary.failed[name] = f"{type(exc).__name__}: {exc}"
                    log(f"eval_on: FAILED {name}: {exc}")
                    continue
                summary.evaluated.append(name)
                log(f"eval_on: evaluated {name}")
    return summary
