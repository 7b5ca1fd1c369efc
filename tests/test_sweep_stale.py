"""End to end, in a copy of the repository: the smoke sweep trains; a statement added to
softennet/losses.py makes its runs stale in ``sweep status --json``; a rerun that fails leaves the old
run in place; ``sweep run --rerun stale`` leaves none stale; ``plan --set`` gives other ids and
``--only`` one run; ``status`` with the spec's path given from another folder finds the runs; the
report footnotes stale rows and ``--strict`` fails on them."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.fixture
def copy(tmp_path, monkeypatch):
    """The package and the smoke sweep in a fresh git repository (its own code, its own commit)."""
    root = tmp_path / "repo"
    shutil.copytree(REPO / "softennet", root / "softennet", ignore=shutil.ignore_patterns("__pycache__"))
    (root / "sweeps").mkdir()
    shutil.copy(REPO / "sweeps" / "smoke.yaml", root / "sweeps" / "smoke.yaml")
    git = ["git", "-c", "user.email=t@example.org", "-c", "user.name=t", "-C", str(root)]
    subprocess.run(["git", "init", "-q", str(root)], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-qm", "copy"], check=True)
    commit = subprocess.run([*git, "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    # the eager PAC: the fused kernel's build records its source path, so the copy's would rebuild it
    # (about a minute), and the suite's next process at the repository's path again
    env = {**os.environ, "PYTHONPATH": str(root), "SOFTENNET_CACHE": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1",
           "OMP_NUM_THREADS": "1", "SOFTENNET_PAC_KERNEL": "eager"}
    env.pop("RAY_ADDRESS", None)
    return root, env, commit


def cli(args, env, cwd, ok=(0,)) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "softennet.cli", *map(str, args)], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode in ok, (args, proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    return proc


def status(env, cwd, spec="sweeps/smoke.yaml") -> list[dict]:
    return json.loads(cli(["sweep", "status", spec, "--json"], env, cwd).stdout)


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_code_changes_make_runs_stale_and_rerun_stale_replaces_them(copy, tmp_path):
    root, env, commit = copy
    cli(["sweep", "run", "sweeps/smoke.yaml", "--workers", "2", "--quiet"], env, root)
    rows = status(env, root)
    assert len(rows) == 4 and {r["state"] for r in rows} == {"done"} and not any(r["stale"] for r in rows)
    assert {r["run_dir"] for r in rows} == {str(root / "runs" / r["id"]) for r in rows}  # the store the spec names
    first = {r["id"]: (root / "runs" / r["id"] / "metrics.json").read_text() for r in rows}

    # the spec given from another folder finds the same finished runs
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    away = status(env, elsewhere, os.path.relpath(root / "sweeps" / "smoke.yaml", elsewhere))
    assert [(r["id"], r["state"]) for r in away] == [(r["id"], "done") for r in rows]

    # a docstring or comment does not change the code digest; a statement does
    losses = root / "softennet" / "losses.py"
    edit(losses, "from __future__ import annotations\n", "from __future__ import annotations\n# a comment\n")
    assert not any(r["stale"] for r in status(env, root))
    losses.write_text(losses.read_text() + "\n_HARNESS_TEST_STATEMENT = 1\n")
    rows = status(env, root)
    assert all(r["stale"] and r["staleness"]["code"] and not r["staleness"]["data"] for r in rows)
    assert {r["staleness"]["commit"] for r in rows} == {commit}
    plain = cli(["sweep", "status", "sweeps/smoke.yaml"], env, root).stdout
    assert "4 done (4 stale)" in plain and "--rerun stale" in plain

    # the report marks those rows and --strict refuses them
    report = cli(["report", "sweeps/smoke.yaml", "--out", tmp_path / "report", "--no-figures", "--format", "md"],
                 env, root)
    md = (tmp_path / "report" / "report.md").read_text()
    assert "built from stale runs" in md and f"code changed since commit {commit[:8]}" in md
    strict = cli(["report", "sweeps/smoke.yaml", "--out", tmp_path / "strict", "--strict", "--no-figures"], env, root,
                 ok=(2,))
    assert "--strict: some rows are built from stale runs" in strict.stderr and report.returncode == 0

    # a plain run reuses them and says so
    reuse = cli(["sweep", "run", "sweeps/smoke.yaml", "--quiet"], env, root)
    assert "4 already done" in reuse.stdout and "4 of the done runs are stale" in reuse.stdout

    # a rerun that fails leaves the old run in place
    changed = losses.read_text()
    losses.write_text(changed + "\n\ndef compute_losses(*args, **kwargs):\n"
                      "    raise RuntimeError('harness test: broken loss')\n")
    lumen = next(r for r in rows if r["label"] == "baseline_lumen")
    failed = cli(["sweep", "run", "sweeps/smoke.yaml", "--rerun", "stale", "--only", "baseline_lumen", "--executor",
                  "inline", "--quiet", "--json"], env, root, ok=(1,))
    assert list(json.loads(failed.stdout)["failed"]) == [lumen["id"]]
    old_dir = root / "runs" / lumen["id"]
    assert (old_dir / "metrics.json").read_text() == first[lumen["id"]]
    assert "harness test: broken loss" in (root / "runs" / ".rerun" / lumen["id"] / "log.txt").read_text()
    assert next(r for r in status(env, root) if r["id"] == lumen["id"])["state"] == "done"

    # the fix: --rerun stale retrains all four from scratch and swaps them in
    losses.write_text(changed)
    done = json.loads(cli(["sweep", "run", "sweeps/smoke.yaml", "--rerun", "stale", "--workers", "2", "--quiet",
                           "--json"], env, root).stdout)
    assert sorted(done["replaced"]) == sorted(first) and done["stale"] == [] and done["failed"] == {}
    rows = status(env, root)
    assert {r["state"] for r in rows} == {"done"} and not any(r["stale"] for r in rows)
    assert not (root / "runs" / ".rerun" / lumen["id"]).exists()
    for r in rows:
        run_dir = root / "runs" / r["id"]
        log = (run_dir / "log.txt").read_text()
        assert "replaced the previous one" in log and not (run_dir / "lease.json").exists()
        history = json.loads((run_dir / "status.json").read_text())["history"]
        # a fresh directory: one attempt, or the failed rerun attempt then this one (nothing to resume)
        expected = ["failed", "done"] if r["id"] == lumen["id"] else ["done"]
        assert [h["outcome"] for h in history] == expected and not any(h["resumed"] for h in history)
        assert log.count("train_started") == len(expected)

    # overrides plan other ids, --only one run
    plan = json.loads(cli(["sweep", "plan", "sweeps/smoke.yaml", "--set", "train.epochs=2", "--json"], env, root).stdout)
    assert len(plan) == 4 and not {r["id"] for r in plan} & set(first)
    assert {r["state"] for r in plan} == {"pending"}
    only = json.loads(cli(["sweep", "plan", "sweeps/smoke.yaml", "--only", "softennet", "--json"], env, root).stdout)
    assert [r["label"] for r in only] == ["softennet"] and only[0]["state"] == "done"
