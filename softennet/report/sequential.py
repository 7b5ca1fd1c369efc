"""Seeds added until decided: the group-sequential rule and its looks file. No torch.

``softennet sweep run --until-decided`` (:mod:`softennet.report.until_decided`) looks at the primary
comparisons of its sweeps after each added seed. Testing after every seed and stopping when a test
passes would inflate the error rate (optional stopping), so the error rate ``alpha`` is spent over
the planned looks (docs/verdicts.md, "Seeds added until decided"):

- the looks: at ``first = max(declared seeds, MIN_SEEDS)``, ``first + 1``, ..., ``max_seeds`` paired
  seeds (below :data:`MIN_SEEDS` a comparison is ``too few seeds`` and no look is made);
- :func:`spent`: the cumulative error rate at information fraction ``t = seeds / max_seeds``
  (Lan-DeMets O'Brien-Fleming-type, Pocock-type, or equal shares: Bonferroni over the looks);
  look ``k`` tests at the increment ``level_k = spent(t_k) - spent(t_{k-1})`` (the first look
  gets ``spent(t_1)``), so the levels of all looks add up to ``alpha``;
- :func:`judge_look`: at look ``k``, the report's verdict rule at ``level_k`` over the primary
  comparisons not decided yet: the step-down of :func:`softennet.report.seed_stats.judge_family_detail`
  over their difference (paired t-test) and equivalence (TOST) hypotheses, where a comparison decided
  at an earlier look that still holds an unrejected hypothesis counts as one open comparison with
  p = 1 (its verdict stays frozen; it only keeps the step-down's count honest).

Why that holds the error rate: at the first false verdict, at look ``k``, every comparison holding
a true null still has one open (decided earlier or not), so the step-down's count there is at
least ``k0``, the number of true nulls, and the rejection needs a true null with ``p <= level_k /
k0`` at look ``k`` (a t-test on a fixed number of seeds): the chance of any is at most
``sum_k level_k = alpha``, whatever the dependence between comparisons and looks. With one planned
look (``first == max_seeds``) it is the fixed design's rule at ``alpha``. The simulation in
tests/test_until_decided.py measures it.

The looks file (:func:`looks_path`, JSON, written atomically): the plan, every look made (its seed
count, level, p-values, verdicts) and each decided comparison's verdict, frozen at the look that
decided it, so an interrupted procedure resumes and ``softennet report`` can say at which seed
count each comparison was decided (:func:`load_looks`).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np
from scipy import stats as scipy_stats

from softennet.errors import DataError, UserError
from softennet.report.verdicts import planned_seeds
from softennet.runfiles import atomic_write_json, read_json

ALPHA = 0.05
MIN_SEEDS = 3  # below it: "too few seeds", no look
RULES = ("obrien-fleming", "pocock", "bonferroni")
RULE_NAMES = {"obrien-fleming": "O'Brien-Fleming-type alpha spending", "pocock": "Pocock-type alpha spending",
              "bonferroni": "Bonferroni over the looks"}  # as reports name them
RULE = "obrien-fleming"  # the rule the command uses (docs/verdicts.md says why)
DECIDED = ("supported", "contradicted", "equivalent")
LOOKS_DIR = ".sequential"  # in the run store; a dot folder is no run
FORMAT = 1


def spent(rule: str, fraction: float, alpha: float = ALPHA) -> float:
    """The error rate spent by information fraction ``fraction`` in (0, 1] (cumulative).

    ``obrien-fleming``: ``2 - 2 Phi(z_{1-alpha/2} / sqrt(t))`` (Lan and DeMets 1983; little early);
    ``pocock``: ``alpha ln(1 + (e - 1) t)`` (Lan-DeMets Pocock-type). ``bonferroni`` has no spending
    function of ``t``: :func:`plan_looks` gives each planned look ``alpha / looks``."""
    if not 0 < fraction <= 1:
        raise ValueError(f"information fraction: expected (0, 1], got {fraction}")
    if rule == "obrien-fleming":
        z = scipy_stats.norm.isf(alpha / 2)
        return float(2 * scipy_stats.norm.sf(z / math.sqrt(fraction)))
    if rule == "pocock":
        return float(alpha * math.log(1 + (math.e - 1) * fraction))
    raise UserError(f"sequential rule: unknown {rule!r}: expected one of {', '.join(RULES)}")


@dataclass(frozen=True)
class Look:
    """One planned look: at ``n_seeds`` paired seeds, testing at ``level`` (the increment of the
    spending function); ``cumulative`` is what the looks so far have spent."""

    n_seeds: int
    level: float
    cumulative: float


def plan_looks(first: int, max_seeds: int, alpha: float = ALPHA, rule: str = RULE) -> list[Look]:
    """The looks at ``first, first + 1, ..., max_seeds`` seeds (``first`` at least :data:`MIN_SEEDS`)
    with the levels of :func:`spent`, ``t = seeds / max_seeds`` (a rate not spent by a look before
    ``first``, had there been one, goes to the first)."""
    if first < MIN_SEEDS or max_seeds < first:
        raise UserError(f"--max-seeds {max_seeds}: expected at least {max(first, MIN_SEEDS)} (the looks start at "
                        f"{max(first, MIN_SEEDS)} paired seeds)")
    if rule not in RULES:
        raise UserError(f"sequential rule: unknown {rule!r}: expected one of {', '.join(RULES)}")
    looks, before, count = [], 0.0, max_seeds - first + 1
    for i, n in enumerate(range(first, max_seeds + 1)):
        if rule == "bonferroni":
            total = alpha * (i + 1) / count
        else:
            total = alpha if n == max_seeds else spent(rule, n / max_seeds, alpha)
        looks.append(Look(n, total - before, total))
        before = total
    return looks


# ---------------------------------------------------------------------------------------------
# one look (vectorised: the calibration test simulates thousands of procedures through these)

VERDICT_CODES = ("inconclusive", "supported", "contradicted", "equivalent", "too few seeds")


@dataclass(frozen=True)
class LookTests:
    """The tests of comparisons at one look, arrays of shape (..., m): ``diff`` (mean of the per-seed
    differences), ``p`` (paired t-test, two-sided), ``p_equivalence`` (TOST against the margin;
    NaN without one), and ``n_seeds`` (an int: the seeds every comparison of the look has)."""

    diff: np.ndarray
    p: np.ndarray
    p_equivalence: np.ndarray
    n_seeds: int


def look_tests(d: np.ndarray, margins: np.ndarray) -> LookTests:
    """The paired t-test and TOST of per-seed differences ``d`` (..., m, S), S >= 2, against
    ``margins`` (m,) (NaN: none): the report's own :func:`~softennet.report.seed_stats.t_arrays` and
    :func:`~softennet.report.seed_stats.tost_arrays`."""
    from softennet.report.seed_stats import t_arrays, tost_arrays

    d = np.asarray(d, dtype=np.float64)
    if d.shape[-1] < 2 or not np.isfinite(d).all():
        raise ValueError(f"per-seed differences: expected at least 2 finite values per comparison, shape {d.shape}")
    margins = np.broadcast_to(np.asarray(margins, dtype=np.float64), d.shape[:-1])
    none = np.isnan(margins)
    tested = t_arrays(d)
    p_eq = np.where(none, np.nan, tost_arrays(d, np.where(none, 1.0, margins)))
    return LookTests(tested["diff"], tested["p"], p_eq, int(d.shape[-1]))


def step_down(p: np.ndarray, q: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """(difference rejected, equivalence rejected), bool (..., m), of the step-down of
    :func:`softennet.report.seed_stats.judge_family_detail` at ``level``, vectorised over the leading
    axes: the hypotheses ``p`` (difference; NaN: not in the family) and ``q`` (equivalence; NaN: none)
    of each row sorted by p (ties: difference ones first, then by comparison), each tested at
    ``level / t`` with ``t`` the comparisons that still have a hypothesis at that position or later;
    the first that fails stops it (tests/test_until_decided.py checks it against judge_family)."""
    m = p.shape[-1]
    both = np.concatenate([p, q], axis=-1)
    present = ~np.isnan(both)
    order = np.argsort(np.where(present, both, np.inf), axis=-1, kind="stable")
    position = np.argsort(order, axis=-1, kind="stable")
    at = np.where(present, position, -1)
    last = np.maximum(at[..., :m], at[..., m:])  # each comparison's last sorted position (-1: none)
    counts = _bincount_last(np.where(last >= 0, last, 2 * m), 2 * m + 1)
    open_at = np.flip(np.cumsum(np.flip(counts[..., :2 * m], -1), -1), -1)  # comparisons with a hypothesis at >= pos
    ranked = np.take_along_axis(np.where(present, both, np.inf), order, axis=-1)
    with np.errstate(invalid="ignore"):
        adjusted = np.maximum.accumulate(np.minimum(1.0, np.where(np.isfinite(ranked), open_at * ranked, np.inf)), -1)
    rejected = np.zeros(both.shape, dtype=bool)
    np.put_along_axis(rejected, order, adjusted <= level, axis=-1)
    rejected &= present
    return rejected[..., :m], rejected[..., m:]


def _bincount_last(index: np.ndarray, size: int) -> np.ndarray:
    """Counts of each value in ``[0, size)`` along the last axis of an int array (..., n)."""
    flat = index.reshape(-1, index.shape[-1])
    offset = (np.arange(flat.shape[0]) * size)[:, None]
    counts = np.bincount((flat + offset).ravel(), minlength=flat.shape[0] * size)
    return counts.reshape(index.shape[:-1] + (size,)).astype(np.float64)


def judge_look(tests: LookTests, directions: np.ndarray, level: float, undecided: np.ndarray,
               still_open: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(verdict codes, open): codes index :data:`VERDICT_CODES` (shape (..., m)) for the
    ``undecided`` comparisons at a look testing at ``level``, -1 for the others; ``open`` (bool)
    says which undecided ones keep a hypothesis not rejected (a decided one passes that on as
    ``still_open`` to the next looks).

    The step-down of :func:`step_down` over the undecided comparisons' difference and equivalence
    hypotheses and one hypothesis of p = 1 for each comparison decided at an earlier look that
    ``still_open`` holds an unrejected hypothesis (it never rejects: it keeps that comparison
    counted, as the error-rate argument of the module docstring needs). Difference rejected:
    ``supported`` or ``contradicted`` by the sign and ``directions`` (m,) (+1 higher is better, -1
    lower); else equivalence rejected: ``equivalent``; else ``inconclusive``. Fewer than
    :data:`MIN_SEEDS` seeds: ``too few seeds``."""
    undecided = np.asarray(undecided, dtype=bool)
    if tests.n_seeds < MIN_SEEDS:
        return np.where(undecided, VERDICT_CODES.index("too few seeds"), -1), undecided
    padded = ~undecided & np.asarray(still_open, dtype=bool)
    p = np.where(undecided, tests.p, np.where(padded, 1.0, np.nan))
    q = np.where(undecided, tests.p_equivalence, np.nan)
    diff_rejected, eq_rejected = step_down(p, q, level)
    better = np.sign(tests.diff) == np.asarray(directions)
    codes = np.where(diff_rejected, np.where(better, 1, 2), np.where(eq_rejected, 3, 0))
    still = undecided & (~diff_rejected | (~np.isnan(q) & ~eq_rejected))
    return np.where(undecided, codes, -1), still


# ---------------------------------------------------------------------------------------------
# the procedure's state, kept in the looks file


@dataclass
class Sequential:
    """The state of one seeds-until-decided procedure.

    ``comparisons``: key -> ``{"sweep", "name", "better", "than", "metric", "direction", "margin"}``
    (the primary comparisons, in report order); ``looks``: the looks made, each ``{"n_seeds",
    "seeds", "level", "cumulative", "tests": {key: {"diff", "p", "p_equivalence", "verdict"}}}``;
    ``decided``: key -> ``{"verdict", "n_seeds", "seeds", "look", "diff", "p"}``, frozen at the look
    that decided it; ``stopped``: why it ended (None while it goes on)."""

    rule: str
    alpha: float
    max_seeds: int
    seeds: list[int]  # the seed order: declared, then the added ones
    n_declared: int  # how many of them the sweeps declare
    comparisons: dict[str, dict]
    looks: list[dict] = field(default_factory=list)
    decided: dict[str, dict] = field(default_factory=dict)
    stopped: Optional[str] = None

    @property
    def plan(self) -> list[Look]:
        return plan_looks(self.first_look, self.max_seeds, self.alpha, self.rule)

    @property
    def first_look(self) -> int:
        return max(MIN_SEEDS, self.n_declared)

    def undecided(self) -> list[str]:
        return [k for k in self.comparisons if k not in self.decided]

    def next_look(self) -> Optional[Look]:
        """The next planned look not made yet (None when all are)."""
        made = len(self.looks)
        plan = self.plan
        return plan[made] if made < len(plan) else None

    def record_look(self, look: Look, seeds: Sequence[int], differences: Mapping[str, np.ndarray]) -> dict:
        """Test the undecided comparisons on their per-seed ``differences`` (key -> (S,) in the order
        of ``seeds``) at ``look``; freeze the newly decided; return the look's record."""
        keys = self.undecided()
        missing = [k for k in keys if k not in differences]
        if missing:
            raise ValueError(f"look at {look.n_seeds} seeds: no per-seed differences for {missing}")
        if not keys:
            raise ValueError(f"look at {look.n_seeds} seeds: every comparison is decided")
        every = list(self.comparisons)
        undecided = np.array([k not in self.decided for k in every])
        still_open = np.array([self.decided.get(k, {}).get("open", True) for k in every])
        d = np.stack([np.asarray(differences[k], dtype=np.float64) if k in differences
                      else np.zeros(look.n_seeds) for k in every])
        tests = look_tests(d, np.array([_margin(self.comparisons[k]) for k in every]))
        directions = np.array([1 if self.comparisons[k]["direction"] == "max" else -1 for k in every])
        codes, open_after = judge_look(tests, directions, look.level, undecided, still_open)
        record = {"n_seeds": look.n_seeds, "seeds": list(seeds), "level": look.level, "cumulative": look.cumulative,
                  "tests": {}}
        for i, k in enumerate(every):
            if not undecided[i]:
                continue
            verdict = VERDICT_CODES[codes[i]]
            p_eq = float(tests.p_equivalence[i])
            record["tests"][k] = {"diff": float(tests.diff[i]), "p": float(tests.p[i]),
                                  "p_equivalence": None if math.isnan(p_eq) else p_eq, "verdict": verdict}
            if verdict in DECIDED:
                self.decided[k] = {"verdict": verdict, "n_seeds": look.n_seeds, "seeds": list(seeds),
                                   "look": len(self.looks) + 1, "diff": float(tests.diff[i]), "p": float(tests.p[i]),
                                   "open": bool(open_after[i])}
        self.looks.append(record)
        return record

    def verdicts(self) -> dict[str, dict]:
        """Key -> ``{"verdict", "decided_at"}``: the frozen verdict and its seed count, or the last
        look's verdict with ``decided_at`` None for a comparison never decided."""
        last = self.looks[-1]["tests"] if self.looks else {}
        out = {}
        for k in self.comparisons:
            if k in self.decided:
                out[k] = {"verdict": self.decided[k]["verdict"], "decided_at": self.decided[k]["n_seeds"]}
            else:
                out[k] = {"verdict": (last.get(k) or {}).get("verdict", "too few seeds"), "decided_at": None}
        return out

    def to_json(self) -> dict:
        return {"format": FORMAT, **asdict(self)}

    @classmethod
    def from_json(cls, data: Mapping, where: str) -> "Sequential":
        if not isinstance(data, Mapping) or data.get("format") != FORMAT:
            raise DataError(f"{where}: not a looks file of format {FORMAT} (delete it to start the procedure again)")
        body = {k: v for k, v in data.items() if k != "format"}
        try:
            return cls(**body)
        except TypeError as exc:
            raise DataError(f"{where}: unexpected content ({exc}); delete it to start the procedure again") from None


@dataclass(frozen=True)
class SimulatedProcedures:
    """What :func:`simulate_procedures` measured over ``reps`` simulated procedures of ``m``
    comparisons: ``false_verdict`` (share of procedures with a verdict against the truth: supported or
    contradicted at a true difference of 0, contradicted or equivalent otherwise), ``decided`` (share of
    comparisons decided by the last look), ``mean_seeds`` (mean seed count at which they stopped)."""

    false_verdict: float
    decided: float
    mean_seeds: float


def simulate_procedures(rng: np.random.Generator, reps: int, m: int, delta: float, first: int, max_seeds: int,
                        margin: Optional[float] = None, rule: str = RULE, alpha: float = ALPHA,
                        sd: float = 1.0, looks: Optional[Sequence[Look]] = None,
                        correlation: float = 0.0) -> SimulatedProcedures:
    """Run ``reps`` procedures of :func:`plan_looks` and :func:`judge_look` (the functions of the
    command) on simulated per-seed differences: ``m`` independent comparisons, ``d_s ~ N(delta, sd)``,
    all declared "higher is better" with ``margin`` (None: none). ``looks``: other looks than the
    plan's (e.g. the full ``alpha`` at every look, to show what spending prevents). ``correlation``:
    between the comparisons' differences of one seed (0.5: each compares its row with one shared row
    of the same spread, as "learned weights beat each fixed pair" does)."""
    own = rng.normal(0.0, 1.0, size=(reps, m, max_seeds))
    shared = rng.normal(0.0, 1.0, size=(reps, 1, max_seeds))
    d = delta + sd * (math.sqrt(1 - correlation) * own + math.sqrt(correlation) * shared)
    margins = np.full(m, np.nan if margin is None else margin)
    directions = np.ones(m, dtype=int)
    verdict = np.full((reps, m), -1)
    still_open = np.ones((reps, m), dtype=bool)
    stopped = np.full((reps, m), max_seeds)
    for look in looks if looks is not None else plan_looks(first, max_seeds, alpha, rule):
        undecided = verdict < 0
        codes, open_after = judge_look(look_tests(d[..., :look.n_seeds], margins), directions, look.level,
                                       undecided, still_open)
        new = undecided & np.isin(codes, [1, 2, 3])
        verdict = np.where(new, codes, verdict)
        still_open = np.where(new, open_after, still_open)
        stopped = np.where(new, look.n_seeds, stopped)
    wrong = (1, 2) if delta == 0 else ((2,) if margin is None or abs(delta) < margin else (2, 3))
    return SimulatedProcedures(float(np.isin(verdict, wrong).any(axis=1).mean()), float((verdict > 0).mean()),
                               float(stopped.mean()))


def _margin(comparison: Mapping) -> float:
    margin = comparison.get("margin")
    return float("nan") if margin is None else float(margin)


def comparison_key(sweep: str, name: str, better: str, than: str, metric: str) -> str:
    """``sweep:claim:better>than:metric``, the key of a primary comparison in the looks file."""
    return f"{sweep}:{name}:{better}>{than}:{metric}"


def procedure_id(comparisons: Mapping[str, dict], declared: Sequence[int], max_seeds: int, rule: str,
                 alpha: float, overrides: Mapping) -> str:
    """12 hex digits naming a procedure: its comparisons, declared seeds, plan and ``--set``; another
    ``--max-seeds`` or claim set is another procedure (its own file)."""
    blob = json.dumps({"comparisons": list(comparisons), "declared": list(declared), "max_seeds": max_seeds,
                       "rule": rule, "alpha": alpha, "overrides": dict(overrides)}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def looks_path(store_root, sweeps: Sequence[str], pid: str) -> Path:
    """``<store>/.sequential/<sweep>+<sweep>-<id>.json``."""
    return Path(store_root) / LOOKS_DIR / f"{'+'.join(sweeps)}-{pid}.json"


def save(state: Sequential, path: Path) -> None:

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, state.to_json())


def read(path: Path) -> Optional[Sequential]:

    data = read_json(path, "looks file of --until-decided")
    return None if data is None else Sequential.from_json(data, str(path))


def load_states(store_root, specs) -> list[tuple[Path, Sequential]]:
    """(file, state) of every looks file of the store that has made a look and whose comparisons all
    belong to ``specs``' sweeps, oldest first."""
    folder = Path(store_root) / LOOKS_DIR
    names = {s.name for s in specs}
    files = sorted(folder.glob("*.json"), key=lambda p: p.stat().st_mtime) if folder.is_dir() else []
    found = []
    for path in files:
        state = read(path)
        if state is not None and state.looks and not {c["sweep"] for c in state.comparisons.values()} - names:
            found.append((path, state))
    return found


def row_seeds(state: Sequential) -> dict[tuple[str, str], list[int]]:
    """(sweep, row label) -> the seeds at which the procedure's looks compared that row (the declared
    seeds, then the ones it added), in the procedure's seed order."""
    out: dict[tuple[str, str], list[int]] = {}
    for look in state.looks:
        for key in look["tests"]:
            comparison = state.comparisons[key]
            for label in (comparison["better"], comparison["than"]):
                seeds = out.setdefault((comparison["sweep"], label), [])
                seeds.extend(s for s in look["seeds"] if s not in seeds)
    return out


def load_looks(store_root, specs) -> dict[str, dict]:
    """What ``softennet report`` adds to its claims: ``comparison key`` (:func:`comparison_key`) ->
    ``{"verdict", "decided_at", "max_seeds", "rule", "file"}`` from every looks file of
    :func:`load_states` (the newest file wins for a comparison in several); empty without any."""
    out: dict[str, dict] = {}
    for path, state in load_states(store_root, specs):
        for key, v in state.verdicts().items():
            out[key] = {**v, "max_seeds": state.max_seeds, "rule": state.rule, "file": f"{LOOKS_DIR}/{path.name}"}
    return out


def annotate_claims(section: dict, looks: Mapping[str, dict]) -> dict:
    """Add to each primary record of a report's claims section (``claims_section``'s dict) the
    procedure's ``decided_at`` (the seed count of the look that decided it; None when never) and
    ``sequential_verdict`` (its frozen verdict), which also becomes the record's ``verdict`` (the
    report's one-look verdict on all its seeds is kept as ``fixed_sample_verdict``; one the procedure
    left open gets ``seeds_needed`` as any inconclusive comparison, :func:`planned_seeds`), where ``looks``
    (:func:`load_looks`) has it, and ``statistics.sequential`` (rule, plan, looks files by name).
    Records without a procedure are left as they are."""
    files = {}
    for record in section.get("claims", []):
        if not record.get("primary"):
            continue
        found = looks.get(comparison_key(record["table"], record["name"], record["better"], record["than"],
                                         record["metric"]))
        if found is not None:
            # seeds were added while looking at the data: only the procedure's verdict keeps its error
            # rate (the one-look verdict on all seeds would be a test after optional stopping)
            record["decided_at"], record["sequential_verdict"] = found["decided_at"], found["verdict"]
            record["fixed_sample_verdict"], record["verdict"] = record.get("verdict"), found["verdict"]
            if found["verdict"] in DECIDED:
                record["seeds_needed"] = None
            elif record["fixed_sample_verdict"] in DECIDED:
                # the one-look test decided it, so it planned no seeds; the procedure has not yet
                record["seeds_needed"] = planned_seeds(record.get("sd_pooled"), record.get("margin"),
                                                       record["diff"], record.get("level"))
            files[found["file"]] = {"rule": found["rule"], "max_seeds": found["max_seeds"]}
    if files:
        section.setdefault("statistics", {})["sequential"] = [{"file": f, **v} for f, v in files.items()]
    return section


__all__ = ["annotate_claims", "ALPHA", "RULE", "RULES", "RULE_NAMES", "MIN_SEEDS", "Look", "Sequential", "spent", "plan_looks",
           "look_tests", "LookTests", "step_down", "simulate_procedures", "SimulatedProcedures", "judge_look",
           "VERDICT_CODES", "comparison_key", "procedure_id", "looks_path", "save", "read", "load_looks",
           "load_states", "row_seeds"]
