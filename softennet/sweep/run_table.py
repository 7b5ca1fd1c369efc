"""The runs of a store or of some sweeps as flat records: one per (sweep, run), for DataFrames. No torch.

:func:`run_records` is what :func:`softennet.api.runs` turns into a DataFrame and what the MLflow
export reads. Each record holds, in this column order:

- :data:`RUN_COLUMNS`: the run's id, the ``sweep`` and row ``label`` that name it (``key``: its name
  in the store index, ``label@seed=N`` when the sweep has several seeds), ``display`` and
  ``paper_row`` (from the sweep file; None for a store read without sweeps), ``seed``, ``state``,
  ``stale`` (and why), the last failure's ``error``, ``wall_s`` (training time of the attempt that
  finished it, s), the resolved ``precision`` (``env.json``), the ``code_digest`` it was trained
  with (``fingerprint.json``), its ``commit`` and ``dirty`` flag, when it ``finished``, ``run_dir``;
- every key of its ``metrics.json`` (the test metrics, then ``best_epoch``, ``train_wall_s``, ...);
- its resolved configuration flattened to dotted keys (``alpha.value``, ``loss.w_depth``), lists as
  tuples (so a column can be grouped on). A key that is also a run column (``seed``) is left out.

A run that several of the given sweeps share (the same id) gives one record per sweep; a store read
without sweeps gives one record per index entry (``sweep:key``), and one with ``sweep`` None for a
run no index entry names. States, staleness and labels come from :mod:`softennet.sweep.runs_view`.
"""
from __future__ import annotations

from typing import Iterator, Optional

from softennet.config import flatten
from softennet.fingerprint import read_run_fingerprint
from softennet.runfiles import read_json
from softennet.sweep.runs_view import RunView, list_views, metric_names
from softennet.sweep.spec import SweepSpec
from softennet.sweep.store import RunStore

RUN_COLUMNS = ("id", "sweep", "label", "key", "display", "paper_row", "seed", "state", "stale", "stale_reason",
               "error", "wall_s", "precision", "code_digest", "commit", "dirty", "finished", "run_dir")
SEED_KEY = "@seed="


def label_of(key: str) -> str:
    """The row label of an index key: ``softennet@seed=1`` -> ``softennet`` (a label alone as given)."""
    label, sep, seed = key.rpartition(SEED_KEY)
    return label if sep and seed.isdigit() else key


def _names(store: RunStore, specs: Optional[list[SweepSpec]]) -> Iterator[tuple[str, dict]]:
    """(run id, its sweep / label / key / display / paper_row) for every record, in order."""
    if specs:
        for spec in specs:
            for v in spec.variants:
                yield v.id, {"sweep": spec.name, "label": v.label, "key": v.key, "display": v.display,
                             "paper_row": v.paper_row}
        return
    ids = set(store.ids())
    named = set()
    for sweep, rows in sorted(store.index().items()):
        for key, rid in rows.items():
            if rid in ids:
                named.add(rid)
                yield rid, {"sweep": sweep, "label": label_of(key), "key": key, "display": None, "paper_row": None}
    for rid in sorted(ids - named):
        yield rid, {"sweep": None, "label": None, "key": None, "display": None, "paper_row": None}


def _cell(value):
    """A configuration value as a DataFrame cell: lists (and lists inside) as tuples, so it hashes."""
    if isinstance(value, list):
        return tuple(_cell(v) for v in value)
    return value


def _record(view: RunView, names: dict, store: RunStore) -> dict:
    status = store.read_status(view.id)
    env = read_json(store.run_dir(view.id) / "env.json", "run environment") or {}
    fingerprint = read_run_fingerprint(store.run_dir(view.id)) or {}
    record = {"id": view.id, **names, "seed": view.seed, "state": view.state, "stale": view.stale,
              "stale_reason": view.stale_reason, "error": status.error, "wall_s": status.wall_s,
              "precision": (env.get("precision") or {}).get("name"),
              "code_digest": (fingerprint.get("code") or {}).get("digest"), "commit": view.commit,
              "dirty": view.dirty, "finished": view.finished, "run_dir": view.run_dir}
    for name, value in (view.metrics or {}).items():
        record.setdefault(name, value)
    for key, value in flatten(view.config or {}).items():
        record.setdefault(key, _cell(value))
    return record


def run_records(store: RunStore, specs: Optional[list[SweepSpec]] = None) -> tuple[list[dict], list[str]]:
    """One record per (sweep, run) of ``specs`` (started or not), or per index entry of ``store``
    (see the module docstring), and their columns: :data:`RUN_COLUMNS`, the metrics (the
    registry's first, in its order), then the configuration keys in the order they first appear."""
    views = {v.id: v for v in list_views(store, specs)}
    records = [_record(views[rid], names, store) for rid, names in _names(store, specs)]
    metrics = metric_names(v.metrics for v in views.values())
    known = {*RUN_COLUMNS, *metrics}
    config = dict.fromkeys(k for r in records for k in r if k not in known)
    return records, [*RUN_COLUMNS, *metrics, *config]


__all__ = ["RUN_COLUMNS", "label_of", "run_records"]
