"""The Python API: runs, per-frame metrics and claims as pandas DataFrames; sweeps, reports and exports.

``import softennet as sn`` gives every name of :data:`__all__` (``sn.runs``, ``sn.claims``, ...).
Importing the package or this module loads neither torch nor pandas; :func:`runs`, :func:`frames`,
:func:`claims`, :func:`plan` and :func:`export_mlflow` never load torch; :func:`run_sweeps` trains
in worker processes (the inline executor trains here); :func:`load_model`, :func:`export` and a
:func:`report` with its qualitative grid load it.

A selection is what the command line's is, through the same code: sweep spec files (or a run
store folder, or both), ``set`` (``--set``: ``{"train.epochs": 2}`` or ``["train.epochs=2"]``),
``only`` (``--only``: labels or shell patterns), ``seeds`` (``--seeds``: ``[0, 1]`` or ``"0,1"``), and
``store`` (``--store``). Every function below is the implementation the CLI command calls (or the
function it calls), so their results are the command's. Worked example: docs/api.md.
"""
from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Optional, Sequence, Union

from softennet.errors import UserError
from softennet.deployment.export import export_selected
from softennet.evaluation.frames_csv import TABLE_COLUMNS, frames_file_name, read_frame_rows
from softennet.report.mlflow_export import export_runs
from softennet.sweep.options import parse_seeds, parse_set
from softennet.sweep.plan_rows import plan_rows
from softennet.sweep.run_table import label_of, run_records
from softennet.sweep.runs_view import read_config, resolve
from softennet.sweep.scheduler import plan_runs
from softennet.sweep.session import run_session, split_rerun
from softennet.sweep.spec import SweepOptions, SweepSpec, load_sweeps, store_for, with_data_root
from softennet.sweep.store import DEFAULT_ROOT, RunStore

if TYPE_CHECKING:  # pragma: no cover
    import pandas


PathLike = Union[str, os.PathLike]
RUN_KEYS = ("id", "sweep", "label", "seed")  # the columns frames() puts before each run's rows


class ApiError(UserError, ValueError):
    """A selection or an argument of the API that names nothing (the message lists what exists)."""

# ---------------------------------------------------------------------------------------------
# selection: the command line's rules


def _options(overrides=None, only=None, seeds=None) -> "SweepOptions":
    """The :class:`~softennet.sweep.spec.SweepOptions` of ``set``/``only``/``seeds`` (see the module doc)."""
    if overrides is None or isinstance(overrides, dict):
        parsed = dict(overrides or {})
    else:
        parsed = parse_set([overrides] if isinstance(overrides, str) else list(overrides))
    if isinstance(seeds, str):
        seed_tuple = parse_seeds(seeds)
    elif seeds is None:
        seed_tuple = None
    else:
        seed_list = [seeds] if isinstance(seeds, int) else list(seeds)
        if any(isinstance(s, bool) or not isinstance(s, int) for s in seed_list):
            raise ApiError(f"seeds: expected integers (or '0,1'), got {seeds!r}")
        seed_tuple = tuple(seed_list)
    only_tuple = (only,) if isinstance(only, str) else (tuple(only) if only else None)
    return SweepOptions(overrides=parsed, seeds=seed_tuple, only=only_tuple)


def _missing_source(path: Path) -> str:
    folder = path.parent
    if not folder.is_dir():
        return f"{path}: no such sweep spec file or run store (the folder {folder} does not exist either)"
    specs = sorted(p.name for p in folder.iterdir() if p.suffix in (".yaml", ".yml"))
    return (f"{path}: no such sweep spec file or run store (sweep specs in {folder}: "
            f"{', '.join(specs) or 'none'})")


def _sources(items: Iterable, store: Optional[PathLike]) -> tuple[list[Path], Optional[Path]]:
    """(sweep spec files, run store folder or None) named by ``items`` and ``store``."""
    specs, dirs = [], [Path(store)] if store is not None else []
    for item in items:
        if isinstance(item, (list, tuple)):
            more, more_dir = _sources(item, None)
            specs += more
            dirs += [more_dir] if more_dir is not None else []
            continue
        path = Path(item)
        if path.is_dir():
            dirs.append(path)
        elif path.is_file():
            specs.append(path)
        else:
            raise ApiError(_missing_source(path))
    roots = list(dict.fromkeys(p.resolve() for p in dirs))
    if len(roots) > 1:
        raise ApiError(f"run store: several given ({', '.join(map(str, dirs))}): expected one")
    return specs, dirs[0] if dirs else None


def _select(items: Sequence, store: Optional[PathLike], options: "SweepOptions",
            need_specs: bool = False, what: str = "runs") -> tuple[list["SweepSpec"], "RunStore"]:
    """The sweeps (with ``options`` applied) and the run store a selection names. Without sweep
    files: every run of the store (``store``, a folder among ``items``, else ``runs/``), which must exist."""
    spec_paths, root = _sources(items, store)
    if spec_paths:
        specs = load_sweeps(spec_paths, options)
        return specs, store_for(specs, root)
    if need_specs:
        raise ApiError(f"{what}: give sweep spec files (sweeps/*.yaml)")
    if not options.empty:
        raise ApiError(f"{what}: set/only/seeds change a sweep's runs: give sweep spec files too")
    run_store = RunStore(root if root is not None else DEFAULT_ROOT)
    run_store.require("given" if root is not None else "the default store, relative to the working folder")
    return [], run_store


def _keep_columns(df: "pandas.DataFrame", columns: Optional[Sequence[str]], what: str) -> "pandas.DataFrame":
    """``df`` with only ``columns`` (in that order); an :class:`ApiError` naming an unknown one and
    listing the columns there are."""
    if columns is None:
        return df
    columns = [columns] if isinstance(columns, str) else list(columns)
    unknown = [c for c in columns if c not in df.columns]
    if unknown:
        raise ApiError(f"{what}: unknown column {unknown[0]!r}; the columns are: {', '.join(map(str, df.columns))}")
    return df[columns]


def _frame(records: list[dict], columns: Sequence[str]) -> "pandas.DataFrame":
    import pandas as pd

    return pd.DataFrame.from_records(records, columns=list(columns))


# ---------------------------------------------------------------------------------------------
# reading the store


def runs(*specs_or_store: PathLike, store: Optional[PathLike] = None, set=None, only=None, seeds=None,
         stale: Optional[bool] = None, columns: Optional[Sequence[str]] = None) -> "pandas.DataFrame":
    """One row per run of the given sweeps (started or not), or per run of a store (every run of
    ``runs/`` when nothing is given): the columns of :mod:`softennet.sweep.run_table` (id, sweep,
    label, display, seed, state, stale, wall time, precision, code digest, ..., every test metric,
    the resolved configuration as dotted columns such as ``alpha.value``). ``stale``: True keeps the
    stale runs only, False the others; ``columns``: keep only these. No torch."""
    specs, run_store = _select(specs_or_store, store, _options(set, only, seeds))
    records, names = run_records(run_store, specs)
    df = _frame(records, names)
    if stale is not None:
        if not isinstance(stale, bool):
            raise ApiError(f"stale: expected True, False or None, got {stale!r}")
        df = df[df["stale"] == stale].reset_index(drop=True)
    return _keep_columns(df, columns, "runs")


def _run_ref(ref, store: Optional[PathLike]) -> dict:
    """``{"id", "sweep", "label", "seed", "run_dir", "state"}`` of one run named by a row of
    :func:`runs` (a Series or mapping with ``id`` and ``run_dir``), a run folder, or an id, id prefix
    or ``SWEEP:LABEL[@SEED]`` of ``store`` (default ``runs/``)."""
    if hasattr(ref, "iterrows"):  # a DataFrame: of one run
        if len(ref) != 1:
            raise ApiError(f"run: a DataFrame of {len(ref)} rows: expected one run (a row, such as df.iloc[0])")
        ref = ref.iloc[0]
    if hasattr(ref, "keys") and not isinstance(ref, (str, os.PathLike)):
        missing = [k for k in ("id", "run_dir") if k not in ref.keys()]
        if missing:
            raise ApiError(f"run: a row without {', '.join(missing)}: expected a row of softennet.api.runs()")
        return {k: ref.get(k) for k in (*RUN_KEYS, "run_dir", "state")}
    path = Path(ref)
    if path.is_dir() and ((path / "config.yaml").is_file() or (path / "status.json").is_file()):
        rid, run_dir, labels = path.name, path, []
    else:
        run_store = RunStore(store if store is not None else DEFAULT_ROOT)
        run_store.require("where run names are looked up: pass store=")
        rid = resolve(run_store, str(ref))
        run_dir, labels = run_store.run_dir(rid), run_store.labels(rid)
    sweep, _, key = (labels[0].partition(":") if labels else (None, "", None))
    config = read_config(run_dir) or {}
    state = "done" if (run_dir / "metrics.json").is_file() else "not finished"
    return {"id": rid, "sweep": sweep, "label": label_of(key) if key else None, "seed": config.get("seed"),
            "run_dir": str(run_dir), "state": state}


def _run_refs(run_or_runs, store: Optional[PathLike]) -> list[dict]:
    import pandas as pd

    if isinstance(run_or_runs, pd.DataFrame):
        missing = [k for k in ("id", "run_dir") if k not in run_or_runs.columns]
        if missing:
            raise ApiError(f"frames: the DataFrame has no column {missing[0]!r}: expected one from "
                           "softennet.api.runs() (columns id and run_dir at least)")
        return [_run_ref(row, store) for _, row in run_or_runs.iterrows()]
    if isinstance(run_or_runs, (list, tuple)):
        return [_run_ref(item, store) for item in run_or_runs]
    return [_run_ref(run_or_runs, store)]


def frames(run_or_runs, *, store: Optional[PathLike] = None, split: str = "test", checkpoint: str = "best",
           columns: Optional[Sequence[str]] = None) -> "pandas.DataFrame":
    """The per-frame test metrics of runs (``metrics_frames.csv``, :mod:`softennet.evaluation.frames_csv`): one
    row per frame, after the run's ``id``, ``sweep``, ``label`` and ``seed``. ``run_or_runs``: a
    DataFrame of :func:`runs` (one block per row), one of its rows, a run folder, an id, id prefix
    or ``SWEEP:LABEL[@SEED]`` (looked up in ``store``, default ``runs/``), or a list of these.
    ``split``/``checkpoint``: another evaluation's file (``softennet eval --split val``). A run
    without the file (not finished, or trained before it existed) is left out with a
    :class:`~softennet.report.run_frames.MissingFramesWarning`. No torch."""
    import pandas as pd

    # the report layer's statistics import scipy and statsmodels: loaded only when frames() runs
    from softennet.report.run_frames import MissingFramesWarning

    name = frames_file_name(split, checkpoint)
    parts = []
    for ref in _run_refs(run_or_runs, store):
        path = Path(ref["run_dir"]) / name
        if not path.is_file():
            why = "" if ref.get("state") == "done" else f" (state {ref.get('state')})"
            warnings.warn(f"{ref['sweep']}:{ref['label']} (run {ref['id']}): no {name}{why}; left out",
                          MissingFramesWarning, stacklevel=2)
            continue
        part = pd.DataFrame.from_records(read_frame_rows(path))
        for i, key in enumerate(RUN_KEYS):
            part.insert(i, key, ref[key])
        parts.append(part)
    df = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(columns=[*RUN_KEYS, *TABLE_COLUMNS])
    return _keep_columns(df, columns, "frames")


def claims(*specs: PathLike, store: Optional[PathLike] = None, set=None, seeds=None) -> "pandas.DataFrame":
    """Every comparison the sweeps' ``claims:`` declare, one row each, with the fields of
    ``report.json``'s ``claims`` records (from the report's own computation: :func:`report`'s
    statistics, without writing anything), then those not evaluated (``evaluated`` False, with their
    ``reason``). ``ci_low``/``ci_high`` split ``ci``; ``attrs["statistics"]``: the bootstrap's settings.
    No torch."""
    import tempfile

    from softennet.report.build import build_report

    spec_paths, root = _sources(specs, store)
    if not spec_paths:
        raise ApiError("claims: give sweep spec files (the claims are declared in them)")
    with tempfile.TemporaryDirectory(prefix="softennet-claims-") as tmp:
        built = build_report(spec_paths, tmp, store=root, formats=(), figures=False, qualitative_frames=0,
                             options=_options(set, None, seeds))
    section = built.claims
    records = [{**r, "evaluated": True} for r in section.get("claims", [])]
    records += [{**r, "evaluated": False} for r in section.get("claims_not_evaluated", [])]
    for r in records:
        if r.get("ci") is not None:
            r["ci_low"], r["ci_high"] = r["ci"]
    names = list(dict.fromkeys(k for r in records for k in r)) or ["name", "table", "metric", "better", "than"]
    df = _frame(records, names)
    df.attrs["statistics"] = section.get("statistics", {})
    return df


# ---------------------------------------------------------------------------------------------
# planning, training, reporting, exporting


def plan(*specs: PathLike, store: Optional[PathLike] = None, set=None, only=None, seeds=None,
         rerun: Union[str, Sequence[str]] = ()) -> "pandas.DataFrame":
    """``softennet sweep plan``'s rows (one per distinct run: id, label, display, seed, state,
    stale, overrides, the ``sweep:label`` names, dependency), plus ``will_train``: whether
    :func:`run_sweeps` with this ``rerun`` (stale | failed | all) would train it. Trains nothing."""
    chosen, run_store = _select(specs, store, _options(set, only, seeds), need_specs=True, what="plan")
    rows = plan_rows(chosen, run_store)
    queued = {v.id for v in plan_runs(chosen, run_store, rerun=split_rerun(rerun)).queue}
    for row in rows:
        row["will_train"] = row["id"] in queued
    return _frame(rows, list(rows[0]) if rows else ["id", "label", "state", "will_train"])


def run_sweeps(*specs: PathLike, store: Optional[PathLike] = None, set=None, only=None, seeds=None,
               workers: int = 2, executor: str = "local", rerun: Union[str, Sequence[str]] = (),
               retries: Optional[int] = None, data_root: Optional[PathLike] = None, quiet: bool = False,
               **executor_options) -> "pandas.DataFrame":
    """``softennet sweep run``: train every run of the sweeps that is not done (``rerun``: also
    stale | failed | all), on ``executor`` (inline | local | ray) with ``workers`` parallel runs,
    then the ``eval_on`` evaluations; progress on stderr unless ``quiet``. ``executor_options``:
    ``address``, ``ray_local``, ``ray_cpus``, ``heartbeat_s``. Returns :func:`runs` of the sweeps
    (their final states and metrics) with ``outcome``: what this call did with each run;
    ``attrs["summary"]``: the scheduler's summary. A failed run is a row with state ``failed`` and
    its ``error``, not an exception; Ctrl-C raises KeyboardInterrupt (rerun to resume)."""
    chosen, run_store = _select(specs, store, _options(set, only, seeds), need_specs=True, what="run_sweeps")
    if data_root is not None:
        with_data_root(chosen, data_root)
    result = run_session(chosen, run_store, rerun=split_rerun(rerun), executor=executor, workers=workers,
                         retries=retries, quiet=quiet, **executor_options)
    summary = result.summary
    if summary.interrupted:
        raise KeyboardInterrupt("run_sweeps: interrupted; call it again to resume (finished runs are kept)")
    outcome = {**{rid: "already done" for rid in summary.already_done}, **{rid: "trained" for rid in summary.trained},
               **{rid: "finished by another process" for rid in summary.by_others},
               **{rid: "failed" for rid in summary.failed}, **{rid: "blocked" for rid in summary.blocked}}
    records, names = run_records(run_store, chosen)
    df = _frame(records, names)
    df.insert(df.columns.get_loc("state") + 1, "outcome", df["id"].map(outcome))
    df.attrs["summary"] = summary.to_dict()
    return df


def report(*specs: PathLike, out: PathLike, store: Optional[PathLike] = None, set=None, seeds=None,
           **options: Any):
    """``softennet report``: the tables, claims and figures of the sweeps' runs written to ``out``
    (:func:`softennet.report.build.build_report`; ``options``: its ``strict``, ``formats``,
    ``figures``, ``qualitative_frames``, ``title``, ``readme``, ``log``). Returns its
    :class:`~softennet.report.build.Report`; missing or stale runs are Python warnings."""
    from softennet.report.build import build_report

    spec_paths, root = _sources(specs, store)
    if not spec_paths:
        raise ApiError("report: give sweep spec files (one table each)")
    return build_report(spec_paths, out, store=root, options=_options(set, None, seeds), **options)


def _say(quiet: bool):
    return (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr))


def export(*specs: PathLike, out: PathLike, run=None, metric: Optional[str] = None, mode: Optional[str] = None,
           store: Optional[PathLike] = None, set=None, seeds=None, quiet: bool = False, **options: Any) -> dict:
    """``softennet export``: the sweeps' winner (their ``select:`` rule, or ``metric``/``mode``), or
    ``run`` (a row of :func:`runs`, a run folder, an id or ``SWEEP:LABEL[@SEED]``), exported to
    ``out``/model.onnx with its parity check and model card (``options``: the keywords of
    :func:`softennet.deployment.export.export_run`, e.g. ``precision="int8"``, ``latency_repeats=0``).
    Returns the model card (``card["verified"]``)."""
    spec_paths, root = _sources(specs, store)
    run_dir = Path(_run_ref(run, store)["run_dir"]) if run is not None else None
    opts = _options(set, None, seeds)
    return export_selected(spec_paths, Path(out), run=run_dir, metric=metric, mode=mode, store_root=root,
                           options=None if run is not None and opts.empty else opts, announce=_say(quiet),
                           progress=_say(quiet), **options)


def load_model(run, checkpoint: str = "best", *, store: Optional[PathLike] = None, device: str = "cpu"):
    """The trained network of ``run`` (a row of :func:`runs`, a run folder, an id, id prefix or
    ``SWEEP:LABEL[@SEED]``) from ``checkpoints/<checkpoint>.pt`` (best | last), in eval mode on
    ``device``: a :class:`~softennet.checkpoint.LoadedRun` (``.model``, ``.config``, ``.weighting``,
    ``.meta``). Loads torch."""
    from softennet.checkpoint import load_run

    return load_run(_run_ref(run, store)["run_dir"], which=checkpoint, device=device)


def export_mlflow(*specs_or_store: PathLike, to: PathLike, store: Optional[PathLike] = None, set=None, only=None,
                  seeds=None, experiment: str = "softennet", quiet: bool = False) -> dict:
    """``softennet runs export-mlflow``: every finished (or failed) run of the selection (as for
    :func:`runs`) as an MLflow run in ``experiment`` of the tracking store ``to`` (a folder: MLflow's
    file store; or a tracking URI), updated in place on a second export
    (:mod:`softennet.report.mlflow_export`). Returns the counts ``{"created", "updated", "replaced",
    "unchanged", "skipped"}`` and the ``tracking_uri``/``experiment_id``. Needs ``mlflow``
    (``pip install 'softennet[mlflow]'``)."""
    chosen, run_store = _select(specs_or_store, store, _options(set, only, seeds), what="export_mlflow")
    records, _ = run_records(run_store, chosen)
    return export_runs(records, to, experiment=experiment, log=_say(quiet))


__all__ = ["runs", "frames", "claims", "plan", "run_sweeps", "report", "export", "load_model", "export_mlflow",
           "ApiError"]
