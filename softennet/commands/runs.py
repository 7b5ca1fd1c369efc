"""``softennet runs ls|show|diff|compare|rm|gc``: list, inspect, compare and delete runs of a store.

The logic is :mod:`softennet.sweep.runs_view`; this module parses and prints.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from softennet.commands.sweep import _STATE_STYLE, _console, _fmt_value, escape

from softennet.sweep.store import DEFAULT_ROOT


def _specs_and_store(args, spec_args: list[str]):
    """The sweeps named by ``spec_args`` and the store (``--store``, else theirs, else ``runs/``)."""
    from softennet.sweep.spec import load_sweeps
    from softennet.sweep.spec import store_for
    from softennet.sweep.store import RunStore

    specs = load_sweeps(spec_args) if spec_args else []
    store = store_for(specs, args.store) if specs else RunStore(args.store or DEFAULT_ROOT)
    return specs, store


def _print_json(data) -> int:
    print(json.dumps(data, indent=2, default=str))
    return 0


def _state_cell(state: str) -> str:
    style = _STATE_STYLE.get(state, "magenta")
    return f"[{style}]{state}[/]"


def _metric_cell(metrics, name: str) -> str:
    from softennet.metric_registry import METRICS

    value = (metrics or {}).get(name)
    if value is None:
        return "-"
    return METRICS[name].format(value) if name in METRICS else escape(_fmt_value(value))


def _labels_cell(labels: list[str]) -> str:
    return escape(", ".join(labels)) if labels else "-"


# ---------------------------------------------------------------------------------------------
# ls, show


def _ls(args: argparse.Namespace) -> int:
    from rich.table import Table

    from softennet.sweep.runs_view import fmt_age, fmt_size, key_metrics, list_views

    specs, store = _specs_and_store(args, args.specs)
    views = list_views(store, specs)
    if args.json:
        return _print_json([v.to_json() for v in views])
    metrics = key_metrics(specs)
    table = Table()
    for col in ("id", "sweep:label", "seed", "state", "stale", *metrics, "age", "size"):
        table.add_column(col)
    for v in views:
        table.add_row(v.id, _labels_cell(v.labels), "-" if v.seed is None else str(v.seed), _state_cell(v.state),
                      "stale" if v.stale else "", *[_metric_cell(v.metrics, m) for m in metrics],
                      fmt_age(v.age_s), fmt_size(v.size_bytes))
    _console().print(table)
    total = sum(v.size_bytes for v in views)
    counts = {}
    for v in views:
        counts[v.state] = counts.get(v.state, 0) + 1
    print(f"{len(views)} runs in {store.root}, {fmt_size(total)} on disk; "
          + ", ".join(f"{n} {s}" for s, n in counts.items()))
    return 0


def _show(args: argparse.Namespace) -> int:
    import yaml

    from softennet.sweep.runs_view import fmt_age, fmt_size, metric_names, resolve, view

    _, store = _specs_and_store(args, [])
    run = view(store, resolve(store, args.run))
    status = store.run_status(run.id).to_json()
    if args.json:
        return _print_json({**run.to_json(with_config=True), "status": status})
    commit = run.commit or "unknown"
    console = _console()
    console.print(f"[bold]{run.id}[/]  {_labels_cell(run.labels)}")
    console.print(f"state: {_state_cell(run.state)}{' (stale)' if run.stale else ''}, "
                  f"attempts {status['attempts']}, finished {status['finished'] or '-'} ({fmt_age(run.age_s)} ago), "
                  f"train wall {status['wall_s'] or '-'} s")
    console.print(f"commit: {commit}{' (dirty)' if run.dirty else ''}; "
                  f"{fmt_size(run.size_bytes)} in {escape(run.run_dir)}")
    if run.stale_reason:
        console.print(f"stale: {escape(run.stale_reason)} (`softennet sweep run --rerun stale` retrains it)")
    if status.get("error"):
        console.print(f"error: {escape(status['error'])} (log: {escape(run.run_dir)}/log.txt)")
    if run.metrics:
        console.print("[bold]metrics[/]")
        for name in metric_names([run.metrics]):
            console.print(f"  {name}: {_metric_cell(run.metrics, name)}")
    console.print("[bold]config[/]")
    print(yaml.safe_dump(run.config, sort_keys=False).rstrip() if run.config else "  (no config.yaml yet)")
    return 0


# ---------------------------------------------------------------------------------------------
# diff, compare


def _diff(args: argparse.Namespace) -> int:
    from rich.table import Table

    from softennet.sweep.runs_view import diff, resolve, view

    _, store = _specs_and_store(args, [])
    a, b = (view(store, resolve(store, ref)) for ref in (args.a, args.b))
    result = diff(a, b)
    if args.json:
        return _print_json({"a": a.to_json(), "b": b.to_json(), **result})
    console = _console()
    names = [f"{r.id} {_labels_cell(r.labels)}" for r in (a, b)]
    if result["config"]:
        table = Table(title="configuration keys that differ")
        for col in ("key", *names):
            table.add_column(col)
        for key, (va, vb) in result["config"].items():
            table.add_row(key, escape(_fmt_value(va)), escape(_fmt_value(vb)))
        console.print(table)
    else:
        console.print("the configurations are the same")
    table = Table(title="metrics")
    for col in ("metric", *names):
        table.add_column(col)
    for name, (ma, mb) in result["metrics"].items():
        table.add_row(name, _metric_cell({name: ma}, name), _metric_cell({name: mb}, name))
    console.print(table if result["metrics"] else "neither run has metrics yet")
    return 0


def _is_spec(arg: str) -> bool:
    return arg.endswith((".yaml", ".yml")) or Path(arg).is_file()


def _compare(args: argparse.Namespace) -> int:
    from rich.table import Table

    from softennet.config import flatten
    from softennet.sweep.runs_view import changed_keys, key_metrics, list_views, resolve, sort_views, view

    spec_args = [a for a in args.runs if _is_spec(a)]
    specs, store = _specs_and_store(args, spec_args)
    views = list_views(store, specs) if specs else []
    seen = {v.id for v in views}
    for ref in (a for a in args.runs if not _is_spec(a)):
        rid = resolve(store, ref)
        if rid not in seen:
            seen.add(rid)
            views.append(view(store, rid))
    keys = changed_keys(v.config for v in views)
    metrics = key_metrics(specs)
    if args.sort:
        views = sort_views(views, args.sort)
        metrics = [args.sort, *(m for m in metrics if m != args.sort)]
    values = [{k: flatten(v.config or {}).get(k) for k in keys} for v in views]
    if args.json:
        return _print_json({"keys": keys, "metrics": metrics, "sort": args.sort,
                            "runs": [{**v.to_json(), "values": vals} for v, vals in zip(views, values)]})
    title = f"{len(views)} runs, {len(keys)} keys differ" + (f", best {args.sort} first" if args.sort else "")
    table = Table(title=title)
    for col in ("id", "sweep:label", "state", *keys, *metrics):
        table.add_column(col)
    for v, vals in zip(views, values):
        table.add_row(v.id, _labels_cell(v.labels), _state_cell(v.state), *[escape(_fmt_value(vals[k])) for k in keys],
                      *[_metric_cell(v.metrics, m) for m in metrics])
    _console().print(table)
    return 0


# ---------------------------------------------------------------------------------------------
# rm, gc


def _print_removal(removal, store) -> None:
    from softennet.sweep.runs_view import fmt_size

    for rid, size in removal.removed.items():
        print(f"removed {rid} ({fmt_size(size)})")
    for rid, lease in removal.held.items():
        print(f"kept {rid}: running (pid {lease.get('pid')} on {lease.get('host')}); stop it first")
    print(f"{len(removal.removed)} runs removed from {store.root}, {fmt_size(removal.freed_bytes)} freed"
          + (f"; {len(removal.held)} running, kept" if removal.held else ""))


def _rm(args: argparse.Namespace) -> int:
    from softennet.sweep.runs_view import remove_runs, resolve, view

    _, store = _specs_and_store(args, [])
    ids = list(dict.fromkeys(resolve(store, ref) for ref in args.runs))  # every name checked before any removal
    removal = remove_runs(store, [view(store, rid) for rid in ids])
    if args.json:
        _print_json(removal.to_json())
    else:
        _print_removal(removal, store)
    return 1 if removal.held else 0


def _gc(args: argparse.Namespace) -> int:
    from rich.table import Table

    from softennet.sweep.runs_view import fmt_age, fmt_size, gc_plan, remove_runs

    specs, store = _specs_and_store(args, args.specs)
    plan = gc_plan(store, specs, stale=args.stale)
    if args.yes:
        removal = remove_runs(store, [item.run for item in plan])
        if args.json:
            return _print_json({"dry_run": False, **removal.to_json()})
        _print_removal(removal, store)
        return 0
    freed = sum(item.run.size_bytes for item in plan)
    if not plan and not args.json:
        print(f"runs gc: nothing to delete in {store.root}")
        return 0
    if args.json:
        return _print_json({"dry_run": True, "freed_bytes": freed,
                            "runs": [{**item.run.to_json(), "reasons": item.reasons} for item in plan]})
    table = Table(title=f"runs gc would delete {len(plan)} runs from {store.root}")
    for col in ("id", "sweep:label", "state", "why", "age", "size"):
        table.add_column(col)
    for item in plan:
        run = item.run
        why = ", ".join(item.reasons) + ("; running: kept" if run.state == "running" else "")
        table.add_row(run.id, _labels_cell(run.labels), _state_cell(run.state), why, fmt_age(run.age_s),
                      fmt_size(run.size_bytes))
    _console().print(table)
    print(f"dry run: {fmt_size(freed)} would be freed; pass --yes to delete (running runs are always kept)")
    return 0


def _export_mlflow(args: argparse.Namespace) -> int:
    from softennet.api import export_mlflow

    result = export_mlflow(*args.specs, to=args.to, store=args.store, experiment=args.experiment, quiet=args.json)
    if args.json:
        return _print_json(result)
    print(f"{result['created']} MLflow runs created, {result['updated']} updated, {result['replaced']} replaced "
          f"(retrained), {result['skipped']} not finished and left out; experiment {args.experiment} "
          f"({result['experiment_id']}) in {result['tracking_uri']}")
    return 0


# ---------------------------------------------------------------------------------------------
# the parser


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("runs", help="list, show, diff, compare and delete runs of a run store",
                       description="Runs of a store (default runs/, or the sweeps' store:, or --store). A run is "
                       "named by its id, a unique id prefix, or SWEEP:LABEL[@SEED]. A running run (live lease) is "
                       "never removed.")
    ss = p.add_subparsers(dest="runs_command", metavar="ACTION")

    def add(name: str, func, help: str, description: str):
        q = ss.add_parser(name, help=help, description=description)
        q.add_argument("--store", help=f"run store folder (default: the sweeps' store:, else {DEFAULT_ROOT}/)")
        q.add_argument("--json", action="store_true", help="machine-readable output")
        q.set_defaults(func=func)
        return q

    q = add("ls", _ls, "id, labels, seed, state, stale, key metrics, age and size of each run",
            "Every run of the store, or the runs of the given sweeps (started or not).")
    q.add_argument("specs", nargs="*", metavar="SPEC", help="sweep spec files (default: every run in the store)")
    q = add("show", _show, "one run: state, status, metrics, commit and resolved configuration",
            "One run in full: state, attempts, metrics, the commit it was trained at, its configuration.")
    q.add_argument("run", metavar="RUN", help="ID, ID prefix or SWEEP:LABEL[@SEED]")
    q = add("diff", _diff, "the configuration keys two runs differ in, then their metrics side by side",
            "Only the configuration keys that differ between A and B, then every metric of both.")
    q.add_argument("a", metavar="A", help="ID, ID prefix or SWEEP:LABEL[@SEED]")
    q.add_argument("b", metavar="B", help="ID, ID prefix or SWEEP:LABEL[@SEED]")
    q = add("compare", _compare, "one table of runs with only the keys that differ between them",
            "The runs of the given sweeps (and/or runs named by id or label) in one table: the configuration "
            "keys that are not the same in all of them, then the key metrics.")
    q.add_argument("runs", nargs="+", metavar="SPEC|RUN", help="sweep spec files and/or run names")
    q.add_argument("--sort", metavar="METRIC", help="best first on this metric (in its registry direction)")
    q = add("rm", _rm, "delete runs (never a running one)",
            "Delete the named runs: each is renamed into the store's .trash/ under its lease, dropped from "
            "index.json, then deleted. A run another process is training is kept (exit status 1).")
    q.add_argument("runs", nargs="+", metavar="RUN", help="ID, ID prefix or SWEEP:LABEL[@SEED]")
    q = add("gc", _gc, "delete runs no given sweep references (and stale ones with --stale); dry run unless --yes",
            "Lists the runs of the store that none of the given sweeps references (and, with --stale, those "
            "trained by other code or data) and the space they take; deletes them with --yes, as rm does.")
    q.add_argument("specs", nargs="*", metavar="SPEC", help="sweep spec files whose runs are kept")
    q.add_argument("--stale", action="store_true", help="also delete stale runs (state stale)")
    q.add_argument("--yes", action="store_true", help="delete (default: a dry run listing what would go)")

    q = add("export-mlflow", _export_mlflow, "every finished run as an MLflow run (params, metrics, curves, artifacts)",
            "Each finished (or failed) run of the store, or of the given sweeps, becomes one MLflow run: params "
            "the flattened configuration, metrics the test metrics and the training curves with their steps, "
            "tags sweep, label, seed, code_digest, stale, artifacts config.yaml, metrics.json and the "
            "per-frame CSV. A second export updates the same MLflow runs (tag softennet.run_id), never "
            "duplicates them. Needs mlflow (pip install 'softennet[mlflow]').")
    q.add_argument("specs", nargs="*", metavar="SPEC", help="sweep spec files (default: every run in the store)")
    q.add_argument("--to", required=True, metavar="DIR_OR_URI",
                   help="an MLflow tracking folder (file store) or tracking URI (sqlite:///mlflow.db, http://host:5000)")
    q.add_argument("--experiment", default="softennet", help="MLflow experiment name (default softennet)")

    def _help(args):
        p.print_help()
        return 2

    p.set_defaults(func=_help)
