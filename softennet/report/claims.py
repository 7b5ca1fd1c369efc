"""The report's verdicts on the claims its sweeps declare (``claims:`` in a sweep spec). No torch.

Every claim of every sweep of a report expands into comparisons (better row x than row x metric,
:meth:`softennet.sweep.spec.Claim.comparisons`); the claim's ``primary`` metric gives its primary
comparisons, the other metrics secondary ones. Those whose two rows have per-seed table values
(:class:`~softennet.report.verdicts.TableValues`: from the runs' per-frame metrics, or from what a
report recorded when it is re-judged) are evaluated together by
:func:`softennet.report.verdicts.judge_comparisons`, so the Holm step-down runs over the primary
comparisons of the whole report. Rows are named ``<sweep>:<label>`` inside
that call (two sweeps may use one label for different runs); the records give the label and the
sweep apart.

What the report stores (``report.json``) and renders is :func:`claims_section`'s dict:

- ``claims``: one record per evaluated comparison (:class:`~softennet.report.verdicts.ClaimResult`):
  ``name, metric, primary, better, than, direction, diff, ci [low, high], p, p_holm, margin,
  p_tost, verdict, n_seeds, seeds, per_seed, seeds_needed, sd``, then ``sd_pooled, level,
  p_tost_holm, n_frames, table`` (the sweep), ``better_display``, ``than_display``; secondary
  records have ``p_holm``, ``verdict`` and ``seeds_needed`` ``None``;
- ``claims_not_evaluated``: ``name, table, metric, primary, better, than, reason`` for each
  comparison whose rows lack finished runs or per-frame metrics (not in the family);
- ``statistics``: the method (:data:`~softennet.report.verdicts.METHOD`), its levels and the
  number of primary and secondary comparisons.

The text helpers (:func:`claim_cells`, :func:`claims_legend`) format those dicts for the Markdown,
LaTeX and HTML renderers and the README block, so all of them show the same numbers. They also
read a report.json written by the earlier bootstrap method (records without ``primary``: all
judged), and say so in the legend.
"""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

from softennet.report.aggregate import Table
from softennet.report.columns import COLUMNS
from softennet.report.seed_stats import MAX_SEEDS_NEEDED, MIN_SEEDS
from softennet.report.verdicts import ALPHA, LEVEL, METHOD, POWER, VERDICTS, Comparison, TableValues, judge_comparisons
from softennet.report.sequential import RULE_NAMES

HEADERS = ("Claim", "Table", "Better", "Than", "Metric", "Role", "Diff", "95% CI", "p", "p (Holm)", "Margin",
           "Seeds", "Seeds needed", "Verdict")
NUMERIC = ("Diff", "95% CI", "p", "p (Holm)", "Margin", "Seeds", "Seeds needed")


def _key(sweep: str, label: str) -> str:
    return f"{sweep}:{label}"


def metrics_of(spec, table: Table) -> list[str]:
    """The metrics the statistics of ``spec``'s table need: its columns, then its claims' metrics."""
    return list(dict.fromkeys([c.key for c in table.columns] + [m for claim in spec.claims for m in claim.metrics]))


def _no_shared_seed(values: TableValues, better: str, than: str, metric: str) -> Optional[str]:
    """Why the two rows cannot be paired on ``metric`` (no seed in common), or ``None``."""
    rows = values.rows
    if metric not in rows[better].metrics or metric not in rows[than].metrics:
        return None  # judge_comparisons says which row lacks it
    seeds = sorted(rows[better].metrics[metric]), sorted(rows[than].metrics[metric])
    if set(seeds[0]) & set(seeds[1]):
        return None
    return f"rows {better!r} and {than!r} share no finished seed (seeds {seeds[0]} and {seeds[1]})"


def _plan(specs, tables: Sequence[Table], values: Sequence[TableValues]):
    """(comparisons to evaluate, their record stubs, not-evaluated records, namespaced rows)."""
    comparisons, stubs, skipped, rows = [], [], [], {}
    for spec, table, table_values in zip(specs, tables, values):
        displays = {row.label: row.display for row in table.rows}
        rows.update({_key(spec.name, label): row for label, row in table_values.rows.items()})
        for claim in spec.claims:
            for better, than, metric in claim.comparisons():
                primary = metric == claim.primary
                stub = {"name": claim.name, "table": spec.name, "metric": metric, "primary": primary,
                        "better": better, "than": than}
                reason = next((table_values.unavailable[label] for label in (better, than)
                               if label in table_values.unavailable), None)
                if reason is None:
                    reason = _no_shared_seed(table_values, better, than, metric)
                if reason is not None:
                    skipped.append({**stub, "reason": reason})
                    continue
                comparisons.append(Comparison(claim.name, metric, _key(spec.name, better), _key(spec.name, than),
                                              primary, claim.margin if primary else None))
                stubs.append({**stub, "better_display": displays[better], "than_display": displays[than]})
    return comparisons, stubs, skipped, rows


def claims_section(specs, tables: Sequence[Table], values: Sequence[TableValues], *, alpha: float = ALPHA) -> dict:
    """The verdicts of every claim of ``specs`` (one :class:`Table` and
    :class:`~softennet.report.verdicts.TableValues` each, in the same order): ``{"claims",
    "claims_not_evaluated", "statistics"}`` (see the module doc). ``alpha``: the family-wise level of
    the primary comparisons (a sequential procedure passes the level it spends on one look)."""
    comparisons, stubs, skipped, rows = _plan(specs, tables, values)
    results = judge_comparisons(comparisons, rows, alpha=alpha)
    records = []
    for stub, result in zip(stubs, results):
        record = result.to_dict()
        record.update(better=stub["better"], than=stub["than"], table=stub["table"],
                      better_display=stub["better_display"], than_display=stub["than_display"])
        records.append(record)
    primary = sum(r["primary"] for r in records)
    statistics = {"method": METHOD, "level": LEVEL, "alpha": alpha, "min_seeds": MIN_SEEDS,
                  "correction": "holm step-down over the primary comparisons' difference and equivalence tests",
                  "power": POWER, "seeds_needed_cap": MAX_SEEDS_NEEDED, "n_primary": primary,
                  "n_secondary": len(records) - primary, "n_comparisons": len(records)}
    return {"claims": records, "claims_not_evaluated": skipped, "statistics": statistics}


# ---------------------------------------------------------------------------------------------
# text shared by the renderers (inputs are report.json's dicts)


def signed(value: float, decimals: int = 4) -> str:
    """``+0.0123`` / ``-0.0045`` (``0.0000`` when it rounds to zero); ``nan`` when undefined."""
    if value != value:
        return "nan"
    text = f"{value:+.{decimals}f}"
    return text[1:] if float(text) == 0 else text


def p_text(p: Optional[float]) -> str:
    """Two significant digits (``0.0002``, ``0.013``, ``1``); ``-`` when there is none."""
    if p is None:
        return "-"
    return "nan" if p != p else format(p, ".2g")


def metric_header(metric: str) -> str:
    return COLUMNS[metric].header() if metric in COLUMNS else metric


def is_primary(record: Mapping) -> bool:
    """Whether a record is judged (a report of the earlier method judged every comparison)."""
    return bool(record.get("primary", True))


def seeds_needed_text(record: Mapping) -> str:
    """``7``, ``> 50``, or ``-`` (decided, secondary, or too few seeds to estimate)."""
    if not is_primary(record) or record.get("verdict") != "inconclusive" or "seeds_needed" not in record:
        return "-"
    needed = record["seeds_needed"]
    return f"> {MAX_SEEDS_NEEDED}" if needed is None else str(needed)


def _number(value: Optional[float]) -> float:
    return float("nan") if value is None else value


def claim_cells(record: Mapping) -> list[str]:
    """The plain-text cells of one evaluated record, in :data:`HEADERS` order (renderers escape them)."""
    low, high = (_number(v) for v in record["ci"])
    primary = is_primary(record)
    margin = record.get("margin")
    return [record["name"], record["table"], record["better_display"], record["than_display"],
            metric_header(record["metric"]), "primary" if primary else "secondary", signed(record["diff"]),
            f"[{signed(low)}, {signed(high)}]", p_text(record.get("p")),
            p_text(record.get("p_holm")) if primary else "-", "-" if margin is None else f"±{margin:g}",
            str(record["n_seeds"]), seeds_needed_text(record), verdict_text(record)]


def verdict_text(record: Mapping) -> str:
    """``equivalent at 6 seeds`` (decided by an until-decided procedure at that look), the verdict
    word, or ``-`` (secondary)."""
    if not is_primary(record):
        return "-"
    verdict = record.get("verdict") or "-"
    decided_at = record.get("decided_at")
    return verdict if decided_at is None else f"{verdict} at {decided_at} seeds"


def sequential_sentence(section: Mapping) -> Optional[str]:
    """What the verdicts of a report after ``sweep run --until-decided`` are (``None`` without one)."""
    procedures = (section.get("statistics") or {}).get("sequential") or []
    if not procedures:
        return None
    plans = "; ".join(f"{RULE_NAMES.get(p['rule'], p['rule'])}, up to {p['max_seeds']} seeds, looks in the run "
                      f"store's {p['file']}" for p in procedures)
    return (f"Primary verdicts are the until-decided procedure's at its latest look ({plans}): \"at k seeds\" names "
            "the look that decided one, frozen there; an undecided one is inconclusive, whatever a one-look test "
            "on all its seeds would say (fixed_sample_verdict in report.json).")


def skipped_cells(record: Mapping) -> list[str]:
    """The cells of a comparison that was not evaluated (its reason in the verdict column)."""
    role = "primary" if record.get("primary", True) else "secondary"
    return [record["name"], record["table"], record["better"], record["than"], metric_header(record["metric"]),
            role] + ["-"] * (len(HEADERS) - 7) + [f"not evaluated: {record['reason']}"]


def verdict_counts(records: Sequence[Mapping]) -> str:
    """``"1 supported, 2 equivalent, 3 inconclusive, 12 secondary"`` (the primary verdicts present,
    then the number of secondary comparisons)."""
    judged = [r for r in records if is_primary(r)]
    counts = {v: sum(r.get("verdict") == v for r in judged) for v in VERDICTS}
    parts = [f"{n} {v}" for v, n in counts.items() if n]
    secondary = len(records) - len(judged)
    return ", ".join(parts + ([f"{secondary} secondary"] if secondary else []))


def claims_legend(section: Mapping) -> list[str]:
    """Plain sentences explaining the claims table (from report.json's ``statistics``)."""
    st = section.get("statistics") or {}
    if st.get("method") != METHOD:
        return ["These verdicts were made by the earlier method (a percentile bootstrap over seeds and test frames, "
                "Holm over every comparison), which simulation showed is not calibrated (docs/verdicts.md): "
                "regenerate the report."]
    level = int(round(100 * st.get("level", LEVEL)))
    alpha = st.get("alpha", ALPHA)
    return [
        "Diff: the mean over the seeds both rows share of d = (better − than) of the table value, each over all "
        "its test frames; for a lower-is-better metric (↓) a negative diff favours the better row, for a "
        "higher-is-better one (↑) a positive one.",
        f"{level}% CI and p: Student t on the per-seed differences (seeds − 1 degrees of freedom), the paired "
        "t test's two-sided p, uncorrected. The training runs are the replicates: the interval says where "
        "another set of seeds would put the difference, on these test frames.",
        f"Primary: each claim's primary metric, judged; p (Holm): the step-down over the "
        f"{st.get('n_primary', 0)} primary comparisons of this report (difference and equivalence tests "
        f"together), family-wise level {alpha:g}. Secondary: the claim's other metrics, shown with their "
        "uncorrected interval and no verdict.",
        f"supported / contradicted: p (Holm) ≤ {alpha:g}, the difference going the declared way / the other way; "
        "equivalent: not that, and the two one-sided t tests put it inside ± the margin at the Holm level; "
        "inconclusive otherwise (the seeds cannot tell: it does not mean no difference); too few seeds: "
        f"fewer than {st.get('min_seeds', MIN_SEEDS)} paired seeds, never judged.",
        f"Seeds needed (inconclusive only): paired seeds for {int(round(100 * st.get('power', POWER)))}% power at "
        "the margin (or the observed difference without one) at the comparison's Holm level, from the seed "
        f"spread pooled over the report's comparisons of the metric; > {st.get('seeds_needed_cap', MAX_SEEDS_NEEDED)} "
        "when more. Method: docs/verdicts.md.",
    ] + [sentence for sentence in (sequential_sentence(section),) if sentence]


__all__ = ["claims_section", "metrics_of", "claim_cells", "verdict_text", "sequential_sentence", "skipped_cells", "claims_legend", "verdict_counts", "is_primary",
           "seeds_needed_text", "HEADERS", "NUMERIC"]
