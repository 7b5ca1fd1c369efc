"""Run dependencies (softennet/sweep/deps.py): ``data.lumen_labels.from`` resolved to the dependency's
run id at expansion (hashed into the dependent's id), spec errors for unknown labels, cycles and
dependencies without depth, the scheduler's gate (wait, go, blocked) on a real store, and a real
sweep whose dependency fails: its dependent is blocked with the reason, the rest goes on."""
from __future__ import annotations

import json

import pytest

from softennet.cli import main
from softennet.config import config_hash
from softennet.sweep import deps
from softennet.sweep.spec import SweepError, load_sweep
from softennet.sweep.state import Attempt, Outcome, RunState, RunStatus
from softennet.sweep.store import RunStore

DEPTH = {"label": "depth", "overrides": {"model.tasks": ["depth"], "model.pathway": "none"}}


def pseudo(label: str, source: str, **extra) -> dict:
    return {"label": label, "overrides": {"data.lumen_labels": {"from": source, **extra}}}


@pytest.fixture
def spec_file(tiny_sweep, tmp_path):
    """``spec_file(variants, name="deps", **top) -> Path``: a sweep on the pseudo-label smoke sweep's base."""
    return lambda variants, name="deps", **top: tiny_sweep(tmp_path, variants, name=name, base_from="smoke_pseudo",
                                                           **top)


def test_from_resolves_to_the_dependencys_id_which_the_dependent_hashes(spec_file):
    spec = load_sweep(spec_file([pseudo("soft", "depth"), DEPTH]))
    soft, depth = spec.variant("soft"), spec.variant("depth")
    lumen = soft.config.data.lumen_labels
    assert lumen.run == depth.id and lumen.from_ == "depth" and lumen.run_dir is None
    assert soft.id == config_hash(soft.config) and deps.dependency_id(soft) == depth.id
    assert deps.dependency_id(depth) is None
    assert soft.overrides["data.lumen_labels.run"] == depth.id
    other_run = soft.config.model_copy(update={"data": soft.config.data.model_copy(
        update={"lumen_labels": lumen.model_copy(update={"run": "0" * 12})})})
    assert config_hash(other_run) != soft.id


def test_the_id_follows_the_dependency_not_the_label(spec_file):
    ref = load_sweep(spec_file([pseudo("soft", "depth"), DEPTH], name="a")).variant("soft").id
    longer = {**DEPTH, "overrides": {**DEPTH["overrides"], "train.max_steps_per_epoch": 3}}
    changed = load_sweep(spec_file([pseudo("soft", "depth"), longer], name="b"))
    assert changed.variant("soft").id != ref  # new depth, new labels, new dependent
    renamed = load_sweep(spec_file([pseudo("soft", "d2"), {**DEPTH, "label": "d2"}], name="c"))
    assert renamed.variant("soft").id == ref  # a label is a name: the same runs
    extra = load_sweep(spec_file([pseudo("soft", "depth"), DEPTH, {"label": "plain"}], name="d"))
    assert extra.variant("soft").id == ref
    rule = load_sweep(spec_file([pseudo("soft", "depth", percentile=90), DEPTH], name="e"))
    assert rule.variant("soft").id != ref


def test_seeds_pair_each_dependent_with_the_dependency_of_its_seed(spec_file):
    spec = load_sweep(spec_file([pseudo("soft", "depth"), DEPTH], seeds=[0, 1]))
    for seed in (0, 1):
        assert spec.variant("soft", seed).config.data.lumen_labels.run == spec.variant("depth", seed).id
    assert spec.variant("soft", 0).id != spec.variant("soft", 1).id


def test_chains_resolve_in_dependency_order(spec_file):
    # c takes its labels from b, b from a: b must be resolved before c hashes it
    full = {"label": "a"}
    spec = load_sweep(spec_file([pseudo("c", "b"), pseudo("b", "a"), full]))
    assert spec.variant("b").config.data.lumen_labels.run == spec.variant("a").id
    assert spec.variant("c").config.data.lumen_labels.run == spec.variant("b").id


@pytest.mark.parametrize("variants, message", [
    ([pseudo("soft", "dpeth"), DEPTH], r"soft: data.lumen_labels.from: 'dpeth' is not a label of this sweep "
                                       r"\(labels: soft, depth\)"),
    ([pseudo("a", "b"), pseudo("b", "a")], r"a cycle of dependencies: a -> b -> a"),
    ([pseudo("a", "a")], r"a cycle of dependencies: a -> a"),
    ([pseudo("soft", "lumen"), {"label": "lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none"}}],
     r"soft: data.lumen_labels.from: 'lumen' has no depth task"),
    ([{"label": "d", "overrides": {"model.tasks": ["depth"], "model.pathway": "none",
                                   "data.lumen_labels": {"from": "x"}}}], r"the model has no lumen task"),
    ([pseudo("soft", "depth", rule="median"), DEPTH], r"data.lumen_labels.rule"),
])
def test_spec_errors_name_the_labels(variants, message, spec_file):
    with pytest.raises(SweepError, match=message):
        load_sweep(spec_file(variants))


def test_sweep_plan_shows_the_dependency(tmp_path, capsys, spec_file):
    path = spec_file([pseudo("soft", "depth"), DEPTH])
    spec = load_sweep(path)
    assert main(["sweep", "plan", str(path), "--store", str(tmp_path / "runs"), "--json"]) == 0
    rows = {r["label"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["soft"]["depends_on"] == spec.variant("depth").id and rows["depth"]["depends_on"] is None
    assert main(["sweep", "plan", str(path), "--store", str(tmp_path / "runs")]) == 0
    text = capsys.readouterr().out
    assert "after" in text and f"depth ({spec.variant('depth').id}): depth_percentile 95" in text


# ---------------------------------------------------------------------------------------------
# the scheduler's side


def _set_state(store: RunStore, rid: str, state: RunState, error: str = None) -> None:
    run_dir = store.run_dir(rid)
    run_dir.mkdir(parents=True, exist_ok=True)
    if state == RunState.DONE:
        (run_dir / "metrics.json").write_text("{}")
        return
    outcome = Outcome.FAILED if state == RunState.FAILED else None
    store.write_status(rid, RunStatus(id=rid, state=state, attempts=1, error=error,
                                      history=[Attempt(attempt=1, outcome=outcome)]))


def test_gate_waits_goes_and_blocks(tmp_path, spec_file):
    spec = load_sweep(spec_file([pseudo("soft", "depth"), DEPTH]))
    soft, depth = spec.variant("soft"), spec.variant("depth")
    store, names = RunStore(tmp_path / "runs"), {depth.id: "depth"}
    assert deps.gate(depth, store, set(), names) is None  # no dependency
    assert deps.gate(soft, store, {depth.id}, names) == deps.WAIT  # queued in this sweep run
    assert deps.gate(soft, store, set(), names) == \
        f"dependency depth ({depth.id}) is not done and not part of this sweep run"
    _set_state(store, depth.id, RunState.FAILED, "ValueError: no weights")
    assert deps.gate(soft, store, {depth.id}, names) == deps.WAIT  # a retry is queued
    assert deps.gate(soft, store, set(), names) == f"dependency depth ({depth.id}) failed: ValueError: no weights"
    assert deps.record_blocked(store, soft.id, "because")
    assert store.state(soft.id) == RunState.BLOCKED and store.read_status(soft.id).error == "because"
    _set_state(store, depth.id, RunState.DONE)
    assert deps.gate(soft, store, set(), names) is None


def test_task_config_locates_the_dependency_in_the_store(tmp_path, spec_file):
    from softennet.sweep.scheduler import make_task

    spec = load_sweep(spec_file([pseudo("soft", "depth"), DEPTH]))
    store = RunStore(tmp_path / "runs")
    task = make_task(spec.variant("soft"), store)
    assert task.config["data"]["lumen_labels"]["run_dir"] == str((store.run_dir(spec.variant("depth").id)).resolve())
    assert make_task(spec.variant("depth"), store).config["data"]["lumen_labels"] is None


@pytest.mark.slow
def test_a_failed_dependency_blocks_its_dependent_and_the_rest_goes_on(tmp_path, monkeypatch, capsys, spec_file,
                                                                         phantom_cache):
    monkeypatch.setenv("SOFTENNET_CACHE", str(phantom_cache))
    broken = {"label": "depth", "overrides": {**DEPTH["overrides"], "model.pretrained": str(tmp_path / "none.pt")}}
    lumen = {"label": "lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none",
                                             "data.train_labels": "dataset"}}
    path = spec_file([pseudo("soft", "depth"), pseudo("after_soft", "soft"), broken, lumen])
    spec = load_sweep(path)
    ids = {label: spec.variant(label).id for label in ("soft", "after_soft", "depth", "lumen")}
    store_root = tmp_path / "runs"
    rc = main(["sweep", "run", str(path), "--store", str(store_root), "--executor", "inline", "--quiet", "--json"])
    out = capsys.readouterr()
    summary = json.loads(out.out)
    assert rc == 1 and list(summary["failed"]) == [ids["depth"]] and summary["trained"] == [ids["lumen"]]
    assert set(summary["blocked"]) == {ids["soft"], ids["after_soft"]}
    assert summary["blocked"][ids["soft"]].startswith(f"dependency depth ({ids['depth']}) failed: ")
    assert summary["blocked"][ids["after_soft"]].startswith(f"dependency soft ({ids['soft']}) blocked: ")
    assert f"BLOCKED soft ({ids['soft']})" in out.err
    store = RunStore(store_root)
    status = store.run_status(ids["soft"])
    assert status.state == RunState.BLOCKED and status.attempts == 0 and "failed" in status.error
    assert not (store.run_dir(ids["soft"]) / "config.yaml").exists()  # never started
    assert main(["sweep", "status", str(path), "--store", str(store_root), "--json"]) == 0
    states = {r["label"]: r["state"] for r in json.loads(capsys.readouterr().out)}
    assert states == {"soft": "blocked", "after_soft": "blocked", "depth": "failed", "lumen": "done"}
