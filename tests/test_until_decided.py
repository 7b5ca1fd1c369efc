"""Seeds added until decided: the group-sequential rule (levels, one look against the report's own
verdict rule, calibration by simulation) and the real ``sweep run --until-decided`` loop on tiny runs."""
import json
import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from softennet.errors import UserError
from softennet.report import sequential as Q
from softennet.report.seed_stats import judge_family, paired_t, tost_p
from softennet.report.until_decided import parse_duration, seed_order


# ---------------------------------------------------------------------------------------------
# the rule


@pytest.mark.parametrize("text, seconds", [("45s", 45), ("90m", 5400), ("2h", 7200), ("1h30m", 5400),
                                           ("0.5h", 1800), (" 2H ", 7200)])
def test_budget_durations(text, seconds):
    assert parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["", "90", "m", "2 h", "1x", "-5m", "0s", "1h 30m", "5min"])
def test_bad_budget_names_the_value_and_the_expected_form(text):
    with pytest.raises(UserError, match=r"--budget .*expected a duration"):
        parse_duration(text)


def test_seed_order_adds_seeds_after_the_declared_ones():
    assert seed_order([0, 1, 2], 5) == [0, 1, 2, 3, 4]
    assert seed_order([4, 7], 4) == [4, 7, 8, 9]
    with pytest.raises(UserError, match=r"--max-seeds 2: .*3 seeds"):
        seed_order([0, 1, 2], 2)


@pytest.mark.parametrize("rule", Q.RULES)
def test_the_levels_of_the_looks_add_up_to_alpha(rule):
    looks = Q.plan_looks(3, 10, 0.05, rule)
    assert [lk.n_seeds for lk in looks] == list(range(3, 11))
    assert all(lk.level > 0 for lk in looks)
    assert math.isclose(sum(lk.level for lk in looks), 0.05, rel_tol=1e-12)
    assert math.isclose(looks[-1].cumulative, 0.05)


def test_spending_functions_against_their_closed_forms():
    z = scipy_stats.norm.ppf(1 - 0.025)
    for t in (0.3, 0.5, 0.8, 1.0):
        assert math.isclose(Q.spent("obrien-fleming", t), 2 * (1 - scipy_stats.norm.cdf(z / math.sqrt(t))),
                            rel_tol=1e-9)
        assert math.isclose(Q.spent("pocock", t), 0.05 * math.log(1 + (math.e - 1) * t), rel_tol=1e-12)
    assert math.isclose(Q.spent("obrien-fleming", 1.0), 0.05, rel_tol=1e-9)
    looks = Q.plan_looks(3, 10, 0.05, "obrien-fleming")
    assert math.isclose(looks[0].level, Q.spent("obrien-fleming", 0.3))
    assert looks[0].level < 0.0004 < looks[-1].level  # little spent early
    assert np.allclose([lk.level for lk in Q.plan_looks(3, 10, 0.05, "bonferroni")], [0.05 / 8] * 8, rtol=1e-12)
    assert Q.plan_looks(10, 10) == [Q.Look(10, 0.05, 0.05)]  # one look: the fixed design
    with pytest.raises(UserError, match="--max-seeds 2"):
        Q.plan_looks(3, 2)
    with pytest.raises(UserError, match="unknown 'wald'"):
        Q.plan_looks(3, 5, rule="wald")


def test_look_tests_match_the_reports_t_test_and_tost():
    rng = np.random.default_rng(3)
    d = np.concatenate([rng.normal(0.3, 1.0, size=(20, 5)), [[0.2] * 5, [0.0] * 5, [0.9] * 5]])
    margins = np.full(d.shape[0], 0.5)
    tests = Q.look_tests(d, margins)
    for i, row in enumerate(d):
        ref = paired_t(row)
        assert math.isclose(tests.diff[i], ref.diff, rel_tol=1e-12, abs_tol=1e-15)
        assert math.isclose(tests.p[i], ref.p, rel_tol=1e-9, abs_tol=1e-15)
        assert math.isclose(tests.p_equivalence[i], tost_p(row, 0.5), rel_tol=1e-9, abs_tol=1e-15)
    assert np.isnan(Q.look_tests(d[:2], np.array([np.nan, 0.5])).p_equivalence[0])


def _holm_by_hand(p, alpha):
    """Holm's step-down as the textbook states it: sorted p_(j) <= alpha / (n - j), stop at the first miss."""
    rejected = np.zeros(len(p), dtype=bool)
    for j, i in enumerate(np.argsort(p, kind="stable")):
        if p[i] > alpha / (len(p) - j):
            break
        rejected[i] = True
    return rejected


def test_the_step_down_without_margins_is_holm_on_the_members():
    from statsmodels.stats.multitest import multipletests

    rng = np.random.default_rng(5)
    p = rng.uniform(0, 0.02, size=(2000, 7)) ** rng.uniform(0.5, 2, size=(2000, 1))
    members = rng.uniform(size=p.shape) < 0.7
    got, equivalent = Q.step_down(np.where(members, p, np.nan), np.full(p.shape, np.nan), 0.05)
    assert not equivalent.any()
    for row, mask, out in zip(p, members, got):
        expected = np.zeros(7, dtype=bool)
        expected[mask] = _holm_by_hand(row[mask], 0.05)
        assert (out == expected).all()
    assert (_holm_by_hand(p[0], 0.05) == multipletests(p[0], alpha=0.05, method="holm")[0]).all()
    assert 0.2 < got.mean() < 0.8  # the rows test both outcomes


def test_one_look_gives_the_reports_verdicts():
    """With every comparison undecided, a look at level alpha is judge_family (seed_stats) at alpha:
    200 random families, with and without margins, checked one by one."""
    rng = np.random.default_rng(11)
    for _ in range(200):
        m, n = rng.integers(1, 8), rng.integers(3, 9)
        d = rng.normal(rng.choice([0.0, 0.5, 2.0], size=(m, 1)), 1.0, size=(m, n))
        margins = [None if rng.uniform() < 0.4 else float(rng.choice([0.3, 1.0, 3.0])) for _ in range(m)]
        directions = [str(rng.choice(["min", "max"])) for _ in range(m)]
        expected = judge_family(list(d), directions, margins, alpha=0.05)
        tests = Q.look_tests(d, np.array([np.nan if x is None else x for x in margins]))
        codes, _ = Q.judge_look(tests, np.array([1 if x == "max" else -1 for x in directions]), 0.05,
                                np.ones(m, dtype=bool), np.ones(m, dtype=bool))
        assert [Q.VERDICT_CODES[c] for c in codes] == expected


def test_a_decided_comparison_keeps_counting_while_it_has_an_open_hypothesis():
    """Comparison 0 was declared equivalent earlier: it stays in the count, so comparison 1's p must
    pass level / 2, not level / 1."""
    tests = Q.LookTests(np.array([0.0, 1.0]), np.array([1.0, 0.03]), np.array([np.nan, np.nan]), 5)
    undecided = np.array([False, True])
    codes, _ = Q.judge_look(tests, np.array([1, 1]), 0.05, undecided, still_open=np.array([True, True]))
    assert codes.tolist() == [-1, 0]
    codes, _ = Q.judge_look(tests, np.array([1, 1]), 0.05, undecided, still_open=np.array([False, True]))
    assert codes.tolist() == [-1, 1]


# ---------------------------------------------------------------------------------------------
# calibration: the procedure the command runs, on simulated per-seed differences with known truth


def test_calibration_false_verdicts_at_no_difference():
    """15 null primary comparisons, 3 declared seeds, up to 10: a report with a false supported or
    contradicted in at most 7% of 4,000 simulated procedures (with and without margins, comparisons
    independent or sharing a row)."""
    for margin, correlation in ((None, 0.0), (0.5, 0.0), (None, 0.5)):
        result = Q.simulate_procedures(np.random.default_rng(2026), 4000, 15, 0.0, 3, 10, margin=margin,
                                       correlation=correlation)
        assert result.false_verdict <= 0.07, (margin, correlation, result)
    # the same looks without spending (alpha at every look: optional stopping) fail the test
    naive = [Q.Look(n, 0.05, 0.05) for n in range(3, 11)]
    result = Q.simulate_procedures(np.random.default_rng(2026), 4000, 15, 0.0, 3, 10, looks=naive)
    assert result.false_verdict > 0.07, result


def test_calibration_a_difference_of_twice_the_seed_spread_is_decided_by_ten_seeds():
    result = Q.simulate_procedures(np.random.default_rng(7), 4000, 15, 2.0, 3, 10)
    assert result.decided >= 0.8, result
    assert result.false_verdict <= 0.07, result  # a contradicted is false here
    assert result.mean_seeds < 9  # and decided early, on average


# ---------------------------------------------------------------------------------------------
# the state and its file


def _state(max_seeds=5):
    comparisons = {"t:a>b:m": {"sweep": "t", "name": "a", "better": "a", "than": "b", "metric": "abs_rel",
                               "direction": "min", "margin": 0.5},
                   "t:c>b:m": {"sweep": "t", "name": "c", "better": "c", "than": "b", "metric": "abs_rel",
                               "direction": "min", "margin": None}}
    return Q.Sequential(rule=Q.RULE, alpha=0.05, max_seeds=max_seeds, seeds=list(range(max_seeds)), n_declared=3,
                        comparisons=comparisons)


def test_a_verdict_is_frozen_at_the_look_that_decided_it_and_the_file_round_trips(tmp_path):
    state = _state()
    plan = state.plan
    assert [lk.n_seeds for lk in plan] == [3, 4, 5]
    look = state.next_look()
    state.record_look(look, [0, 1, 2], {"t:a>b:m": np.zeros(3), "t:c>b:m": np.array([0.1, -0.2, 0.05])})
    assert state.decided["t:a>b:m"]["verdict"] == "equivalent" and state.decided["t:a>b:m"]["n_seeds"] == 3
    assert state.undecided() == ["t:c>b:m"]
    look = state.next_look()
    assert look.n_seeds == 4
    state.record_look(look, [0, 1, 2, 3], {"t:c>b:m": np.array([0.1, -0.2, 0.05, 0.0])})
    assert set(state.looks[1]["tests"]) == {"t:c>b:m"}  # the decided one is not tested again
    path = tmp_path / Q.LOOKS_DIR / "x.json"
    Q.save(state, path)
    again = Q.read(path)
    assert again.to_json() == json.loads(path.read_text()) == state.to_json()
    assert again.verdicts() == {"t:a>b:m": {"verdict": "equivalent", "decided_at": 3},
                                "t:c>b:m": {"verdict": "inconclusive", "decided_at": None}}
    path.write_text(json.dumps({"format": 99}))
    with pytest.raises(UserError, match="not a looks file"):
        Q.read(path)


def _primary(verdict, seeds_needed, diff=0.014, name="c"):
    return {"table": "t", "name": name, "better": "a", "than": "b", "metric": "abs_rel", "primary": True,
            "verdict": verdict, "seeds_needed": seeds_needed, "diff": diff, "margin": 0.01,
            "sd_pooled": 0.0072, "level": 0.05 / 14}


def test_the_report_takes_the_procedures_verdict_and_plans_seeds_for_what_it_left_open():
    """A comparison the one-look test decides but the procedure has not yet: the procedure's
    ``inconclusive`` wins and gets ``seeds_needed`` at its level and margin (the one-look test
    planned none, so the report would otherwise say "> 50"); a decided one plans none."""
    section = {"claims": [_primary("contradicted", None, name="waits"), _primary("inconclusive", 12, name="open"),
                          _primary("inconclusive", 12, name="done")]}
    looks = {Q.comparison_key("t", n, "a", "b", "abs_rel"): {"verdict": v, "decided_at": at, "max_seeds": 10,
                                                              "rule": Q.RULE, "file": ".sequential/x.json"}
             for n, v, at in (("waits", "inconclusive", None), ("open", "inconclusive", None),
                              ("done", "equivalent", 4))}
    waits, still_open, done = Q.annotate_claims(section, looks)["claims"]
    assert (waits["verdict"], waits["fixed_sample_verdict"], waits["decided_at"]) == ("inconclusive", "contradicted", None)
    power = lambda n: paired_t_power(n, 0.01 / 0.0072, 0.05 / 14)
    assert power(waits["seeds_needed"]) >= 0.8 > power(waits["seeds_needed"] - 1)
    assert still_open["seeds_needed"] == 12
    assert (done["verdict"], done["decided_at"], done["seeds_needed"]) == ("equivalent", 4, None)
    assert section["statistics"]["sequential"] == [{"file": ".sequential/x.json", "rule": Q.RULE, "max_seeds": 10}]


def paired_t_power(n, effect_size, alpha):
    """Power of the two-sided one-sample t test, written out apart from seed_stats: P(|T| > t_crit)
    with T noncentral t (n - 1 df, noncentrality sqrt(n) * effect_size)."""
    critical = scipy_stats.t.ppf(1 - alpha / 2, n - 1)
    nc = math.sqrt(n) * effect_size
    return scipy_stats.nct.sf(critical, n - 1, nc) + scipy_stats.nct.cdf(-critical, n - 1, nc)


# ---------------------------------------------------------------------------------------------
# end to end: the real loop on tiny runs


DEPTH = {"model.tasks": ["depth"], "model.pathway": "none"}
OTHER = {**DEPTH, "data.hflip": False}


def _spec(tmp_path, tiny_sweep):
    """Rows base = twin (one run per seed) and left = right (another): d = 0 exactly in both claims,
    so the first is equivalent at the first look (inside its margin) and the second, without a
    margin, never decided (p = 1): the outcome is known whatever the tiny runs learn."""
    variants = [{"label": "base", "overrides": DEPTH}, {"label": "twin", "overrides": DEPTH},
                {"label": "left", "overrides": OTHER}, {"label": "right", "overrides": OTHER}]
    claims = [{"name": "twin ties base", "better": "twin", "than": "base", "metrics": ["abs_rel"], "margin": 0.05},
              {"name": "left beats right", "better": "left", "than": "right", "metrics": ["abs_rel", "rmse"]}]
    return tiny_sweep(tmp_path, variants, seeds=[0, 1, 2], claims=claims, store=str(tmp_path / "store"))


def _cli(path, *extra):
    from softennet.cli import main

    return main(["sweep", "run", str(path), "--executor", "inline", "--quiet", "--until-decided", *extra])


TIE, OPEN = "tiny:twin ties base:twin>base:abs_rel", "tiny:left beats right:left>right:abs_rel"


def test_until_decided_trains_the_undecided_rows_looks_and_resumes(tmp_path, tiny_sweep, phantom_cache, monkeypatch,
                                                                   capsys):
    from softennet.sweep.spec import SweepOptions, load_sweep
    from softennet.sweep.state import RunState
    from softennet.sweep.store import RunStore

    monkeypatch.setenv("SOFTENNET_CACHE", str(phantom_cache))
    path = _spec(tmp_path, tiny_sweep)
    store = RunStore(tmp_path / "store")

    def trained(seed):
        return {v.label for v in load_sweep(path, SweepOptions(seeds=(seed,))).variants
                if store.state(v.id) == RunState.DONE}

    assert _cli(path, "--max-seeds", "4") == 0
    files = list((store.root / Q.LOOKS_DIR).glob("tiny-*.json"))
    assert len(files) == 1
    state = Q.read(files[0])
    assert set(state.comparisons) == {TIE, OPEN}  # the primaries only (rmse is secondary)
    assert state.decided == {TIE: {"verdict": "equivalent", "n_seeds": 3, "seeds": [0, 1, 2], "look": 1, "diff": 0.0,
                                   "p": 1.0, "open": True}}
    assert [(lk["n_seeds"], lk["seeds"], sorted(lk["tests"])) for lk in state.looks] == [
        (3, [0, 1, 2], sorted([TIE, OPEN])), (4, [0, 1, 2, 3], [OPEN])]
    assert [lk["level"] for lk in state.looks] == [lk.level for lk in Q.plan_looks(3, 4)]
    assert state.stopped == "4 seeds reached"
    # seed 3 went to exactly the rows of the undecided comparison
    assert trained(2) == {"base", "twin", "left", "right"} and trained(3) == {"left", "right"}
    assert trained(4) == set()
    captured = capsys.readouterr()
    assert f"{TIE}: equivalent (decided at 3 seeds)" in captured.out
    assert f"{OPEN}: inconclusive (not decided)" in captured.out
    assert "until-decided: next round: 1 run (seed 3) of tiny:left, tiny:right; estimated" in captured.err
    # rerun: the looks are read back, nothing is trained or looked at again
    before = files[0].read_text()
    assert _cli(path, "--max-seeds", "4") == 0
    assert files[0].read_text() == before
    # an interrupted procedure (its last look lost) resumes at that look, with the same result
    cut = json.loads(before)
    cut["looks"] = cut["looks"][:1]
    files[0].write_text(json.dumps(cut))
    assert _cli(path, "--max-seeds", "4") == 0
    assert json.loads(files[0].read_text()) == json.loads(before)
    # the report's reader: each comparison's verdict and the seed count it was decided at
    looks = Q.load_looks(store.root, [load_sweep(path)])
    assert {k: (v["verdict"], v["decided_at"]) for k, v in looks.items()} == {
        TIE: ("equivalent", 3), OPEN: ("inconclusive", None)}
    # another plan (--max-seeds 6) is another procedure; a budget its next round would pass stops it
    capsys.readouterr()
    assert _cli(path, "--max-seeds", "6", "--budget", "1s") == 0
    six = [p for p in (store.root / Q.LOOKS_DIR).glob("tiny-*.json") if p != files[0]]
    assert len(six) == 1
    state6 = Q.read(six[0])
    assert [lk["n_seeds"] for lk in state6.looks] == [3, 4]  # seed 3 was there: no training before the look at 4
    assert "would pass the budget of 1 s" in state6.stopped
    assert "until-decided: next round: 1 run (seed 4) of tiny:left, tiny:right" in capsys.readouterr().err
    assert trained(4) == set()
    # the report says at which seed count each primary comparison was decided
    from softennet.report.build import build_report

    report = build_report([path], tmp_path / "report", formats=("json",), figures=False, qualitative_frames=0)
    records = {(r["name"], r["metric"]): r for r in report.claims["claims"]}
    tie = records["twin ties base", "abs_rel"]
    assert (tie["decided_at"], tie["sequential_verdict"]) == (3, "equivalent")
    assert (records["left beats right", "abs_rel"]["decided_at"],
            records["left beats right", "abs_rel"]["sequential_verdict"]) == (None, "inconclusive")
    assert "decided_at" not in records["left beats right", "rmse"]  # secondary
    # the procedure's verdict is the report's verdict; the rows it added a seed to are read at that seed
    assert tie["verdict"] == "equivalent" and tie["seeds_needed"] is None
    assert records["left beats right", "abs_rel"]["seeds"] == [0, 1, 2, 3]
    assert tie["seeds"] == [0, 1, 2]
    rows = {row.label: row for row in report.tables[0].rows}
    assert [r.seed for r in rows["left"].runs] == [0, 1, 2, 3] and [r.seed for r in rows["base"].runs] == [0, 1, 2]
    written = json.loads((tmp_path / "report" / "report.json").read_text())
    assert [s["file"] for s in written["statistics"]["sequential"]] == [f"{Q.LOOKS_DIR}/{six[0].name}"]  # the newest


@pytest.mark.parametrize("extra, message", [
    ((), "--max-seeds and --budget go with --until-decided, which needs --max-seeds N"),
    (("--max-seeds", "4", "--budget", "2 hours"), "--budget '2 hours': expected a duration such as 45s"),
    (("--max-seeds", "2"), "--max-seeds 2: the sweeps already declare 3 seeds"),
    (("--max-seeds", "4", "--json"), "--rerun and --json do not go with it")])
def test_until_decided_refuses_bad_options_before_training(tmp_path, tiny_sweep, capsys, extra, message):
    path = _spec(tmp_path, tiny_sweep)
    assert _cli(path, *extra) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "store").exists()
