"""Run store: leases (exclusive across processes, heartbeats, stale takeover), states, the index."""
import json
import multiprocessing as mp
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from softennet.runfiles import CorruptFileError
from softennet.sweep import lease as lease_mod
from softennet.sweep.lease import Lease, is_stale, pid_start_time, read_lease
from softennet.sweep.state import Attempt, Outcome, RunState, RunStatus
from softennet.sweep.store import RunStore
from softennet.sweep.worker import record_crash, repair_done

CTX = mp.get_context("fork")


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _claim_many(run_dir, barrier, done, results, i):
    barrier.wait()
    got = Lease.claim(Path(run_dir))
    results.put((i, got is not None))
    done.wait()  # the winner holds its lease until everyone has tried
    if got is not None:
        got.release()


def _race(run_dir: Path, n: int = 6) -> list[int]:
    barrier, done, results = CTX.Barrier(n), CTX.Barrier(n), CTX.Queue()
    procs = [CTX.Process(target=_claim_many, args=(str(run_dir), barrier, done, results, i)) for i in range(n)]
    for p in procs:
        p.start()
    out = [results.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    return sorted(i for i, won in out if won)


def test_claim_is_exclusive_and_release_frees(tmp_path):
    run = tmp_path / "r1"
    first = Lease.claim(run)
    assert first is not None and first.previous is None
    info = read_lease(run)
    assert info["pid"] == os.getpid() and info["token"] == first.token and info["pid_start"] == pid_start_time(os.getpid())
    assert Lease.claim(run) is None  # held by a live process (this one)
    first.release()
    assert read_lease(run) is None
    again = Lease.claim(run)
    assert again is not None
    again.release()


def test_exactly_one_of_many_processes_wins_a_free_lease(tmp_path):
    for trial in range(3):
        winners = _race(tmp_path / f"free{trial}")
        assert len(winners) == 1, winners


def test_exactly_one_of_many_processes_takes_over_a_stale_lease(tmp_path):
    for trial in range(3):
        run = tmp_path / f"stale{trial}"
        run.mkdir()
        (run / "lease.json").write_text(json.dumps({"pid": _dead_pid(), "host": lease_mod.hostname(),
                                                    "token": "old", "heartbeat": time.time()}))
        winners = _race(run)
        assert len(winners) == 1, winners
        assert not (run / "lease.json.break").exists()


def test_staleness_rules(tmp_path):
    me = {"pid": os.getpid(), "host": lease_mod.hostname(), "pid_start": pid_start_time(os.getpid()),
          "heartbeat": 0.0}
    assert not is_stale(me)  # same host, alive: heartbeat age does not matter
    assert is_stale({**me, "pid": _dead_pid()})
    assert is_stale({**me, "pid_start": "1"})  # the pid was reused by another process
    other = {"pid": 1, "host": "elsewhere.invalid", "heartbeat": 1000.0}
    assert is_stale(other, timeout=60, now=1061.0)
    assert not is_stale(other, timeout=60, now=1059.0)


def test_heartbeat_refreshes_and_detects_loss(tmp_path):
    run = tmp_path / "hb"
    held = Lease.claim(run)
    before = read_lease(run)["heartbeat"]
    time.sleep(0.02)
    assert held.heartbeat() is True
    assert read_lease(run)["heartbeat"] > before
    held.start_heartbeat(interval=0.05)
    time.sleep(0.3)
    assert read_lease(run)["heartbeat"] > before + 0.05
    # another process decided we were dead and took the lease over
    theirs = run / ".theirs.tmp"  # written whole, then renamed in, as every lease is
    theirs.write_text(json.dumps({**read_lease(run), "token": "theirs"}))
    os.replace(theirs, run / "lease.json")
    time.sleep(0.3)
    assert held.lost
    held.release()
    assert read_lease(run)["token"] == "theirs"  # release never removes someone else's lease


def test_leftover_break_lock_is_cleaned(tmp_path, monkeypatch):
    run = tmp_path / "brk"
    run.mkdir()
    (run / "lease.json").write_text(json.dumps({"pid": _dead_pid(), "host": lease_mod.hostname(), "token": "t",
                                                "heartbeat": 0}))
    brk = run / "lease.json.break"
    brk.write_text("")
    os.utime(brk, (time.time() - 3600, time.time() - 3600))
    got = Lease.claim(run)  # the old break lock is removed on the first try, the stale lease on a later one
    assert got is not None and got.previous["token"] == "t"
    got.release()


def test_stale_lease_of_a_killed_process_is_taken_over(tmp_path):
    run = tmp_path / "killed"
    code = ("import sys, time; from pathlib import Path; from softennet.sweep.lease import Lease;"
            "l = Lease.claim(Path(sys.argv[1])); print('held' if l else 'busy', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(run)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        store = RunStore(tmp_path)
        assert store.state("killed") == "running"
        assert store.lease("killed")["pid"] == proc.pid
        assert store.claim("killed") is None
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert store.state("killed") == "pending"
        taken = store.claim("killed")
        assert taken is not None and taken.previous["pid"] == proc.pid
        taken.release()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_states_from_files(tmp_path):
    store = RunStore(tmp_path)
    assert store.state("abc") == "pending" and store.status("abc")["attempts"] == 0
    assert store.metrics("abc") is None
    d = store.run_dir("abc")
    d.mkdir()
    (d / "metrics.json").write_text("{not json")
    # every run file is written atomically, so a corrupt one was damaged from outside: an error naming
    # it, never a silent "pending" that would retrain over it
    with pytest.raises(CorruptFileError, match=r"abc/metrics\.json: not valid JSON"):
        store.state("abc")
    (d / "metrics.json").unlink()
    assert store.state("abc") == "pending"
    store.write_status("abc", RunStatus(state=RunState.FAILED, attempts=2, error="boom"))
    assert store.state("abc") == "failed"
    st = store.status("abc")
    assert (st["state"], st["attempts"], st["error"], st["lease"]) == ("failed", 2, "boom", None)
    held = store.claim("abc")
    assert store.state("abc") == "running" and store.status("abc")["lease"]["token"] == held.token
    held.release()
    store.write_status("abc", RunStatus(state=RunState.RUNNING, attempts=3))  # its process died: no live lease
    assert store.state("abc") == "pending"
    (d / "metrics.json").write_text(json.dumps({"abs_rel": 0.5}))
    assert store.state("abc") == "done" and store.metrics("abc") == {"abs_rel": 0.5}
    assert store.ids() == ["abc"]


def test_record_crash_marks_the_attempt_failed(tmp_path):
    store = RunStore(tmp_path)
    d = store.run_dir("x1")
    d.mkdir()
    store.write_status("x1", RunStatus(state=RunState.RUNNING, attempts=1,
                                       history=[Attempt(attempt=1, pid=_dead_pid())]))
    (d / "lease.json").write_text(json.dumps({"pid": _dead_pid(), "host": lease_mod.hostname(), "token": "z",
                                              "heartbeat": 0}))
    assert record_crash(store, "x1", "worker process 123 died without a result (killed by signal 9)")
    st = store.status("x1")
    assert st["state"] == "failed" and "signal 9" in st["error"]
    assert st["history"][-1]["outcome"] == "crashed"
    assert "worker crashed" in (d / "log.txt").read_text()
    assert read_lease(d) is None


def test_a_done_run_keeps_no_lease_of_a_process_killed_after_its_last_status_write(tmp_path):
    """Killed between writing status done and releasing its lease: the next sweep run's repair
    removes the dead holder's lease (a live holder's is left alone)."""
    store = RunStore(tmp_path)
    d = store.run_dir("x2")
    d.mkdir()
    store.write_status("x2", RunStatus(state=RunState.DONE, attempts=1, history=[Attempt(attempt=1, pid=_dead_pid())]))
    (d / "metrics.json").write_text(json.dumps({"abs_rel": 0.5}))
    (d / "lease.json").write_text(json.dumps({"pid": _dead_pid(), "host": lease_mod.hostname(), "token": "z",
                                              "heartbeat": 0}))
    assert repair_done(store, "x2") and not (d / "lease.json").exists()
    held = store.claim("x2")
    assert repair_done(store, "x2") and (d / "lease.json").exists()  # ours, alive: kept
    held.release()
    assert store.status("x2")["state"] == "done" and store.metrics("x2") == {"abs_rel": 0.5}


def _register(root, name):
    spec = SimpleNamespace(name=name, index_name=name, partial=False,
                           variants=[SimpleNamespace(key=f"{name}-{i}", id=f"{name}{i}") for i in range(20)])
    for _ in range(10):
        RunStore(root).register([spec])


def test_index_updates_from_concurrent_processes_all_survive(tmp_path):
    procs = [CTX.Process(target=_register, args=(str(tmp_path), f"s{i}")) for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    index = RunStore(tmp_path).index()
    assert sorted(index) == ["s0", "s1", "s2", "s3"]
    assert index["s2"]["s2-5"] == "s25"
    assert RunStore(tmp_path).labels("s37") == ["s3:s3-7"]


@pytest.mark.parametrize("bad", ["", "{", "[]"])
def test_a_corrupt_status_or_lease_is_an_error_naming_it(tmp_path, bad):
    # both are written whole before they are renamed or linked into place: a corrupt one was damaged
    # from outside, and guessing its state could retrain over a finished run or steal a live lease
    store = RunStore(tmp_path)
    d = store.run_dir("q")
    d.mkdir()
    (d / "status.json").write_text(bad)
    with pytest.raises(CorruptFileError, match=r"q/status\.json: .*run status"):
        store.read_status("q")
    (d / "status.json").unlink()
    assert store.read_status("q") == RunStatus() and store.state("q") == "pending"
    (d / "lease.json").write_text(bad)
    with pytest.raises(CorruptFileError, match=r"q/lease\.json: .*run lease"):
        store.state("q")


def test_select_winner_over_finished_runs(tmp_path):
    import yaml

    from softennet.sweep.select import select_winner
    from softennet.sweep.spec import SweepError, load_sweep

    path = tmp_path / "w.yaml"
    path.write_text(yaml.safe_dump({"name": "w", "base": "cpu", "select": {"metric": "abs_rel", "mode": "min"},
                                    "variants": [{"label": "a"}, {"label": "b", "overrides": {"model.pathway": "conv"}},
                                                 {"label": "c", "overrides": {"model.pathway": "none",
                                                                              "model.tasks": ["lumen"]}},
                                                 {"label": "d", "overrides": {"loss.w_depth": 0.5}}]}))
    spec = load_sweep(path)
    store = RunStore(tmp_path / "runs")
    with pytest.raises(SweepError, match=r"w: no finished run has metric abs_rel \(0 of 4 runs done"):
        select_winner([spec], store)
    values = {"a": {"abs_rel": 0.30, "lumen_iou": 0.5}, "b": {"abs_rel": 0.20, "lumen_iou": 0.7},
              "c": {"lumen_iou": 0.9}, "d": {"abs_rel": 0.20, "lumen_iou": 0.1}}
    for v in spec.variants:
        d = store.run_dir(v.id)
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps(values[v.label]))
    winner, metrics = select_winner([spec], store)
    assert winner.label == "b" and metrics["abs_rel"] == 0.20  # tie with d: the first listed wins
    assert select_winner([spec], store, metric="lumen_iou", mode="max")[0].label == "c"
    assert select_winner([spec], store, metric="abs_rel", mode="max")[0].label == "a"
    with pytest.raises(SweepError, match=r"select: metric: unknown metric 'psnr'"):
        select_winner([spec], store, metric="psnr")


# ---------------------------------------------------------------------------------------------
# status.json: one dataclass, one builder


def _full_status() -> RunStatus:
    history = [Attempt(attempt=i + 1, pid=100 + i, host="h", started=f"t{i}", finished=f"t{i}+", outcome=o,
                       resumed=i > 0)
               for i, o in enumerate([Outcome.LOST, Outcome.INTERRUPTED, Outcome.CRASHED, Outcome.FAILED])]
    history.append(Attempt(attempt=5, pid=200, host="h", started="t5"))  # still open
    return RunStatus(id="abc", state=RunState.RUNNING, attempts=5, lease={"pid": 200, "host": "h", "token": "k"},
                     started="t0", error=None, traceback=None, history=history)


def test_status_round_trips_through_the_dataclass_and_the_file(tmp_path):
    status = _full_status()
    data = json.loads(json.dumps(status.to_json()))  # what the file holds: plain strings, no enum names
    assert data["state"] == "running" and [h["outcome"] for h in data["history"]] == [
        "lost", "interrupted", "crashed", "failed", None]
    assert set(data) == {"id", "state", "attempts", "lease", "started", "finished", "error", "traceback",
                         "wall_s", "history"}
    back = RunStatus.from_json(data, "x/status.json")
    assert back == status and isinstance(back.state, RunState) and isinstance(back.history[0].outcome, Outcome)
    store = RunStore(tmp_path)
    store.write_status("abc", status)
    assert json.loads((store.run_dir("abc") / "status.json").read_text()) == data
    assert store.read_status("abc") == status
    # a file written before the typing (fewer keys) reads with the defaults
    old = RunStatus.from_json({"state": "failed", "attempts": 2, "error": "boom",
                               "history": [{"attempt": 1, "pid": 7, "outcome": None}]}, "old/status.json")
    assert old == RunStatus(state=RunState.FAILED, attempts=2, error="boom", history=[Attempt(attempt=1, pid=7)])


def test_close_attempt_marks_only_the_open_one_and_open_attempt_marks_leftovers_lost():
    status = RunStatus(attempts=1, history=[Attempt(attempt=1, started="t1")])  # its process died
    status.open_attempt("abc", Attempt(attempt=2, started="t2", resumed=True), {"token": "k"})
    assert [h.outcome for h in status.history] == [Outcome.LOST, None]
    assert (status.state, status.attempts, status.started, status.lease) == (RunState.RUNNING, 2, "t1", {"token": "k"})
    status.close_attempt(Outcome.DONE, RunState.DONE, "t3")
    status.close_attempt(Outcome.CRASHED, RunState.FAILED, "t4")  # nothing open any more: the outcome stays
    assert [(h.outcome, h.finished) for h in status.history] == [(Outcome.LOST, None), (Outcome.DONE, "t3")]
    assert status.lease is None


@pytest.mark.parametrize("content, message", [
    ({"state": "exploded", "attempts": 1}, r"status\.json: state: unknown RunState 'exploded': expected one of "
                                           r"done, running, failed, blocked, pending"),
    ({"state": "failed", "history": [{"attempt": 1, "outcome": "vanished"}]},
     r"status\.json: history\[0\]\.outcome: unknown Outcome 'vanished': expected one of done, skipped, busy, lost, "
     r"interrupted, failed, crashed"),
    ({"state": "failed", "colour": "red"}, r"status\.json: colour: unknown key: expected one of id, state"),
    ({"history": [{"pid": 3}]}, r"status\.json: history\[0\]\.attempt: missing"),
    ({"history": {"attempt": 1}}, r"status\.json: history: expected a list of attempts"),
])
def test_a_bad_status_file_is_an_error_naming_the_file_and_key(tmp_path, content, message):
    from softennet.errors import DataError
    from softennet.report.runs import run_state

    store = RunStore(tmp_path)
    d = store.run_dir("bad")
    d.mkdir()
    (d / "status.json").write_text(json.dumps(content))
    path = re.escape(str(d / "status.json"))
    for read in (lambda: store.read_status("bad"), lambda: store.state("bad"), lambda: run_state(d),
                 lambda: run_state(d, store)):
        with pytest.raises(DataError, match=path.replace(r"status\.json", "") + message):
            read()


def test_the_scheduler_handles_every_outcome_and_the_executors_share_one_interface(tmp_path):
    import inspect

    from softennet.sweep.executors import Executor, InlineExecutor, LocalExecutor, RayExecutor
    from softennet.sweep.scheduler import Scheduler

    scheduler = Scheduler([], RunStore(tmp_path), InlineExecutor())
    assert set(scheduler._handlers) == set(Outcome)
    assert scheduler.run().exit_code == 0  # nothing to do
    protocol = {name: inspect.signature(getattr(Executor, name)) for name in ("submit", "wait", "running", "shutdown")}
    for kind in (InlineExecutor, LocalExecutor, RayExecutor):
        for name, sig in protocol.items():
            params = list(inspect.signature(getattr(kind, name)).parameters)
            assert params[:len(sig.parameters)] == list(sig.parameters), (kind.__name__, name, params)
    for ex in (InlineExecutor(), LocalExecutor(workers=1, cpus=1, preload=False)):
        assert isinstance(ex, Executor)
        assert ex.shutdown(interrupt=False) == [] and ex.wait(0.0, on_progress=lambda: None) == []
