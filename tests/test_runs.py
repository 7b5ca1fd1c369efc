"""``softennet runs``: listing, naming, diffing, comparing and deleting runs of a store (hand-made run
directories: config.yaml, status.json, metrics.json, env.json and a checkpoint file of known size)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from softennet import cli
from softennet.config import config_hash, dump_yaml, load_config
from softennet.fingerprint import read_run_fingerprint, run_fingerprint, write_run_fingerprint
from softennet.runfiles import atomic_write_json
from softennet.sweep import runs_view
from softennet.sweep.lease import Lease
from softennet.sweep.runs_view import RunsError, changed_keys, diff, gc_plan, list_views, resolve, sort_views, view
from softennet.sweep.spec import load_sweep
from softennet.sweep.state import Attempt, Outcome, RunState, RunStatus
from softennet.sweep.store import RunStore, now_iso

SPEC = """\
name: t
base: {extends: cpu, device: cpu}
seeds: [0, 1]
variants:
  - label: pac
  - label: conv
    overrides: {model.pathway: conv}
store: runs
"""
# abs_rel (min) and a1 (max) of each run: conv@1 is best on both, pac@0 worst
METRICS = {"pac@seed=0": (0.30, 0.40), "pac@seed=1": (0.25, 0.50), "conv@seed=0": (0.20, 0.55),
           "conv@seed=1": (0.10, 0.70)}


def make_run(store: RunStore, cfg, metrics=None, payload: int = 1000, name=None) -> str:
    """A finished (``metrics`` given) or never-finished run directory; returns its id."""
    rid = name or config_hash(cfg)
    run = store.run_dir(rid)
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yaml").write_text(dump_yaml(cfg))
    (run / "checkpoints" / "last.pt").write_bytes(b"\0" * payload)
    atomic_write_json(run / "env.json", {"git": {"commit": "abc123" + rid[:4], "dirty": False}})
    status = RunStatus()
    status.open_attempt(rid, Attempt(attempt=1, pid=1, host="h", started=now_iso()), lease={})
    if metrics is not None:
        atomic_write_json(run / "metrics.json", metrics)
        write_run_fingerprint(run, run_fingerprint(cfg), resuming=False)  # trained by this code: not stale
        status.close_attempt(Outcome.DONE, RunState.DONE, now_iso())
        status.finished = status.history[-1].finished
    else:
        status.close_attempt(Outcome.INTERRUPTED, RunState.PENDING, now_iso())
    store.write_status(rid, status)
    return rid


@pytest.fixture
def store_with_runs(tmp_path):
    """A sweep of 4 finished runs (registered in index.json), plus one run no sweep references."""
    spec_path = tmp_path / "t.yaml"
    spec_path.write_text(SPEC)
    spec = load_sweep(spec_path)
    store = RunStore(tmp_path / "runs")
    ids = {}
    for v in spec.variants:
        abs_rel, a1 = METRICS[v.key]
        ids[v.key] = make_run(store, v.config, {"abs_rel": abs_rel, "a1": a1, "global_step": 6}, payload=1000)
    store.register([spec])
    orphan = make_run(store, load_config("cpu", {"device": "cpu", "optim.lr": 1e-3}), None, payload=5000)
    return spec, store, ids, orphan


def files_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def run_cli(argv, capsys) -> tuple[int, str]:
    rc = cli.main(argv)
    return rc, capsys.readouterr().out


# ---------------------------------------------------------------------------------------------


def test_ls_lists_every_run_with_labels_seed_state_metrics_and_size(store_with_runs, capsys):
    spec, store, ids, orphan = store_with_runs
    rc, out = run_cli(["runs", "ls", "--store", str(store.root), "--json"], capsys)
    assert rc == 0
    rows = {r["id"]: r for r in json.loads(out)}
    assert set(rows) == {*ids.values(), orphan}
    pac0 = rows[ids["pac@seed=0"]]
    assert pac0["labels"] == ["t:pac@seed=0"] and pac0["seed"] == 0 and pac0["state"] == "done"
    assert pac0["stale"] is False and pac0["metrics"]["abs_rel"] == 0.30 and pac0["commit"].startswith("abc123")
    assert pac0["size_bytes"] == files_size(store.run_dir(ids["pac@seed=0"])) > 1000
    assert 0 <= pac0["age_s"] < 600
    assert rows[orphan]["labels"] == [] and rows[orphan]["state"] == "pending" and rows[orphan]["metrics"] is None
    # the runs of a sweep, in its order, labelled by it; the table shows the report's columns
    rc, out = run_cli(["runs", "ls", str(spec.path), "--store", str(store.root), "--json"], capsys)
    assert [r["id"] for r in json.loads(out)] == [v.id for v in spec.variants]
    rc, out = run_cli(["runs", "ls", "--store", str(store.root)], capsys)
    assert "t:conv@seed=1" in out and "5 runs in" in out and "4 done, 1 pending" in out and "abs_rel" in out


def test_a_run_is_named_by_id_unique_prefix_or_sweep_label_and_seed(store_with_runs, tmp_path):
    spec, store, ids, orphan = store_with_runs
    rid = ids["conv@seed=1"]
    assert resolve(store, rid) == rid
    assert resolve(store, "t:conv@seed=1") == rid and resolve(store, "t:conv@1") == rid
    unique = next(n for n in range(1, 13) if sum(i.startswith(rid[:n]) for i in store.ids()) == 1)
    assert resolve(store, rid[:unique]) == rid
    with pytest.raises(RunsError, match=r"t:conv: 'conv' has several seeds in sweep t: add one, e\.g\. t:conv@0"):
        resolve(store, "t:conv")
    with pytest.raises(RunsError, match=r"nope:conv: no sweep 'nope' in .*index\.json \(sweeps: t\)"):
        resolve(store, "nope:conv")
    with pytest.raises(RunsError, match=r"t:pac@7: no label 'pac@7' in sweep t"):
        resolve(store, "t:pac@7")
    with pytest.raises(RunsError, match="zzzz: no run with this id or id prefix"):
        resolve(store, "zzzz")
    make_run(store, load_config("cpu", {"seed": 5}), name="abc111")
    make_run(store, load_config("cpu", {"seed": 6}), name="abc222")
    with pytest.raises(RunsError, match=r"abc: id prefix of 2 runs .*\(abc111, abc222\): give more digits"):
        resolve(store, "abc")
    # a one-seed sweep keys its runs by label alone; LABEL@SEED still finds the run of that seed
    one = tmp_path / "one.yaml"
    one.write_text(SPEC.replace("name: t", "name: one").replace("seeds: [0, 1]\n", ""))
    store.register([load_sweep(one)])
    assert resolve(store, "one:pac") == resolve(store, "one:pac@0") == ids["pac@seed=0"]
    with pytest.raises(RunsError, match="no label 'pac@1' in sweep one"):
        resolve(store, "one:pac@1")


def test_show_gives_the_resolved_config_status_metrics_and_commit(store_with_runs, capsys):
    spec, store, ids, _ = store_with_runs
    rc, out = run_cli(["runs", "show", "t:pac@1", "--store", str(store.root), "--json"], capsys)
    shown = json.loads(out)
    assert rc == 0 and shown["id"] == ids["pac@seed=1"]
    assert shown["config"]["model"]["pathway"] == "pac" and shown["config"]["seed"] == 1
    assert shown["status"]["state"] == "done" and shown["status"]["attempts"] == 1
    assert shown["metrics"]["a1"] == 0.50 and shown["commit"] == "abc123" + ids["pac@seed=1"][:4]
    rc, out = run_cli(["runs", "show", ids["pac@seed=1"], "--store", str(store.root)], capsys)
    assert "state: done" in out and "abs_rel: 0.2500" in out and "pathway: pac" in out and "commit: abc123" in out


def test_diff_shows_only_the_keys_that_differ_then_the_metrics_side_by_side(store_with_runs, capsys):
    spec, store, ids, orphan = store_with_runs
    rc, out = run_cli(["runs", "diff", "t:pac@0", "t:conv@1", "--store", str(store.root), "--json"], capsys)
    result = json.loads(out)
    assert result["config"] == {"model.pathway": ["pac", "conv"], "seed": [0, 1]}
    assert list(result["metrics"]) == ["abs_rel", "a1", "global_step"]  # the registry's first, then the rest
    assert result["metrics"]["abs_rel"] == [0.30, 0.10] and result["metrics"]["global_step"] == [6, 6]
    # a run without metrics: None on its side
    d = diff(view(store, ids["pac@seed=0"]), view(store, orphan))
    assert d["config"] == {"optim.lr": [0.0003, 0.001]} and d["metrics"]["abs_rel"] == [0.30, None]
    rc, out = run_cli(["runs", "diff", "t:pac@0", "t:conv@1", "--store", str(store.root)], capsys)
    assert "model.pathway" in out and "optim.lr" not in out and "0.1000" in out


def test_changed_keys_counts_a_missing_key_as_changed():
    assert changed_keys([{"a": {"b": 1, "c": 2}}, {"a": {"b": 1, "c": 3}}, None]) == ["a.c"]
    assert changed_keys([{"a": 1}, {"a": 1, "b": [1]}]) == ["b"]
    assert changed_keys([{"a": [1, 2]}, {"a": [1, 2]}]) == []


def test_compare_keeps_the_changed_keys_and_sorts_in_the_metrics_direction(store_with_runs, capsys):
    spec, store, ids, orphan = store_with_runs
    base = ["runs", "compare", str(spec.path), "--store", str(store.root), "--json"]
    rc, out = run_cli([*base, "--sort", "abs_rel"], capsys)
    table = json.loads(out)
    assert table["keys"] == ["model.pathway", "seed"]
    assert [r["id"] for r in table["runs"]] == [ids[k] for k in ("conv@seed=1", "conv@seed=0", "pac@seed=1",
                                                                 "pac@seed=0")]
    assert table["runs"][0]["values"] == {"model.pathway": "conv", "seed": 1}
    rc, out = run_cli([*base, "--sort", "a1"], capsys)  # higher is better: the same order
    assert [r["id"] for r in json.loads(out)["runs"]][0] == ids["conv@seed=1"]
    # a spec plus a run named by id: the orphan's lr now differs too; without metrics it sorts last
    rc, out = run_cli(["runs", "compare", str(spec.path), orphan[:8], "--store", str(store.root), "--json",
                       "--sort", "a1"], capsys)
    table = json.loads(out)
    assert table["keys"] == ["model.pathway", "optim.lr", "seed"] and table["runs"][-1]["id"] == orphan
    assert cli.main([*base, "--sort", "iou"]) == 2
    assert "error: --sort: unknown metric 'iou': expected one of abs_rel" in capsys.readouterr().err
    views = sort_views(list_views(store), "abs_rel")
    assert [v.id for v in views][-1] == orphan
    rc, out = run_cli(["runs", "compare", str(spec.path), "--store", str(store.root), "--sort", "abs_rel"], capsys)
    assert "4 runs, 2 keys differ, best abs_rel first" in out
    # a run of the sweep not started yet is in the table, configured as the sweep says
    shutil.rmtree(store.run_dir(ids["pac@seed=1"]))
    rc, out = run_cli(base, capsys)
    rows = {r["id"]: r for r in json.loads(out)["runs"]}
    assert json.loads(out)["keys"] == ["model.pathway", "seed"]
    assert rows[ids["pac@seed=1"]]["state"] == "pending" and rows[ids["pac@seed=1"]]["values"]["seed"] == 1


def test_rm_removes_atomically_drops_the_index_entry_and_never_a_running_run(store_with_runs, capsys):
    spec, store, ids, orphan = store_with_runs
    gone = ids["pac@seed=0"]
    size = files_size(store.run_dir(gone))
    rc, out = run_cli(["runs", "rm", "t:pac@0", "--store", str(store.root), "--json"], capsys)
    assert rc == 0 and json.loads(out) == {"removed": {gone: size}, "held": {}, "freed_bytes": size}
    assert not store.run_dir(gone).exists() and gone not in store.ids()
    assert "pac@seed=0" not in store.index()["t"] and store.index()["t"]["pac@seed=1"] == ids["pac@seed=1"]
    assert list((store.root / ".trash").iterdir()) == []
    # a run whose lease a live process holds (this one) is never removed
    held_id = ids["conv@seed=0"]
    lease = Lease.claim(store.run_dir(held_id))
    try:
        assert store.state(held_id) == "done" and store.lease(held_id)["pid"] == os.getpid()
        rc, out = run_cli(["runs", "rm", held_id, ids["conv@seed=1"], "--store", str(store.root)], capsys)
        assert rc == 1 and f"kept {held_id}: running (pid {os.getpid()}" in out
        assert store.run_dir(held_id).is_dir() and (store.run_dir(held_id) / "metrics.json").is_file()
        assert not store.run_dir(ids["conv@seed=1"]).exists()
        assert store.index()["t"]["conv@seed=0"] == held_id
    finally:
        lease.release()
    # every name is checked before any removal
    assert cli.main(["runs", "rm", ids["pac@seed=1"], "nosuchrun", "--store", str(store.root)]) == 2
    assert "error: nosuchrun: no run with this id" in capsys.readouterr().err
    assert store.run_dir(ids["pac@seed=1"]).is_dir()


def test_gc_lists_unreferenced_runs_as_a_dry_run_and_deletes_them_with_yes(store_with_runs, capsys):
    spec, store, ids, orphan = store_with_runs
    second = make_run(store, load_config("cpu", {"device": "cpu", "optim.lr": 2e-3}), {"abs_rel": 0.5}, payload=3000)
    sizes = {rid: files_size(store.run_dir(rid)) for rid in (orphan, second)}
    base = ["runs", "gc", str(spec.path), "--store", str(store.root)]
    rc, out = run_cli([*base, "--json"], capsys)
    plan = json.loads(out)
    assert plan["dry_run"] is True and {r["id"] for r in plan["runs"]} == {orphan, second}
    assert plan["freed_bytes"] == sum(sizes.values()) and all(r["reasons"] == ["unreferenced"] for r in plan["runs"])
    assert store.run_dir(orphan).is_dir() and store.run_dir(second).is_dir()  # a dry run deletes nothing
    rc, out = run_cli(base, capsys)
    assert "dry run" in out and "--yes" in out and orphan in out
    # --yes deletes them, except one that is running
    lease = Lease.claim(store.run_dir(second))
    try:
        rc, out = run_cli([*base, "--yes", "--json"], capsys)
    finally:
        lease.release()
    result = json.loads(out)
    assert result["removed"] == {orphan: sizes[orphan]} and list(result["held"]) == [second]
    assert not store.run_dir(orphan).exists() and store.run_dir(second).is_dir()
    assert sorted(store.ids()) == sorted([*ids.values(), second])
    rc, out = run_cli([*base, "--yes"], capsys)
    assert f"removed {second}" in out and sorted(store.ids()) == sorted(ids.values())
    rc, out = run_cli(base, capsys)
    assert "nothing to delete" in out


def test_gc_stale_selects_the_runs_trained_by_other_code(store_with_runs, capsys):
    spec, store, ids, orphan = store_with_runs
    stale_id = ids["pac@seed=1"]
    # staleness is the sweep layer's rule (softennet.sweep.stale): a recorded code digest that is not today's
    recorded = read_run_fingerprint(store.run_dir(stale_id))
    atomic_write_json(store.run_dir(stale_id) / "fingerprint.json",
                      {**recorded, "code": {**recorded["code"], "digest": "0" * 16}})
    plan = gc_plan(store, stale=True)
    assert [(item.run.id, item.reasons) for item in plan] == [(stale_id, ["stale"])] and plan[0].run.stale
    assert plan[0].run.stale_reason.startswith("code changed: digest 0000000000000000")
    both = {item.run.id: item.reasons for item in gc_plan(store, [spec], stale=True)}
    assert both == {stale_id: ["stale"], orphan: ["unreferenced"]}
    rc, out = run_cli(["runs", "gc", "--stale", "--yes", "--store", str(store.root)], capsys)
    assert f"removed {stale_id}" in out and not store.run_dir(stale_id).exists() and store.run_dir(orphan).is_dir()
    with pytest.raises(RunsError, match="give the sweep specs whose runs to keep, or --stale"):
        gc_plan(store)


def test_a_deletion_left_half_done_is_finished_by_the_next_one(store_with_runs):
    spec, store, ids, orphan = store_with_runs
    leftover = store.root / ".trash" / "deadbeef.1234"
    (leftover / "checkpoints").mkdir(parents=True)
    (leftover / "checkpoints" / "last.pt").write_bytes(b"x" * 10)
    assert ".trash" not in store.ids()
    assert store.remove(orphan) is None
    assert list((store.root / ".trash").iterdir()) == []
    assert store.remove("never-there") is None  # nothing to remove is no error


def test_size_and_age_text():
    assert runs_view.fmt_size(999) == "999 B" and runs_view.fmt_size(1500) == "1.5 kB"
    assert runs_view.fmt_size(257_400_000) == "257.4 MB" and runs_view.fmt_size(3 * 10**12) == "3000.0 GB"
    assert runs_view.fmt_age(None) == "-" and runs_view.fmt_age(59) == "59s" and runs_view.fmt_age(3 * 3600 + 5) == "3h"
    assert runs_view.fmt_age(2 * 86400) == "2d" and runs_view.fmt_age(61) == "1m"


def test_a_run_another_process_trains_is_kept_and_removable_once_that_process_is_gone(store_with_runs):
    spec, store, ids, orphan = store_with_runs
    run_dir = store.run_dir(orphan)
    code = ("import sys, time; from pathlib import Path; from softennet.sweep.lease import Lease; "
            "lease = Lease.claim(Path(sys.argv[1])); print('held' if lease else 'busy', flush=True); time.sleep(120)")
    holder = subprocess.Popen([sys.executable, "-c", code, str(run_dir)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[1])
    try:
        assert holder.stdout.readline().strip() == "held"
        assert store.state(orphan) == "running"
        held = store.remove(orphan)
        assert held["pid"] == holder.pid and run_dir.is_dir() and (run_dir / "config.yaml").is_file()
    finally:
        holder.kill()
        holder.wait()
    assert store.remove(orphan) is None and not run_dir.exists()  # its holder died: the lease is stale
