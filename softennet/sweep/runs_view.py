"""What ``softennet runs`` shows and removes: runs of a store as records, reached by id or by label.

A run is named by its id, a unique prefix of it, or ``SWEEP:LABEL[@SEED]`` through the store's
``index.json`` (:func:`resolve`). :func:`view` reads one run directory into a :class:`RunView`
(state from ``RunStore.state``, metrics, commit, age, size on disk, resolved configuration);
:func:`list_views` does it for a store or for the runs of some sweeps. :func:`changed_keys` is the
``--only-changed`` rule of comparisons: the dotted configuration keys whose values are not the same
in every run. :func:`gc_plan` says what ``runs gc`` would delete and why; :func:`remove_runs` deletes
through :meth:`RunStore.remove` (under each run's lease: a running run is never removed).

Staleness is :mod:`softennet.sweep.stale`'s: a finished run is stale when its ``fingerprint.json``
differs from the current code or from the data its configuration names (:func:`run_staleness`);
this module computes no digest of its own. Torch-free.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Iterable, Optional

import yaml

from softennet.config import flatten, to_dict
from softennet.errors import DataError, UserError
from softennet.metric_registry import KEY_METRICS, METRICS, resolve_mode
from softennet.runfiles import read_json
from softennet.sweep.spec import SweepSpec, unique_variants
from softennet.sweep.stale import StaleChecker, Staleness
from softennet.sweep.store import RunStore


class RunsError(UserError, ValueError):
    """A run reference that names no run (or several), or a request that cannot be carried out."""


def run_staleness(store: RunStore, id: str, config: Optional[dict], checker: StaleChecker) -> Optional[Staleness]:
    """Why finished run ``id`` is stale (None when it is not finished, or up to date), against the data
    its ``config`` (resolved configuration dict) names."""
    if store.metrics(id) is None:
        return None
    return checker.check(store.run_dir(id), (config or {}).get("data"))


@dataclass
class RunView:
    """One run as the ``runs`` commands show it. ``labels``: ``sweep:key`` names pointing to it;
    ``age_s``: seconds since it finished (else since its folder last changed); ``size_bytes``: the
    bytes of its files; ``config``: the resolved configuration (``config.yaml``, or the sweep's)."""

    id: str
    run_dir: str
    labels: list[str]
    seed: Optional[int]
    state: str
    stale: bool
    metrics: Optional[dict]
    finished: Optional[str]
    age_s: Optional[float]
    size_bytes: int
    commit: Optional[str]
    dirty: Optional[bool]
    config: Optional[dict] = field(default=None, repr=False)
    stale_reason: Optional[str] = None

    def to_json(self, with_config: bool = False) -> dict:
        out = asdict(self)
        if not with_config:
            out.pop("config")
        return out


# ---------------------------------------------------------------------------------------------
# reading one run


def dir_size(path: Path) -> int:
    """Bytes of the files under ``path`` (0 when it does not exist); links are not followed."""
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except FileNotFoundError:  # removed while we looked
                pass
    return total


def read_config(run_dir: Path) -> Optional[dict]:
    """The run's ``config.yaml`` as a plain dict, None when it has none; a file that does not parse to
    a mapping is a :class:`DataError` naming it."""
    path = Path(run_dir) / "config.yaml"
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise DataError(f"{path}: not valid YAML, expected the run's resolved configuration ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: expected a mapping (the run's resolved configuration), got {type(data).__name__}")
    return data


def _age_s(finished: Optional[str], run_dir: Path, now: float) -> Optional[float]:
    if finished:
        try:
            return max(0.0, now - datetime.strptime(finished, "%Y-%m-%dT%H:%M:%S%z").timestamp())
        except ValueError:
            pass
    try:
        return max(0.0, now - run_dir.stat().st_mtime)
    except FileNotFoundError:
        return None


def view(store: RunStore, id: str, labels: Optional[list[str]] = None, config: Optional[dict] = None,
         now: Optional[float] = None, checker: Optional[StaleChecker] = None) -> RunView:
    """Read run ``id`` of ``store``. ``labels`` default to the index's, ``config`` to the run's
    ``config.yaml``; ``checker`` (shared by a listing) decides staleness."""
    run_dir = store.run_dir(id)
    status = store.read_status(id)
    state = str(store.state(id))
    git = (read_json(run_dir / "env.json", "run environment") or {}).get("git") or {}
    config = read_config(run_dir) if config is None else config
    seed = config.get("seed") if isinstance(config, dict) else None
    age = _age_s(status.finished, run_dir, time.time() if now is None else now)
    stale = run_staleness(store, id, config if isinstance(config, dict) else None, checker or StaleChecker())
    return RunView(id=id, run_dir=str(run_dir), labels=store.labels(id) if labels is None else labels,
                   seed=seed, state=state, stale=stale is not None, metrics=store.metrics(id),
                   finished=status.finished, age_s=age,
                   size_bytes=dir_size(run_dir), commit=git.get("commit"), dirty=git.get("dirty"), config=config,
                   stale_reason=stale.reason if stale else None)


def list_views(store: RunStore, specs: Optional[list[SweepSpec]] = None) -> list[RunView]:
    """Every run of ``store`` (by id), or, given ``specs``, every distinct run of those sweeps in
    their order (started or not), labelled ``sweep:key`` and configured as the sweeps say (the same
    result keys as their ``config.yaml``, and the same paths for every run, started or not)."""
    checker = StaleChecker()
    if not specs:
        return [view(store, rid, checker=checker) for rid in store.ids()]
    labels: dict[str, list[str]] = {}
    for spec in specs:
        for v in spec.variants:
            labels.setdefault(v.id, []).append(f"{spec.name}:{v.key}")
    return [view(store, v.id, labels[v.id], to_dict(v.config), checker=checker) for v in unique_variants(specs)]


def key_metrics(specs: Optional[list[SweepSpec]] = None) -> list[str]:
    """The metric columns of a listing: the sweeps' report columns (or their selection metric), in
    order without repeats; without sweeps the registry's :data:`KEY_METRICS`."""
    if not specs:
        return list(KEY_METRICS)
    columns: list[str] = []
    for spec in specs:
        for name in spec.report.columns or [spec.select.metric]:
            if name not in columns:
                columns.append(name)
    return columns


# ---------------------------------------------------------------------------------------------
# naming runs


def _by_label(store: RunStore, ref: str) -> str:
    sweep, _, label = ref.partition(":")
    index = store.index()
    if sweep not in index:
        known = ", ".join(sorted(index)) or "none: run `softennet sweep run` first"
        raise RunsError(f"{ref}: no sweep {sweep!r} in {store.root / 'index.json'} (sweeps: {known})")
    rows = index[sweep]
    if label in rows:
        return rows[label]
    name, at, seed = label.rpartition("@")
    if at and seed.isdigit() and f"{name}@seed={seed}" in rows:
        return rows[f"{name}@seed={seed}"]
    if at and seed.isdigit() and name in rows:  # a one-seed sweep keys its runs by label alone
        found = read_config(store.run_dir(rows[name])) or {}
        if found.get("seed") == int(seed):
            return rows[name]
    seeded = sorted(k for k in rows if k.startswith(f"{label}@seed="))
    if seeded:
        raise RunsError(f"{ref}: {label!r} has several seeds in sweep {sweep}: add one, e.g. "
                        f"{sweep}:{label}@{seeded[0].rsplit('=', 1)[1]} (keys: {', '.join(seeded)})")
    raise RunsError(f"{ref}: no label {label!r} in sweep {sweep} (labels: {', '.join(sorted(rows))})")


def resolve(store: RunStore, ref: str) -> str:
    """The run id that ``ref`` names: an id, a unique id prefix, or ``SWEEP:LABEL[@SEED]`` (the index's
    key ``LABEL`` or ``LABEL@seed=SEED``). :class:`RunsError` naming the reference otherwise."""
    if ":" in ref:
        return _by_label(store, ref)
    ids = store.ids()
    if ref in ids:
        return ref
    found = [rid for rid in ids if rid.startswith(ref)] if ref else []
    if len(found) == 1:
        return found[0]
    if found:
        raise RunsError(f"{ref}: id prefix of {len(found)} runs in {store.root} ({', '.join(found[:6])}"
                        f"{', ...' if len(found) > 6 else ''}): give more digits")
    raise RunsError(f"{ref}: no run with this id or id prefix in {store.root} "
                    "(a label is written SWEEP:LABEL[@SEED])")


# ---------------------------------------------------------------------------------------------
# comparing


_MISSING = object()


def changed_keys(configs: Iterable[Optional[dict]]) -> list[str]:
    """Dotted keys whose value is not the same in every configuration (a key one of them lacks counts
    as changed), sorted; None configurations (nothing known yet) are left out."""
    flat = [flatten(c) for c in configs if c is not None]
    keys = sorted({k for f in flat for k in f})
    return [k for k in keys if len({repr(f.get(k, _MISSING)) for f in flat}) > 1]


def metric_names(metrics: Iterable[Optional[dict]]) -> list[str]:
    """The keys of these metrics dicts: the registry's in its order, then the others sorted."""
    present = {k for m in metrics if m for k in m}
    return [n for n in METRICS if n in present] + sorted(present - set(METRICS))


def diff(a: RunView, b: RunView) -> dict:
    """``{"config": {key: [a's, b's]}, "metrics": {name: [a's, b's]}}``: only the configuration keys
    that differ; every metric of either run (None where one lacks it)."""
    configs = [a.config or {}, b.config or {}]
    flat = [flatten(c) for c in configs]
    ma, mb = a.metrics or {}, b.metrics or {}
    return {"config": {k: [flat[0].get(k), flat[1].get(k)] for k in changed_keys(configs)},
            "metrics": {k: [ma.get(k), mb.get(k)] for k in metric_names([ma, mb])}}


def sort_views(views: list[RunView], metric: str) -> list[RunView]:
    """``views`` best first on ``metric`` (its registry direction); runs without a finite value last."""
    mode = resolve_mode(metric, where="--sort")

    def key(v: RunView):
        value = (v.metrics or {}).get(metric)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return (1, 0.0)
        return (0, value if mode == "min" else -value)

    return sorted(views, key=key)


# ---------------------------------------------------------------------------------------------
# removing


@dataclass
class GcItem:
    """A run ``runs gc`` deletes: its view and why (``unreferenced`` by the given sweeps, ``stale``)."""

    run: RunView
    reasons: list[str]


def gc_plan(store: RunStore, specs: Optional[list[SweepSpec]] = None, stale: bool = False) -> list[GcItem]:
    """The runs of ``store`` that no sweep of ``specs`` references (when sweeps are given) or that are
    stale (with ``stale``), in id order. Running runs are listed too: :func:`remove_runs` keeps them."""
    if not specs and not stale:
        raise RunsError("runs gc: give the sweep specs whose runs to keep, or --stale (or both)")
    keep = {v.id for v in unique_variants(specs)} if specs else None
    checker = StaleChecker()
    plan = []
    for rid in store.ids():
        judged_stale = stale and run_staleness(store, rid, read_config(store.run_dir(rid)), checker) is not None
        reasons = (["unreferenced"] if keep is not None and rid not in keep else []) + (["stale"] if judged_stale else [])
        if reasons:
            plan.append(GcItem(view(store, rid, checker=checker), reasons))
    return plan


@dataclass
class Removal:
    """What :func:`remove_runs` did: ``removed`` (id -> bytes freed) and ``held`` (id -> the live lease
    of the process training it: not removed)."""

    removed: dict[str, int] = field(default_factory=dict)
    held: dict[str, dict] = field(default_factory=dict)

    @property
    def freed_bytes(self) -> int:
        return sum(self.removed.values())

    def to_json(self) -> dict:
        return {"removed": self.removed, "held": self.held, "freed_bytes": self.freed_bytes}


def remove_runs(store: RunStore, runs: list[RunView]) -> Removal:
    """Delete ``runs`` through :meth:`RunStore.remove` (atomically, under each run's lease)."""
    out = Removal()
    for run in runs:
        held = store.remove(run.id)
        if held is None:
            out.removed[run.id] = run.size_bytes
        else:
            out.held[run.id] = {k: held.get(k) for k in ("pid", "host", "heartbeat")}
    return out


# ---------------------------------------------------------------------------------------------
# text


def fmt_size(n_bytes: int) -> str:
    """``1.5 MB``-style size (powers of 1000)."""
    size, unit = float(n_bytes), "B"
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            break
        size /= 1000
    return f"{int(size)} B" if unit == "B" else f"{size:.1f} {unit}"


def fmt_age(seconds: Optional[float]) -> str:
    """``45s``, ``12m``, ``5h``, ``3d``; ``-`` when unknown."""
    if seconds is None:
        return "-"
    for unit, length in (("d", 86400), ("h", 3600), ("m", 60)):
        if seconds >= length:
            return f"{int(seconds // length)}{unit}"
    return f"{int(seconds)}s"
