"""``softennet sweep plan|run|status SPEC...``: declarative sweeps over the run store."""
from __future__ import annotations

import argparse
import json
import signal
import sys


def _load(args):
    from softennet.sweep.spec import load_sweeps, with_data_root
    from softennet.sweep.store import store_for

    specs = load_sweeps(args.specs)
    if getattr(args, "data_root", None):
        with_data_root(specs, args.data_root)
    return specs, store_for(specs, args.store, lease_timeout=getattr(args, "lease_timeout", None) or 120.0)


def _rows(specs, store, with_metrics: bool = False) -> list[dict]:
    """One row per distinct run id, with every sweep:label that points to it."""
    from softennet.sweep.deps import dependency_id, describe

    names = {v.id: v.label for spec in specs for v in spec.variants}
    rows: dict[str, dict] = {}
    for spec in specs:
        for v in spec.variants:
            row = rows.get(v.id)
            if row is None:
                st = store.status(v.id)
                row = rows[v.id] = {
                    "id": v.id, "label": v.label, "display": v.display, "paper_row": v.paper_row, "seed": v.seed,
                    "sweeps": [], "labels": [], "overrides": v.overrides, "state": st["state"],
                    "attempts": st.get("attempts", 0), "run_dir": st["run_dir"],
                    "depends_on": dependency_id(v), "dependency": describe(v, names)}
                if with_metrics:
                    row["metrics"] = store.metrics(v.id)
                    row["error"] = st.get("error")
                    lease = st.get("lease")
                    row["lease"] = {k: lease.get(k) for k in ("pid", "host", "heartbeat")} if lease else None
                    row["progress"] = store.progress(v.id) if st["state"] == "running" else None
            row["sweeps"].append(spec.name)
            row["labels"].append(f"{spec.name}:{v.key}")
    return list(rows.values())


def _fmt_value(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, list):
        return "[" + ",".join(_fmt_value(x) for x in v) + "]"
    return str(v)


def escape(text: str) -> str:
    from rich.markup import escape as rich_escape

    return rich_escape(text)


def _console():
    from rich.console import Console

    # a pipe or a log file gets full-width rows instead of a table squeezed to 80 columns
    return Console() if sys.stdout.isatty() else Console(width=240)


_STATE_STYLE = {"done": "green", "running": "cyan", "failed": "red", "blocked": "magenta", "pending": "yellow"}


def _state_counts(rows: list[dict]) -> str:
    """``3 done, 0 running, 1 failed, 2 pending``: every run state, in the enum's order."""
    from softennet.sweep.state import RunState

    return ", ".join(f"{sum(r['state'] == s for r in rows)} {s}" for s in RunState)


def _plan(args: argparse.Namespace) -> int:
    specs, store = _load(args)
    rows = _rows(specs, store)
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
        return 0
    from rich.table import Table

    for spec in specs:
        print(f"{spec.name} ({spec.path}): {len(spec.variants)} runs, spec hash {spec.spec_hash}, store {store.root}")
    table = Table(show_lines=False)
    after = any(r["dependency"] for r in rows)
    for col in ("id", "label", "state", "attempts", "differs from base", *(("after",) if after else ()), "in"):
        table.add_column(col)
    for r in rows:
        diff = ", ".join(f"{k}={_fmt_value(v)}" for k, v in r["overrides"].items()
                         if not k.startswith("data.lumen_labels.")) or "(base)"
        style = _STATE_STYLE.get(r["state"], "")
        # values such as [depth] would otherwise be read as rich markup and vanish
        table.add_row(r["id"], escape(r["label"]), f"[{style}]{r['state']}[/]", str(r["attempts"]), escape(diff),
                      *((escape(r["dependency"] or "-"),) if after else ()), escape(", ".join(r["labels"])))
    _console().print(table)
    print(f"{len(rows)} distinct runs; " + _state_counts(rows))
    return 0


def _status(args: argparse.Namespace) -> int:
    specs, store = _load(args)
    rows = _rows(specs, store, with_metrics=True)
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
        return 0
    from rich.table import Table

    from softennet.sweep.runs_view import key_metrics

    columns = key_metrics(specs)
    table = Table()
    for col in ("id", "label", "state", "attempts", *columns, "note"):
        table.add_column(col)
    for r in rows:
        m = r.get("metrics") or {}
        note = ""
        if r["state"] == "failed":
            note = f"{(r.get('error') or '')[:60]} (log: {r['run_dir']}/log.txt)"
        elif r["state"] == "blocked":
            note = (r.get("error") or "")[:120]
        elif r["state"] == "running":
            p, lease = r.get("progress") or {}, r.get("lease") or {}
            note = f"step {p.get('step', '?')}/{p.get('total_steps', '?')} pid {lease.get('pid')}@{lease.get('host')}"
        style = _STATE_STYLE.get(r["state"], "")
        table.add_row(r["id"], escape(r["label"]), f"[{style}]{r['state']}[/]", str(r["attempts"]),
                      *[f"{m[c]:.4f}" if isinstance(m.get(c), (int, float)) else "-" for c in columns],
                      escape(note))
    _console().print(table)
    print(f"{len(rows)} distinct runs in {store.root}; " + _state_counts(rows))
    return 0


def _run(args: argparse.Namespace) -> int:
    from softennet.sweep.executors import make_executor
    from softennet.sweep.progress import SweepDisplay
    from softennet.sweep.scheduler import preflight, run_sweeps

    specs, store = _load(args)
    preflight(specs)  # nothing is launched when a data folder is missing
    resources = specs[0].resources
    executor = make_executor(args.executor, workers=args.workers, address=args.address, ray_local=args.ray_local,
                             ray_cpus=args.ray_cpus, resources=resources)
    display = SweepDisplay(quiet=args.quiet)

    def _term(signum, frame):  # a batch scheduler's SIGTERM stops as cleanly as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    summary = run_sweeps(specs, store, executor, retries=args.retries, display=display,
                         heartbeat_s=args.heartbeat)
    extra = None if summary.interrupted else _eval_on(specs, store, args)
    names = {v.id: v.label for s in specs for v in s.variants}
    if args.json:
        print(json.dumps({**summary.to_dict(), **({"eval_on": extra.to_dict()} if extra else {})}, indent=2))
    else:
        print(f"{summary.total} runs: {len(summary.already_done)} already done, {len(summary.trained)} trained now, "
              f"{len(summary.by_others)} finished by another process, {len(summary.failed)} failed, "
              f"{len(summary.blocked)} blocked "
              f"({summary.wall_s:.1f} s, executor {executor.name}, store {store.root})")
        if extra:
            print(f"eval_on: {len(extra.evaluated)} evaluations now, {extra.already} already made, "
                  f"{len(extra.skipped)} datasets skipped, {len(extra.failed)} failed")
    for rid, result in summary.failed.items():
        print(f"FAILED {names.get(rid, rid)} ({rid}): {result.error}\n  log: {store.run_dir(rid) / 'log.txt'}"
              f"\n  status: {store.run_dir(rid) / 'status.json'}", file=sys.stderr)
    for rid, reason in summary.blocked.items():
        print(f"BLOCKED {names.get(rid, rid)} ({rid}): {reason}", file=sys.stderr)
    for name, error in (extra.failed.items() if extra else ()):
        print(f"FAILED eval {name}: {error}", file=sys.stderr)
    if summary.interrupted:
        print("interrupted: rerun the same command to resume (finished runs are kept)", file=sys.stderr)
    return max(summary.exit_code, 1 if extra and extra.failed else 0)


def _eval_on(specs, store, args):
    """The sweeps' ``eval_on:`` datasets for every finished run (softennet/sweep/eval_on.py), or None."""
    if not any(spec.eval_on for spec in specs):
        return None
    from softennet.sweep.eval_on import run_eval_on

    return run_eval_on(specs, store, log=None if args.quiet else lambda m: print(m, file=sys.stderr))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="plan, run and inspect declarative sweeps (sweeps/*.yaml)",
                       description="Declarative sweeps: a base configuration, variants, grid/zip axes and seeds "
                       "expand into runs identified by the hash of their configuration. Runs shared by several "
                       "sweeps are trained once; finished runs are never retrained.")
    ss = p.add_subparsers(dest="sweep_command", metavar="ACTION")

    def common(q):
        q.add_argument("specs", nargs="+", metavar="SPEC", help="sweep spec files (sweeps/*.yaml)")
        q.add_argument("--store", help="run store folder (default: the specs' store:, usually runs/)")
        q.add_argument("--data-root", help="data folder for every variant (instead of the spec's data.root / "
                       "$SOFTENNET_UCL2019); not part of the run ids")
        q.add_argument("--json", action="store_true", help="machine-readable output")

    q = ss.add_parser("plan", help="list the runs: id, label, keys that differ from the base, state",
                      description="Expand and validate the sweeps without training anything. Runs shared "
                      "between the given sweeps are listed once.")
    common(q)
    q.set_defaults(func=_plan)

    q = ss.add_parser("status", help="state, attempts and key metrics of every run",
                      description="State (pending, running, done, failed), attempts, key test metrics and, "
                      "for failures, where the log is.")
    common(q)
    q.set_defaults(func=_status)

    q = ss.add_parser("run", help="train every run that is not done yet",
                      description="Train the runs that are not done, in parallel, resuming interrupted ones "
                      "from their checkpoints. Safe to run twice at once on one store: each run is trained "
                      "by one process. Ctrl-C stops cleanly; rerun to resume.")
    common(q)
    q.add_argument("--executor", choices=["inline", "local", "ray"], default="local",
                   help="inline (this process), local (worker processes, default) or ray")
    q.add_argument("--workers", type=int, default=1, help="parallel runs (local; ray: cap on parallel tasks)")
    q.add_argument("--retries", type=int, default=None, help="retries per failing run (default: the spec's retries:)")
    q.add_argument("--address", help="ray: cluster address to join (default $RAY_ADDRESS)")
    q.add_argument("--ray-local", action="store_true", help="ray: start a local Ray cluster for this sweep")
    q.add_argument("--ray-cpus", type=int, default=None, help="ray: CPUs of the local cluster (default: all)")
    q.add_argument("--heartbeat", type=float, default=10.0, help="lease heartbeat period, s")
    q.add_argument("--lease-timeout", type=float, default=120.0,
                   help="heartbeat age after which another host's lease is stale, s")
    q.add_argument("--quiet", action="store_true", help="no progress display")
    q.set_defaults(func=_run)

    def _help(args):
        p.print_help()
        return 2

    p.set_defaults(func=_help)
