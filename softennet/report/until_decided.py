"""``sweep run SPEC... --until-decided --max-seeds N [--budget DURATION]``: seeds added until decided.

The procedure (its statistics: :mod:`softennet.report.sequential`, docs/verdicts.md "Seeds added
until decided"):

1. train the declared seeds (an ordinary ``sweep run``);
2. at each planned look (``max(declared, 3)``, ..., ``N`` paired seeds), test the primary comparisons
   not decided yet on their per-seed differences over the seeds so far, at the look's spent level;
   a comparison decided there (supported, contradicted, equivalent) keeps that verdict;
3. before the next look, train the next seed of exactly the rows of the undecided comparisons (a
   row in several comparisons or sweeps is one run per seed; the seeds stay paired: seed order is
   the declared seeds, then ``max + 1``, ``max + 2``, ...). The runs are ordinary content-addressed
   runs of the sweep at that seed, the runs ``--seeds`` would make;
4. stop when every primary comparison is decided, ``N`` seeds are reached, or the next round's
   estimated time (the mean wall time of the finished runs of each row, or of all of them,
   divided over the workers; printed before each round) would pass ``--budget``.

The looks are kept in the run store (:func:`softennet.report.sequential.looks_path`), written
after each look: rerunning the same command resumes at the next look.
"""
from __future__ import annotations

import re
import time
from typing import Callable, Optional

import numpy as np

from softennet.errors import UserError
from softennet.metric_registry import get_metric
from softennet.report import sequential as Q
from softennet.report.frame_metrics import default_metric_stats
from softennet.report.run_frames import read_run_frames
from softennet.report.verdicts import per_seed_differences
from softennet.sweep.state import RunState

_DURATION = re.compile(r"(\d+(?:\.\d+)?)([smhd])")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_duration(text: str) -> float:
    """``"90m"``, ``"2h"``, ``"45s"``, ``"1h30m"`` -> seconds; a :class:`UserError` otherwise."""
    cleaned = (text or "").strip().lower()
    parts = _DURATION.findall(cleaned)
    if not cleaned or "".join(f"{n}{u}" for n, u in parts) != cleaned:
        raise UserError(f"--budget {text!r}: expected a duration such as 45s, 90m, 2h or 1h30m "
                        "(numbers with a unit s, m, h or d)")
    seconds = sum(float(n) * _UNIT_S[u] for n, u in parts)
    if seconds <= 0:
        raise UserError(f"--budget {text!r}: expected a duration above 0")
    return seconds


def _duration_text(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def primary_comparisons(specs) -> dict[str, dict]:
    """Key (:func:`~softennet.report.sequential.comparison_key`) -> the primary comparison's
    ``sweep, name, better, than, metric, direction, margin``, in report order."""
    out = {}
    for spec in specs:
        for claim in spec.claims:
            for better, than, metric in claim.comparisons():
                if metric != claim.primary:
                    continue
                key = Q.comparison_key(spec.name, claim.name, better, than, metric)
                out[key] = {"sweep": spec.name, "name": claim.name, "better": better, "than": than, "metric": metric,
                            "direction": get_metric(metric).direction, "margin": claim.margin}
    if not out:
        raise UserError("--until-decided: the sweeps declare no claims: nothing to decide (add claims:, "
                        "docs/verdicts.md)")
    return out


def declared_seeds(specs) -> list[int]:
    """The seeds the sweeps run (all must run the same ones: the comparisons are paired by seed)."""
    seeds = {tuple(spec.seeds) for spec in specs}
    if len(seeds) != 1:
        named = "; ".join(f"{s.path}: {s.seeds}" for s in specs)
        raise UserError(f"--until-decided: the sweeps declare different seeds ({named}): expected the same seeds "
                        "(or pass --seeds)")
    return list(seeds.pop())


def seed_order(declared: list[int], max_seeds: int) -> list[int]:
    """The declared seeds, then ``max + 1``, ``max + 2``, ... up to ``max_seeds`` of them."""
    if max_seeds < len(declared):
        raise UserError(f"--max-seeds {max_seeds}: the sweeps already declare {len(declared)} seeds {declared}: "
                        f"expected at least {len(declared)}")
    added = list(range(max(declared) + 1, max(declared) + 1 + max_seeds - len(declared)))
    return list(declared) + added


class Procedure:
    """One ``--until-decided`` run: the sweeps at any seed, the looks state, training and waiting.

    ``load(seeds)`` -> the sweeps with those seeds (``softennet.sweep.spec.load_sweeps`` with the
    command's options); ``train(specs)`` -> exit code (an ordinary ``sweep run`` of those sweeps);
    ``log``: progress lines (stderr)."""

    def __init__(self, specs, store, load: Callable, train: Callable, max_seeds: int, budget_s: Optional[float],
                 workers: int = 1, log: Callable[[str], None] = print, overrides: Optional[dict] = None,
                 rule: str = Q.RULE, alpha: float = Q.ALPHA):
        self.specs, self.store, self.load, self.train, self.log = specs, store, load, train, log
        self.budget_s, self.workers = budget_s, max(1, workers)
        declared = declared_seeds(specs)
        comparisons = primary_comparisons(specs)
        seeds = seed_order(declared, max_seeds)
        Q.plan_looks(max(Q.MIN_SEEDS, len(declared)), max_seeds, alpha, rule)  # a bad --max-seeds fails now
        pid = Q.procedure_id(comparisons, declared, max_seeds, rule, alpha, overrides or {})
        self.path = Q.looks_path(store.root, [s.name for s in specs], pid)
        self.state = Q.read(self.path) or Q.Sequential(rule=rule, alpha=alpha, max_seeds=max_seeds, seeds=seeds,
                                                        n_declared=len(declared), comparisons=comparisons)
        self.t0 = time.time()

    # -- which runs ------------------------------------------------------------------------------
    def rows(self, keys) -> dict[str, set]:
        """Sweep name -> the labels of the rows of comparisons ``keys``."""
        out: dict[str, set] = {}
        for k in keys:
            c = self.state.comparisons[k]
            out.setdefault(c["sweep"], set()).update((c["better"], c["than"]))
        return out

    def round_specs(self, keys, seeds) -> list:
        """The sweeps at ``seeds`` cut to the rows of comparisons ``keys`` (what a round trains)."""
        rows = self.rows(keys)
        specs = self.load(tuple(seeds))
        for spec in specs:
            kept = [v for v in spec.variants if v.label in rows.get(spec.name, ())]
            if len(kept) != len(spec.variants):
                spec.variants, spec.partial = kept, True
        return [s for s in specs if s.variants]

    def variants(self, keys, seeds) -> list:
        """The runs (Variants, one per distinct id) of the rows of ``keys`` at ``seeds``."""
        seen, out = set(), []
        for spec in self.round_specs(keys, seeds):
            for v in spec.variants:
                if v.id not in seen:
                    seen.add(v.id)
                    out.append(v)
        return out

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> int:
        """Train, look, add seeds (module docstring); the exit code (0: stopped as planned)."""
        rc = self.train(self.specs)
        if rc:
            return rc
        self.state.stopped = None
        while True:
            look, undecided = self.state.next_look(), self.state.undecided()
            if not undecided or look is None:
                self.state.stopped = ("every primary comparison is decided" if not undecided
                                      else f"{self.state.max_seeds} seeds reached")
                break
            seeds = self.state.seeds[:look.n_seeds]
            missing = [v for v in self.variants(undecided, seeds) if self.store.state(v.id) != RunState.DONE]
            if missing:
                if not self._within_budget(missing, self._row_names(undecided, seeds, missing)):
                    break
                rc = self.train(self.round_specs(undecided, seeds))
                if rc:
                    Q.save(self.state, self.path)
                    return rc
            self._look(look, seeds, undecided)
        Q.save(self.state, self.path)
        return 0

    def _row_names(self, keys, seeds, missing) -> list[str]:
        """``sweep:label`` of every row that one of the ``missing`` runs is (a run may be several rows)."""
        ids = {v.id for v in missing}
        return sorted({f"{spec.name}:{v.label}" for spec in self.round_specs(keys, seeds) for v in spec.variants
                       if v.id in ids})

    def _within_budget(self, missing: list, rows: list[str]) -> bool:
        """Print the round's estimate; False (and the reason recorded) when it would pass the budget."""
        estimate = self.estimate_s(missing)
        elapsed = time.time() - self.t0
        budget = "" if self.budget_s is None else f", budget {_duration_text(self.budget_s)}"
        seeds = ", ".join(str(s) for s in sorted({v.seed for v in missing}))
        self.log(f"until-decided: next round: {len(missing)} run{'s' if len(missing) > 1 else ''} (seed {seeds}) "
                 f"of {', '.join(rows)}; "
                 f"estimated {_duration_text(estimate)} from the finished runs' wall times "
                 f"({self.workers} worker{'s' if self.workers > 1 else ''}), elapsed {_duration_text(elapsed)}{budget}")
        if self.budget_s is not None and elapsed + estimate > self.budget_s:
            self.state.stopped = (f"the next round (about {_duration_text(estimate)}) would pass the budget of "
                                  f"{_duration_text(self.budget_s)} after {_duration_text(elapsed)}")
            self.log(f"until-decided: stopped: {self.state.stopped}")
            return False
        return True

    def estimate_s(self, missing: list) -> float:
        """Seconds the runs ``missing`` should take: each the mean wall time of its row's finished runs
        (of any seed), else of every finished run of the procedure's rows; over the workers."""
        by_row: dict[tuple, list] = {}
        for v in self.variants(self.state.comparisons, self.state.seeds):
            wall = self.store.read_status(v.id).wall_s if self.store.state(v.id) == RunState.DONE else None
            if wall is not None:
                by_row.setdefault((v.sweep, v.label), []).append(wall)
        every = [w for walls in by_row.values() for w in walls]
        fallback = float(np.mean(every)) if every else 0.0
        total = sum(float(np.mean(by_row[(v.sweep, v.label)])) if (v.sweep, v.label) in by_row else fallback
                    for v in missing)
        return total / min(self.workers, max(1, len(missing)))

    def differences(self, keys, seeds) -> dict[str, np.ndarray]:
        """Key -> the per-seed differences (better - than, the report's table values) over ``seeds``."""
        stats = default_metric_stats()
        ids = {(v.sweep, v.label, v.seed): v.id for spec in self.round_specs(keys, seeds) for v in spec.variants}
        frames: dict[str, object] = {}

        def runs(sweep, label):
            out = {}
            for seed in seeds:
                rid = ids[(sweep, label, seed)]
                if rid not in frames:
                    frames[rid] = read_run_frames(self.store.run_dir(rid))
                if frames[rid] is None:
                    raise UserError(f"--until-decided: run {rid} ({sweep}:{label}, seed {seed}) has no per-frame "
                                    f"test metrics (state {self.store.state(rid)}): rerun the command once it is done")
                out[seed] = frames[rid]
            return out

        out = {}
        for k in keys:
            c = self.state.comparisons[k]
            where = f"claim {c['name']!r} ({c['sweep']}: {c['better']} vs {c['than']}, {c['metric']})"
            out[k] = per_seed_differences(runs(c["sweep"], c["better"]), runs(c["sweep"], c["than"]),
                                          stats[c["metric"]], where=where).values
        return out

    def _look(self, look, seeds, undecided) -> None:
        record = self.state.record_look(look, seeds, self.differences(undecided, seeds))
        Q.save(self.state, self.path)
        new = [k for k, t in record["tests"].items() if t["verdict"] in Q.DECIDED]
        self.log(f"until-decided: look at {look.n_seeds} seeds (level {look.level:.2g}, spent {look.cumulative:.2g} "
                 f"of {self.state.alpha:g}): {len(new)} decided now, "
                 f"{len(self.state.undecided())} of {len(self.state.comparisons)} undecided")
        for k in new:
            self.log(f"  decided: {k}: {record['tests'][k]['verdict']}")

    def summary(self) -> list[str]:
        """The outcome in lines: why the procedure stopped, then each primary comparison's verdict and
        the seed count it was decided at."""
        lines = [f"until-decided: {self.state.stopped}; looks in {self.path}"]
        for k, v in self.state.verdicts().items():
            at = f"decided at {v['decided_at']} seeds" if v["decided_at"] else "not decided"
            lines.append(f"  {k}: {v['verdict']} ({at})")
        return lines


def run_until_decided(specs, store, load: Callable, train: Callable, max_seeds: int, budget: Optional[str] = None,
                      workers: int = 1, log: Callable[[str], None] = print, overrides: Optional[dict] = None,
                      result: Callable[[str], None] = print) -> int:
    """The command's entry (see :class:`Procedure`); ``budget``: a duration text (:func:`parse_duration`).
    ``log`` gets the progress lines, ``result`` the summary's (:meth:`Procedure.summary`) once the
    procedure stops without an error."""
    budget_s = parse_duration(budget) if budget is not None else None
    procedure = Procedure(specs, store, load, train, max_seeds, budget_s, workers, log, overrides)
    rc = procedure.run()
    if rc == 0:
        for line in procedure.summary():
            result(line)
    return rc


__all__ = ["parse_duration", "primary_comparisons", "declared_seeds", "seed_order", "Procedure",
           "run_until_decided"]
