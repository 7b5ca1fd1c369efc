"""End to end: real ``softennet sweep run`` on tiny phantom variants (inline, local pool, ray), a failing
variant with retries, kill -9 mid-way and rerun, and two concurrent runs on one store."""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from softennet.cli import main
from softennet.sweep.spec import load_sweep
from softennet.sweep.store import RunStore

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "sweeps" / "smoke.yaml"

pytestmark = pytest.mark.slow


@pytest.fixture
def env(phantom_cache, monkeypatch):
    monkeypatch.setenv("SOFTENNET_CACHE", str(phantom_cache))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    e = dict(os.environ)
    e["PYTHONUNBUFFERED"] = "1"
    return e


def sweep(args, env, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "softennet.cli", "sweep", *map(str, args)], env=env,
                          capture_output=True, text=True, timeout=kw.pop("timeout", 600), **kw)


def log_count(store: RunStore, rid: str, pattern: str) -> int:
    path = store.run_dir(rid) / "log.txt"
    return len(re.findall(pattern, path.read_text())) if path.exists() else 0


def assert_trained_once(store: RunStore, ids):
    for rid in ids:
        st = store.status(rid)
        assert st["state"] == "done", (rid, st)
        assert [h["outcome"] for h in st["history"]].count("done") == 1, st["history"]
        assert log_count(store, rid, r"train_started") == 1, (store.run_dir(rid) / "log.txt").read_text()
        assert {"abs_rel", "lumen_iou"} & set(store.metrics(rid))


def test_inline_failure_is_recorded_others_continue_retries_and_rerun_skips(tmp_path, env, capsys, tiny_sweep):
    path = tiny_sweep(tmp_path, [
        {"label": "broken", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none",
                                          "model.pretrained": str(tmp_path / "no-such-weights.pt")}},
        {"label": "lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none"}},
    ], retries=1)
    spec = load_sweep(path)
    broken, ok = spec.variant("broken").id, spec.variant("lumen").id
    store_root = tmp_path / "runs"
    rc = main(["sweep", "run", str(path), "--store", str(store_root), "--executor", "inline", "--quiet"])
    out = capsys.readouterr()
    assert rc == 1
    assert f"FAILED broken ({broken})" in out.err and str(store_root / broken / "log.txt") in out.err
    store = RunStore(store_root)
    assert store.state(ok) == "done", store.status(ok)
    st = store.status(broken)
    assert st["state"] == "failed" and st["attempts"] == 2  # one retry
    assert [h["outcome"] for h in st["history"]] == ["failed", "failed"]
    assert "no-such-weights.pt" in st["error"] and "Traceback" in st["traceback"]
    log = (store_root / broken / "log.txt").read_text()
    assert "attempt 2 failed" in log and "Traceback" in log
    assert store.index() == {"tiny": {"broken": broken, "lumen": ok}}

    # status shows it; a rerun retrains nothing that is done
    assert main(["sweep", "status", str(path), "--store", str(store_root), "--json"]) == 0
    rows = {r["label"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["lumen"]["state"] == "done" and rows["broken"]["state"] == "failed"
    assert rows["lumen"]["metrics"]["lumen_iou"] == store.metrics(ok)["lumen_iou"]
    before = (store_root / ok / "status.json").read_text()
    assert main(["sweep", "run", str(path), "--store", str(store_root), "--executor", "inline", "--quiet",
                 "--retries", "0"]) == 1
    assert "1 already done, 0 trained now" in capsys.readouterr().out
    assert (store_root / ok / "status.json").read_text() == before
    assert store.status(broken)["attempts"] == 3


def test_kill_9_mid_way_then_rerun_resumes_and_trains_nothing_twice(tmp_path, env):
    """The smoke sweep with 2 local workers, killed -9 once a run is done and another has a
    checkpoint, then rerun to the end."""
    store_root = tmp_path / "runs"
    store = RunStore(store_root)
    ids = [v.id for v in load_sweep(SMOKE).variants]
    proc = subprocess.Popen([sys.executable, "-m", "softennet.cli", "sweep", "run", str(SMOKE), "--store",
                             str(store_root), "--workers", "2", "--quiet"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    done_at_kill, ckpt_at_kill = [], []
    deadline = time.time() + 600
    try:
        while time.time() < deadline and proc.poll() is None:
            done = [i for i in ids if store.metrics(i) is not None]
            mid = [i for i in ids if i not in done and (store.run_dir(i) / "lease.json").exists()
                   and (store.run_dir(i) / "checkpoints" / "last.pt").exists()]
            if done and mid:
                os.kill(proc.pid, signal.SIGKILL)
                done_at_kill, ckpt_at_kill = done, mid
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and not done_at_kill:
            proc.kill()
        proc.wait()
    assert done_at_kill and ckpt_at_kill, f"never saw a finished and a checkpointed run at once: {proc.stdout.read()}"
    # the workers die with the sweep process (their watchdog notices within a second)
    deadline = time.time() + 30
    while any(store.lease(i) for i in ids) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(store.lease(i) for i in ids), "a worker outlived the killed sweep process"
    done_at_kill = [i for i in ids if store.metrics(i) is not None]
    ckpt_at_kill = [i for i in ckpt_at_kill if i not in done_at_kill]
    snapshot = {i: (store.run_dir(i) / "status.json").read_text() for i in done_at_kill}
    # the next run takes the stale leases over
    res = sweep(["run", SMOKE, "--store", store_root, "--workers", "2", "--json"], env)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout)
    assert sorted(summary["already_done"]) == sorted(done_at_kill)
    assert not set(summary["trained"]) & set(done_at_kill)
    assert sorted(summary["trained"] + summary["already_done"]) == sorted(ids)
    for i in done_at_kill:  # finished runs were not retrained (at most their status was closed)
        assert store.status(i)["history"][:-1] == json.loads(snapshot[i]).get("history", [])[:-1]
        assert store.status(i)["attempts"] == json.loads(snapshot[i])["attempts"]
    for i in ckpt_at_kill:  # interrupted runs resumed from their checkpoints
        hist = store.status(i)["history"]
        assert hist[-1]["outcome"] == "done" and hist[-1]["resumed"] is True
        assert [h["outcome"] for h in hist[:-1]] == ["lost"] * (len(hist) - 1)
        assert log_count(store, i, r"resumed from .*last\.pt") >= 1
    assert_trained_once(store, ids)
    assert sorted(p.name for p in store_root.iterdir() if p.is_dir() and not p.name.startswith(".")) == sorted(ids)
    assert not list((store_root / ".markers").iterdir())  # the killed driver's marker went with the next run
    assert not any((store.run_dir(i) / "lease.json").exists() for i in ids)
    # one fresh worker process per attempt; each of the 2 workers got half of the CPUs
    pids = [h["pid"] for i in ids for h in store.status(i)["history"]]
    assert len(pids) == len(set(pids))
    cpus = len(os.sched_getaffinity(0))
    for i in ids:
        assert json.loads((store.run_dir(i) / "env.json").read_text())["torch_threads"] == max(1, cpus // 2)
    plan = sweep(["plan", SMOKE, "--store", store_root, "--json"], env)
    assert {r["state"] for r in json.loads(plan.stdout)} == {"done"}


def test_two_concurrent_sweep_runs_train_each_variant_once(tmp_path, env, tiny_sweep):
    path = tiny_sweep(tmp_path, [{"label": "lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none"}}],
                      seeds=[0, 1, 2, 3])
    store_root = tmp_path / "runs"
    cmd = [sys.executable, "-m", "softennet.cli", "sweep", "run", str(path), "--store", str(store_root),
           "--workers", "1", "--json", "--quiet"]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    try:
        outs = [p.communicate(timeout=600) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    summaries = [json.loads(out) for out, _ in outs]
    ids = [v.id for v in load_sweep(path).variants]
    assert len(set(ids)) == 4
    trained = summaries[0]["trained"] + summaries[1]["trained"]
    assert sorted(trained) == sorted(ids)  # each trained by exactly one of the two
    for s in summaries:  # and each process saw the other's runs finish
        assert sorted(s["trained"] + s["by_others"]) == sorted(ids)
    store = RunStore(store_root)
    assert_trained_once(store, ids)
    for i in ids:
        assert store.status(i)["attempts"] == 1


def test_smoke_sweep_through_ray_on_a_local_two_cpu_cluster(tmp_path, env):
    pytest.importorskip("ray", reason="ray is an optional dependency (pip install 'softennet[ray]'); CI installs it")
    store_root = tmp_path / "runs"
    plan = sweep(["plan", SMOKE, "--store", store_root, "--json"], env)
    planned = [r["id"] for r in json.loads(plan.stdout)]
    res = sweep(["run", SMOKE, "--store", store_root, "--executor", "ray", "--ray-local", "--ray-cpus", "2",
                 "--json", "--quiet"], env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert sorted(json.loads(res.stdout)["trained"]) == sorted(planned)
    store = RunStore(store_root)
    assert_trained_once(store, planned)
    assert sorted(store.index()["smoke"].values()) == sorted(planned)


def test_ctrl_c_stops_cleanly_and_the_rerun_resumes(tmp_path, env, tiny_sweep):
    path = tiny_sweep(tmp_path, [{"label": "lumen", "overrides": {"model.tasks": ["lumen"], "model.pathway": "none",
                                                                  "train.max_steps_per_epoch": 3}}])
    rid = load_sweep(path).variants[0].id
    store_root = tmp_path / "runs"
    store = RunStore(store_root)
    proc = subprocess.Popen([sys.executable, "-m", "softennet.cli", "sweep", "run", str(path), "--store",
                             str(store_root), "--quiet"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.time() + 600
        while time.time() < deadline and proc.poll() is None:
            if (store.run_dir(rid) / "checkpoints" / "last.pt").exists() and store.metrics(rid) is None:
                proc.send_signal(signal.SIGINT)  # what Ctrl-C delivers to the sweep process
                break
            time.sleep(0.05)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    if store.metrics(rid) is not None:
        pytest.skip("the run finished before the interrupt landed (machine too fast for this window)")
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted: rerun the same command to resume" in err
    st = store.status(rid)
    assert st["state"] == "pending" and st["lease"] is None
    assert st["history"][-1]["outcome"] == "interrupted"
    assert "interrupted; rerun to resume" in (store.run_dir(rid) / "log.txt").read_text()
    res = sweep(["run", path, "--store", store_root, "--json", "--quiet"], env)
    assert res.returncode == 0, res.stderr[-2000:]
    hist = store.status(rid)["history"]
    assert [h["outcome"] for h in hist] == ["interrupted", "done"] and hist[-1]["resumed"] is True
    assert_trained_once(store, [rid])


def test_local_workers_split_cpu_threads_and_get_one_cuda_device_each(monkeypatch):
    from softennet.errors import UserError
    from softennet.sweep.executors import LocalExecutor, cuda_devices

    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5")
    assert cuda_devices() == ["3", "5"]
    ex = LocalExecutor(workers=3, cpus=16, preload=False)
    assert ex.threads == 5 and ex.slots == 3
    envs = [ex._env(slot) for slot in range(3)]
    assert [e["CUDA_VISIBLE_DEVICES"] for e in envs] == ["3", "5", "3"]  # round robin over the devices
    assert {e["OMP_NUM_THREADS"] for e in envs} == {"5"}
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "-1")
    assert cuda_devices() == []
    assert "CUDA_VISIBLE_DEVICES" not in LocalExecutor(workers=2, cpus=2, preload=False)._env(0)
    with pytest.raises(UserError, match="--workers: expected a positive number of workers, got 0"):
        LocalExecutor(workers=0)


def test_ray_executor_without_a_cluster_says_how_to_get_one(monkeypatch):
    pytest.importorskip("ray", reason="ray is an optional dependency (pip install 'softennet[ray]'); CI installs it")
    from softennet.errors import UserError
    from softennet.sweep.executors import make_executor

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    with pytest.raises(UserError, match=r"--executor ray: no cluster to join: set RAY_ADDRESS, pass --address "
                                        r"HOST:PORT, or pass --ray-local"):
        make_executor("ray")
    with pytest.raises(UserError, match=r"--executor: unknown executor 'slurm': expected one of inline, local, ray"):
        make_executor("slurm")
