"""The report's verdicts on the claims its sweeps declare (``claims:`` in a sweep spec). No torch.

Every claim of every sweep of a report expands into comparisons (better row x than row x metric,
:meth:`softennet.sweep.spec.Claim.comparisons`); those whose two rows have per-frame metrics are
evaluated together by :func:`softennet.report.verdicts.evaluate_comparisons`, so the Holm correction
runs over all comparisons of the report. Rows are named ``<sweep>:<label>`` inside that call (two
sweeps may use one label for different runs); the records give the label and the sweep apart.

What the report stores (``report.json``) and renders is :func:`claims_section`'s dict:

- ``claims``: one record per evaluated comparison: ``name, metric, better, than, diff, ci [low,
  high], p, p_holm, n_seeds, n_frames, verdict``, then ``direction, p_ttest, p_wilcoxon, seeds,
  n_resamples, table`` (the sweep), ``better_display``, ``than_display``;
- ``claims_not_evaluated``: ``name, table, metric, better, than, reason`` for each comparison whose
  rows lack finished runs or per-frame metrics (not counted in the correction);
- ``statistics``: the bootstrap's settings and the number of comparisons corrected over.

The text helpers (:func:`claim_cells`, :func:`claims_legend`) format those dicts for the Markdown,
LaTeX and HTML renderers and the README block, so all of them show the same numbers.
"""
from __future__ import annotations

from typing import Mapping, Sequence

from softennet.report.aggregate import Table
from softennet.report.bootstrap import BOOTSTRAP_SEED, LEVEL, N_RESAMPLES
from softennet.report.columns import COLUMNS
from softennet.report.run_frames import TableFrames
from softennet.report.verdicts import ALPHA, Comparison, evaluate_comparisons

HEADERS = ("Claim", "Table", "Better", "Than", "Metric", "Diff", "95% CI", "p (Holm)", "Seeds", "Frames",
           "Verdict")


def _key(sweep: str, label: str) -> str:
    return f"{sweep}:{label}"


def _plan(specs, tables: Sequence[Table], frames: Sequence[TableFrames]):
    """(comparisons to evaluate, their record stubs, not-evaluated records, namespaced runs)."""
    comparisons, stubs, skipped, runs = [], [], [], {}
    for spec, table, table_frames in zip(specs, tables, frames):
        displays = {row.label: row.display for row in table.rows}
        runs.update({_key(spec.name, label): tables_ for label, tables_ in table_frames.runs.items()})
        for claim in spec.claims:
            for better, than, metric in claim.comparisons():
                stub = {"name": claim.name, "table": spec.name, "metric": metric, "better": better, "than": than}
                reason = next((table_frames.unavailable[label] for label in (better, than)
                               if label in table_frames.unavailable), None)
                if reason is None and not set(table_frames.runs[better]) & set(table_frames.runs[than]):
                    reason = (f"rows {better!r} and {than!r} share no finished seed (seeds "
                              f"{sorted(table_frames.runs[better])} and {sorted(table_frames.runs[than])})")
                if reason is not None:
                    skipped.append({**stub, "reason": reason})
                    continue
                comparisons.append(Comparison(claim.name, metric, _key(spec.name, better), _key(spec.name, than)))
                stubs.append({**stub, "better_display": displays[better], "than_display": displays[than]})
    return comparisons, stubs, skipped, runs


def claims_section(specs, tables: Sequence[Table], frames: Sequence[TableFrames], *,
                   n_resamples: int = N_RESAMPLES, seed: int = BOOTSTRAP_SEED) -> dict:
    """The verdicts of every claim of ``specs`` (one :class:`Table` and :class:`TableFrames` each,
    in the same order): ``{"claims", "claims_not_evaluated", "statistics"}`` (see the module doc)."""
    comparisons, stubs, skipped, runs = _plan(specs, tables, frames)
    results = evaluate_comparisons(comparisons, runs, n_resamples=n_resamples, seed=seed, alpha=ALPHA)
    records = []
    for stub, result in zip(stubs, results):
        record = result.to_dict()
        record.update(better=stub["better"], than=stub["than"], table=stub["table"],
                      better_display=stub["better_display"], than_display=stub["than_display"])
        records.append(record)
    statistics = {"n_resamples": n_resamples, "bootstrap_seed": seed, "level": LEVEL, "alpha": ALPHA,
                  "correction": "holm", "n_comparisons": len(records)}
    return {"claims": records, "claims_not_evaluated": skipped, "statistics": statistics}


# ---------------------------------------------------------------------------------------------
# text shared by the renderers (inputs are report.json's dicts)


def signed(value: float, decimals: int = 4) -> str:
    """``+0.0123`` / ``-0.0045`` (``0.0000`` when it rounds to zero); ``nan`` when undefined."""
    if value != value:
        return "nan"
    text = f"{value:+.{decimals}f}"
    return text[1:] if float(text) == 0 else text


def p_text(p: float) -> str:
    """Two significant digits (``0.0002``, ``0.013``, ``1``)."""
    return "nan" if p != p else format(p, ".2g")


def metric_header(metric: str) -> str:
    return COLUMNS[metric].header() if metric in COLUMNS else metric


def claim_cells(record: Mapping) -> list[str]:
    """The plain-text cells of one evaluated record, in :data:`HEADERS` order (renderers escape them)."""
    low, high = record["ci"]
    return [record["name"], record["table"], record["better_display"], record["than_display"],
            metric_header(record["metric"]), signed(record["diff"]), f"[{signed(low)}, {signed(high)}]",
            p_text(record["p_holm"]), str(record["n_seeds"]), str(record["n_frames"]), record["verdict"]]


def skipped_cells(record: Mapping) -> list[str]:
    """The cells of a comparison that was not evaluated (its reason in the verdict column)."""
    return [record["name"], record["table"], record["better"], record["than"], metric_header(record["metric"]),
            "-", "-", "-", "-", "-", f"not evaluated: {record['reason']}"]


def verdict_counts(records: Sequence[Mapping]) -> str:
    """``"3 supported, 1 contradicted, 59 inconclusive"`` (the verdicts present)."""
    counts = {v: sum(r["verdict"] == v for r in records) for v in ("supported", "contradicted", "inconclusive")}
    return ", ".join(f"{n} {v}" for v, n in counts.items() if n)


def claims_legend(section: Mapping) -> list[str]:
    """Plain sentences explaining the claims table (from report.json's ``statistics``)."""
    st = section.get("statistics") or {}
    level = int(round(100 * st.get("level", LEVEL)))
    alpha = st.get("alpha", ALPHA)
    parts = [
        "Diff: the mean over the seeds both rows share of (better − than) of the table value; for a "
        "lower-is-better metric (↓) a negative diff favours the better row, for a higher-is-better one (↑) a "
        "positive one.",
        f"{level}% CI and p: hierarchical paired bootstrap (seeds, then test frames within each, the same draws "
        f"for both rows; {st.get('n_resamples', N_RESAMPLES):,} resamples, seed {st.get('bootstrap_seed', BOOTSTRAP_SEED)}); "
        f"p (Holm): corrected over all {st.get('n_comparisons', 0)} comparisons of this report.",
        f"supported / contradicted: p (Holm) < {alpha:g} and the CI excludes 0, the difference going the declared "
        "way / the other way; inconclusive otherwise (the runs cannot tell; it does not mean no difference).",
        "Method: docs/verdicts.md.",
    ]
    return parts


__all__ = ["claims_section", "claim_cells", "skipped_cells", "claims_legend", "verdict_counts", "HEADERS"]
