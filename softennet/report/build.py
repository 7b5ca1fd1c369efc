"""From sweep specs and the run store to ``reports/<name>/`` (reads runs, never trains).

Outputs (each written atomically): ``report.md``, ``tables.tex``, ``report.html`` (self-contained),
``runs.csv``, ``report.json`` and ``figures/*.png``; with ``readme``, the results block of a README
(:mod:`softennet.report.readme`), made from the ``report.json`` just written. After each sweep's main
tables come its extra tables (:mod:`softennet.report.extra`: its pseudo-labels, its ``eval_on`` datasets).

The statistics (confidence intervals, "indistinguishable from best" marks, the claims' verdicts)
come from each finished run's per-frame metrics (:mod:`softennet.report.run_frames`); a run without
them is a warning (an error with ``strict``) and its row keeps only mean ± std.
"""
from __future__ import annotations

import datetime as _dt
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Union

import yaml

from softennet.bars import progress_bar
from softennet.errors import UserError
from softennet.report import extra, figures as fig, html, latex, markdown, provenance as prov_mod, rawdata
from softennet.report.aggregate import IncompleteRunsError, MissingRunWarning, Table, aggregate_table, check_strict
from softennet.report.claims import claims_section, metrics_of
from softennet.report.columns import DEFAULT_COLUMNS
from softennet.report.files import atomic_write_text
from softennet.report.provenance import describe_data, summary_lines
from softennet.report.readme import check_readme, update_readme
from softennet.report.run_frames import MissingFramesWarning, collect_table_frames
from softennet.report.runs import read_env, read_history, read_run
from softennet.report.sequential import annotate_claims, load_looks, load_states, row_seeds
from softennet.report.stale import check_not_stale, mark_stale, stale_warnings
from softennet.report.table_marks import annotate_table
from softennet.runfiles import git_info
from softennet.sweep.spec import SweepOptions, load_sweeps
from softennet.sweep.store import RunStore

FORMATS = ("md", "tex", "html", "csv", "json")
REFERENCE_FILE = Path(__file__).resolve().parent.parent / "reference" / "paper_tables.yaml"


def load_reference() -> dict:
    """The paper's reported numbers (package data ``softennet/reference/paper_tables.yaml``)."""
    try:
        return yaml.safe_load(REFERENCE_FILE.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise UserError(f"{REFERENCE_FILE}: cannot read the paper's tables ({exc})") from None


def slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "x"


@dataclass
class Report:
    """What :func:`build_report` produced: tables, provenance, the claims' verdicts
    (:func:`softennet.report.claims.claims_section`), files written, warnings."""

    title: str
    tables: list[Table]
    provenance: dict
    claims: dict = field(default_factory=dict)
    extra_tables: list[Table] = field(default_factory=list)  # report.extra: pseudo-labels, eval_on datasets
    files: dict[str, Path] = field(default_factory=dict)
    figures: list[tuple[str, Path]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def _store_root(spec, store: Optional[Union[str, Path]]) -> Path:
    return Path(store) if store is not None else Path(spec.store)


def spec_table(spec, store_root: Path, reference: dict) -> tuple[Table, list]:
    """One sweep -> one :class:`Table` (plus its variants paired with their run directories)."""
    runs, located = [], []
    store = RunStore(store_root)  # the sweep layer decides where a run lives and what state it is in
    for v in spec.variants:
        run_dir = Path(store.run_dir(v.id))
        runs.append(read_run(run_dir, label=v.label, display=v.display, seed=v.seed, run_id=v.id,
                             paper_row=v.paper_row, store=store))
        located.append((v, run_dir))
    datas = {}
    for v in spec.variants:
        short, long = describe_data(v.config.data)
        datas.setdefault(short, long)
    caption = spec.report.caption or spec.description or ""
    if "UCL 2019" not in datas:
        # a caption copied from the paper must not label our phantom (or other) runs as UCL 2019
        caption = re.sub(r"UCL 2019( synthetic)?( data)?", f"the {', '.join(datas)} data", caption)
    ours = "; ".join(datas.values())
    caption = (caption.rstrip(".") + ". " if caption else "") + f"Our runs: {ours}."
    ref_key = spec.report.reference
    if ref_key is not None and ref_key not in reference:
        raise UserError(f"{spec.path}: report.reference: {ref_key!r} is not a table of {REFERENCE_FILE}")
    columns = spec.report.columns or list(DEFAULT_COLUMNS)
    table = aggregate_table(spec.name, runs, columns, title=spec.report.title or spec.name, caption=caption,
                            data_label=", ".join(datas), reference=reference.get(ref_key) if ref_key else None,
                            reference_key=ref_key)
    return table, located


def _pick_qualitative(located: list, table: Table):
    """(SoftEnNet variant, run dir), (baseline depth variant, run dir) | None, from finished runs."""
    done = {r.id for row in table.rows for r in row.runs if r.usable}
    ok = [(v, d) for v, d in located if v.id in done and (d / "checkpoints" / "best.pt").is_file()]
    both = [(v, d) for v, d in ok if set(v.config.model.tasks) == {"depth", "lumen"}]
    if not both:
        return None, None
    named = [(v, d) for v, d in both if "softennet" in (v.paper_row or v.label).lower()
             and v.config.model.pathway == "pac"]
    soft = (named or both)[0]
    base = next(((v, d) for v, d in ok if list(v.config.model.tasks) == ["depth"]
                 and v.config.data == soft[0].config.data), None)
    return soft, base


def judge_tables(specs, tables: list[Table], values: list, log) -> dict:
    """CIs and marks on every table and the claims' verdicts (the claims section), from each table's
    per-seed values (:class:`~softennet.report.verdicts.TableValues`, one per spec and table): the
    one step both ``softennet report`` and ``--rejudge`` (:mod:`softennet.report.rejudge`) take."""
    for table, table_values in zip(tables, values):
        annotate_table(table, table_values.rows)
    section = claims_section(specs, tables, values)
    if section["claims"] or section["claims_not_evaluated"]:
        log(f"claims: {len(section['claims'])} comparisons evaluated, "
            f"{len(section['claims_not_evaluated'])} not evaluated")
    return section


def _statistics(specs, tables: list[Table], located_by_table: list, log) -> tuple[dict, list[str]]:
    """CIs and marks on every table, and the claims' verdicts, from the runs' per-frame metrics
    (each run's table values computed from them first); also the warnings about runs lacking them."""
    values, warned, cache = [], [], {}
    for spec, table, located in zip(specs, tables, located_by_table):
        table_frames = collect_table_frames(table, {v.id: d for v, d in located}, cache)
        values.append(table_frames.values(metrics_of(spec, table), where=table.name))
        warned += table_frames.warnings
    return judge_tables(specs, tables, values, log), warned


def with_added_seeds(spec_paths: list, options, specs: list, store: Optional[Union[str, Path]]) -> list:
    """``specs`` with the seeds that ``sweep run --until-decided`` added to some of their rows
    (:func:`~softennet.report.sequential.row_seeds` of the store's looks files): every row keeps its
    declared seeds and gains those its comparisons were looked at with. ``--seeds`` given: as given."""
    if options is not None and options.seeds is not None:
        return specs
    added: dict[tuple[str, str], set] = {}
    for root in {_store_root(s, store) for s in specs}:
        for _, state in load_states(root, specs):
            for row, seeds in row_seeds(state).items():
                added.setdefault(row, set()).update(seeds)
    declared = {s.name: set(s.seeds) for s in specs}
    extra = {row: seeds - declared[row[0]] for row, seeds in added.items() if seeds - declared[row[0]]}
    if not extra:
        return specs
    every = sorted(set().union(*declared.values(), *extra.values()))
    wide = load_sweeps([Path(p) for p in spec_paths], SweepOptions(
        overrides=dict(options.overrides) if options is not None else {}, seeds=tuple(every),
        only=options.only if options is not None else None))
    for spec in wide:
        spec.variants = [v for v in spec.variants
                         if v.seed in declared[spec.name] or v.seed in extra.get((spec.name, v.label), ())]
    return wide


def _check_options(formats, readme: Optional[Union[str, Path]]) -> None:
    """Refuse unknown formats, and a README that cannot take the results block, before any work."""
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise UserError(f"--format: unknown format {bad[0]!r}; expected some of {', '.join(FORMATS)}")
    if readme is not None:
        if "json" not in formats:
            raise UserError("--readme: the README block is made from report.json: keep json in --format")
        check_readme(Path(readme))


def build_report(spec_paths: list, out_dir: Union[str, Path], *, store: Optional[Union[str, Path]] = None,
                 strict: bool = False, formats=FORMATS, figures: bool = True, qualitative_frames: int = 3,
                 title: Optional[str] = None, now: Optional[_dt.datetime] = None,
                 log: Optional[Callable[[str], None]] = None, readme: Optional[Union[str, Path]] = None,
                 options=None) -> Report:
    """Aggregate the runs of ``spec_paths`` into ``out_dir``. Missing or unfinished runs give a
    :class:`MissingRunWarning` (and a dash + footnote), rows built from stale runs (trained by other
    code or data) a footnote and a warning, finished runs without per-frame metrics a
    :class:`~softennet.report.run_frames.MissingFramesWarning`; with ``strict`` any of them raises
    :class:`IncompleteRunsError` before anything is written. ``readme``: a README whose results
    block is rewritten from the new ``report.json`` (needs the ``json`` format). ``options``: the
    command line's ``SweepOptions`` (``--set``, ``--seeds``). The store must exist."""
    _check_options(formats, readme)
    log = log or (lambda msg: None)
    out_dir = Path(out_dir)
    specs = with_added_seeds(spec_paths, options, load_sweeps([Path(p) for p in spec_paths], options), store)
    reference = load_reference()
    tables, located_by_table, sweeps_prov, runs_prov, seen, extra_tables = [], [], [], [], set(), []
    for spec in specs:
        root = _store_root(spec, store)
        RunStore(root).require("--store" if store is not None else f"named by {spec.path}")
        table, located = spec_table(spec, root, reference)
        tables.append(table)
        located_by_table.append(located)
        sweeps_prov.append({"name": spec.name, "path": str(spec.path), "spec_hash": spec.spec_hash,
                            "preset": prov_mod.spec_base(spec.path), "store": str(root),
                            "data": "; ".join(prov_mod.describe_data(v.config.data)[1] for v in spec.variants[:1])})
        states = {r.id: r for row in table.rows for r in row.runs}
        for v, run_dir in located:
            if v.id in seen:
                continue
            seen.add(v.id)
            env = read_env(run_dir)
            git = env.get("git") or {}
            runs_prov.append({"id": v.id, "sweep": spec.name, "label": v.label, "seed": v.seed,
                              "state": states[v.id].state, "commit": git.get("commit"), "dirty": git.get("dirty"),
                              "device": env.get("device_name") or env.get("device"), "host": env.get("host"),
                              "precision": (env.get("precision") or {}).get("name"),
                              "compiled": (env.get("compile") or {}).get("enabled")})
        log(f"{spec.name}: {len(spec.variants)} runs read from {root}")
        extra_tables.extend(_extra_tables(spec, root))
    stale = mark_stale(tables, located_by_table)
    for entry in runs_prov:
        entry["stale"] = stale[entry["id"]].short if entry["id"] in stale else None
    stale_rows = stale_warnings(tables, stale)
    all_warnings = [w for t in tables + extra_tables for w in t.warnings] + stale_rows
    if strict:
        check_strict(tables)
        check_not_stale(stale_rows)
    claims, frame_warnings = _statistics(specs, tables, located_by_table, log)
    annotate_claims(claims, {k: v for root in {_store_root(s, store) for s in specs} for k, v in
                             load_looks(root, specs).items()})
    if strict and frame_warnings:
        raise IncompleteRunsError("--strict: some finished runs have no usable per-frame test metrics:\n  "
                                  + "\n  ".join(frame_warnings))
    for w in all_warnings:
        warnings.warn(w, MissingRunWarning, stacklevel=2)
    for w in frame_warnings:
        warnings.warn(w, MissingFramesWarning, stacklevel=2)
    title = title or default_title(specs)
    provenance = dict(prov_mod.collect(sweeps_prov, runs_prov, git_info(), now=now), title=title)
    report = Report(title=title, tables=tables,
                    provenance=provenance, claims=claims, warnings=list(all_warnings) + frame_warnings,
                    extra_tables=extra_tables)
    if figures:
        _figures(report, specs, located_by_table, out_dir / "figures", reference, qualitative_frames, strict, log)
    _write(report, out_dir, formats)
    if readme is not None:
        report.files["readme"] = update_readme(Path(readme), report.files["json"])
        log(f"results block of {readme} rewritten from {report.files['json']}")
    return report


def default_title(specs) -> str:
    return "SoftEnNet results: " + ", ".join(s.name for s in specs)


def _extra_tables(spec, root: Path) -> list[Table]:
    """The sweep's pseudo-label table and ``eval_on`` tables (:mod:`softennet.report.extra`)."""
    store = RunStore(root)
    labels = extra.pseudo_label_table(spec, store)
    return ([labels] if labels is not None else []) + extra.eval_on_tables(
        spec, store, spec.report.columns or list(DEFAULT_COLUMNS))


def _figures(report: Report, specs, located_by_table, fig_dir: Path, reference: dict, qualitative_frames: int,
             strict: bool, log) -> None:
    jobs, plotted = [], set()
    for spec, table, located in zip(specs, report.tables, located_by_table):
        ref = {r["name"]: r for r in (reference.get(table.reference_key) or {}).get("rows", [])} \
            if table.reference_key else None
        jobs.append((f"{table.title}: each variant per metric (mean, std over seeds)",
                     lambda t=table, r=ref: fig.ablation_chart(t, fig_dir / f"{slug(t.name)}_ablation.png", r)))
        for row in table.rows:
            first = next((r for r in row.runs if r.usable), None)
            if first is None or first.id in plotted:  # a run shared by several tables is drawn once
                continue
            plotted.add(first.id)
            variant, run_dir = next((v, d) for v, d in located if v.id == first.id)
            pathways = variant.config.model.pathway != "none"
            jobs.append((f"Training curves: {row.display} (seed {first.seed}, run {first.id})",
                         lambda d=run_dir, r=row, run=first, pw=pathways: fig.training_curves(
                             read_history(d), f"{r.display} (seed {run.seed}, run {run.id})",
                             fig_dir / f"curves_{slug(r.label)}_{run.id[:8]}.png", pathways=pw)))
    qual = None
    if qualitative_frames > 0:
        for table, located in zip(report.tables, located_by_table):
            soft, base = _pick_qualitative(located, table)
            if soft is not None:
                qual = (table, soft, base)
                break
        if qual is None:
            msg = "qualitative grid: no finished run with both tasks and a best checkpoint"
            report.warnings.append(msg)
            warnings.warn(msg, MissingRunWarning, stacklevel=3)
    seen_paths = set()
    with progress_bar(transient=True) as progress:
        task = progress.add_task("figures", total=len(jobs) + (qual is not None))
        for caption, job in jobs:
            path = job()
            if path is not None and path not in seen_paths:
                seen_paths.add(path)
                report.figures.append((caption, Path(path)))
            progress.advance(task)
        if qual is not None:
            _qualitative(report, qual, fig_dir, qualitative_frames, strict)
            progress.advance(task)
    _remove_stale_curves(fig_dir, {Path(p).resolve() for _, p in report.figures}, log)
    log(f"{len(report.figures)} figures in {fig_dir}")


def _remove_stale_curves(fig_dir: Path, current: set, log) -> None:
    """Delete ``curves_*.png`` this report did not write: the curves of runs no longer in its tables
    (their names carry the run id), which a regenerated report would otherwise keep beside the new ones."""
    stale = [p for p in sorted(fig_dir.glob("curves_*.png")) if p.resolve() not in current]
    for path in stale:
        path.unlink()
    if stale:
        log(f"removed {len(stale)} training-curve figures of runs no longer in the report")


def _qualitative(report: Report, qual, fig_dir: Path, n_frames: int, strict: bool) -> None:
    """Draw the qualitative grid; a failure (no data, bad checkpoint) is a warning, or an error
    with ``strict``, never a silently missing figure."""
    table, (sv, sdir), base = qual
    try:
        from softennet.report.qualitative import grid_from_runs  # torch (checkpoints): loaded for this figure only

        path = grid_from_runs(fig_dir / "qualitative.png", sdir, sv.config, base[1] if base else None,
                              n_frames=n_frames, title=f"{sv.display} on {table.data_label} (test frames)")
    except (UserError, ImportError, OSError) as exc:
        msg = f"qualitative grid: not drawn: {exc}"
        if strict:
            raise IncompleteRunsError(f"--strict: {msg}") from exc
        report.warnings.append(msg)
        warnings.warn(msg, MissingRunWarning, stacklevel=3)
        return
    parts = ["input"]
    if sv.config.data.dataset != "frames":
        parts.append("ground-truth depth")
    if base:
        parts.append(f"{base[0].display} depth (run {base[0].id})")
    parts.append(f"{sv.display} depth and lumen overlay (run {sv.id})")
    caption = (f"Qualitative, {table.data_label} test frames: " + ", ".join(parts)
               + "; predicted depth median-scaled to the ground truth")
    report.figures.insert(0, (caption, Path(path)))


def _markdown_page(report: Report, out_dir: Path) -> str:

    lines = [f"# {markdown.escape(report.title)}", ""]
    lines += [f"- **{k}**: {markdown.escape(v)}" for k, v in summary_lines(report.provenance)]
    lines.append("")
    if report.warnings:
        lines += ["> **Warning: missing, unfinished or stale runs**", ">"]
        lines += [f"> - {markdown.escape(w)}" for w in report.warnings]
        lines.append("")
    for t in report.tables + report.extra_tables:
        lines.append(markdown.render_table(t))
    if _has_claims(report):
        lines.append(markdown.render_claims(report.claims, heading="##"))
    if report.figures:
        lines += ["## Figures", ""]
        for caption, path in report.figures:
            rel = path.relative_to(out_dir) if path.is_relative_to(out_dir) else path
            lines += [f"![{markdown.escape(caption)}]({rel.as_posix()})", "", f"*{markdown.escape(caption)}*", ""]
    return "\n".join(lines).rstrip() + "\n"


def _has_claims(report: Report) -> bool:
    """Whether some sweep of the report declares claims (the Claims sections appear only then)."""
    return bool(report.claims.get("claims") or report.claims.get("claims_not_evaluated"))


def _latex_file(report: Report) -> str:

    head = ["% Generated by `softennet report`; needs \\usepackage{booktabs}."]
    head += [f"% {k}: {v}" for k, v in summary_lines(report.provenance)]
    body = "\n".join(latex.render_table(t) for t in report.tables + report.extra_tables)
    if _has_claims(report):
        body += "\n" + latex.render_claims(report.claims)
    return "\n".join(head) + "\n\n" + body


FILE_NAMES = {"md": "report.md", "tex": "tables.tex", "html": "report.html", "csv": "runs.csv", "json": "report.json"}


def render_files(report: Report, out_dir: Path, formats) -> dict[str, tuple[Path, str]]:
    """format -> (path, text) of each output file, all rendered before any is written (the HTML
    embeds the figure files of ``report.figures``)."""

    tables = report.tables + report.extra_tables
    render = {
        "md": lambda: _markdown_page(report, out_dir),
        "tex": lambda: _latex_file(report),
        "html": lambda: html.render_page(report.title, tables, summary_lines(report.provenance),
                                         [(c, p.read_bytes()) for c, p in report.figures], report.warnings,
                                         claims=report.claims if _has_claims(report) else None),
        "csv": lambda: rawdata.to_csv(tables),
        "json": lambda: rawdata.to_json(tables, dict(report.provenance, warnings=report.warnings, figures=[
            {"caption": c, "file": str(p)} for c, p in report.figures]), report.claims),
    }
    return {kind: (out_dir / FILE_NAMES[kind], render[kind]()) for kind in FORMATS if kind in formats}


def write_files(report: Report, files: dict[str, tuple[Path, str]]) -> None:
    """Write what :func:`render_files` rendered (each file atomically), recording the paths."""
    for kind, (path, text) in files.items():
        path.parent.mkdir(parents=True, exist_ok=True)
        report.files[kind] = atomic_write_text(path, text)


def _write(report: Report, out_dir: Path, formats) -> None:
    write_files(report, render_files(report, out_dir, formats))


__all__ = ["build_report", "judge_tables", "render_files", "write_files", "default_title", "Report", "FORMATS", "IncompleteRunsError", "load_reference", "spec_table"]
