"""The report's extra tables of a sweep (no torch): its runs on the ``eval_on:`` datasets, and the
pseudo-labels its runs trained on, measured against the data set's own labels.

Both are ordinary :class:`~softennet.report.aggregate.Table` objects (same renderers, seeds
aggregated the same way), kept apart from the sweep's main table:

- :func:`eval_on_tables`: one table per ``eval_on`` entry, a row per variant, from
  ``<run>/eval/<dataset>-<digest>/metrics.json`` (:mod:`softennet.evaluation.eval_data`); a finished run
  not evaluated yet shows a dash and a footnote (``sweep run`` or ``softennet eval --data`` fills it);
- :func:`pseudo_label_table`: a row per variant with ``data.lumen_labels`` and split of the data,
  the IoU of its pseudo-labels against the true lumen (``truth_agreement`` of the label set's
  manifest, :mod:`softennet.training.pseudo`); none when no variant has pseudo-labels.
"""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from softennet.data import labels as L
from softennet.evaluation.eval_data import read_eval_metrics
from softennet.metric_registry import group_metrics
from softennet.report.aggregate import MISSING, RunResult, Table, aggregate_table
from softennet.report.provenance import describe_data
from softennet.runfiles import read_json
from softennet.sweep.state import RunState

LABEL_COLUMNS = [m.name for m in group_metrics("lumen")]  # the IoUs of the labels against the truth
SPLIT_ORDER = ("train", "val", "test")


def _eval_run(v, run_dir: Path, state: str, entry) -> RunResult:
    metrics, detail = None, ""
    if state == RunState.DONE:
        metrics = read_eval_metrics(run_dir, entry.target())
        if metrics is None:
            state, detail = MISSING, f"not evaluated on {entry.dataset} yet (sweep run, or softennet eval --data)"
    return RunResult(label=v.label, display=v.display, seed=v.seed, id=v.id, state=state, metrics=metrics,
                     paper_row=v.paper_row, detail=detail)


def eval_on_tables(spec, store, columns: list[str]) -> list[Table]:
    """One table per usable ``eval_on`` entry of ``spec`` (an entry without ``root`` is left out)."""
    tables = []
    for i, entry in enumerate(spec.eval_on):
        if entry.root is None:
            continue
        target = entry.target()
        runs = [_eval_run(v, store.run_dir(v.id), store.state(v.id), entry) for v in spec.variants]
        title = entry.title or f"{spec.report.title or spec.name}: evaluated on {target.describe()}"
        caption = (f"The runs of {spec.name}, each evaluated on {target.describe()} at its own input size "
                   f"(the data set's camera and ground truth; softennet eval --data).")
        tables.append(aggregate_table(f"{spec.name}-on-{entry.dataset}-{i}", runs, columns, title=title,
                                      caption=caption, data_label=entry.dataset))
    return tables


def _label_runs(v, store, names: dict[str, str]) -> list[RunResult]:
    """The pseudo-label rows of dependent ``v``: one per split the label set was measured on."""
    lumen = v.config.data.lumen_labels
    source = f"{names.get(lumen.run, lumen.from_)} (percentile {lumen.percentile:g})"
    folder = L.labels_folder(store.run_dir(lumen.run), lumen)
    manifest = read_json(folder / L.MANIFEST, "pseudo-label manifest")
    agreement = (manifest or {}).get("truth_agreement")
    if not agreement:
        detail = "pseudo-labels not computed yet" if manifest is None else "the data set has no ground truth"
        return [RunResult(label=f"{v.label}:labels", display=source, seed=v.seed,
                          id=lumen.run, state=MISSING, detail=detail)]
    return [RunResult(label=f"{v.label}:{split}", display=f"{source}: {split} frames",
                      seed=v.seed, id=lumen.run, state=RunState.DONE,
                      metrics={k: agreement[split][k] for k in LABEL_COLUMNS})
            for split in SPLIT_ORDER if split in agreement]


def pseudo_label_table(spec, store) -> Optional[Table]:
    """The pseudo-labels' IoU against the true lumen, per dependent variant and split (or None)."""
    dependents = [v for v in spec.variants if v.config.data.lumen_labels is not None]
    if not dependents:
        return None

    names = {v.id: v.display for v in spec.variants}
    runs = [r for v in dependents for r in _label_runs(v, store, names)]
    caption = ("Lumen pseudo-labels (a pixel is lumen where the depth run's predicted depth is at or beyond "
               "the frame's percentile) against the data set's own lumen labels (the same rule on the true "
               "depth, hidden from training), by split of the data.")
    return aggregate_table(f"{spec.name}-pseudo-labels", runs, LABEL_COLUMNS,
                           title=f"{spec.report.title or spec.name}: pseudo-labels against the true lumen",
                           caption=caption, data_label=describe_data(dependents[0].config.data)[0])
