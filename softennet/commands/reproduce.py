"""``softennet reproduce``: the main job, end to end on the embedded phantom.

Stages (the sweeps stage skips finished runs and resumes interrupted ones, so an interrupted job
continues where it stopped; the later stages are quick and are redone from what is on disk):
1. sweeps: the CPU-sized twins of the paper's Tables I-III (``sweeps/phantom/``), run together so the
   shared variants train once; the phantom renders into its cache on first use;
2. report: Tables I-III in every format with figures and provenance (``reports/phantom-cpu/``; with
   ``--readme README.md`` also the README's results block);
3. export: the Table III run (all its variants predict depth and lumen) with the best mean IoU, since
   a steering robot needs the lumen, to ONNX, verified against PyTorch with onnxruntime, with its card;
4. predict: the exported model on a held-out phantom sequence (rendered with another seed), with its
   lumen centres compared to the ground truth (``<out>/predict/``).
Each stage calls the library function behind its command, so a failure arrives as that function's
exception and message. What each stage did and how long it took goes to ``<out>/stages.json``
(rewritten after every stage, a failed one included; paths in it are relative to the working folder
or the phantom cache).

``--set KEY=VALUE`` and ``--seeds`` change every sweep's runs (a quick job:
``--set train.max_steps_per_epoch=2``); such a job writes to ``reports/phantom-cpu+<hash>`` (the
hash of the changes, recorded in stages.json as ``overrides``) unless ``--out`` names a folder, so
the committed ``reports/phantom-cpu`` is only replaced when asked. The run store is the one the
sweep files name unless ``--store`` is given.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from softennet.errors import UserError
from softennet.metric_registry import DIRECTIONS, EXPORT_METRIC
from softennet.paths import portable_path
from softennet.registry import EXECUTORS

DEFAULT_SWEEPS = ("sweeps/phantom/table1.yaml", "sweeps/phantom/table2.yaml", "sweeps/phantom/table3.yaml")
DEFAULT_OUT = "reports/phantom-cpu"
STAGES_FILE = "stages.json"


class StageError(UserError):
    """A stage of the main job that ran but did not succeed (failed runs, a model that fails parity)."""


@dataclass(frozen=True)
class JobOptions:
    """What ``softennet reproduce`` runs; the defaults are the main job's."""

    sweeps: tuple[str, ...] = DEFAULT_SWEEPS
    store: Optional[str] = None  # default: the store the sweep files name
    out: str = DEFAULT_OUT
    predict_out: Optional[str] = None  # default: <out>/predict
    export_sweep: Optional[str] = None  # default: the last sweep
    export_metric: Optional[str] = EXPORT_METRIC  # None: the export sweep's own select rule
    export_mode: Optional[str] = None  # None: the metric's direction
    exporter: str = "dynamo"
    latency_repeats: int = 20
    executor: str = "local"
    workers: int = 2
    skip_predict: bool = False
    heldout_seed_offset: int = 1000
    overrides: dict = field(default_factory=dict)  # --set, over every variant of every sweep
    seeds: Optional[tuple[int, ...]] = None  # --seeds
    readme: Optional[str] = None  # --readme: a README whose results block the report stage rewrites

    @property
    def sweep_options(self):
        from softennet.sweep.spec import SweepOptions

        return SweepOptions(overrides=dict(self.overrides), seeds=self.seeds)


@dataclass
class StageLog:
    """Times the stages and keeps their record in ``path`` (written after every stage)."""

    path: Path
    record: dict = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)

    @contextmanager
    def stage(self, name: str, command: Optional[str] = None):
        """Run one stage: yields a dict the stage fills with what it did; on an exception the
        record gets the error and the exception goes on unchanged."""
        from rich.console import Console

        console = Console(stderr=True)
        console.rule(f"[bold]{name}[/]" + (f": {command}" if command else ""))
        entry: dict = {} if command is None else {"command": command}
        t0 = time.perf_counter()
        try:
            yield entry
        except KeyboardInterrupt:
            entry["interrupted"] = True
            raise
        except Exception as exc:
            entry["error"] = f"{type(exc).__name__}: {exc}"
            console.print(f"[red]stage '{name}' failed[/]: fix it and rerun `softennet reproduce`; "
                          "finished work is kept")
            raise
        finally:
            self.record[name] = {"seconds": round(time.perf_counter() - t0, 1), **entry}
            self.write()

    def write(self) -> None:
        from softennet.runfiles import atomic_write_text

        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps(self.record, indent=2))

    def finish(self) -> dict:
        self.record["total_seconds"] = round(time.perf_counter() - self.started, 1)
        self.write()
        return self.record


def _cmd(*parts) -> str:
    """The equivalent command line, for the record (paths portable)."""
    return " ".join(["softennet", *(portable_path(p) if isinstance(p, Path) else str(p) for p in parts)])


def option_args(opts: JobOptions) -> list[str]:
    """``--set K=V ... --seeds S,...`` of the job, for the recorded command lines."""
    import json as _json

    out = []
    for key, value in sorted(opts.overrides.items()):
        out += ["--set", f"{key}={_json.dumps(value, separators=(',', ':'))}"]
    if opts.seeds is not None:
        out += ["--seeds", ",".join(map(str, opts.seeds))]
    return out


def changes_hash(overrides: dict, seeds: Optional[tuple]) -> str:
    """8 hex digits naming a job's ``--set``/``--seeds`` changes (its default report folder)."""
    import hashlib

    blob = json.dumps({"set": overrides, "seeds": list(seeds) if seeds is not None else None}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:8]


def run_sweeps_stage(opts: JobOptions, entry: dict) -> None:
    """Train what is missing of ``opts.sweeps``; StageError when a run failed, KeyboardInterrupt when
    interrupted (the runs stay resumable)."""
    from softennet.sweep.session import run_session
    from softennet.sweep.spec import load_sweeps, store_root
    from softennet.sweep.store import RunStore

    specs = load_sweeps([Path(p) for p in opts.sweeps], opts.sweep_options)
    store = RunStore(store_root(specs, opts.store))
    # what `softennet sweep run` does: nothing is launched when a data source is unusable
    summary = run_session(specs, store, executor=opts.executor, workers=opts.workers).summary
    entry.update(runs=summary.total, already_done=len(summary.already_done), trained=len(summary.trained),
                 failed=len(summary.failed), stale=len(summary.stale))
    if summary.interrupted:
        raise KeyboardInterrupt
    if summary.failed:
        lines = [f"{rid}: {result.error} (log: {portable_path(store.run_dir(rid) / 'log.txt')})"
                 for rid, result in summary.failed.items()]
        raise StageError(f"sweeps: {len(summary.failed)} of {summary.total} runs failed:\n  " + "\n  ".join(lines))


def report_stage(opts: JobOptions, entry: dict) -> None:
    """Tables, figures and provenance of ``opts.sweeps`` into ``opts.out``."""
    from rich.console import Console

    from softennet.report.build import build_report

    console = Console(stderr=True)
    report = build_report(list(opts.sweeps), opts.out, store=opts.store, log=lambda m: console.print(f"[dim]{m}[/]"),
                          options=opts.sweep_options, readme=opts.readme)
    entry.update(tables=[t.name for t in report.tables], warnings=len(report.warnings))
    if opts.readme is not None:
        entry["readme"] = portable_path(Path(opts.readme))


def export_stage(opts: JobOptions, model_dir: Path, entry: dict) -> None:
    """The export sweep's winner to ``model_dir``; StageError when it fails the parity check."""
    from rich.console import Console

    from softennet.deployment.export import CARD_JSON, export_run, select_run

    console = Console(stderr=True)
    # the robot needs both outputs, so the winner is taken from the sweep whose variants all predict
    # depth and lumen (by default Table III: the SoftEnNet family)
    spec = opts.export_sweep or opts.sweeps[-1]
    metric = opts.export_metric or None
    run_dir, source = select_run([spec], metric, opts.export_mode if metric else None, opts.store,
                                 options=opts.sweep_options)
    sel = source["selection"]
    console.print(f"winner: {source['label']} (run {run_dir.name}), {sel['metric']} = {sel['value']} ({sel['mode']})")
    card = export_run(run_dir, model_dir, source=source, exporter=opts.exporter,
                      latency_repeats=opts.latency_repeats, progress=console.print)
    entry.update(run_id=run_dir.name, label=source["label"], selection=sel, verified=card["verified"])
    if not card["verified"]:
        raise StageError(f"export: the ONNX model of run {run_dir.name} fails the parity check against PyTorch "
                         f"(see {portable_path(model_dir / CARD_JSON)})")


def heldout_sequence(sweep_path: str, seed_offset: int = 1000, options=None) -> Path:
    """Render (once) one phantom sequence with an unseen seed and the sweep's rendering parameters
    (with ``options``' ``--set`` applied); returns its ``Frames_*`` folder."""
    from softennet.data.pairs import default_cache_root
    from softennet.data.phantom import ensure_phantom, options_from_config
    from softennet.sweep.spec import load_sweep

    spec = load_sweep(sweep_path, options)
    data_cfg = spec.variants[0].config.data
    phantom = data_cfg.phantom.model_copy(update={"seed": data_cfg.phantom.seed + seed_offset, "sequences": 1})
    root = ensure_phantom(options_from_config(phantom), default_cache_root(data_cfg))
    return sorted(p for p in Path(root).glob("Frames_*") if p.is_dir())[0]


def predict_stage(model_path: Path, frames: Path, out_dir: Path, entry: dict) -> None:
    """The exported model on ``frames``, lumen centres compared with the frames' own depth."""
    from softennet.deployment.predict import predict

    summary = predict(model_path, frames, out_dir, reference_depth=frames, progress=True)
    ref = summary.get("reference") or {}
    entry.update(frames=summary["frames"], frames_with_lumen=summary["frames_with_lumen"],
                 median_centre_error_px=ref.get("median_centre_error_px"))


def reproduce(opts: JobOptions = JobOptions()) -> dict:
    """Run the main job's stages; returns the stage record (also in ``<out>/stages.json``).

    Raises what a stage raises (a :class:`~softennet.errors.UserError` with its message for bad input,
    :class:`StageError` for failed runs or a model that fails parity); KeyboardInterrupt when stopped.
    """
    out, sweeps = Path(opts.out), [Path(p) for p in opts.sweeps]
    if opts.readme is not None:  # a README that cannot take the block fails now, not after training
        from softennet.report.readme import check_readme

        check_readme(Path(opts.readme))
    store = [] if opts.store is None else ["--store", Path(opts.store)]
    readme = [] if opts.readme is None else ["--readme", Path(opts.readme)]
    changes = option_args(opts)
    log = StageLog(out / STAGES_FILE)
    if opts.overrides or opts.seeds is not None:
        log.record["overrides"] = {"set": opts.overrides, "seeds": list(opts.seeds) if opts.seeds else None}
    workers = ["--workers", opts.workers] if EXECUTORS.get(opts.executor, "--executor").fact("parallel") else []
    with log.stage("sweeps", _cmd("sweep", "run", *sweeps, *store, *changes, "--executor", opts.executor,
                                  *workers)) as entry:
        run_sweeps_stage(opts, entry)
    with log.stage("report", _cmd("report", *sweeps, *store, *changes, "--out", out, *readme)) as entry:
        report_stage(opts, entry)
    model_dir = out / "model"
    metric = ["--metric", opts.export_metric] if opts.export_metric else []
    metric += ["--mode", opts.export_mode] if opts.export_metric and opts.export_mode else []
    with log.stage("export", _cmd("export", Path(opts.export_sweep) if opts.export_sweep else sweeps[-1],
                                  *store, *changes, "--out", model_dir, *metric)) as entry:
        export_stage(opts, model_dir, entry)
    if not opts.skip_predict:
        with log.stage("render_heldout") as entry:
            frames = heldout_sequence(opts.sweeps[0], opts.heldout_seed_offset, opts.sweep_options)
            entry["frames"] = portable_path(frames)
        predict_out = Path(opts.predict_out or out / "predict")
        model_path = model_dir / "model.onnx"
        with log.stage("predict", _cmd("predict", model_path, frames, "--out", predict_out,
                                       "--reference-depth", frames)) as entry:
            predict_stage(model_path, frames, predict_out, entry)
    return log.finish()


def default_out(overrides: dict, seeds: Optional[tuple]) -> str:
    """The report folder of a job: :data:`DEFAULT_OUT`, or ``DEFAULT_OUT+<changes_hash>`` for a job
    with ``--set``/``--seeds`` (so a quick job never replaces the committed results)."""
    if not overrides and seeds is None:
        return DEFAULT_OUT
    return f"{DEFAULT_OUT}+{changes_hash(overrides, seeds)}"


def _run(args: argparse.Namespace) -> int:
    import signal

    def _term(signum, frame):  # a batch scheduler's SIGTERM stops as cleanly as Ctrl-C
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    from softennet.sweep.options import parse_seeds, parse_set

    overrides, seeds = parse_set(args.set), parse_seeds(args.seeds)
    out = args.out or default_out(overrides, seeds)
    if out != args.out and out != DEFAULT_OUT:
        print(f"--set/--seeds change the runs: the report goes to {out} (pass --out to choose)", file=sys.stderr)
    opts = JobOptions(sweeps=tuple(args.sweeps or DEFAULT_SWEEPS), store=args.store, out=out,
                      overrides=overrides, seeds=seeds,
                      predict_out=args.predict_out, export_sweep=args.export_sweep,
                      export_metric=args.export_metric or None, export_mode=args.export_mode,
                      exporter=args.exporter, executor=args.executor, workers=args.workers,
                      skip_predict=args.skip_predict, readme=args.readme)
    print(json.dumps(reproduce(opts), indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reproduce", help="the main job: phantom sweeps -> report -> export -> predict",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweeps", nargs="+", help=f"sweep specs (default: {' '.join(DEFAULT_SWEEPS)})")
    p.add_argument("--store", help="run store (default: the one the sweep files name, runs/ of the repository)")
    p.add_argument("--out", help=f"report folder (default {DEFAULT_OUT}; with --set or --seeds: {DEFAULT_OUT}+<hash>)")
    p.add_argument("--predict-out", help="predict output folder (default: <out>/predict)")
    p.add_argument("--export-sweep", help="sweep whose winner is exported (default: the last of --sweeps)")
    p.add_argument("--export-metric", default=EXPORT_METRIC,
                   help=f"test metric that picks the exported winner (default {EXPORT_METRIC}: steering needs "
                   "the lumen; empty string: the sweep's own select rule)")
    p.add_argument("--export-mode", choices=DIRECTIONS, help="default: the metric's direction")
    p.add_argument("--exporter", default="dynamo", choices=["dynamo", "torchscript"],
                   help="torch.onnx exporter (default dynamo; torchscript is faster to export)")
    p.add_argument("--executor", default="local", choices=EXECUTORS.names())
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--skip-predict", action="store_true")
    p.add_argument("--readme", metavar="README", help="also rewrite the results block of this README (between its "
                   "softennet:results markers) from the report, as `softennet report --readme` does")
    from softennet.commands.sweep import add_sweep_options

    add_sweep_options(p, only=False)
    p.set_defaults(func=_run)
