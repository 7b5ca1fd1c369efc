"""``softennet sweep plan|run|status SPEC...``: declarative sweeps over the run store.

Every action takes ``--set KEY=VALUE`` (repeatable; the value is YAML: ``2``, ``[depth]``, ``null``),
``--only LABEL[,LABEL...]`` (labels or shell patterns) and ``--seeds 0,1``, applied to the sweeps
before their runs are hashed (so ``--set`` and new seeds give other run ids). The store is the one
the spec files name (relative to each file), or ``--store`` (relative to the working folder).
``run --until-decided --max-seeds N [--budget D]`` adds seeds to the rows of undecided primary
comparisons in rounds (:mod:`softennet.report.until_decided`).
"""
from __future__ import annotations

import argparse
import json
import signal
import sys

from softennet.registry import EXECUTORS
from softennet.sweep.options import parse_seeds, parse_set
from softennet.sweep.plan_rows import plan_rows


def sweep_options(args):
    """The :class:`~softennet.sweep.spec.SweepOptions` of a command's ``--set``/``--seeds``/``--only``."""
    from softennet.sweep.spec import SweepOptions

    only = tuple(getattr(args, "only", None) or ()) or None
    return SweepOptions(overrides=parse_set(getattr(args, "set", None)), seeds=parse_seeds(getattr(args, "seeds", None)),
                        only=only)


def add_sweep_options(q, only: bool = True) -> None:
    """``--set``, ``--seeds`` (and ``--only``) on a parser."""
    q.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a configuration key in every variant (repeatable; YAML value); changes the ids")
    q.add_argument("--seeds", metavar="S[,S...]", help="run these seeds instead of the spec's seeds:")
    if only:
        q.add_argument("--only", action="append", metavar="LABEL[,LABEL...]",
                       help="keep these variant labels (or shell patterns such as 'softennet*'; repeatable)")


def _load(args):
    from softennet.sweep.spec import load_sweeps, store_for, with_data_root

    specs = load_sweeps(args.specs, sweep_options(args))
    if getattr(args, "data_root", None):
        with_data_root(specs, args.data_root)
    return specs, store_for(specs, args.store, lease_timeout=getattr(args, "lease_timeout", None) or 120.0)


def _store_hint(args, specs) -> str:
    return "--store" if args.store else f"named by {', '.join(str(s.path) for s in specs)}"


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


def _state_cell(r: dict) -> str:
    style = "dark_orange" if r["stale"] else _STATE_STYLE.get(r["state"], "")
    text = r["state"]
    if r["stale"]:
        s = r["staleness"]
        what = "+".join(k for k in ("code", "data") if s[k])
        text += f" (stale: {what}" + (f", from {s['commit'][:8]}" if s.get("commit") else "") + ")"
    return f"[{style}]{escape(text)}[/]"


def _state_counts(rows: list[dict]) -> str:
    """``3 done (1 stale), 0 running, 1 failed, 2 pending``: every run state, in the enum's order."""
    from softennet.sweep.state import RunState

    parts = []
    for s in RunState:
        part = f"{sum(r['state'] == s for r in rows)} {s}"
        if s == RunState.DONE and any(r["stale"] for r in rows):
            part += f" ({sum(r['stale'] for r in rows)} stale)"
        parts.append(part)
    return ", ".join(parts)


def _stale_hint(rows: list[dict]) -> str:
    n = sum(r["stale"] for r in rows)
    return (f"\n{n} finished runs are stale (trained by other code or data): `sweep run --rerun stale` "
            "retrains them" if n else "")


def _plan(args: argparse.Namespace) -> int:
    specs, store = _load(args)
    if not store.exists():
        print(f"note: run store {store.root} does not exist yet (`sweep run` creates it)", file=sys.stderr)
    rows = plan_rows(specs, store)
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
        # values such as [depth] would otherwise be read as rich markup and vanish
        table.add_row(r["id"], escape(r["label"]), _state_cell(r), str(r["attempts"]), escape(diff),
                      *((escape(r["dependency"] or "-"),) if after else ()), escape(", ".join(r["labels"])))
    _console().print(table)
    print(f"{len(rows)} distinct runs; " + _state_counts(rows) + _stale_hint(rows))
    return 0


def _status_note(r: dict) -> str:
    if r["state"] == "failed":
        return f"{(r.get('error') or '')[:60]} (log: {r['run_dir']}/log.txt)"
    if r["state"] == "blocked":
        return (r.get("error") or "")[:120]
    if r["state"] == "running":
        p, lease = r.get("progress") or {}, r.get("lease") or {}
        return f"step {p.get('step', '?')}/{p.get('total_steps', '?')} pid {lease.get('pid')}@{lease.get('host')}"
    if r["stale"]:
        return r["staleness"]["reason"][:100]
    return ""


def _status(args: argparse.Namespace) -> int:
    specs, store = _load(args)
    store.require(_store_hint(args, specs))
    rows = plan_rows(specs, store, with_metrics=True)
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
        table.add_row(r["id"], escape(r["label"]), _state_cell(r), str(r["attempts"]),
                      *[f"{m[c]:.4f}" if isinstance(m.get(c), (int, float)) else "-" for c in columns],
                      escape(_status_note(r)))
    _console().print(table)
    print(f"{len(rows)} distinct runs in {store.root}; " + _state_counts(rows) + _stale_hint(rows))
    return 0


def _print_summary(summary, store, executor_name: str, extra) -> None:
    """What ``sweep run`` did, on stdout (``extra``: the ``eval_on`` evaluations, or None)."""
    print(f"{summary.total} runs: {len(summary.already_done)} already done, {len(summary.trained)} trained now"
          + (f" ({len(summary.replaced)} replacing older runs)" if summary.replaced else "")
          + f", {len(summary.by_others)} finished by another process, {len(summary.failed)} failed, "
          f"{len(summary.blocked)} blocked ({summary.wall_s:.1f} s, executor {executor_name}, store {store.root})")
    if summary.stale:
        print(f"{len(summary.stale)} of the done runs are stale (trained by other code or data) and were reused: "
              "`sweep run --rerun stale` retrains them")
    if extra:
        print(f"eval_on: {len(extra.evaluated)} evaluations now, {extra.already} already made, "
              f"{len(extra.skipped)} datasets skipped, {len(extra.failed)} failed")


def _print_problems(summary, specs, store, extra) -> None:
    """Failed and blocked runs and failed evaluations, on stderr (also with ``--json``)."""
    names = {v.id: v.label for s in specs for v in s.variants}
    for rid, result in summary.failed.items():
        print(f"FAILED {names.get(rid, rid)} ({rid}): {result.error}\n  log: {result.log or store.run_dir(rid) / 'log.txt'}"
              f"\n  status: {store.run_dir(rid) / 'status.json'}", file=sys.stderr)
    for rid, reason in summary.blocked.items():
        print(f"BLOCKED {names.get(rid, rid)} ({rid}): {reason}", file=sys.stderr)
    for name, error in (extra.failed.items() if extra else ()):
        print(f"FAILED eval {name}: {error}", file=sys.stderr)


def _run(args: argparse.Namespace) -> int:
    specs, store = _load(args)
    if args.until_decided or args.max_seeds is not None or args.budget is not None:
        return _until_decided(args, specs, store)
    return _train(specs, store, args)


def _train(specs, store, args) -> int:
    """Train what ``specs`` lack, then their ``eval_on`` evaluations (sweep/session.py, the one
    implementation behind this command, ``reproduce`` and ``softennet.api``); print what happened;
    the exit code."""
    from softennet.sweep.session import run_session, split_rerun

    def _term(signum, frame):  # a batch scheduler's SIGTERM stops as cleanly as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    result = run_session(specs, store, rerun=split_rerun(args.rerun), executor=args.executor, workers=args.workers,
                         address=args.address, ray_local=args.ray_local, ray_cpus=args.ray_cpus,
                         retries=args.retries, heartbeat_s=args.heartbeat, quiet=args.quiet)
    summary, extra = result.summary, result.extra
    if args.json:
        print(json.dumps({**summary.to_dict(), **({"eval_on": extra.to_dict()} if extra else {})}, indent=2))
    else:
        _print_summary(summary, store, result.executor, extra)
    _print_problems(summary, specs, store, extra)
    if summary.interrupted:
        print("interrupted: rerun the same command to resume (finished runs are kept)", file=sys.stderr)
    return result.exit_code


def _until_decided(args, specs, store) -> int:
    """``--until-decided --max-seeds N [--budget D]`` (softennet/report/until_decided.py)."""
    from softennet.errors import UserError
    from softennet.sweep.spec import SweepOptions, load_sweeps, with_data_root
    from softennet.report.until_decided import run_until_decided

    if not args.until_decided or args.max_seeds is None:
        raise UserError("--max-seeds and --budget go with --until-decided, which needs --max-seeds N")
    if args.rerun or args.json:
        raise UserError("--until-decided: --rerun and --json do not go with it (run `sweep run --rerun ...` first; "
                        "the looks are in the run store's .sequential/ folder)")
    options = sweep_options(args)

    def load(seeds):
        loaded = load_sweeps(args.specs, SweepOptions(overrides=options.overrides, seeds=seeds, only=options.only))
        if getattr(args, "data_root", None):
            with_data_root(loaded, args.data_root)
        return loaded

    say = lambda msg: print(msg, file=sys.stderr)  # noqa: E731 (a few lines per look, also with --quiet)
    return run_until_decided(specs, store, load, lambda round_specs: _train(round_specs, store, args),
                             args.max_seeds, args.budget, workers=args.workers, log=say,
                             overrides=options.overrides, result=print)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="plan, run and inspect declarative sweeps (sweeps/*.yaml)",
                       description="Declarative sweeps: a base configuration, variants, grid/zip axes and seeds "
                       "expand into runs identified by the hash of their configuration. Runs shared by several "
                       "sweeps are trained once; finished runs are never retrained unless asked (--rerun). "
                       "A finished run whose code or data has changed since is shown as stale.")
    ss = p.add_subparsers(dest="sweep_command", metavar="ACTION")

    def common(q):
        q.add_argument("specs", nargs="+", metavar="SPEC", help="sweep spec files (sweeps/*.yaml)")
        q.add_argument("--store", help="run store folder (default: the specs' store:, relative to each spec file)")
        q.add_argument("--data-root", help="data folder for every variant (instead of the spec's data.root / "
                       "$SOFTENNET_UCL2019); not part of the run ids")
        add_sweep_options(q)
        q.add_argument("--json", action="store_true", help="machine-readable output")

    q = ss.add_parser("plan", help="list the runs: id, label, keys that differ from the base, state",
                      description="Expand and validate the sweeps without training anything. Runs shared "
                      "between the given sweeps are listed once; finished runs trained by other code or data "
                      "are marked stale.")
    common(q)
    q.set_defaults(func=_plan)

    q = ss.add_parser("status", help="state, attempts and key metrics of every run",
                      description="State (pending, running, done, failed; done runs trained by other code or "
                      "data are marked stale, with their commit), attempts, key test metrics and, for failures, "
                      "where the log is. An error when the store does not exist.")
    common(q)
    q.set_defaults(func=_status)

    q = ss.add_parser("run", help="train every run that is not done yet",
                      description="Check each data source once, then train the runs that are not done, in "
                      "parallel, resuming interrupted ones from their checkpoints. Safe to run twice at once on "
                      "one store: each run is trained by one process. Ctrl-C stops cleanly; rerun to resume. "
                      "Creates the store when it does not exist.")
    common(q)
    q.add_argument("--rerun", action="append", metavar="stale|failed|all",
                   help="also retrain, from scratch, the stale done runs, the failed runs (instead of resuming "
                   "them) or every run; the old run directory is replaced only when the new run finishes")
    q.add_argument("--executor", choices=EXECUTORS.names(), default="local",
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
    q.add_argument("--until-decided", action="store_true",
                   help="after the declared seeds, add the next seed to the rows of undecided primary comparisons, "
                   "look again, and so on (a group-sequential rule spends the error rate over the looks; "
                   "docs/verdicts.md); needs --max-seeds")
    q.add_argument("--max-seeds", type=int, metavar="N", help="--until-decided: stop at N paired seeds")
    q.add_argument("--budget", metavar="DURATION",
                   help="--until-decided: stop before a round that would pass this wall time (45s, 90m, 2h), "
                   "estimated from the finished runs' wall times")
    q.set_defaults(func=_run)

    def _help(args):
        p.print_help()
        return 2

    p.set_defaults(func=_help)
