"""Run dependencies: a variant that trains on another variant's pseudo-labels (torch-free).

A variant with ``data.lumen_labels: {from: LABEL, ...}`` depends on the variant labelled LABEL in
the same sweep (the one with its seed, or the only one). Three places use this module:

- expansion (:func:`resolve_dependencies`, called by ``load_sweep``): each ``from`` becomes the
  dependency's run id, ``data.lumen_labels.run``, which the dependent's id hashes (so new depth
  gives new labels and a new dependent id). Dependencies are resolved first, in topological order;
  an unknown label, a cycle or a dependency without the depth task is a :class:`SweepError` naming
  them. Call it again after changing variants' configurations (it re-resolves every ``from``).
- scheduling (:func:`gate`, from ``Scheduler.ready``): a dependent starts once its dependency is
  done; it waits while the dependency is queued or training; otherwise (failed for good, blocked
  itself, or not part of this ``sweep run``) it is ``blocked`` with the reason, recorded in its
  ``status.json`` (:func:`record_blocked`), and the rest of the sweep goes on.
- the task (:func:`task_config`): the worker gets the dependency's run directory in
  ``data.lumen_labels.run_dir``, where training computes or reuses the pseudo-labels.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Union

from softennet.config import config_diff, config_hash
from softennet.sweep.errors import SweepError
from softennet.sweep.state import RunState

WAIT = "wait"  # gate(): the dependency is still queued or training


def dependency_id(v) -> Optional[str]:
    """The run id ``v`` takes its lumen labels from (None: the dataset's own labels)."""
    lumen = v.config.data.lumen_labels
    return None if lumen is None else lumen.run


# ---------------------------------------------------------------------------------------------
# expansion


def _edges(variants: list, path: Path) -> dict[str, str]:
    """label -> the label it takes its labels from; unknown labels raise."""
    labels = list(dict.fromkeys(v.label for v in variants))
    edges: dict[str, str] = {}
    for v in variants:
        lumen = v.config.data.lumen_labels
        if lumen is None:
            continue
        if lumen.from_ not in labels:
            raise SweepError(f"{path}: {v.label}: data.lumen_labels.from: {lumen.from_!r} is not a label of this sweep "
                         f"(labels: {', '.join(labels)})")
        edges[v.label] = lumen.from_
    return edges


def _order(edges: dict[str, str], path: Path) -> list[str]:
    """The dependent labels, each after the one it depends on; a cycle raises naming its labels."""
    order: list[str] = []
    for start in edges:
        chain = [start]
        while chain[-1] in edges and chain[-1] not in order:
            nxt = edges[chain[-1]]
            if nxt in chain:
                cycle = chain[chain.index(nxt):] + [nxt]
                raise SweepError(f"{path}: data.lumen_labels.from: a cycle of dependencies: {' -> '.join(cycle)} "
                             "(each variant must take its labels from one that does not depend on it)")
            chain.append(nxt)
        order.extend(label for label in reversed(chain) if label in edges and label not in order)
    return order


def _dependency_of(v, candidates: list, path: Path):
    same_seed = [d for d in candidates if d.seed == v.seed]
    found = same_seed or (candidates if len(candidates) == 1 else [])
    if len(found) != 1:
        raise SweepError(f"{path}: {v.label}: data.lumen_labels.from: no single run of {candidates[0].label!r} "
                     f"with seed {v.seed} (seeds: {sorted(d.seed for d in candidates)})")
    dep = found[0]
    if "depth" not in dep.config.model.tasks:
        raise SweepError(f"{path}: {v.label}: data.lumen_labels.from: {dep.label!r} has no depth task "
                     f"(model.tasks {dep.config.model.tasks}): pseudo-labels come from predicted depth")
    return dep


def resolve_dependencies(variants: list, base_cfg, path: Union[str, Path]) -> None:
    """Resolve every ``data.lumen_labels.from`` of ``variants`` (one sweep's) in place: set
    ``data.lumen_labels.run`` to the dependency's id, then the dependent's ``id`` and ``overrides``."""
    path = Path(path)
    order = _order(_edges(variants, path), path)
    by_label: dict[str, list] = {}
    for v in variants:
        by_label.setdefault(v.label, []).append(v)
    for label in order:
        for v in by_label[label]:
            lumen = v.config.data.lumen_labels
            dep = _dependency_of(v, by_label[lumen.from_], path)
            resolved = lumen.model_copy(update={"run": dep.id, "run_dir": None})
            v.config = v.config.model_copy(update={"data": v.config.data.model_copy(update={"lumen_labels": resolved})})
            v.id = config_hash(v.config)
            v.overrides = config_diff(base_cfg, v.config)


def describe(v, names: dict[str, str]) -> str:
    """``label (id), rule percentile`` of ``v``'s dependency for ``sweep plan`` ('' without one)."""
    dep = dependency_id(v)
    if dep is None:
        return ""
    lumen = v.config.data.lumen_labels
    return f"{names.get(dep, lumen.from_)} ({dep}): {lumen.rule} {lumen.percentile:g}"


# ---------------------------------------------------------------------------------------------
# scheduling


def gate(v, store, active: set, names: dict[str, str]) -> Optional[str]:
    """Whether ``v`` may start: None (no dependency, or it is done), :data:`WAIT` (it is queued or in
    flight in this scheduler, ``active``, or trained by another process), else why ``v`` is blocked."""
    dep = dependency_id(v)
    if dep is None:
        return None
    state = store.state(dep)
    if state == RunState.DONE:
        return None
    if dep in active or state == RunState.RUNNING:
        return WAIT
    name = f"{names.get(dep, v.config.data.lumen_labels.from_)} ({dep})"
    if state in (RunState.FAILED, RunState.BLOCKED):
        error = store.read_status(dep).error or "no error recorded"
        return f"dependency {name} {state}: {error}"
    return f"dependency {name} is not done and not part of this sweep run"


def record_blocked(store, rid: str, reason: str) -> bool:
    """Record in ``status.json`` that run ``rid`` is blocked (state ``blocked``, ``error`` the
    reason). False when another live process holds the run (nothing recorded)."""
    def blocked(status) -> None:
        status.state, status.lease, status.error, status.traceback = RunState.BLOCKED, None, reason, None

    return store.update_unfinished_status(rid, blocked)


def task_config(config: dict, store) -> dict:
    """The worker's configuration: ``data.lumen_labels.run_dir`` set to the dependency's run
    directory in ``store`` (absolute). ``config`` is the plain dict of a task, changed in place."""
    lumen = config["data"].get("lumen_labels")
    if lumen and lumen.get("run"):
        lumen["run_dir"] = str(store.run_dir(lumen["run"]).resolve())
    return config
